"""Black-DROPS on the MJX cart-pole: wall time per episode (model learning and policy
optimisation apart, compile apart), interaction time to solve, and brax PPO on the same
MJX cart-pole as the baseline users would otherwise pick (simulated interaction seconds
PPO needs to reach the reward Black-DROPS reaches, within a bounded PPO budget).

The reference (resibots/blackdrops README) states that "at least 8-12 cores are needed
to get reasonable computation times"; it publishes no per-episode seconds, so that row
carries no peer value.

    python bench/blackdrops.py --quick --json out.json     # 2 replicates, 1 episode
    python bench/blackdrops.py --json out.json             # 10 replicates (GPU: 32), 4 episodes
    python bench/blackdrops.py --ppo-only 9.6 --json p.json  # only PPO, to a given reward

Full mode uses the command's defaults (see ``jaxmdrl.methods.blackdrops.BlackDropsConfig``
and ``SYSTEM_DEFAULTS``): 4 independent CMA-ES runs per optimisation, each lambda0 = 64,
2 model rollouts per evaluation, 12 000 evaluations, no uncertainty handling, the first
optimisation from small weights (+/- 0.5), the policy seeing the learned observation noise
in model rollouts; 4 learned episodes (20 s of interaction);
``--max-evals`` raises the budget towards the reference's run-to-convergence CMA-ES. The
driver fits and rolls out the GP on the rows in use per episode (one compile per episode,
counted in ``compile_s``), so the per-episode fit and optimisation seconds grow with the
data.
"""

from __future__ import annotations

import time

import numpy as np
from _common import Recorder, parser

import jax


def run_blackdrops(replicates: int, episodes: int, max_evals: int, seed: int = 0, **kwargs):
    """R vmapped replicates of the whole experiment; returns (config, summary, driver,
    wall s, CPU s (process_time, all threads), records)."""
    from jaxmdrl.methods import blackdrops as bd

    task = bd.make_system("cartpole", "mjx")
    cfg = bd.system_config(task, episodes=episodes, max_evals=max_evals, **kwargs).validate()
    t0, c0 = time.perf_counter(), time.process_time()
    driver = bd.ReplicatedRun(cfg, jax.random.key(seed), replicates)
    recs, timings = [driver.first], []
    for out in driver.episodes():
        recs.append(out["record"])
        timings.append({k: out[k] for k in ("fit_s", "opt_s", "run_s")})
        print(f"  episode {len(recs) - 1}: reward median {np.median(np.asarray(out['record'].reward)):.2f}"
              f" fit {out['fit_s']:.2f} s opt {out['opt_s']:.2f} s", flush=True)
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    records = jax.tree_util.tree_map(lambda *a: np.stack(a, axis=1), *recs)
    out = bd.summarise(cfg, records, timings)
    return cfg, out["summary"], driver, total, cpu, records


def bd_summary_replicates(cfg, records):
    from jaxmdrl.methods import blackdrops as bd

    return bd.summarise(cfg, records)["replicates"]


def run_ppo(target: float, num_timesteps: int, num_envs: int, seed: int = 0):
    """brax PPO on the same MJX cart-pole; returns (interaction_s to reach ``target`` or
    None, best eval reward, wall s, curve)."""
    from brax.training.agents.ppo import train as ppo

    from jaxmdrl.envs.brax_env import trainer_compat
    from jaxmdrl.envs.cartpole import CartPole

    task = CartPole()
    env = task.as_brax_env()
    curve = []

    def progress(steps, metrics):
        curve.append((int(steps), float(metrics.get("eval/episode_reward", np.nan))))
        print(f"  ppo {curve[-1][0]} steps: eval reward {curve[-1][1]:.2f}", flush=True)

    t0 = time.perf_counter()
    with trainer_compat():
        ppo.train(environment=env, num_timesteps=num_timesteps, episode_length=task.horizon,
                  num_envs=num_envs, batch_size=num_envs, num_minibatches=4, unroll_length=10,
                  num_updates_per_batch=4, discounting=0.97, learning_rate=3e-4,
                  entropy_cost=1e-3, normalize_observations=True, num_evals=12,
                  num_eval_envs=32, seed=seed, progress_fn=progress)
    wall = time.perf_counter() - t0
    reach = [s for s, r in curve if r >= target]
    t_reach = reach[0] * task.control_dt if reach else None
    best = max((r for _, r in curve if np.isfinite(r)), default=float("nan"))
    return t_reach, best, wall, curve


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--replicates", type=int, default=None)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--max-evals", type=int, default=None)
    p.add_argument("--popsize", type=int, default=None)
    p.add_argument("--rollouts", type=int, default=None)
    p.add_argument("--starts", type=int, default=None,
                   help="independent CMA-ES runs per optimisation (default: the config's)")
    p.add_argument("--ppo-steps", type=int, default=None, help="PPO budget in env steps")
    p.add_argument("--no-ppo", action="store_true")
    p.add_argument("--seed", type=int, default=0, help="key of the replicates")
    p.add_argument("--ppo-only", type=float, default=None, metavar="TARGET",
                   help="skip Black-DROPS; run PPO to this episode reward only")
    args = p.parse_args()
    gpu = jax.devices()[0].platform == "gpu"
    R = args.replicates or (2 if args.quick else (32 if gpu else 10))
    E = args.episodes or (1 if args.quick else 4)
    # full mode: the command's defaults on every device, so CPU and GPU rows compare;
    # quick mode: a small CI-size run (one CMA-ES run, lambda0 16, one rollout, 600
    # evaluations)
    evals = args.max_evals or (600 if args.quick else None)
    popsize = args.popsize or (16 if args.quick else None)
    rollouts = args.rollouts or (1 if args.quick else None)
    starts = args.starts or (1 if args.quick else None)
    ppo_steps = args.ppo_steps or (10_000 if args.quick else (2_000_000 if gpu else 300_000))
    rec = Recorder("blackdrops", quick=args.quick, peers=("brax",))

    if args.ppo_only is None:
        cfg, s, driver, total, cpu, records = run_blackdrops(
            R, E, evals, seed=args.seed, popsize=popsize, rollouts=rollouts,
            starts=starts)
        case = f"cartpole-R{R}-E{E}"
        common = dict(compile_s=driver.compile_s, replicates=R, seed=args.seed,
                      max_evals=cfg.max_evals,
                      popsize=cfg.popsize, rollouts=cfg.rollouts, starts=cfg.starts)
        fit_med = float(np.median(s["model_fit_s_per_episode"]))
        opt_med = float(np.median(s["policy_opt_s_per_episode"]))
        rec.row(case, "model_fit_s_per_episode", "lower", fit_med, per_replicate=fit_med / R,
                **common)
        rec.row(case, "policy_opt_s_per_episode", "lower", opt_med, per_replicate=opt_med / R,
                **common)
        rec.row(case, "experiment_wall_s", "lower", total, cpu_s=cpu,
                peer="blackdrops C++ (README: needs 8-12 cores; no seconds published)",
                peer_value=None, **common)
        rec.row(case, "interaction_s_to_solve", "lower", s["interaction_s_to_solve_median"],
                solved_fraction=s["solved_fraction"],
                per_replicate=[r["interaction_s_to_solve"] for r in
                               bd_summary_replicates(cfg, records)],
                peer="blackdrops (published, IROS 2017: 16-20 s median)", peer_value=18.0)
        final = float(np.median(np.asarray(records.reward)[:, -1]))
        best_so_far = np.maximum.accumulate(np.asarray(records.reward), axis=1)  # [R, E+1]
        # interaction seconds at which each replicate first reached the median final reward
        hit = best_so_far >= final
        first = np.where(hit.any(1), hit.argmax(1) + 1, np.inf) * cfg.task.horizon_s
        bd_reach = float(np.median(first))
        bd_reach = bd_reach if np.isfinite(bd_reach) else None  # JSON has no inf
        control_dt = cfg.task.control_dt
    else:
        final, bd_reach, control_dt = args.ppo_only, None, 0.1
    if not args.no_ppo:
        t_reach, best, wall, curve = run_ppo(final, ppo_steps, num_envs=256 if gpu else 32)
        budget_s = ppo_steps * control_dt
        rec.row("cartpole-interaction-to-reward", "interaction_s", "lower", bd_reach,
                peer="brax-ppo", peer_value=t_reach if t_reach is not None else budget_s,
                target_reward=final, ppo_reached=t_reach is not None,
                ppo_budget_interaction_s=budget_s, ppo_best_eval_reward=best,
                ppo_wall_s=wall, ppo_curve=curve,
                note=None if t_reach is not None else
                "PPO did not reach the target within its budget: peer_value is the budget "
                "(a lower bound), so the ratio is a lower bound too")
    rec.finish(args.json)


if __name__ == "__main__":
    main()
