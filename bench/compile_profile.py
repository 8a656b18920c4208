"""Where the test suite's time goes: JAX's tracing, lowering and XLA compilation, per test.

A pytest plugin and its report (a study, not a timing benchmark: no peer to run). As a
plugin it records, for every test, the seconds JAX spends tracing, lowering to StableHLO and
compiling with XLA (``jax.monitoring``'s duration events), and every XLA compilation with its
persistent-cache key, so that the report can tell a program compiled twice from two programs.
Each process (each pytest-xdist worker) writes one JSON file to ``DIR``:

    JAXMDRL_COMPILE_PROFILE=DIR PYTHONPATH=bench python -m pytest -p compile_profile --durations=0
    python bench/compile_profile.py DIR [--top 20]

Measured on the 2-core CI machine (2026-12-21, jax 0.10.2, cold cache, two workers, every
test file but the notebooks and the x64 re-run, whose work runs in other processes): of
2,962 s of test time, 1,883 s were XLA's compilation, 254 s tracing and 159 s lowering (78 %
in all). A second profiled run counted 3,922 compilations, of which the 205 that took 1 s or
more made 1,763 s; only 68 s went to programs compiled a second time (same cache key). The
suite is bound by the number and size of its distinct programs, not by repeats. The largest
(the 32-key Black-DROPS program of tests/test_blackdrops.py) takes 31 s to compile alone and
60-90 s beside the other worker; in one of 62 s (XLA's own log, ``TF_CPP_VMODULE=
hlo_pass_pipeline=1,cpu_compiler=1``) the HLO passes took 6 s, emitting its 429 kernels 8 s
and LLVM compiling them 54 s. On a sample of 5 slow tests (one process, 140-151 s in two
baseline runs, so about +-5 % noise), XLA flags that trade code quality for compile time did
not help: --xla_backend_optimization_level=1 153 s, --xla_llvm_disable_expensive_passes
168 s, --xla_cpu_parallel_codegen_split_count=1 140 s; --xla_cpu_use_fusion_emitters=false
129 s (its compilation 47 s against 60 s), too little to set a flag that XLA may drop (an
unknown flag aborts the process).

JAX's own switches (2026-12-21, same machine, no persistent cache, test_blackdrops.py,
test_bo.py and test_cmaes.py on two workers; summed test time, then wall time):
- default: 1,191 s, 672 s;
- ``JAX_OPTIMIZATION_LEVEL=O1``: 1,232 s, 693 s (the 32-key Black-DROPS program alone
  compiles in 24.7 s against 29.0 s, runs in the same 3 s, same returns);
- ``JAX_DISABLE_MOST_OPTIMIZATIONS=1`` (LLVM O0 and no expensive passes): 1,199 s, 880 s.
  That program compiles in 7.8 s instead of 29.0 s but runs in 8.8 s instead of 3.3 s;
  Black-DROPS and CMA-ES files get faster (528 -> 329 s, 357 -> 260 s), the BO file, bound by
  running, twice as slow (306 -> 610 s). Its float32 results differ too: IPOP-CMA-ES on
  Rastrigin took other paths and failed the 1.5x-of-pycma check.
Neither is worth setting: the suite's time is the size of what it compiles and runs.

JAX's classic threefry layout (``JAX_THREEFRY_PARTITIONABLE=0``, the default before jax 0.5;
2026-12-21, same machine, compile alone, one process): IPOP-CMA-ES on Rastrigin (the
test_cmaes program, 5 seeds) 28.1 -> 15.2 s, the 32-key 4-start Black-DROPS program 38.1 ->
18.7 s, CMA-ES on the sphere 4.0 -> 2.6 s, BO on Hartmann-6 14.3 -> 11.9 s, with the same run
times (under ``unsafe_rbg`` keys the Black-DROPS policy search compiles faster still, 27.3 ->
10.6 s, but its draws change under vmap). A fresh-clone CI run with the layout set for the
whole suite took 1,651 s (against 1,815-2,079 s) and 7 of 229 tests failed: their assertions
hold for the draws of the default layout and not for these (a random gait's duty factor, the
first episode's reward, 3 instead of 4 of 8 random gaits within 1 cm, a p-value of 0.055, a
float32 difference of 2.6e-6 at atol 1e-6, IT&E on leg 2), and one found a real bug (NaN
actions of the RBF policy for log length-scales below -87, since mended). The suite keeps
JAX's default; the README tells CPU users of the switch.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import sys
import time

_EVENTS = {"/jax/core/compile/backend_compile_duration": "compile",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
           "/jax/core/compile/jaxpr_trace_duration": "trace",
           "/jax/compilation_cache/compile_time_saved_sec": "saved"}


class _Recorder:
    """Per-test sums of JAX's duration events, and one row per XLA compilation."""

    def __init__(self):
        self.test = "<collection>"
        self.sums = collections.defaultdict(lambda: collections.defaultdict(float))
        self.compiles = []   # [test, module name, cache key, seconds]

    def install(self):
        import jax
        from jax._src import compiler

        jax.monitoring.register_event_duration_secs_listener(self._on_event)
        original = compiler._compile_and_write_cache   # the persistent cache's miss path

        def timed(backend, computation, devices, options, callbacks, module_name, cache_key):
            t0 = time.monotonic()
            try:
                return original(backend, computation, devices, options, callbacks,
                                module_name, cache_key)
            finally:
                self.compiles.append([self.test, module_name, cache_key,
                                      time.monotonic() - t0])

        compiler._compile_and_write_cache = timed

    def _on_event(self, event, seconds, **_):
        if event in _EVENTS:
            self.sums[self.test][_EVENTS[event]] += seconds

    def dump(self, folder):
        os.makedirs(folder, exist_ok=True)
        name = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(os.path.join(folder, f"compile_{name}.json"), "w") as f:
            json.dump({"tests": self.sums, "compiles": self.compiles}, f)


_RECORDER = _Recorder()


def pytest_configure(config):
    import jax
    import pytest

    if not os.environ.get("JAXMDRL_COMPILE_PROFILE"):
        raise pytest.UsageError("compile_profile: set JAXMDRL_COMPILE_PROFILE=DIR, the folder "
                                "for its JSON files")
    # compilations are seen on the persistent cache's miss path: with the cache off they
    # would all go unrecorded (the suite's conftest turns it on unless JAXMDRL_JAX_CACHE=off)
    if not jax.config.jax_compilation_cache_dir:
        raise pytest.UsageError("compile_profile: the persistent compilation cache is off; "
                                "unset JAXMDRL_JAX_CACHE=off (a fresh folder keeps it cold)")
    _RECORDER.install()


def pytest_runtest_setup(item):
    _RECORDER.test = item.nodeid


def pytest_sessionfinish(session):
    _RECORDER.dump(os.environ["JAXMDRL_COMPILE_PROFILE"])


def report(folder: str, top: int = 20) -> None:
    """Print per-file sums, the tests with the most compilation and the repeats."""
    files = sorted(glob.glob(os.path.join(folder, "compile_*.json")))
    if not files:
        raise ValueError(f"no compile_*.json in {folder!r}: run the suite with the plugin "
                         "first (see this file's docstring)")
    per_test = collections.defaultdict(lambda: collections.defaultdict(float))
    per_file = collections.defaultdict(lambda: collections.defaultdict(float))
    compiles = []
    for path in files:
        with open(path) as f:
            data = json.load(f)
        if not isinstance(data, dict) or not {"tests", "compiles"} <= data.keys():
            raise ValueError(f"{path!r} was not written by this plugin (no 'tests' and "
                             "'compiles'): profile into an empty folder")
        for test, sums in data["tests"].items():
            for k, v in sums.items():
                per_test[test][k] += v
                per_file[test.split("::")[0]][k] += v
        compiles += data["compiles"]
    cols = ("compile", "lower", "trace", "saved")
    print(f"{'file':44s}" + "".join(f"{c:>10s}" for c in cols))
    for name, sums in sorted(per_file.items(), key=lambda kv: -kv[1]["compile"]):
        print(f"{name[:44]:44s}" + "".join(f"{sums[c]:10.1f}" for c in cols))
    total = {c: sum(s[c] for s in per_file.values()) for c in cols}
    print(f"{'all':44s}" + "".join(f"{total[c]:10.1f}" for c in cols))
    print(f"\nthe {top} tests with the most compilation [s]:")
    for test, sums in sorted(per_test.items(), key=lambda kv: -kv[1]["compile"])[:top]:
        print(f"{sums['compile']:8.1f}  {test}")
    seen = collections.defaultdict(list)
    for test, module, key, seconds in compiles:
        seen[key].append(seconds)
    repeats = sum(sum(s) - s[0] for s in seen.values() if len(s) > 1)
    slow = [s for _, _, _, s in compiles if s >= 1.0]
    print(f"\n{len(compiles)} compilations, {sum(s for *_, s in compiles):.1f} s; {len(slow)} of "
          f"them 1 s or more ({sum(slow):.1f} s); programs compiled again (same key): "
          f"{sum(len(s) - 1 for s in seen.values())}, {repeats:.1f} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="the JAXMDRL_COMPILE_PROFILE folder of a profiled run")
    ap.add_argument("--top", type=int, default=20)
    a = ap.parse_args(argv)
    if not os.path.isdir(a.folder):
        ap.error(f"no folder {a.folder!r}")
    try:
        report(a.folder, a.top)
    except ValueError as e:   # one line, exit 2
        ap.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
