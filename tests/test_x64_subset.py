"""The CI-sized subset of the suite (tests marked ``x64``), run again under JAX_ENABLE_X64=1,
in a fresh process with no persistent compilation cache.

History of its one failure, settled 2026-12-20: ``test_gp.py::test_posterior_and_lml_match_
rw_and_sklearn[matern]`` failed in a few of every 15 or so CI runs (mostly in this re-run),
returning the squared-exponential case's log marginal likelihood (exactly -24.195981,
against -27.569937) or a posterior mean off by up to 42 %. Sessions 8-14 blamed the
persistent compilation cache and isolated it; the failure came back without one. The cause
was jaxlib 0.10.2's ``register_dataclass`` (behind ``flax.struct.dataclass``): the tree
structures of ``SquaredExpARD`` and ``Matern52ARD`` (same field names) compared equal
while hashing differently, so when the two happened to share a bucket of jit's cache, the
Matern call ran the squared-exponential program; string hashing is salted per process,
hence the rare, unreproducible failures. Our classes now use ``jaxmdrl.utils.dataclass``,
whose structures include the class (tests/test_pytrees.py).
"""

import os
import subprocess
import sys

import pytest


@pytest.mark.skipif(os.environ.get("JAXMDRL_X64_SUBSET") == "1", reason="already the x64 run")
def test_x64_subset_passes():
    env = dict(os.environ, JAX_ENABLE_X64="1", JAXMDRL_X64_SUBSET="1", JAXMDRL_JAX_CACHE="off")
    here = os.path.dirname(__file__)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-x", "-n", "0", "-p", "no:cacheprovider", here],
        env=env, capture_output=True, text=True, timeout=1500,
    )
    tail = (proc.stdout + proc.stderr)[-4000:]
    # exit code 0: all passed; 5 would mean no test is marked x64, which is a defect too.
    assert proc.returncode == 0, tail
    assert " passed" in proc.stdout, tail
