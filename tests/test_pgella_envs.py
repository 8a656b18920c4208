"""The go-to-goal robots of PG-ELLA: kinematic unicycle and MJX wheeled robot."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxmdrl.envs import unicycle as U
from jaxmdrl.envs import wheeled as W

pytestmark = pytest.mark.xla_optimized  # no faster with optimisations off (17.5 -> 20 s)


def test_polar_state_and_features_match_float64_formulas():
    rng = np.random.default_rng(0)
    pose = rng.uniform([-2, -2, -np.pi], [2, 2, np.pi], size=(50, 3))
    goal = rng.uniform(-2, 2, size=(50, 2))
    heading = rng.uniform(-1, 1, size=50)
    obs = np.asarray(U.polar_state(jnp.asarray(pose), jnp.asarray(goal), jnp.asarray(heading)))
    dx, dy = goal[:, 0] - pose[:, 0], goal[:, 1] - pose[:, 1]
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    bearing = np.arctan2(dy, dx)
    rho, gamma, psi = np.hypot(dx, dy), wrap(bearing - pose[:, 2]), wrap(bearing - heading)
    tol = 1e-5 if obs.dtype == np.float32 else 1e-10
    np.testing.assert_allclose(obs[:, 0], rho, atol=tol)
    np.testing.assert_allclose(np.cos(obs[:, 1] - gamma), 1.0, atol=tol)
    np.testing.assert_allclose(np.cos(obs[:, 2] - psi), 1.0, atol=tol)
    feats = np.asarray(U.aicardi_features(jnp.asarray(obs)))
    g, p = obs[:, 1].astype(np.float64), obs[:, 2].astype(np.float64)
    ref = np.stack([obs[:, 0] * np.cos(g), g, np.cos(g) * np.sin(g) / g * (g + p), np.ones(50)], 1)
    np.testing.assert_allclose(feats, ref, rtol=1e-4, atol=1e-5)
    # at gamma = 0 the third feature is its limit, psi
    f0 = np.asarray(U.aicardi_features(jnp.asarray([[1.0, 0.0, 0.4]])))
    np.testing.assert_allclose(f0[0], [1.0, 0.0, 0.4, 1.0], atol=1e-6)


def test_aicardi_law_brings_the_unicycle_to_its_goal():
    cfg = U.UnicycleConfig(horizon=150)
    tasks = U.sample_tasks(jax.random.key(0), 8, cfg)
    tasks = tasks.replace(disturbance=jnp.zeros(8))
    theta = U.aicardi_theta(1.0, 3.0)
    rolls = jax.jit(jax.vmap(lambda t: U.rollout(jax.random.key(1), cfg, t, theta)))(tasks)
    final_rho = -np.asarray(rolls.rewards[:, -1])
    assert np.all(final_rho < 0.02), final_rho
    # the return improves with the gains of the law over a weak version of it
    weak = jax.vmap(lambda t: U.rollout(jax.random.key(1), cfg, t, U.aicardi_theta(0.2, 0.5)))(tasks)
    assert np.all(np.asarray(rolls.ret) > np.asarray(weak.ret))


def test_omega_bias_cancels_the_disturbance():
    # the constant feature's omega weight -w_d undoes a disturbance w_d (small commands stay
    # in tanh's linear range, so the cancellation is near exact); without it the path differs
    cfg = U.UnicycleConfig()
    task = jax.tree.map(lambda x: x[0], U.sample_tasks(jax.random.key(2), 1, cfg))
    clean = U.rollout(jax.random.key(3), cfg, task.replace(disturbance=jnp.float32(0.0)),
                      U.aicardi_theta(0.3, 0.8))
    dist = task.replace(disturbance=jnp.float32(0.1))
    fixed = U.rollout(jax.random.key(3), cfg, dist, U.aicardi_theta(0.3, 0.8, bias=-0.1))
    raw = U.rollout(jax.random.key(3), cfg, dist, U.aicardi_theta(0.3, 0.8))
    err_fixed = np.abs(np.asarray(fixed.poses - clean.poses)).max()
    err_raw = np.abs(np.asarray(raw.poses - clean.poses)).max()
    assert err_fixed < 0.1 * err_raw and err_raw > 0.01


def _c_control_steps(action, disturbance, n):
    m, _ = W.load_model()
    d = mujoco.MjData(m)
    d.qpos[2] = W.WHEEL_RADIUS
    d.qpos[3] = 1.0
    n_sub = int(round(0.1 / m.opt.timestep))
    target = np.asarray(W.wheel_targets(W.WheeledConfig(), jnp.asarray(action), disturbance))
    poses = []
    for _ in range(n):
        d.ctrl[:] = target
        for _ in range(n_sub):
            mujoco.mj_step(m, d)
        w, x, y, z = d.qpos[3:7]
        poses.append([d.qpos[0], d.qpos[1], np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))])
    return np.asarray(poses)


def test_wheeled_mjx_agrees_with_mujoco_c_and_follows_the_command():
    _, mx = W.load_model()
    cfg = W.WheeledConfig()
    action, dist, n = np.array([0.3, 0.4]), 0.1, 20

    def run(d, _):
        d = W.control_step(cfg, mx, d, jnp.asarray(action, jnp.float32), jnp.float32(dist))
        return d, W.pose_of(d)

    _, poses = jax.jit(lambda d: jax.lax.scan(run, d, None, length=n))(W.reset(mx, jnp.zeros(3)))
    poses = np.asarray(poses)
    ref = _c_control_steps(action, dist, n)
    np.testing.assert_allclose(poses, ref, atol=2e-3)
    # 2 s of (u, omega + w_d): the yaw rate and the speed are near the commanded ones
    u = 0.7 * np.tanh(0.3 / 0.7)
    yaw_rate = np.diff(np.unwrap(ref[:, 2]))[5:] / 0.1
    speed = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1)[5:] / 0.1
    np.testing.assert_allclose(yaw_rate, 0.5, rtol=0.1)
    np.testing.assert_allclose(speed, u, rtol=0.1)
