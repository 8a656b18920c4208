"""Shared plumbing of the benchmarks: timing (compile apart from run), the JSON of
../shared/CONTRACTS.md, and a printed table.

Usage::

    rec = Recorder("cmaes", quick=args.quick, versions={"cma": cma.__version__})
    rec.row("sphere-d10", "wall_s", "lower", ours=0.01, compile_s=1.2,
            peer="pycma", peer_value=0.12)
    rec.finish(args.json)
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402

import jaxmdrl  # noqa: E402
from jaxmdrl.utils import device_description, write_json_atomic  # noqa: E402


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="small sizes (minutes on a 2-core CPU)")
    p.add_argument("--json", default=None, help="write the results as JSON to this path")
    return p


def block(x):
    return jax.block_until_ready(x)


def time_compiled(fn: Callable, *args, repeats: int = 3) -> tuple[float, float, Any]:
    """(compile_s, median run_s, last output) of ``fn(*args)``.

    The first call (which traces and compiles) is timed as compile time; the median of
    ``repeats`` later calls as run time. ``fn`` should be jitted.
    """
    t0 = time.perf_counter()
    out = block(fn(*args))
    compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = block(fn(*args))
        runs.append(time.perf_counter() - t0)
    first_run = min(runs)
    compile_s = max(compile_s - first_run, 0.0)
    return compile_s, statistics.median(runs), out


def time_python(fn: Callable, *args, repeats: int = 3) -> tuple[float, Any]:
    """Median wall time of a plain (non-JAX) call, and its last output."""
    runs = []
    out = None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn(*args)
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), out


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


class Recorder:
    def __init__(self, bench: str, quick: bool, peers: tuple[str, ...] = ()):
        self.bench = bench
        self.quick = quick
        self.rows: list[dict[str, Any]] = []
        self.versions = {"jaxmdrl": jaxmdrl.__version__, "jax": jax.__version__}
        for name in peers:
            v = _version(name)
            if v is not None:
                self.versions[name] = v
        self.device = device_description()
        print(f"[{bench}] device: {self.device}; quick={quick}", flush=True)

    def row(self, case: str, metric: str, better: str, ours: float, compile_s: float | None = None,
            peer: str | None = None, peer_value: float | None = None, **extra: Any) -> dict:
        assert better in ("lower", "higher")
        ratio = None
        if peer is not None and peer_value is not None and ours is not None:
            if better == "lower":
                ratio = peer_value / ours if ours > 0 else None
            else:
                ratio = ours / peer_value if peer_value > 0 else None
        r = {"case": case, "metric": metric, "better": better, "ours": ours,
             "compile_s": compile_s, "peer": peer, "peer_value": peer_value, "ratio": ratio}
        r.update(extra)
        self.rows.append(r)
        print(f"  {case:<34} {metric:<18} ours={_fmt(ours)} peer={peer}:{_fmt(peer_value)} "
              f"ratio={_fmt(ratio)}", flush=True)
        return r

    def table(self) -> str:
        head = f"{'case':<34} {'metric':<18} {'ours':>10} {'compile_s':>9} {'peer':<26} {'peer_value':>10} {'ratio':>8}"
        lines = [head, "-" * len(head)]
        for r in self.rows:
            lines.append(f"{r['case']:<34} {r['metric']:<18} {_fmt(r['ours']):>10} "
                         f"{_fmt(r['compile_s']):>9} {str(r['peer']):<26} "
                         f"{_fmt(r['peer_value']):>10} {_fmt(r['ratio']):>8}")
        return "\n".join(lines)

    def finish(self, json_path: str | None) -> dict:
        out = {"bench": self.bench, "device": self.device, "quick": self.quick,
               "versions": self.versions, "rows": self.rows}
        print()
        print(self.table())
        if json_path:
            write_json_atomic(json_path, out)
            print(f"\nwrote {json_path}")
        return out


def _fmt(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if x == 0 or 1e-3 <= abs(x) < 1e5:
            return f"{x:.4g}"
        return f"{x:.3e}"
    return str(x)
