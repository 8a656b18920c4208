"""Strict JAX flags for the whole suite, and a persistent compilation cache.

- ``jax_debug_key_reuse``: a PRNG key used twice in the project's own code fails the
  test. Tests that drive a peer library which reuses keys opt out with the
  ``allow_key_reuse`` fixture.
- The compilation cache (``~/.cache/jaxmdrl-jax``) lets MJX programs compiled by one
  test (or by an earlier run) be reused instead of shrinking what the tests check.
- The suite runs on every core (pytest-xdist, ``-n auto`` in pyproject.toml, whole files
  per worker so module-level caches are shared by a file's tests; measured on the 2-core
  CI machine: a cold run 1,283 s -> 909 s). Each notebook is a unit of its own, and the
  longest units go first (``_COST_S`` below). The workers and the notebook kernels share one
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
- Each worker is pinned to its own cores (``os.sched_setaffinity``, before JAX starts; XLA
  sizes its thread pool from the affinity), and what it starts (notebook kernels, the x64
  re-run, test_parallel's subprocesses) inherits the pin. Measured on the 2-core CI
  machine, 2026-12-21, cold cache, two workers: test_bo.py and test_cmaes.py 243 s
  unpinned, 194 and 232 s pinned, and later that day, on a slower machine, 354 s unpinned
  then 177 s pinned; the whole suite 1,330 s -> 1,229 s (its tests' summed time 2,628 ->
  2,416 s). A one-thread pool without the pin (pinned while JAX starts, then released)
  took 244 s, and ``--xla_cpu_multi_thread_eigen=false`` 221 s: what pays is each process
  keeping its core, not the pool's size. ``JAXMDRL_PIN_WORKERS=0`` turns it off.
- XLA's optimisations are mostly off (``jax_disable_most_optimizations``: LLVM at O0, no
  expensive passes; the fixture ``xla_effort``) while a test file runs, unless the file is
  marked ``xla_optimized``. Most tests run small instances of big programs, so the suite
  is bound by XLA's compilation (1,830 s of 2,877 s in the test processes,
  bench/compile_profile.py). Measured on the 2-core CI machine, 2026-12-21, every file but
  test_bo.py in one process per core, cold cache, optimised vs O0: 2,544 s vs 2,614 s in
  all, but per file test_rte.py 180 -> 87 s, test_blackdrops.py 267 -> 175 s, test_gp.py
  199 -> 141 s, test_cmaes.py 321 -> 264 s, test_hexapod.py 126 -> 73 s, test_ite.py
  124 -> 88 s, the x64 re-run 123 -> 86 s, the qd and gp_bo notebooks 62 -> 38 s and 57 ->
  34 s; the files whose programs run long (MJX replays, BO loops) stay optimised: O0 made
  test_discrepancy_hexapod.py 233 -> 593 s and test_bo.py 306 -> 610 s, and the files
  that gained nothing (test_qd.py, test_mcts.py, ...) stay optimised too. On two workers,
  six of the slowest files (Black-DROPS, GP, MAP-Elites, RTE, hexapod, IT&E) took 617 s
  optimised and 511 s with ``xla_effort`` (summed 1,166 -> 900 s). Same programs,
  same random draws; float results differ in the last bits. Two findings of that run:
  the O0 build returned NaN for the Matérn likelihood of tests/test_gp.py while r2 went
  through an optimisation barrier (mended in gp._kernels; the test now runs both builds),
  and in test_rte_hexapod.py one of 8 replicates took other actions and its GP improved
  the map's predictions by 1 % instead of the 15 % the test asks of every replicate, so
  that file stays optimised. ``JAXMDRL_FAST_COMPILE=0`` keeps the optimisations on
  everywhere.
"""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("JAXMDRL_SMALL", "1")
# on a GPU, each worker would take 75 % of the card's memory when JAX starts (its default),
# which several workers cannot all have (one H100, -n 8, 2026-12-25: 24 of 40 tests of
# test_discrepancy.py failed with JaxRuntimeError; with this variable set to false in the
# environment, 40 passed). No effect on a CPU.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def pin_worker_cpus() -> list[int] | None:
    """Give this pytest-xdist worker its own share of the cores, before JAX starts (see the
    module doc; ``JAXMDRL_PIN_WORKERS=0`` turns it off). Returns the share, or None."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if (os.environ.get("JAXMDRL_PIN_WORKERS", "1") == "0" or not worker.startswith("gw")
            or count < 2 or not hasattr(os, "sched_setaffinity")):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < count:
        return None
    share = cpus[int(worker[2:]) % count::count]
    os.sched_setaffinity(0, share)
    # what this worker starts (the x64 re-run's pytest, notebook kernels) inherits its
    # environment, worker name included: it keeps the share instead of splitting it again
    os.environ["JAXMDRL_PIN_WORKERS"] = "0"
    return share


_PINNED = pin_worker_cpus()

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


# Seconds each unit of work (a test file; each notebook on its own) took in one cold run on
# the 2-core CI machine, two workers (fresh clone of 2f8b73d + 1, 2026-12-21: 237 passed in
# 901 s; ``JAXMDRL_UNIT_TIMES=PATH`` writes them). The workers take the longest units first
# (longest-processing-time-first scheduling), so that no long file is left to run alone at
# the end, and each notebook comes after the test file whose compiled programs it reuses
# from the shared compilation cache. A unit missing here counts as 20 s.
_COST_S = {
    "test_bo.py": 186, "test_cmaes.py": 178, "test_discrepancy_hexapod.py": 159,
    "test_blackdrops.py": 153, "test_qd.py": 129, "test_brax_training.py": 220,
    "test_gp.py": 109, "test_rte.py": 89,
    "test_discrepancy.py": 88, "test_x64_subset.py": 79, "test_hexapod.py": 73,
    "test_ite.py": 70, "test_rte_hexapod.py": 52, "test_replicates.py": 39,
    "test_cartpole_pendubot.py": 31, "gp_bo.ipynb": 31, "test_mcts.py": 29,
    "ite.ipynb": 28, "test_parallel.py": 28, "qd.ipynb": 24, "blackdrops.ipynb": 22,
    "test_pgella.py": 22, "cmaes.ipynb": 20, "rte.ipynb": 19, "test_pgella_envs.py": 17,
    "test_pytrees.py": 17, "test_cli.py": 15, "test_gp_precision.py": 15,
    "pgella.ipynb": 14, "discrepancy.ipynb": 13, "test_pg.py": 12, "test_policies.py": 9,
}


def work_unit(nodeid: str) -> str:
    """What one worker runs as a whole: a test file (its module-level caches and fixtures
    serve all its tests), except the notebooks, each of which is a kernel of its own."""
    path = nodeid.split("::", 1)[0]
    return nodeid if path.endswith("test_notebooks.py") else path


def _unit_name(nodeid: str) -> str:
    unit = work_unit(nodeid)
    return unit.rsplit("[", 1)[1].rstrip("]") if "[" in unit else os.path.basename(unit)


def _cost(nodeid: str) -> float:
    return _COST_S.get(_unit_name(nodeid), 20.0)


_UNIT_TIMES: dict = {}


def pytest_runtest_logreport(report):
    """Sum each unit's setup, call and teardown seconds (in the controlling process, which
    sees every worker's reports), for ``JAXMDRL_UNIT_TIMES=PATH`` (re-measuring ``_COST_S``)."""
    name = _unit_name(report.nodeid)
    _UNIT_TIMES[name] = _UNIT_TIMES.get(name, 0.0) + float(report.duration)


def pytest_sessionfinish(session):
    path = os.environ.get("JAXMDRL_UNIT_TIMES")
    if path and not hasattr(session.config, "workerinput"):
        import json

        with open(path, "w") as fh:
            json.dump(dict(sorted(_UNIT_TIMES.items(), key=lambda kv: -kv[1])), fh, indent=1)


def pytest_collection_modifyitems(config, items):
    if os.environ.get("JAXMDRL_X64_SUBSET") == "1":
        keep = [it for it in items if it.get_closest_marker("x64")]
        deselected = [it for it in items if not it.get_closest_marker("x64")]
        config.hook.pytest_deselected(items=deselected)
        items[:] = keep
    items.sort(key=lambda it: -_cost(it.nodeid))   # stable: a file keeps its own order


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """``--dist loadfile`` with each notebook a unit of its own (:func:`work_unit`), handed
    out in collection order (``--no-loadscope-reorder`` in pyproject.toml)."""
    if config.getoption("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class _Scheduling(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return work_unit(nodeid)

    return _Scheduling(config, log)


FAST_COMPILE = os.environ.get("JAXMDRL_FAST_COMPILE", "1") != "0"


@pytest.fixture(scope="module", autouse=True)
def xla_effort(request):
    """XLA's optimisations mostly off (``jax_disable_most_optimizations``: LLVM at O0, no
    expensive passes) while a test file runs, unless the file is marked ``xla_optimized``
    (see the module doc; ``JAXMDRL_FAST_COMPILE=0`` keeps them on everywhere)."""
    from jaxmdrl.utils import xla_optimizations

    fast = FAST_COMPILE and request.node.get_closest_marker("xla_optimized") is None
    # and in the processes a test starts: a run resumed in a subprocess must compile as the
    # uninterrupted run it is compared with, bit for bit (tests/test_qd.py)
    with xla_optimizations(not fast, subprocesses=True):
        yield fast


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


@pytest.fixture
def svg_backend():
    """The caller's matplotlib on the "svg" backend (as a notebook is on its inline one), so
    a test can check that a library call writing a plot file leaves the backend alone."""
    import matplotlib

    prev = matplotlib.get_backend()
    matplotlib.use("svg")
    yield
    matplotlib.use(prev)
