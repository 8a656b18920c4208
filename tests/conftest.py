"""Strict JAX flags for the whole suite, and a persistent compilation cache.

- ``jax_debug_key_reuse``: a PRNG key used twice in the project's own code fails the
  test. Tests that drive a peer library which reuses keys opt out with the
  ``allow_key_reuse`` fixture.
- The compilation cache (``~/.cache/jaxmdrl-jax``) lets MJX programs compiled by one
  test (or by an earlier run) be reused instead of shrinking what the tests check.
- The suite runs on every core (pytest-xdist, ``-n auto`` in pyproject.toml, whole files
  per worker so module-level caches are shared by a file's tests; measured on the 2-core
  CI machine: a cold run 1,283 s -> 909 s). The workers and the notebook kernels share one
  compilation cache, with JAX's file lock (its LRU mode, which needs ``filelock``), so a
  program one of them compiled is not compiled again by another: the pgella notebook runs
  the very experiment of tests/test_pgella.py (measured alone: the test 45 s cold, then
  the notebook 30 s from the cache; before, it hit only when both ran on one worker).
  Until the afternoon of 2026-12-20 each worker had a cache of its own: the cache was long
  suspected for the one flaky test, tests/test_x64_subset.py, whose cause, found that
  morning, was jit's in-memory cache confusing pytree classes with the same fields (see
  ``jaxmdrl.utils.dataclass``).
- ``JAXMDRL_X64_SUBSET=1`` (set by tests/test_x64_subset.py) runs only tests marked
  ``x64``, under ``JAX_ENABLE_X64=1``.
- One BLAS thread (NumPy, scikit-learn, pycma; inherited by worker processes and notebook
  kernels): on a 2-core machine that XLA already keeps busy, OpenBLAS's threads spin-wait
  on each other's small products (measured: a scikit-learn GP fit 2.7 s -> 0.08 s).
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("JAXMDRL_SMALL", "1")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import jax  # noqa: E402
import pytest  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402  (scikit-learn's dependency)

threadpool_limits(1, user_api="blas")   # in case NumPy was loaded before this file

_CACHE = os.environ.get("JAXMDRL_JAX_CACHE", os.path.expanduser("~/.cache/jaxmdrl-jax"))


def drop_orphan_cache_entries(folder: str) -> list[str]:
    """Remove compiled programs that lack their access-time file, and return their names.

    JAX's LRU cache writes ``KEY-cache`` and then ``KEY-atime``. A process killed between
    the two (a Ctrl-C'd or timed-out run) leaves an orphan, and from then on every write to
    the folder fails (its eviction scan reads the missing file: "Error writing persistent
    compilation cache entry ... FileNotFoundError"), so every later run compiles everything
    again. Run before any worker starts (the suite's controller process)."""
    dropped = []
    for name in os.listdir(folder):
        if name.endswith("-cache") and not os.path.exists(
                os.path.join(folder, name[: -len("-cache")] + "-atime")):
            try:
                os.remove(os.path.join(folder, name))
                dropped.append(name)
            except FileNotFoundError:
                pass
    return dropped


if _CACHE != "off":  # "off": no persistent cache (the x64 re-run, tests/test_x64_subset.py)
    os.makedirs(_CACHE, exist_ok=True)
    if "PYTEST_XDIST_WORKER" not in os.environ:
        drop_orphan_cache_entries(_CACHE)
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    # a size bound turns on JAX's LRU cache, which locks the folder for every read and write
    # (several processes share it: the workers and the notebook kernels)
    jax.config.update("jax_compilation_cache_max_size", 16 << 30)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
jax.config.update("jax_debug_key_reuse", True)

from jaxmdrl.utils import quiet_import_mjx  # noqa: E402

quiet_import_mjx()


def pytest_collection_modifyitems(config, items):
    if os.environ.get("JAXMDRL_X64_SUBSET") == "1":
        keep = [it for it in items if it.get_closest_marker("x64")]
        deselected = [it for it in items if not it.get_closest_marker("x64")]
        config.hook.pytest_deselected(items=deselected)
        items[:] = keep


@pytest.fixture
def allow_key_reuse():
    """Turn JAX's key-reuse checker off for a test that drives a peer library."""
    prev = jax.config.jax_debug_key_reuse
    jax.config.update("jax_debug_key_reuse", False)
    yield
    jax.config.update("jax_debug_key_reuse", prev)


@pytest.fixture
def x64():
    """Run the test body with 64-bit floats (for float64 reference comparisons)."""
    with jax.enable_x64(True):
        yield
