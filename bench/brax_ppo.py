"""brax's PPO trainer on a jaxmdrl MJX environment against the same trainer, with the same
settings, on one of brax's own MJX environments: environment steps per second of training,
compile time apart, and what the policy learnt.

Cases:
- ``hexapod`` (the default on a GPU): ``jaxmdrl.envs.hexapod.brax_env()`` (18 position
  servos, reward = forward torso speed, done when the torso tilts over) against brax's
  ``ant`` (``backend="mjx"``). On a CPU it is slow rather than impossible: with 64
  environments PPO ran at about 3,500 env steps/s on the 2-core machine after 36 s of
  compiling (2026-12-24). A first attempt on 2026-12-23, taken then for a compilation of
  more than 15 minutes, was XLA:CPU wedged by batched LAPACK calls, which
  ``trainer_compat`` now lowers one matrix at a time.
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

    python bench/brax_ppo.py [--quick] [--robot hexapod|cartpole] [--steps N]
                             [--max-torque NM] [--physics default|fast] [--no-peer]
                             [--json out.json]

A first pair of rows, ``step-ROBOT``, times each env's own ``jit(vmap(step))`` at the
trainer's batch without the trainer (random held actions, 20 steps, compile apart), in env
steps and in physics steps per second; ``--physics fast`` trains on the hexapod's GPU preset
(``hexapod.FAST_PHYSICS``). The learnt deterministic policy is also played closed-loop for
one episode in MJX and in MuJoCo C (float64), with the largest servo force of each physics
step.

Measured (2026-12-23; JSON and logs in bench/results/h200-2026-12-23/ and
bench/results/h100-2026-12-23/):

- H200: hexapod 367k env steps/s (compile 45 s), brax ant 557k (0.66x); simulated time
  11.0k against 27.8k s/s (0.40x: the hexapod steps 0.03 s per action, ant 0.05 s).
- H100: 351k against 519k env steps/s (0.68x), compile 52 s.
- What PPO learnt on the hexapod (no torque limit): deterministic evaluation returns 0.01,
  0.25, 1.34, 1.62, 442, 1,010 (H100 run; 0.01 ... 2.06, 612 on the H200), i.e. a gait found
  late that covers 31.4 m in 15 s in MJX and 34.9 m when the same policy drives MuJoCo C,
  bouncing (torso height 0.11-0.26 m, standing 0.14 m). The two simulators agree, so it is
  a gait of the model, not of MJX's contacts. The model's servos have no forcerange (even
  IT&E's best gaits peak at a median 6.5 N m); ``--max-torque 2.5`` bounds them
  (``hexapod.brax_env(max_torque=...)``).
- Two H200 runs with ``--no-peer`` (without and with ``--max-torque 2.5``) each stopped at
  a 270 s limit that was too short (training 169-179 s, then start-up and the MJX replay);
  the training's figures are now printed before the replay.
- One H200, 2026-12-24, one machine (bench/results/h200-2026-12-24/; ant's rows repeat
  the 12-23 run within 1 %):

  | run | ``step-hexapod``: env steps/s (ant) | PPO env steps/s (ant), compile | evaluation returns | 15 s of the policy, MJX / MuJoCo C | largest servo force |
  |---|---|---|---|---|---|
  | XML physics, ``--steps 1000000`` (cut in its replay) | 501k (1,076k), 0.47x | 363k | - | - | - |
  | XML physics, ``--max-torque 2.5`` | 502k (1,067k), 0.47x | 369k, 51 s | 0.01 2.5 106 231 322 454 | 13.1 / 13.7 m | 7.8 N m |
  | ``--physics fast`` | 722k (1,056k), 0.68x | 488k (562k), 0.87x, 51 s | 0.01 0.02 0.85 0.06 4.1 198 | 4.5 / 17.9 m | 16.2 N m |

  The preset makes the physics 1.44x and PPO 1.33x faster (0.87x the ant instead of
  0.66x), but what PPO learnt on it does not transfer: the same policy drives MuJoCo C
  (with the same 3 / 4 solver settings) 17.9 m instead of 4.5 m, with the torso down to
  1.7 cm above the floor. The unconverged solver's MJX and C answers part (see
  ``hexapod.FAST_PHYSICS``), and a closed-loop policy, which feeds each answer back into its
  next action, carries them apart; at the XML's settings the two agreed within 4-11 % on
  every policy learnt (13.1 / 13.7 m here, 31.4 / 34.9 m and 32.2 / 29.3 m in the other
  runs). With the torque limit the GPU run learns what the CPU run learnt (0.84-0.88 m/s,
  servo forces within 7.8 N m).
- 2-core CPU, the same hexapod settings, ``--no-peer`` (2026-12-24, seed 0; JSON and logs in
  bench/results/cpu-2026-12-24/), 15-s episodes of the learnt policy:

  | run | env steps/s (compile) | evaluation returns | MJX / MuJoCo C distance | torso height | largest servo force (95th pct of steps) |
  |---|---|---|---|---|---|
  | no limit | 6,969 (31 s), 861 s | 0.01 0.20 1.2 14 557 960 | 32.2 / 29.3 m | 0.11-0.23 m | 16.1 N m (14.2) |
  | ``--max-torque 2.5`` | 6,544 (24 s), 902 s | 0.01 1.4 62 231 338 445 | 12.5 / 12.4 m | 0.11-0.16 m | 6.5 N m (5.8) |

  Without a limit PPO again finds the bounding gait (2.1 m/s), and it takes 14-16 N m, about
  six times the MX-28's stall torque. With the limit it learns a gait of 0.84 m/s without a
  flight phase, still improving at the end; its forces above 2.5 N m are the damping term
  kv qdot, which the limit leaves on top (the servo's back-EMF). IT&E's gaits walk 0.1-0.3
  m/s.
- Where the hexapod's step time goes (2-core CPU, 2026-12-24, ``step-hexapod`` rows and
  ``bench/results/cpu-2026-12-24/brax_ppo_fast_cpu.json``): at 2,048 environments its
  ``jit(vmap(step))`` runs 10.6k env steps/s (21k physics steps/s) with the XML's solver
  (Newton 4 / line search 6), 12.0-13.8k with ``--physics fast`` (3 / 4), 9.0k with
  ``max_torque=2.5``; brax's ant 27.8-29.2k (139-146k physics steps/s: 14 dofs, 4 contacts,
  24 constraint rows against the hexapod's 24 dofs, 10 contacts, 58 rows). The ant runs 1
  Newton iteration and 4 line-search steps; with those the hexapod steps 24.6k env steps/s,
  but then none of the shipped map's 600 gaits survives 5 s (``bench/ite_studies.py
  solver``: the stiff position servos at a 0.015 s step need 3 iterations). PPO with
  ``--physics fast``, ``--no-peer``: 8,725 env steps/s (compile 29 s; 1.25x the XML's
  6,969), but in 5.3M steps this seed found no gait (evaluation returns 0.01 ... 1.98, 6 cm
  in 15 s; the default physics' run found its gait only in the last two evaluations). On a
  GPU, where a vmapped solver runs every iteration for the whole batch, the preset gives
  1.44x the physics steps (above).
- 2-core CPU, ``--quick`` (cart-pole, 20,000 steps), two runs: 10.4k and 13.1k env steps/s
  against brax's inverted pendulum's 16.7k and 13.0k (compile 22-30 s); the learnt policy's
  MJX and MuJoCo C episodes end within 1e-7 m of each other.
"""

from __future__ import annotations

import statistics
import time

from _common import Recorder, parser, time_compiled

import jax
import jax.numpy as jnp

from jaxmdrl.envs import hexapod
from jaxmdrl.envs.brax_env import MJXEnv, trainer_compat
from jaxmdrl.utils import unbatched_cpu_linalg

SETTINGS = {
    # Ant-style PPO settings (normalised observations, reward scaling 10, discount 0.97),
    # 5M steps; the same for both rows
    "hexapod": dict(num_timesteps=5_000_000, episode_length=500, num_envs=2048, batch_size=1024,
                    num_minibatches=16, unroll_length=5, num_updates_per_batch=4,
                    discounting=0.97, learning_rate=3e-4, entropy_cost=1e-2,
                    reward_scaling=10.0, normalize_observations=True, num_evals=6,
                    num_eval_envs=128),
    "cartpole": dict(num_timesteps=20_000, episode_length=20, num_envs=16, batch_size=16,
                     num_minibatches=4, unroll_length=10, num_updates_per_batch=2, num_evals=4,
                     num_eval_envs=16),
}


def make_envs(robot: str, max_torque: float | None = None, physics: str = "default"):
    import brax.envs

    if robot == "hexapod":
        return (hexapod.brax_env(hexapod.physics_config(physics), max_torque=max_torque),
                brax.envs.get_environment("ant", backend="mjx"), "brax-ant")
    from jaxmdrl.envs._episodic import mj_model

    ours = MJXEnv(mj_model("cartpole"), reward_fn=lambda d0, d1, a: jnp.tanh(d1.qpos[0]),
                  n_frames=5, action_mode="unit")
    return ours, brax.envs.get_environment("inverted_pendulum", backend="mjx"), \
        "brax-inverted_pendulum"


def play_policy(env, policy, steps: int) -> dict:
    """The learnt deterministic policy played closed-loop for ``steps`` control steps from
    the env's reset state, in MJX (the env itself) and in MuJoCo C (float64, the same
    MjModel, ``n_frames`` mj_step per action, observations built from the C state with the
    env's own ``obs_fn``): is what PPO learnt a gait of the robot, or of MJX's contacts?"""
    import mujoco
    import numpy as np

    act = jax.jit(lambda obs: policy(obs, jax.random.key(0))[0])

    @jax.jit
    def mjx_run(key):
        s = env.reset(key)

        def step(s, _):
            s = env.step(s, act(s.obs))
            return s, (s.pipeline_state.qpos, s.done)

        return jax.lax.scan(step, s, None, length=steps)[1]

    qpos, done = (np.asarray(a) for a in mjx_run(jax.random.key(0)))
    m = env.mj_model
    d = mujoco.MjData(m)
    s0 = env.reset(jax.random.key(0))
    d.qpos[:] = np.asarray(s0.pipeline_state.qpos, np.float64)
    d.qvel[:] = np.asarray(s0.pipeline_state.qvel, np.float64)
    mujoco.mj_forward(m, d)
    obs_of = jax.jit(env.observation)
    filt = None if env.ctrl_fn is None else jax.jit(env.ctrl_fn)
    c_qpos, force = [], []
    for _ in range(steps):
        a = np.asarray(act(obs_of(jnp.asarray(d.qpos, jnp.float32),
                                  jnp.asarray(d.qvel, jnp.float32))), np.float64)
        target = np.asarray(env.ctrl_from_action(a), np.float64)
        for _ in range(env.n_frames):
            d.ctrl[:] = target if filt is None else np.asarray(
                filt(d.qpos.astype(np.float32), d.qvel.astype(np.float32),
                     target.astype(np.float32)), np.float64)
            mujoco.mj_step(m, d)
            force.append(np.abs(d.actuator_force).max())
        c_qpos.append(d.qpos.copy())
    c_qpos = np.array(c_qpos)
    first_done = int(np.argmax(done > 0)) if (done > 0).any() else steps

    def summary(q):
        out = {"distance_x_m": float(q[-1, 0] - float(s0.pipeline_state.qpos[0])),
               "finite": bool(np.isfinite(q).all())}
        if m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE:   # a floating base: its height
            out.update(torso_z_min_m=float(q[:, 2].min()), torso_z_max_m=float(q[:, 2].max()))
        return out

    c = summary(c_qpos)
    # the largest servo force of each physics step (actuator_force: kp err - kv qdot)
    c["actuator_force_max"] = float(np.max(force))
    c["actuator_force_p95_of_step_max"] = float(np.percentile(force, 95))
    return {"steps": steps, "mjx": summary(qpos), "mjx_done_at": first_done, "mujoco_c": c}


def step_rate(env, batch: int, steps: int = 20) -> dict:
    """The env's own ``jit(vmap(step))`` without a trainer: ``batch`` environments from
    their reset states, each holding a random action in [-1, 1] for ``steps`` control
    steps (one compiled ``lax.scan``). Env steps/s and physics steps/s (``n_frames`` per env
    step), compile time apart."""
    keys = jax.random.split(jax.random.key(1), batch)
    with unbatched_cpu_linalg():
        states = jax.jit(jax.vmap(env.reset))(keys)
        actions = jax.random.uniform(jax.random.key(2), (batch, env.action_size),
                                     minval=-1.0, maxval=1.0)

        def hold(state, action):
            return jax.lax.scan(lambda s, _: (env.step(s, action), None), state, None,
                                length=steps)[0].obs   # (a constant reward would let
                                # XLA drop the physics: brax's inverted pendulum pays 1)

        compile_s, run_s, _ = time_compiled(jax.jit(jax.vmap(hold)), states, actions)
    n_frames = int(round(float(env.dt) / float(env.sys.opt.timestep)))
    env_sps = batch * steps / run_s
    return {"env_steps_per_s": env_sps, "physics_steps_per_s": env_sps * n_frames,
            "compile_s": compile_s, "n_frames": n_frames, "batch": batch}


def train(env, settings: dict, label: str, seed: int = 0, play: bool = False) -> dict:
    from brax.training.agents.ppo import train as ppo

    marks = []   # (wall time, steps, metrics) at each progress call

    def progress(step, metrics):
        marks.append((time.perf_counter(), int(step), {k: float(v) for k, v in metrics.items()}))

    t0 = time.perf_counter()
    with trainer_compat():
        make_policy, params, _ = ppo.train(environment=env, seed=seed, deterministic_eval=True,
                                           progress_fn=progress, **settings)
    wall = time.perf_counter() - t0
    sps = [m["training/sps"] for _, _, m in marks[2:] if "training/sps" in m]
    steady = statistics.median(sps) if sps else None
    evals = [m["eval/episode_reward"] for _, _, m in marks if "eval/episode_reward" in m]
    first_epoch_s = marks[1][0] - marks[0][0] if len(marks) > 1 else None
    compile_s = None
    if steady and first_epoch_s is not None:
        compile_s = max(first_epoch_s - (marks[1][1] - marks[0][1]) / steady, 0.0)
    out = {"sps": steady, "compile_s": compile_s, "wall_s": wall, "evals": evals,
           "steps": [s for _, s, _ in marks]}
    print(f"  {label}: eval returns {[round(e, 3) for e in evals]}, {wall:.0f} s, "
          f"{steady} env steps/s", flush=True)
    if play:
        out["played"] = play_policy(env, make_policy(params, deterministic=True),
                                    settings["episode_length"])
    return out


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--robot", choices=("hexapod", "cartpole"), default=None,
                   help="default: hexapod on a GPU, cartpole on a CPU or with --quick")
    p.add_argument("--steps", type=int, default=None, help="PPO environment steps per row")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-torque", type=float, default=None,
                   help="hexapod: keep each servo's stiffness torque within this [N m]")
    p.add_argument("--physics", choices=hexapod.PHYSICS, default="default",
                   help="hexapod: the XML's solver settings or the GPU preset "
                        "(hexapod.FAST_PHYSICS: 3 Newton iterations, a frictionless torso)")
    p.add_argument("--no-peer", action="store_true", help="train only on the jaxmdrl env")
    args = p.parse_args()
    on_cpu = jax.devices()[0].platform == "cpu"
    robot = args.robot or ("cartpole" if args.quick or on_cpu else "hexapod")
    if robot != "hexapod" and (args.max_torque is not None or args.physics != "default"):
        p.error("--max-torque and --physics apply to the hexapod only (add --robot hexapod)")
    if args.max_torque is not None and not args.max_torque > 0:
        p.error(f"--max-torque must be > 0 N m, got {args.max_torque}")
    settings = dict(SETTINGS[robot])
    if args.steps:
        settings["num_timesteps"] = args.steps
    rec = Recorder("brax_ppo", quick=args.quick, peers=("brax",))
    ours_env, peer_env, peer_label = make_envs(robot, args.max_torque, args.physics)
    # the physics without the trainer: each env's jit(vmap(step)) at the trainer's batch
    # (cheap, so the peer's runs also under --no-peer; first, so a run cut short keeps it)
    ours_step, peer_step = (step_rate(e, settings["num_envs"]) for e in (ours_env, peer_env))
    for metric in ("env_steps_per_s", "physics_steps_per_s"):
        rec.row(f"step-{robot}", metric, "higher", ours_step[metric],
                compile_s=ours_step["compile_s"], peer=peer_label,
                peer_value=peer_step[metric], peer_compile_s=peer_step["compile_s"],
                batch=settings["num_envs"], ours_n_frames=ours_step["n_frames"],
                peer_n_frames=peer_step["n_frames"], physics=args.physics,
                max_torque=args.max_torque)
    ours = train(ours_env, settings, robot, args.seed, play=True)
    print(f"  {robot}: the learnt policy played in MJX and in MuJoCo C: {ours['played']}",
          flush=True)
    if args.no_peer:
        peer_name, peer = None, {"sps": None, "evals": None, "wall_s": None, "compile_s": None}
    else:
        peer_name, peer = peer_label, train(peer_env, settings, peer_label, args.seed)
    extra = {"settings": settings, "max_torque": args.max_torque, "physics": args.physics,
             "ours_evals": ours["evals"],
             "peer_evals": peer["evals"],
             "ours_wall_s": ours["wall_s"], "peer_wall_s": peer["wall_s"],
             "peer_compile_s": peer["compile_s"], "eval_steps": ours["steps"],
             "ours_policy_played": ours["played"]}
    if robot == "hexapod":
        # reward = forward speed each step: the mean speed of an evaluation episode [m/s]
        extra["ours_forward_speed_m_s"] = [e / settings["episode_length"] for e in ours["evals"]]
    rec.row(f"ppo-{robot}", "env_steps_per_s", "higher", ours["sps"],
            compile_s=ours["compile_s"], peer=peer_name, peer_value=peer["sps"], **extra)
    # the two envs step different control periods: simulated seconds per second compares
    # the physics throughput the trainer gets
    rec.row(f"ppo-{robot}", "simulated_s_per_s", "higher", ours["sps"] * ours_env.dt,
            compile_s=ours["compile_s"], peer=peer_name,
            peer_value=None if peer["sps"] is None else peer["sps"] * float(peer_env.dt),
            ours_control_period_s=ours_env.dt, peer_control_period_s=float(peer_env.dt))
    rec.finish(args.json)


if __name__ == "__main__":
    main()
