"""The CI-sized subset of the suite (tests marked ``x64``), run again under JAX_ENABLE_X64=1."""

import os
import subprocess
import sys

import pytest


@pytest.mark.skipif(os.environ.get("JAXMDRL_X64_SUBSET") == "1", reason="already the x64 run")
def test_x64_subset_passes():
    env = dict(os.environ, JAX_ENABLE_X64="1", JAXMDRL_X64_SUBSET="1")
    here = os.path.dirname(__file__)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", here],
        env=env, capture_output=True, text=True, timeout=1500,
    )
    tail = (proc.stdout + proc.stderr)[-4000:]
    # exit code 0: all passed; 5 would mean no test is marked x64, which is a defect too.
    assert proc.returncode == 0, tail
    assert " passed" in proc.stdout, tail
