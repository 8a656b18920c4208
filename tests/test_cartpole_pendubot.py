"""Cart-pole and pendubot: analytic model vs MuJoCo C and MJX, rewards by hand, episodes."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxmdrl.envs._episodic import mj_model
from jaxmdrl.envs.cartpole import CartPole
from jaxmdrl.envs.pendubot import Pendubot

TASKS = [CartPole(), Pendubot()]


def _mujoco_control_step(task, s, u):
    """Reference: native MuJoCo (float64), ``substeps`` mj_step with the asset's RK4."""
    m = mj_model(task.ASSET)
    d = mujoco.MjData(m)
    d.qpos[:] = s[:2]
    d.qvel[:] = s[2:]
    d.ctrl[:] = u
    for _ in range(task.substeps):
        mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    return np.concatenate([d.qpos, d.qvel]), d.site_xpos[0].copy()


def _random_cases(task, n=6, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        s = np.concatenate([rng.uniform(-np.pi, np.pi, 2), rng.normal(0, 3, 2)])
        u = rng.uniform(-1.2, 1.2, 1) * task.MAX_U  # beyond the limit too: both clip
        yield s, u


@pytest.mark.x64
@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.ASSET)
def test_analytic_model_matches_mujoco_c(task):
    step = jax.jit(task.analytic_step)
    for s, u in _random_cases(task):
        ref, _ = _mujoco_control_step(task, s, np.clip(u, -task.MAX_U, task.MAX_U))
        got = np.asarray(step(jnp.asarray(s), jnp.asarray(u)))
        # float32 RK4 against float64 MuJoCo; under x64 the gap is ~1e-8 (inertia rounding
        # in the MJCF: 0.0104166667 vs m l^2 / 12)
        tol = 1e-6 if got.dtype == np.float64 else 2e-4
        np.testing.assert_allclose(got, ref, atol=tol * (1 + np.abs(ref).max()))


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.ASSET)
def test_tip_matches_mujoco_site(task):
    for s, u in _random_cases(task, n=3, seed=1):
        ref, tip = _mujoco_control_step(task, s, np.clip(u, -task.MAX_U, task.MAX_U))
        np.testing.assert_allclose(np.asarray(task.tip(jnp.asarray(ref))), tip[[0, 2]], atol=1e-6)


def test_mjx_step_matches_mujoco_c():
    # (the cart-pole's MJX path is checked through a whole episode below)
    task = Pendubot()
    step = jax.jit(jax.vmap(task.mjx_step))
    cases = list(_random_cases(task, n=4, seed=1))
    got = np.asarray(step(jnp.asarray(np.stack([c[0] for c in cases]), jnp.float32),
                          jnp.asarray(np.stack([c[1] for c in cases]), jnp.float32)))
    for (s, u), g in zip(cases, got):
        ref, _ = _mujoco_control_step(task, s, np.clip(u, -task.MAX_U, task.MAX_U))
        np.testing.assert_allclose(g, ref, atol=2e-4 * (1 + np.abs(ref).max()))


def test_rewards_by_hand():
    cp = CartPole()
    # upright at x = 0: d = 0 -> 1; hanging: tip (0, -0.5), d^2 = 1 -> exp(-0.5 / 0.0625) = e^-8
    # upright with the cart at x = 0.25: d^2 = 0.0625 -> exp(-0.5)
    s = jnp.array([[0.0, np.pi, 0, 0], [0.0, 0.0, 0, 0], [0.25, np.pi, 1.0, 2.0]])
    np.testing.assert_allclose(cp.reward(s), [1.0, np.exp(-8.0), np.exp(-0.5)], rtol=1e-5)
    pb = Pendubot()
    # upright -> 1; hanging (pi, 0): tip (0, -1), d^2 = 4 -> exp(-0.5 * 4 / 0.25) = e^-8;
    # link 1 up, link 2 horizontal (0, pi/2): tip (0.5, 0.5), d^2 = 0.25 + 0.25 -> exp(-1)
    s = jnp.array([[0.0, 0.0, 0, 0], [np.pi, 0.0, 0, 0], [0.0, np.pi / 2, 0, 0]])
    np.testing.assert_allclose(pb.reward(s), [1.0, np.exp(-8.0), np.exp(-1.0)], rtol=1e-5)


@pytest.mark.parametrize("task", TASKS, ids=lambda t: t.ASSET)
def test_model_input_roundtrip_and_layout(task):
    s = jnp.array([[0.3, -2.0, 1.5, -0.7], [1.0, 3.0, -4.0, 2.0]])
    z = task.model_input(s)
    assert z.shape[-1] == task.model_input_dim == len(task.policy_input_limits())
    back = task.state_from_input(z)
    ang = list(task.ANGLE_QPOS)
    np.testing.assert_allclose(back, s, atol=1e-6)
    np.testing.assert_allclose(z[:, -len(ang):], jnp.sin(s[:, ang]), atol=1e-6)


def test_episode_mjx_and_analytic_backends_agree_and_noise():
    key = jax.random.key(3)
    key_clone = jax.random.clone(key)
    mjx_task, an_task = CartPole(), CartPole(backend="analytic")
    ep_m = jax.jit(lambda k: mjx_task.run_episode(k, mjx_task.random_action))(key)
    ep_a = jax.jit(lambda k: an_task.run_episode(k, an_task.random_action))(key_clone)
    assert ep_m.states.shape == (41, 4) and ep_m.actions.shape == (40, 1)
    np.testing.assert_allclose(ep_m.actions, ep_a.actions)  # same keys -> same actions
    np.testing.assert_allclose(ep_m.states, ep_a.states, atol=2e-3)
    np.testing.assert_allclose(ep_m.rewards, CartPole().reward(ep_m.states[1:]),
                               rtol=1e-4, atol=1e-9)
    assert np.all(np.abs(ep_m.actions) <= 10.0)
    noise = np.asarray(ep_m.obs - ep_m.states)
    assert 0.007 < noise.std() < 0.013  # 164 draws of N(0, 0.01^2)
    assert abs(float(ep_m.states[0, 1])) < 0.01  # starts hanging, sigma 0.001


def test_solved_criterion():
    cp = CartPole()  # last second = last 10 steps at 0.1 s
    r = np.zeros(40)
    r[-10:] = 0.95
    assert bool(cp.solved(jnp.asarray(r)))
    r[-1] = 0.4  # mean of the last 10 = (9 * 0.95 + 0.4) / 10 = 0.895 < 0.9
    assert not bool(cp.solved(jnp.asarray(r)))


def test_analytic_gradient_wrt_phi_matches_finite_differences(x64):
    pb = Pendubot(backend="analytic")
    s = jnp.array([2.5, 0.3, 1.0, -2.0])
    u = jnp.array([1.5])
    phi = jnp.array([0.7, 0.3, 0.6, 0.4])
    f = jax.jit(lambda p: jnp.sum(pb.analytic_step(s, u, p) ** 2))
    g = jax.grad(f)(phi)
    eps = 1e-6
    fd = jax.vmap(lambda e: (f(phi + eps * e) - f(phi - eps * e)) / (2 * eps))(jnp.eye(4))
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)


def test_brax_env_wraps_task():
    cp = CartPole()
    env = cp.as_brax_env()
    st = env.reset(jax.random.key(0))
    st2 = jax.jit(env.step)(st, jnp.array([0.5]))
    assert env.observation_size == 5 and env.action_size == 1
    ref = cp.analytic_step(st.pipeline_state, jnp.array([5.0]))  # action 0.5 -> 5 N
    np.testing.assert_allclose(st2.pipeline_state, ref, atol=1e-4)
    np.testing.assert_allclose(st2.reward, cp.reward(st2.pipeline_state), rtol=1e-6)
    assert float(jnp.abs(st2.obs - cp.model_input(st2.pipeline_state)).max()) < 0.06
