"""The CI-sized subset of the suite (tests marked ``x64``), run again under JAX_ENABLE_X64=1.

The re-run uses no persistent compilation cache (see the last paragraph). ``test_gp.py::test_posterior_and_lml_match_rw_and_sklearn[matern]``
failed in 3 of about 15 fresh-clone CI runs on this workplace's shared 2-core machine (twice
in this float64 re-run, once in the main suite) and in 1 of 15 back-to-back re-runs of the
subset, each time in a process reading a persistent cache that other processes (here, all
runs, concurrent ones included) had written: with the posterior mean off by up to 42 %,
with the full covariance off, and returning the squared-exponential case's log marginal
likelihood for the Matern kernel (exactly -24.195981, the SE value, against -27.569937;
mean and variance right). The suite's own code is deterministic here, and neither 40
rounds of in-process recompilation nor cache reads of the SE and Matern programs in either
order reproduced it, so the cause (in jaxlib 0.10.2's CPU runtime or its executable cache)
is not established: this isolation is a mitigation, not a proven fix.

It failed once more (session 10, 2026-12-18) with a cache directory that only this re-run
had written, the Matern posterior mean again off by up to 42 %: a process reading its own
entries is enough. The re-run now has no persistent cache at all (its programs are small and
its fresh directory never served another run, so nothing is lost).

Correction (2026-12-19): until then it was not "none". The re-run is started from a
pytest-xdist worker and inherits PYTEST_XDIST_WORKER, and tests/conftest.py appended the
worker's name to JAXMDRL_JAX_CACHE before testing for "off": the re-run read and wrote a
persistent cache in ./off/gw0 (relative to the working directory), kept from one run to
the next in a working copy. The session-10 failure "with a cache directory that only this
re-run had written" was that folder. conftest.py now leaves "off" off; since the Matern
kernel reads one materialised squared distance (gp/_kernels.py, the same day), whether the
flake was the cache or XLA's recomputation of the cancelling r2 is not settled.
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
