"""IT&E over many maps: what decides whether it reaches 90 % of the damaged robot's best gait.

An analysis of recorded results, not a timing benchmark. It reads the JSON files written by
``jaxmdrl ite --json`` (one per map, all six single-leg removals) and, for every damage,
sets the outcome (median ratio to the oracle, with the stop rule) beside where the map's
prior puts the damaged robot's good gaits: the prior rank of the first gait within 90 % of
the oracle (``oracle_band_first_prior_rank`` in the JSON summaries, from
:func:`jaxmdrl.methods.ite.prior_diagnostics`; 0 = the intact robot's best gait).

    python bench/ite_tally.py [FILES...] [--json tally.json] [--plot rank.png]

Without FILES it takes every ``bench/results/*/ite_*.json`` made with the issue's M-BOA
settings (stop ratio 0.9, at most 20 trials, trials may repeat) that records the band.
It prints one row per map and the tally by rank class: top 10 (rank < 10), 10-19, >= 20.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

from jaxmdrl.commands.ite import acceptance_misses

RANK_CLASSES = (("top 10", 0, 10), ("10-19", 10, 20), (">= 20", 20, None))
THRESHOLD = 0.9


def _issue_settings(cfg: dict) -> bool:
    return (abs(cfg.get("stop_ratio", 0.0) - 0.9) < 1e-9 and cfg.get("max_trials") == 20
            and not cfg.get("no_repeat", False))


def load(paths: list[str], explicit: bool) -> list[dict]:
    """One record per file: name, per-damage rows. Files without band data are skipped
    (said on stderr) unless named explicitly, which is an error."""
    maps = []
    for p in paths:
        with open(p) as f:
            d = json.load(f)
        rows = d.get("summaries") or []
        has_band = rows and all("oracle_band_first_prior_rank" in r for r in rows)
        if d.get("command") != "ite" or not has_band or not _issue_settings(d.get("config", {})):
            msg = f"{p}: not an `ite` result with the issue's settings and band data"
            if explicit:
                raise SystemExit(f"ite_tally: {msg}; re-run `jaxmdrl ite` (it records the band)")
            print(f"skipped {msg}", file=sys.stderr)
            continue
        maps.append({"file": p, "map": _map_key(p, d), "device": d.get("device"), "rows": [
            {"damage": r["damage"], "ratio": float(r["ratio_to_oracle_median"]),
             "trials": float(r["trials_median"]), "beats_baseline": bool(r["beats_baseline"]),
             "band_size": int(r["oracle_band_size"]),
             "rank": int(r["oracle_band_first_prior_rank"]),
             "cells": int(r["map_filled_cells"]),
             "met": not acceptance_misses(r)} for r in rows]})
    return latest_per_map(maps)


def _map_key(path: str, result: dict) -> str:
    """The map a result was run on: its file when that file is kept in this repository
    (a relative path that exists, e.g. bench/results/h100-2026-12-13/map_12M_fast.npz);
    otherwise the result itself (maps in /tmp may share a name and differ)."""
    m = result.get("config", {}).get("map")
    if m and not os.path.isabs(m) and os.path.exists(m):
        return os.path.normpath(m)
    return path


def latest_per_map(maps: list[dict]) -> list[dict]:
    """One result per map: the latest by its results folder's date (``DEVICE-YYYY-MM-DD``),
    so a map re-run by newer code (another oracle, e.g. full-precision physics) counts once."""
    def date(m):
        return os.path.basename(os.path.dirname(m["file"]))[-10:]

    keep = {}
    for m in maps:
        if m["map"] not in keep or date(m) >= date(keep[m["map"]]):
            keep[m["map"]] = m
    for m in maps:
        if keep[m["map"]] is not m:
            print(f"skipped {m['file']}: a later result on the same map is "
                  f"{keep[m['map']]['file']}", file=sys.stderr)
    return [m for m in maps if keep[m["map"]] is m]


def _short(path: str) -> str:
    """results-folder/name without the 'ite_', 'map_' and mujoco-version decorations."""
    name = os.path.basename(path).removesuffix(".json").removeprefix("ite_").removeprefix("map_")
    name = name.split("_mujoco")[0]
    return f"{os.path.basename(os.path.dirname(path))}/{name}"


def tally(maps: list[dict]) -> dict:
    """Per rank class: how many damage cases, and in how many IT&E reached 90 %."""
    out = {}
    for name, lo, hi in RANK_CLASSES:
        rows = [r for m in maps for r in m["rows"] if r["rank"] >= lo and (hi is None or r["rank"] < hi)]
        out[name] = {"cases": len(rows), "at_90": sum(r["ratio"] >= THRESHOLD for r in rows)}
    return out


def plot(maps: list[dict], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for m in maps for r in m["rows"]]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.scatter([r["rank"] + 1 for r in rows], [r["ratio"] for r in rows], s=18, alpha=0.7,
               c=["tab:green" if r["ratio"] >= THRESHOLD else "tab:red" for r in rows])
    ax.set_xscale("log")
    ax.axhline(THRESHOLD, color="k", lw=0.8, ls="--")
    counts = tally(maps)
    for name, lo, hi in RANK_CLASSES:  # the tally, written inside each rank class
        c = counts[name]
        if lo:
            ax.axvline(lo + 0.5, color="grey", lw=0.8, ls=":")
        x = np.sqrt((lo + 1) * ((hi or 1000) + 1))
        ax.text(x, 0.4, f"{c['at_90']} of {c['cases']} at 90 %", ha="center", fontsize=8)
    ax.set_ylim(0.35, 1.03)
    ax.set_xlabel("prior rank of the first gait within 90 % of the oracle, + 1")
    ax.set_ylabel("IT&E's gait / oracle")
    ax.set_title(f"{len(maps)} maps x 6 single-leg removals (median of 10 seeds each)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    print(f"saved {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*")
    ap.add_argument("--json")
    ap.add_argument("--plot", help="save the outcome against the rank, one point per case")
    a = ap.parse_args(argv)
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
    paths = a.files or sorted(glob.glob(os.path.join(root, "*", "ite_*.json")))
    maps = load(paths, explicit=bool(a.files))
    if not maps:
        print("ite_tally: no `ite` result with band data found", file=sys.stderr)
        return 2
    print(f"{'map (results folder/file)':44s} {'cells':>6s}  ratio to oracle, legs 0..5"
          "      >=90%  met  first band gait's prior rank")
    for m in maps:
        rs = m["rows"]
        print(f"{_short(m['file']):44s} {rs[0]['cells']:6d}  "
              + " ".join(f"{r['ratio']:.2f}" for r in rs)
              + f"   {sum(r['ratio'] >= THRESHOLD for r in rs)}/{len(rs)}  {sum(r['met'] for r in rs)}/{len(rs)}  "
              + " / ".join(str(r["rank"]) for r in rs))
    t = tally(maps)
    n = sum(len(m["rows"]) for m in maps)
    print(f"\n{len(maps)} maps, {n} damage cases: reached 90 % of the oracle, by the prior rank "
          "of the first gait within 90 %:")
    for name, c in t.items():
        print(f"  {name:7s} {c['at_90']:3d} of {c['cases']:3d}")
    if a.plot:
        plot(maps, a.plot)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"bench": "ite_tally", "maps": maps, "tally": t}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
