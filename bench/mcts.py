"""MCTS (UCT + SPW + DPW) throughput: simulations per second of 1000-simulation searches
over a batch of roots, on the default JAX device (CPU here; the same script on a GPU).

Cases:
- ``point2d``: a point robot in the unit square with continuous actions (a heading in
  [0, 2 pi), step 0.1), Gaussian outcome noise (DPW), a goal disc (+100) and a disc
  obstacle (-1000); random rollouts of depth 10.
- ``rte-diffdrive``: the RTE planner itself (repertoire of the diffdrive robot, GP-predicted
  outcomes, distance-field default policy, bootstrapped rollouts of depth 3).

No JAX MCTS library has progressive widening or continuous outcomes (mctx has neither),
so there is no peer: rows report absolute simulations/s (``peer: null``).

    python bench/mcts.py [--quick] [--json out.json]
"""

from __future__ import annotations

import dataclasses

from _common import Recorder, parser, time_compiled

import jax
import jax.numpy as jnp

from jaxmdrl import mcts


def point2d_problem():
    goal, obstacle = jnp.array([0.9, 0.9]), jnp.array([0.5, 0.5])

    def outcome(key, s, a):
        step = 0.1 * jnp.stack([jnp.cos(a), jnp.sin(a)]) + 0.02 * jax.random.normal(key, (2,))
        p = jnp.clip(s[:2] + step, 0.0, 1.0)
        crashed = jnp.linalg.norm(p - obstacle) < 0.15
        reached = jnp.linalg.norm(p - goal) < 0.08
        return jnp.concatenate([p, jnp.stack([crashed, reached]).astype(s.dtype)])

    return mcts.MCTSProblem(
        propose_action=lambda key, s, k: jax.random.uniform(key, (), maxval=2 * jnp.pi),
        sample_outcome=outcome,
        reward=lambda s: jnp.where(s[2] > 0, -1000.0, jnp.where(s[3] > 0, 100.0, 0.0)),
        is_terminal=lambda s: (s[2] > 0) | (s[3] > 0),
        rollout_action=lambda key, s: jax.random.uniform(key, (), maxval=2 * jnp.pi))


def main():
    args = parser(__doc__.splitlines()[0]).parse_args()
    rec = Recorder("mcts", quick=args.quick)
    on_cpu = jax.devices()[0].platform == "cpu"
    batches = (1, 16, 64) if args.quick or on_cpu else (1, 64, 256, 1024)
    S = 1000

    cfg = mcts.MCTSConfig(num_simulations=S, max_actions=32, max_outcomes=8, max_depth=10,
                          rollout_depth=10, c=50.0, a=0.5, b=0.6)
    problem = point2d_problem()
    for B in batches:
        fn = jax.jit(lambda k: mcts.search_batch(k, jnp.tile(jnp.array([0.1, 0.1, 0, 0]), (B, 1)),
                                                  problem, cfg).node_visits[:, 0])
        compile_s, run_s, visits = time_compiled(fn, jax.random.key(0))
        assert int(visits.min()) == S
        rec.row(f"point2d-S{S}-B{B}", "simulations_per_s", "higher", ours=B * S / run_s,
                compile_s=compile_s, wall_s=run_s)

    # The RTE planner on the diffdrive repertoire (kinematic repertoire: no MJX needed).
    from jaxmdrl.methods import rte

    rep = rte.diffdrive_repertoire(jax.random.key(0), iterations=12 if args.quick else 40,
                                   backend="kinematic")
    world = rte.diffdrive_world()
    rcfg = rte.RTEConfig()
    rcfg = dataclasses.replace(rcfg, mcts=dataclasses.replace(rcfg.mcts, num_simulations=S,
                                                              max_actions=32))
    goal = jnp.array([1.5, 1.5])
    mean = rte.to_gp_targets(rep.outcomes, rcfg.outcome_scale)
    pm = rte.PlanModel(world, goal, rte.distance_field(world, goal), mean,
                       0.1 * jnp.ones_like(mean))
    for B in batches:
        poses = jnp.tile(jnp.array([-1.5, -1.5, 0.0]), (B, 1))
        fn = jax.jit(lambda k: jax.vmap(lambda kk, p: rte.plan(kk, pm, p, rcfg, jnp.float32(1)))(
            jax.random.split(k, B), poses))
        compile_s, run_s, _ = time_compiled(fn, jax.random.key(1))
        rec.row(f"rte-diffdrive-S{S}-B{B}", "simulations_per_s", "higher", ours=B * S / run_s,
                compile_s=compile_s, wall_s=run_s, repertoire=rep.size)
    rec.finish(args.json)


if __name__ == "__main__":
    main()
