"""brax's PPO trainer on a jaxmdrl MJX environment against the same trainer, with the same
settings, on one of brax's own MJX environments: environment steps per second of training,
compile time apart, and what the policy learnt.

Cases:
- ``hexapod`` (the default on a GPU): ``jaxmdrl.envs.hexapod.brax_env()`` (18 position
  servos, reward = forward torso speed, done when the torso tilts over) against brax's
  ``ant`` (``backend="mjx"``). On a CPU, compiling PPO's programs for the hexapod took more
  than 15 minutes (2-core machine, 2026-12-23): it is GPU work.
- ``cartpole`` (``--quick``, and the default on a CPU): the cart-pole MJCF with reward
  ``tanh(x)`` (the task of tests/test_brax_training.py) against brax's
  ``inverted_pendulum``.

The two environments of a case differ in their physics and reward, so the ratio compares
how fast the trainer runs on each, not what it learns. brax 0.14 runs under JAX >= 0.10 only
inside ``jaxmdrl.envs.brax_env.trainer_compat`` (google/brax#671); both rows use it.

Throughput is brax's own ``training/sps`` of each training epoch after the first, median;
``compile_s`` is the wall time of the first epoch (it compiles) less what that many steps
take at that rate. The environments step different control periods (hexapod 0.03 s, ant
0.05 s), so a second row gives simulated seconds per second.

    python bench/brax_ppo.py [--quick] [--robot hexapod|cartpole] [--steps N] [--json out.json]
"""

from __future__ import annotations

import statistics
import time

from _common import Recorder, parser

import jax
import jax.numpy as jnp

from jaxmdrl.envs.brax_env import MJXEnv, trainer_compat

SETTINGS = {
    # brax's published Ant recipe (its training colab), shortened; the same for both rows
    "hexapod": dict(num_timesteps=5_000_000, episode_length=500, num_envs=2048, batch_size=1024,
                    num_minibatches=16, unroll_length=5, num_updates_per_batch=4,
                    discounting=0.97, learning_rate=3e-4, entropy_cost=1e-2,
                    reward_scaling=10.0, normalize_observations=True, num_evals=6,
                    num_eval_envs=128),
    "cartpole": dict(num_timesteps=20_000, episode_length=20, num_envs=16, batch_size=16,
                     num_minibatches=4, unroll_length=10, num_updates_per_batch=2, num_evals=4,
                     num_eval_envs=16),
}


def make_envs(robot: str):
    import brax.envs

    if robot == "hexapod":
        from jaxmdrl.envs import hexapod

        return hexapod.brax_env(), brax.envs.get_environment("ant", backend="mjx"), "brax-ant"
    from jaxmdrl.envs._episodic import mj_model

    ours = MJXEnv(mj_model("cartpole"), reward_fn=lambda d0, d1, a: jnp.tanh(d1.qpos[0]),
                  n_frames=5, action_mode="unit")
    return ours, brax.envs.get_environment("inverted_pendulum", backend="mjx"), \
        "brax-inverted_pendulum"


def train(env, settings: dict, seed: int = 0) -> dict:
    from brax.training.agents.ppo import train as ppo

    marks = []   # (wall time, steps, metrics) at each progress call

    def progress(step, metrics):
        marks.append((time.perf_counter(), int(step), {k: float(v) for k, v in metrics.items()}))

    t0 = time.perf_counter()
    with trainer_compat():
        ppo.train(environment=env, seed=seed, deterministic_eval=True, progress_fn=progress,
                  **settings)
    wall = time.perf_counter() - t0
    sps = [m["training/sps"] for _, _, m in marks[2:] if "training/sps" in m]
    steady = statistics.median(sps) if sps else None
    evals = [m["eval/episode_reward"] for _, _, m in marks if "eval/episode_reward" in m]
    first_epoch_s = marks[1][0] - marks[0][0] if len(marks) > 1 else None
    compile_s = None
    if steady and first_epoch_s is not None:
        compile_s = max(first_epoch_s - (marks[1][1] - marks[0][1]) / steady, 0.0)
    return {"sps": steady, "compile_s": compile_s, "wall_s": wall, "evals": evals,
            "steps": [s for _, s, _ in marks]}


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--robot", choices=("hexapod", "cartpole"), default=None,
                   help="default: hexapod on a GPU, cartpole on a CPU or with --quick")
    p.add_argument("--steps", type=int, default=None, help="PPO environment steps per row")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    on_cpu = jax.devices()[0].platform == "cpu"
    robot = args.robot or ("cartpole" if args.quick or on_cpu else "hexapod")
    settings = dict(SETTINGS[robot])
    if args.steps:
        settings["num_timesteps"] = args.steps
    rec = Recorder("brax_ppo", quick=args.quick, peers=("brax",))
    ours_env, peer_env, peer_name = make_envs(robot)
    ours = train(ours_env, settings, args.seed)
    print(f"  {robot}: eval returns {[round(e, 3) for e in ours['evals']]}, "
          f"{ours['wall_s']:.0f} s", flush=True)
    peer = train(peer_env, settings, args.seed)
    print(f"  {peer_name}: eval returns {[round(e, 3) for e in peer['evals']]}, "
          f"{peer['wall_s']:.0f} s", flush=True)
    extra = {"settings": settings, "ours_evals": ours["evals"], "peer_evals": peer["evals"],
             "ours_wall_s": ours["wall_s"], "peer_wall_s": peer["wall_s"],
             "peer_compile_s": peer["compile_s"], "eval_steps": ours["steps"]}
    if robot == "hexapod":
        # reward = forward speed each step: the mean speed of an evaluation episode [m/s]
        extra["ours_forward_speed_m_s"] = [e / settings["episode_length"] for e in ours["evals"]]
    rec.row(f"ppo-{robot}", "env_steps_per_s", "higher", ours["sps"],
            compile_s=ours["compile_s"], peer=peer_name, peer_value=peer["sps"], **extra)
    # the two envs step different control periods: simulated seconds per second compares
    # the physics throughput the trainer gets
    rec.row(f"ppo-{robot}", "simulated_s_per_s", "higher", ours["sps"] * ours_env.dt,
            compile_s=ours["compile_s"], peer=peer_name, peer_value=peer["sps"] * float(peer_env.dt),
            ours_control_period_s=ours_env.dt, peer_control_period_s=float(peer_env.dt))
    rec.finish(args.json)


if __name__ == "__main__":
    main()
