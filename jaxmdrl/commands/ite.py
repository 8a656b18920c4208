"""``jaxmdrl ite``: damage recovery with Intelligent Trial and Error on a MAP-Elites map.

For each damage, the whole map is first evaluated on the damaged robot (the oracle: the
best any gait of the map can do; cached next to the map, per backend; the shipped map's
native tables ship with the package, its others go to ``~/.cache/jaxmdrl``), then IT&E
adapts from the map with ``--seeds`` replicates per damage, all damages x seeds in one
vmapped, jitted call whose trials read the damaged robot's (deterministic) outcome of the
gait tried.
"""

from __future__ import annotations

import os
import time

NAME = "ite"
HELP = "adapt a damaged hexapod with IT&E (map-based Bayesian optimisation)"
# the paths the command writes, checked by the CLI before it runs
OUTPUTS = {"json": "file"}


def shipped_map_path() -> str:
    return os.path.join(os.path.dirname(os.path.dirname(__file__)), "data", "hexapod_map.npz")


def shipped_oracle_path() -> str:
    return os.path.join(os.path.dirname(os.path.dirname(__file__)), "data",
                        "hexapod_oracle.npz")


def user_oracle_path() -> str:
    """Where oracle tables of the shipped map that the package does not ship are cached
    (``$XDG_CACHE_HOME/jaxmdrl``, default ``~/.cache/jaxmdrl``): never inside the package,
    which may be read-only and whose native tables a GPU's MJX tables must not replace."""
    where = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return os.path.join(where, "jaxmdrl", "hexapod_oracle.npz")


def oracle_cache_paths(map_path: str | None, oracle_cache: str | None) -> tuple[list, str]:
    """(the caches to read, in order, and the one new tables are written to)."""
    if oracle_cache:
        return [oracle_cache], oracle_cache
    if map_path is None:  # the shipped map: its native tables ship with the package
        return [shipped_oracle_path(), user_oracle_path()], user_oracle_path()
    cache = os.path.splitext(map_path)[0] + ".oracle.npz"
    return [cache], cache


def load_duty_map(path: str):
    """``(state, meta)`` of a hexapod-duty map (IT&E's prior), or one line saying why not."""
    from jaxmdrl import qd
    from jaxmdrl.envs.hexapod import check_map_task
    from jaxmdrl.utils import check

    state, meta, _ = qd.load_archive(path)
    check_map_task(meta, state.archive.genotypes, "duty", path)
    check(bool(state.archive.filled.any()), f"{path!r} holds an empty map")
    return state, meta


def acceptance_misses(s: dict) -> list[str]:
    """Which of issue 4's conditions (>= 0.9 of the oracle, <= 15 trials, faster than the
    intact robot's best gait) a damage's summary misses; empty = accepted."""
    ratio = s["ratio_to_oracle_median"]
    misses = []
    if ratio is None:
        misses.append("no valid trial")
    elif ratio < 0.9:  # a third decimal where two would round the miss up (0.899, not 0.90)
        misses.append(f"ratio {ratio:.{2 if round(ratio, 2) < 0.9 else 3}f}")
    if s["trials_median"] > 15:
        misses.append(f"{s['trials_median']:g} trials")
    if not s["beats_baseline"]:
        misses.append("= baseline, which is the oracle" if s["baseline_speed"] >= s["oracle_speed"]
                      else "not above baseline")
    return misses


def _fmt(x, spec: str) -> str:
    """``x`` formatted by ``spec``, or a dash of the same width when it is None (no valid trial)."""
    return format(x, spec) if x is not None else format("-", spec.split(".")[0].rstrip("df"))


def add_arguments(p) -> None:
    p.add_argument("--map", default=None,
                   help="map from `jaxmdrl map-elites --task hexapod-duty` (default: the "
                        "small map shipped with the package)")
    p.add_argument("--damage", default="leg-0..leg-5",
                   help="damages, e.g. leg-0..leg-5, leg-2, short-1, lock-4, weak-7 "
                        "(comma-separated)")
    p.add_argument("--seeds", type=int, default=10, help="replicates per damage")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", choices=("auto", "mjx", "native"), default="auto",
                   help="simulator of the damaged robot (auto: native on CPU, MJX on GPU)")
    p.add_argument("--max-trials", type=int, default=20)
    p.add_argument("--stop-ratio", type=float, default=0.9)
    p.add_argument("--lengthscale", type=float, default=0.4)
    p.add_argument("--kappa", type=float, default=0.05)
    p.add_argument("--no-repeat", action="store_true",
                   help="never re-try a gait already tried (the original may repeat its "
                        "best gait until the stop rule fires)")
    p.add_argument("--obs-noise", type=float, default=0.05,
                   help="relative sd of multiplicative noise on each measured distance "
                        "(what makes the seeds differ: the simulator is deterministic)")
    p.add_argument("--oracle-cache", default=None,
                   help="cache of the damaged robot's evaluation of the whole map, one table "
                        "per backend (default: MAP.oracle.npz; for the shipped map, the "
                        "shipped native tables, then ~/.cache/jaxmdrl/hexapod_oracle.npz)")
    p.add_argument("--json", default=None, help="write the results (CONTRACTS.md)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar while the oracle is evaluated")


def run(args) -> int:
    import jax

    from jaxmdrl.envs.backends import resolve_backend
    from jaxmdrl.envs.hexapod import damage_from_name
    from jaxmdrl.methods import ite
    from jaxmdrl.utils import check, device_description, write_json_atomic

    path = args.map or shipped_map_path()
    state, meta = load_duty_map(path)
    archive = state.archive
    damages = ite.expand_damages(args.damage)
    for d in damages:
        damage_from_name(d)  # one-line error for an unknown damage
    for flag, value in (("--seeds", args.seeds), ("--max-trials", args.max_trials)):
        check(value >= 1, f"{flag} must be >= 1, got {value}")
    backend = resolve_backend(args.backend)
    episode_s = float(meta.get("episode_s", 5.0))
    physics = meta.get("physics", "default")
    config = ite.ITEConfig(max_trials=args.max_trials, stop_ratio=args.stop_ratio,
                           lengthscale=args.lengthscale, kappa=args.kappa,
                           exclude_tried=args.no_repeat,
                           obs_noise=args.obs_noise, episode_s=episode_s).validate()
    reads, cache = oracle_cache_paths(args.map, args.oracle_cache)
    tables = {}
    for p in reversed(reads):  # the first path wins
        tables.update(ite.load_oracle_cache(p, archive, backend, episode_s))
    missing = [d for d in damages if d not in tables]
    t0 = time.perf_counter()
    if missing:
        print(f"evaluating the map's {int(archive.filled.sum())} gaits on "
              f"{len(missing)} damaged robot(s) ({backend}) for the oracle ...", flush=True)
        tables.update(zip(missing, ite.oracle_tables(
            archive, missing, backend=backend, episode_s=episode_s,
            physics=physics, progress=not args.no_progress)))
        try:
            # only the new tables: the cache merges them with what it holds, and the
            # shipped native tables stay in the package, not copied to the user's cache
            ite.save_oracle_cache(cache, archive, {d: tables[d] for d in missing}, backend,
                                  episode_s)
        except OSError as e:  # a read-only folder: run on, the tables are in memory
            print(f"note: the oracle tables were not cached ({e}); pass --oracle-cache PATH "
                  "to keep them", flush=True)
    t1 = time.perf_counter()
    summaries, replicates, _ = ite.run_ite(jax.random.key(args.seed), archive, damages,
                                           args.seeds, config, backend, tables,
                                           physics=physics)
    t2 = time.perf_counter()
    print(f"{'damage':<10} {'trials':>6} {'speed m/s':>9} {'oracle':>7} {'ratio':>6} "
          f"{'baseline':>8} {'random15':>8} {'pctile':>6} {'band':>5} {'rank':>5}  issue 4 "
          "(>= 0.9 oracle, <= 15 trials, beats baseline)")
    ok_all = True
    for s in summaries:
        misses = acceptance_misses(s)
        ok_all &= not misses
        print(f"{s['damage']:<10} {s['trials_median']:>6.1f} {_fmt(s['speed_found_median'], '>9.4f')} "
              f"{s['oracle_speed']:>7.4f} {_fmt(s['ratio_to_oracle_median'], '>6.3f')} "
              f"{s['baseline_speed']:>8.4f} {s['random_search_15_speed_median']:>8.4f} "
              f"{_fmt(s['percentile_in_map_median'], '>6.3f')} {s['oracle_band_size']:>5d} "
              f"{_fmt(s['oracle_band_first_prior_rank'], '>5d')}  "
              f"{'NOT MET (' + '; '.join(misses) + ')' if misses else 'ok'}")
    print(f"speeds in m/s; oracle = best gait of the map on the damaged robot; baseline = the "
          f"intact robot's best gait on it; random15 = best of 15 random map gaits (median); "
          f"pctile = share of the map's gaits slower than IT&E's on the damaged robot; "
          f"band = gaits within 90 % of the oracle; rank = the first one's rank in the map's "
          f"prior (0 = the intact robot's best; past ~10, IT&E rarely reaches the band)\n"
          f"oracle {t1 - t0:.1f} s, adaptation of {len(replicates)} replicates {t2 - t1:.1f} s")
    if args.json:
        out = {"command": NAME, "device": device_description(), "seed": args.seed,
               "config": {"map": path, "damages": damages, "seeds": args.seeds,
                          "backend": backend, "max_trials": args.max_trials,
                          "stop_ratio": args.stop_ratio, "lengthscale": args.lengthscale,
                          "noise": config.noise, "kappa": args.kappa,
                          "no_repeat": args.no_repeat,
                          "obs_noise": args.obs_noise, "episode_s": episode_s},
               "replicates": replicates, "all_accepted": ok_all,
               "oracle_s": t1 - t0, "adapt_s": t2 - t1}
        if len(summaries) == 1:
            out["summary"] = summaries[0]
        else:
            out["summaries"] = summaries
            out["summary"] = {
                "damage": ",".join(damages),
                "trials_median": max(s["trials_median"] for s in summaries),
                "ratio_to_oracle_median": min(s["ratio_to_oracle_median"] or 0.0
                                              for s in summaries),
                "note": "worst damage's trials_median and ratio_to_oracle_median; "
                        "per damage under 'summaries'"}
        write_json_atomic(args.json, out)
    return 0
