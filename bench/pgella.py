"""PG-ELLA experiment timings: the seed's full experiment on the unicycle and on the MJX
wheeled robot (compile apart from run), and rollout throughput against peers run here:
a NumPy batch of the same unicycle, and MuJoCo C stepping the same wheeled model.

    python bench/pgella.py [--quick] [--json out.json]

Full mode: 20 robots x 6 trials, 20 + 80 FD iterations x 15 rollouts x 50 steps (seed §4.1)
on both models (the MJX one is for a GPU: on a 2-core CPU it takes about an hour). Quick: the
unicycle experiment at full size and the rollout throughputs; no MJX experiment.
"""

from __future__ import annotations

import time

import numpy as np
from _common import Recorder, block, parser, time_compiled, time_python

import jax
import jax.numpy as jnp

from jaxmdrl.commands import pgella as cmd
from jaxmdrl.envs import unicycle as U
from jaxmdrl.envs import wheeled as W
from jaxmdrl.methods.pgella import make_experiment


def experiment_row(rec, model, robots, trials, pg_iters, more_iters):
    sample_tasks, rollout, theta0 = cmd.make_model(model)
    cfg = cmd.experiment_config(robots=robots, pg_iters=pg_iters, more_iters=more_iters,
                                step_size=cmd.STEP_SIZE[model])
    fn = jax.jit(jax.vmap(make_experiment(sample_tasks, rollout, theta0, cfg)))
    keys = jax.random.split(jax.random.key(0), trials)
    compile_s, run_s, res = time_compiled(fn, keys, repeats=1)
    s = cmd.summarise(res, model)
    rec.row(f"{model}-experiment-{robots}x{trials}-{pg_iters}+{more_iters}", "wall_s", "lower",
            ours=run_s, compile_s=compile_s, total_s=compile_s + run_s,
            p_values=s["p_values"], never_below=s["never_below"])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def numpy_features(pose, goals):
    """Eq. 3 features (B, 4) of poses (B, 3) relative to goals (B, 2) (goal heading 0)."""
    d = goals - pose[:, :2]
    rho = np.sqrt((d**2).sum(1) + 1e-12)
    bearing = np.arctan2(d[:, 1], d[:, 0])
    g, p = _wrap(bearing - pose[:, 2]), _wrap(bearing)
    small = np.abs(g) < 1e-6
    sinc = np.where(small, 1.0, np.sin(g) / np.where(small, 1.0, g))
    return np.stack([rho * np.cos(g), g, np.cos(g) * sinc * (g + p), np.ones(len(rho))], 1)


def numpy_unicycle(theta, goals, dist, cfg, noise):
    """The same rollout as envs.unicycle.rollout for a batch, in NumPy float64 (the peer)."""
    pose = np.zeros((goals.shape[0], 3))
    total = np.zeros(goals.shape[0])
    for h in range(cfg.horizon):
        a = numpy_features(pose, goals) @ theta.reshape(4, 2) + noise[:, h]
        u = cfg.u_max * np.tanh(a[:, 0] / cfg.u_max)
        w = cfg.omega_max * np.tanh(a[:, 1] / cfg.omega_max) + dist
        mid = pose[:, 2] + 0.5 * cfg.dt * w
        pose = np.stack([pose[:, 0] + cfg.dt * u * np.cos(mid),
                         pose[:, 1] + cfg.dt * u * np.sin(mid), _wrap(pose[:, 2] + cfg.dt * w)], 1)
        total -= np.sqrt(((goals - pose[:, :2])**2).sum(1) + 1e-12)
    return total / cfg.horizon


def unicycle_throughput(rec, batch):
    cfg = U.UnicycleConfig()
    tasks = U.sample_tasks(jax.random.key(1), batch, cfg)
    theta = U.aicardi_theta(0.5, 2.0).reshape(-1)
    keys = jax.random.split(jax.random.key(2), batch)
    fn = jax.jit(jax.vmap(lambda k, t: U.rollout(k, cfg, t, theta, 1e-3).ret))
    compile_s, run_s, ours = time_compiled(fn, keys, tasks)
    noise = np.zeros((batch, cfg.horizon, 2))
    peer_s, _ = time_python(numpy_unicycle, np.asarray(theta, np.float64), np.asarray(tasks.goal),
                            np.asarray(tasks.disturbance), cfg, noise)
    steps = batch * cfg.horizon
    rec.row(f"unicycle-rollouts-B{batch}", "steps_per_s", "higher", ours=steps / run_s,
            compile_s=compile_s, peer="numpy", peer_value=steps / peer_s)


def wheeled_throughput(rec, batch, c_rollouts):
    cfg = W.WheeledConfig()
    m, _ = W.load_model()
    tasks = U.sample_tasks(jax.random.key(3), batch, cfg)
    theta = U.aicardi_theta(0.5, 2.0).reshape(-1)
    keys = jax.random.split(jax.random.key(4), batch)
    fn = jax.jit(jax.vmap(lambda k, t: W.rollout(k, cfg, t, theta, 1e-3).ret))
    compile_s, run_s, _ = time_compiled(fn, keys, tasks, repeats=1)
    import mujoco

    n_sub = int(round(cfg.dt / m.opt.timestep))
    goals, dist = np.asarray(tasks.goal), np.asarray(tasks.disturbance)

    th = np.asarray(theta, np.float64).reshape(4, 2)

    def c_rollouts_fn():
        d = mujoco.MjData(m)
        for i in range(c_rollouts):
            mujoco.mj_resetData(m, d)
            goal, wd = goals[i % batch][None], dist[i % batch]
            for _ in range(cfg.horizon):
                w, x, y, z = d.qpos[3:7]
                yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
                a = numpy_features(np.array([[d.qpos[0], d.qpos[1], yaw]]), goal)[0] @ th
                u = cfg.u_max * np.tanh(a[0] / cfg.u_max)
                om = cfg.omega_max * np.tanh(a[1] / cfg.omega_max) + wd
                half = 0.5 * W.WHEEL_BASE * om
                d.ctrl[:] = [(u - half) / W.WHEEL_RADIUS, (u + half) / W.WHEEL_RADIUS]
                for _ in range(n_sub):
                    mujoco.mj_step(m, d)

    t0 = time.perf_counter()
    c_rollouts_fn()
    peer_s = time.perf_counter() - t0
    rec.row(f"wheeled-rollouts-B{batch}", "control_steps_per_s", "higher",
            ours=batch * cfg.horizon / run_s, compile_s=compile_s,
            peer="mujoco-c (python loop)", peer_value=c_rollouts * cfg.horizon / peer_s)


def main():
    args = parser(__doc__).parse_args()
    rec = Recorder("pgella", quick=args.quick, peers=("mujoco", "mujoco-mjx"))
    gpu = jax.devices()[0].platform == "gpu"
    experiment_row(rec, "unicycle", 20, 6, 20, 80)
    unicycle_throughput(rec, 1800 if args.quick else 18000)
    wheeled_throughput(rec, 64 if args.quick else (4096 if gpu else 600), 4 if args.quick else 20)
    if not args.quick:   # the MJX experiment compiles for minutes on a CPU: full mode only
        experiment_row(rec, "diffdrive", 20, 6, 20, 80)
    block(jnp.zeros(()))
    rec.finish(args.json)


if __name__ == "__main__":
    main()
