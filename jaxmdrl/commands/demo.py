"""``jaxmdrl demo``: a hexapod loses a leg and re-learns to walk in a handful of trials.

Loads the small MAP-Elites map shipped in the package (``jaxmdrl/data/hexapod_map.npz``,
built with ``jaxmdrl map-elites``; the README gives the exact command and seed), removes
a leg, and adapts with IT&E (Cully et al. 2015): each trial is one 5-s episode of the
damaged robot in native MuJoCo, chosen by Bayesian optimisation with the map as prior.
Prints every trial, the recovered speed against the intact robot's best gait played on
the damaged robot, and saves a plot.
"""

from __future__ import annotations

import time

NAME = "demo"
HELP = "IT&E damage recovery on the hexapod from the shipped map (< 3 min on a CPU)"
# the paths the command writes, checked by the CLI before it runs
OUTPUTS = {"plot": "plot"}


def add_arguments(p) -> None:
    p.add_argument("--damage", default="leg-1", help="e.g. leg-0 .. leg-5, short-2, lock-4")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", default="ite_demo.png", help="where to save the figure")
    p.add_argument("--map", default=None, help="another hexapod-duty map (.npz)")


def run(args) -> int:
    import jax
    import numpy as np

    from jaxmdrl.commands.ite import load_duty_map, shipped_map_path, shipped_oracle_path
    from jaxmdrl.envs import hexapod
    from jaxmdrl.methods import ite

    t_start = time.perf_counter()
    path = args.map or shipped_map_path()
    state, meta = load_duty_map(path)
    archive = state.archive
    damage = hexapod.damage_from_name(args.damage)
    episode_s = float(meta.get("episode_s", 5.0))
    config = ite.ITEConfig(episode_s=episode_s)
    fitness = np.asarray(archive.fitness)
    filled = np.isfinite(fitness)
    best_intact = int(np.argmax(fitness))
    print(f"map: {path} ({int(filled.sum())} gaits of {len(fitness)} cells; "
          f"built with: {meta.get('command', '?')})")
    print(f"intact robot, best gait of the map: {fitness[best_intact]:.3f} m in {episode_s:g} s "
          f"= {fitness[best_intact] / episode_s:.3f} m/s")

    def trial(genotype):
        f, _, v = hexapod.evaluate(np.asarray(genotype)[None], damage, backend="native",
                                   episode_s=episode_s)
        return float(np.where(np.asarray(v), np.asarray(f), 0.0)[0])

    baseline = trial(archive.genotypes[best_intact])
    print(f"damage {args.damage}: the intact robot's best gait now covers {baseline:.3f} m "
          f"({baseline / episode_s:.3f} m/s)")
    print(f"{'trial':>5} {'cell':>6} {'distance m':>10} {'best m':>8} {'0.9 max mean':>12}")
    rows = []

    def on_trial(t, idx, y, best, max_mean):
        rows.append((t, idx, y, best))
        print(f"{t:>5} {idx:>6} {y:>10.3f} {best:>8.3f} {0.9 * max_mean:>12.3f}", flush=True)

    _, trace = ite.adapt_host(jax.random.key(args.seed), archive, trial, config, on_trial)
    found = float(trace["chosen_y_true"])
    n = int(trace["num_trials"])
    oracle = None
    tables = ite.load_oracle_cache(shipped_oracle_path() if args.map is None else None,
                                   archive, "native", episode_s)
    if args.damage in tables:
        oracle = float(np.max(tables[args.damage]))
    print(f"\nIT&E stopped after {n} trials ({n * episode_s:g} s on the robot): "
          f"{found:.3f} m = {found / episode_s:.3f} m/s, "
          f"{found / baseline if baseline > 0 else float('inf'):.1f}x the intact robot's best "
          f"gait ({baseline / episode_s:.3f} m/s)"
          + (f"; best gait of the whole map on this damage: {oracle / episode_s:.3f} m/s "
             f"(IT&E reached {found / oracle:.0%})" if oracle else ""))
    _plot(args.plot, rows, baseline, oracle, fitness[best_intact], args.damage, episode_s)
    print(f"plot: {args.plot}; total {time.perf_counter() - t_start:.1f} s")
    return 0


def _plot(path, rows, baseline, oracle, intact, damage, episode_s):
    from jaxmdrl.utils import file_figure

    t = [r[0] for r in rows]
    fig, ax = file_figure(figsize=(6, 3.6))
    ax.plot(t, [r[2] / episode_s for r in rows], "o", label="trial")
    ax.step(t, [r[3] / episode_s for r in rows], where="post", label="best so far (IT&E)")
    ax.axhline(baseline / episode_s, color="C3", ls="--", label="intact best gait, damaged")
    ax.axhline(intact / episode_s, color="C2", ls=":", label="intact best gait, intact")
    if oracle:
        ax.axhline(oracle / episode_s, color="k", lw=0.8, label="best gait of the map (oracle)")
    ax.set_xlabel("trial (5 s each)")
    ax.set_ylabel("speed [m/s]")
    ax.set_title(f"IT&E damage recovery: {damage}")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
