"""CMA-ES side by side: jaxmdrl.cmaes vs pycma vs evosax, whole runs to f < 1e-8.

For each case (sphere / ellipsoid / Rosenbrock at D = 10 and 40, IPOP Rastrigin D = 10)
and each of S seeds, all three libraries start from the same x0 and sigma0 (see
tests/cmaes_reference.py). Rows (ratios > 1: jaxmdrl ahead):

- ``wall_s``: median wall time of one whole run after compilation (compile_s apart),
  vs pycma and vs evosax (a jitted ``lax.while_loop`` over its ask/tell; evosax has no
  jittable restarts, so it has no Rastrigin-IPOP row);
- ``evals``: median evaluations to reach the target (inf if a run missed it);
- ``replicates``: R replicates of sphere-d10 / rosenbrock-d10 in one vmapped call vs R
  sequential pycma runs (and vs evosax vmapped).

Usage: ``python bench/cmaes.py [--quick] [--json out.json] [--seeds N] [--replicates R]``.
"""

from __future__ import annotations

import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from _common import Recorder, block, parser  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cmaes_reference import SIGMA0, jax_funcs, pycma_evals, x0_for  # noqa: E402
from jaxmdrl import cmaes  # noqa: E402

FUNCS = jax_funcs()
TARGET = 1e-8
MAX_EVALS = 10 ** 6


def ours_runner(name, D):
    fun = FUNCS[name]
    kw = {}
    if name == "rastrigin":
        kw = dict(restarts="ipop", max_restarts=7, restart_low=-4.0, restart_high=4.0)

    def run(key, x0):
        return cmaes.minimize(fun, x0, SIGMA0[name], key, ftarget=TARGET, max_evals=MAX_EVALS, **kw)

    return run


def evosax_runner(name, D):
    from evosax.algorithms import CMA_ES

    fun = FUNCS[name]
    lam = cmaes.default_popsize(D)

    def run(key, x0):
        es = CMA_ES(population_size=lam, solution=x0)
        params = es.default_params.replace(std_init=SIGMA0[name])
        key_init, key = jax.random.split(key)
        state = es.init(key_init, x0, params)

        def cond(c):
            st, _, g = c
            return (st.best_fitness > TARGET) & (g * lam < MAX_EVALS)

        def body(c):
            st, k, g = c
            k, k_ask, k_tell = jax.random.split(k, 3)
            X, st = es.ask(k_ask, st, params)
            st, _ = es.tell(k_tell, X, fun(X), st, params)
            return st, k, g + 1

        st, _, g = jax.lax.while_loop(cond, body, (state, key, jnp.asarray(0)))
        return st.best_fitness, g * lam

    return run


def time_seeds(fn, args_per_seed, repeats=1):
    """Compile on the first seed; then (wall per seed, outputs). Wall = min of repeats."""
    t0 = time.perf_counter()
    block(fn(*args_per_seed[0]))
    first = time.perf_counter() - t0
    walls, outs = [], []
    for args in args_per_seed:
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = block(fn(*args))
            best = min(best, time.perf_counter() - t0)
        walls.append(best)
        outs.append(out)
    return max(first - walls[0], 0.0), walls, outs


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=None, help="seeds per case (default 15, quick 3)")
    p.add_argument("--replicates", type=int, default=64)
    args = p.parse_args()
    quick = args.quick
    S = args.seeds or (3 if quick else 15)
    rec = Recorder("cmaes", quick=quick, peers=("cma", "evosax"))
    cases = [("sphere", 10), ("ellipsoid", 10), ("rosenbrock", 10), ("sphere", 40),
             ("ellipsoid", 40), ("rosenbrock", 40), ("rastrigin", 10)]
    for name, D in cases:
        case = f"{name}{'-ipop' if name == 'rastrigin' else ''}-d{D}"
        # pycma (the slow D = 40 cases, 8-15 s a run on an idle 2-core CPU, are skipped
        # in --quick: their rows then compare with evosax only)
        S_peer = 0 if (quick and D == 40 and name != "sphere") else S
        peer = [pycma_evals(name, D, s, TARGET, MAX_EVALS, timed=True) for s in range(S_peer)]
        peer_evals = float(np.median([e for e, _ in peer])) if peer else None
        peer_wall = float(np.median([w for _, w in peer])) if peer else None
        # jaxmdrl
        fn = jax.jit(ours_runner(name, D))
        seed_args = [(jax.random.key(s), jnp.asarray(x0_for(name, D, s), jnp.float32)) for s in range(S)]
        compile_s, walls, outs = time_seeds(fn, seed_args, repeats=3)
        ours_evals = float(np.median([float(o.evals) if bool(o.reached) else np.inf for o in outs]))
        ours_wall = float(statistics.median(walls))
        if peer:
            rec.row(case, "wall_s", "lower", ours_wall, compile_s, peer="pycma",
                    peer_value=peer_wall, seeds=S, peer_seeds=S_peer)
        if name != "rastrigin":
            efn = jax.jit(evosax_runner(name, D))
            e_compile, e_walls, e_outs = time_seeds(efn, seed_args, repeats=3)
            evo_evals = float(np.median([float(n) if float(f) <= TARGET else np.inf for f, n in e_outs]))
            evo_wall = float(statistics.median(e_walls))
            rec.row(case, "wall_s", "lower", ours_wall, compile_s, peer="evosax", peer_value=evo_wall,
                    peer_compile_s=e_compile, seeds=S)
        if peer:
            rec.row(case, "evals", "lower", ours_evals, peer="pycma", peer_value=peer_evals,
                    seeds=S, peer_seeds=S_peer)
        rec.row(case, "reached_fraction", "higher", float(np.mean(np.isfinite(
            [float(o.evals) if bool(o.reached) else np.inf for o in outs]))), seeds=S)
        if name != "rastrigin":
            rec.row(case, "evals", "lower", ours_evals, peer="evosax", peer_value=evo_evals, seeds=S)

    # R replicates in one vmapped call vs R sequential pycma runs
    R = args.replicates
    for name, D in [("sphere", 10), ("rosenbrock", 10)]:
        case = f"{name}-d{D}-x{R}"
        keys = jax.random.split(jax.random.key(123), R)
        x0 = jnp.asarray(np.stack([x0_for(name, D, s) for s in range(R)]), jnp.float32)
        fn = jax.jit(jax.vmap(ours_runner(name, D)))
        compile_s, walls, outs = time_seeds(fn, [(keys, x0)], repeats=3)
        R_peer = min(R, 16) if quick else R
        t0 = time.perf_counter()
        for s in range(R_peer):
            pycma_evals(name, D, s, TARGET, MAX_EVALS)
        peer_wall = (time.perf_counter() - t0) * R / R_peer
        rec.row(case, "wall_s", "lower", walls[0], compile_s, peer="pycma (sequential)",
                peer_value=peer_wall, replicates=R, peer_runs_timed=R_peer,
                all_reached=bool(jnp.all(outs[0].reached)))
        efn = jax.jit(jax.vmap(evosax_runner(name, D)))
        e_compile, e_walls, _ = time_seeds(efn, [(keys, x0)], repeats=3)
        rec.row(case, "wall_s", "lower", walls[0], compile_s, peer="evosax (vmapped)",
                peer_value=e_walls[0], peer_compile_s=e_compile, replicates=R)
    rec.finish(args.json)


if __name__ == "__main__":
    main()
