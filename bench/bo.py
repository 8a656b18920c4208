"""Full 200-evaluation BO runs on Branin (2-D) and Hartmann-6, each one compiled call
(``bo.bo_run`` = one ``lax.scan``): wall time after compilation, evaluations to reach the
optimum, and the published Limbo figures (C++, 2017 hardware; read off
docs/pics/benchmark_limbo_bayes_opt.png: ~1.0 s Branin, ~3.3 s Hartmann-6, whole
200-evaluation run, no hyper-parameter optimisation; ~1.05 s / ~4.1 s with it).

    python bench/bo.py [--quick] [--json PATH]

Our runs re-fit the GP hyper-parameters (L-BFGS, warm start) every ``--hp-period``
trials, so they compare with Limbo's slower "+HP" configuration too.
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import Recorder, block, parser

from jaxmdrl import bo, gp

LIMBO = {"branin": 1.0, "hartmann6": 3.3}
LIMBO_HP = {"branin": 1.05, "hartmann6": 4.1}
TOL = {"branin": 1e-2, "hartmann6": 5e-2}


def make_run(problem: str, acq, budget: int, hp_period: int):
    fn, dim, optimum = {"branin": (bo.branin, 2, bo.BRANIN_MAX),
                        "hartmann6": (bo.hartmann6, 6, bo.HARTMANN6_MAX)}[problem]
    space = bo.Box(jnp.zeros(dim), jnp.ones(dim))
    params = gp.init_params(gp.Matern52ARD.create(dim, lengthscale=0.3), gp.DataMean(), 1,
                            noise=1e-4)
    config = bo.BOConfig(acquisition=acq, max_trials=budget, num_init=10, hp_period=hp_period,
                         fit=gp.FitConfig(restarts=2, max_steps=30,
                                          lengthscale_bounds=(1e-2, 1e2)))

    def run(key):
        state, metrics = bo.bo_run(key, params, fn, space, config)
        best_so_far = jax.lax.cummax(metrics["y"][:, 0])
        return state.best_y, optimum - best_so_far

    return run, optimum


def evals_to(regret_curve, tol):
    hit = np.nonzero(np.asarray(regret_curve) <= tol)[0]
    return int(hit[0]) + 1 if hit.size else None


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--hp-period", type=int, default=50,
                   help="refit every so many trials (Limbo's benchmark: 50)")
    p.add_argument("--acq", default="ucb", choices=["ucb", "ei"])
    args = p.parse_args()
    rec = Recorder("bo", args.quick)
    seeds = 4 if args.quick else 10
    repeats = 1 if args.quick else 3
    for problem in ("branin", "hartmann6"):
        # UCB alpha: Limbo's 0.5 in 2-D, 2.0 in 6-D (0.5 stays on local maxima there)
        acq = {"ucb": bo.UCB(0.5 if problem == "branin" else 2.0), "ei": bo.EI()}[args.acq]
        run, optimum = make_run(problem, acq, 200, args.hp_period)
        single = jax.jit(run)
        t0 = time.perf_counter()
        block(single(jax.random.key(0)))
        first = time.perf_counter() - t0
        walls, evals, finals = [], [], []
        for s in range(seeds):
            t0 = time.perf_counter()
            best, curve = block(single(jax.random.key(100 + s)))
            if s < repeats:
                walls.append(time.perf_counter() - t0)
            evals.append(evals_to(curve, TOL[problem]))
            finals.append(float(curve[-1]))
        wall = statistics.median(walls)
        reached = [e for e in evals if e is not None]
        case = f"{problem}-200evals-{args.acq}-hp{args.hp_period}"
        rec.row(case, "wall_s", "lower", wall, compile_s=max(first - wall, 0.0),
                peer="limbo (published, 2017)", peer_value=LIMBO[problem],
                limbo_with_hp_s=LIMBO_HP[problem])
        rec.row(case, "evals_to_optimum", "lower",
                float(statistics.median(reached)) if reached else None,
                tol=TOL[problem], reached=f"{len(reached)}/{seeds}",
                final_regret_median=statistics.median(finals))
        # the replicates in one compiled call, vmapped and one after another (lax.map): on a
        # CPU the vmapped hyper-parameter fits wait, at every L-BFGS pass, for the slowest
        # of all replicates x restarts, so the sequential map can be the faster way there
        keys = jax.random.split(jax.random.key(7), seeds)
        many = {"vmapped": jax.jit(jax.vmap(lambda k: run(k)[0])),
                "lax.map": jax.jit(lambda ks: jax.lax.map(lambda k: run(k)[0], ks))}
        for how, fn in many.items():
            t0 = time.perf_counter()
            block(fn(keys))
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            block(fn(keys))
            wall_many = time.perf_counter() - t0
            rec.row(f"{problem}-200evals-{args.acq}-x{seeds}-{how}", "wall_s_per_run", "lower",
                    wall_many / seeds, compile_s=max(first - wall_many, 0.0),
                    peer="limbo (published, 2017)", peer_value=LIMBO[problem])
    rec.finish(args.json)


if __name__ == "__main__":
    main()
