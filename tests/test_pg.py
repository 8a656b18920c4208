"""Policy-gradient base learners against analytic gradients and float64 formulas."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl.methods import pg

D = 5
_H = np.diag([1.0, 2.0, 0.5, 3.0, 1.5]) + 0.1  # SPD curvature of the quadratic return
_C = np.array([0.3, -0.2, 0.5, 0.1, -0.4])


def _quadratic_return(theta):
    # J(theta) = -(theta - c)^T H (theta - c); grad J = -2 H (theta - c)
    e = theta - jnp.asarray(_C, theta.dtype)
    # the reference return itself exact to float32 (no TensorFloat-32 products on GPUs)
    return -jnp.dot(e, jnp.dot(jnp.asarray(_H, theta.dtype), e, precision="highest"),
                    precision="highest")


def _episode(key, theta):
    del key
    return _quadratic_return(theta), jnp.zeros_like(theta)


@pytest.mark.x64
def test_antithetic_fd_gradient_is_exact_on_a_quadratic():
    # With +/- pairs the curvature term d^T H d is the same for +d and -d, so the regression
    # (dTheta^T dTheta)^-1 dTheta^T dJ cancels it exactly: g_FD = -2 H (theta - c).
    theta = jnp.asarray([1.0, 0.0, -1.0, 0.5, 0.2])
    cfg = pg.FDConfig(n_rollouts=15, perturbation=0.1, step_size=0.0, antithetic=True)
    _, info = jax.jit(lambda k, th: pg.fd_step(k, th, _episode, cfg))(jax.random.key(0), theta)
    analytic = -2.0 * _H @ (np.asarray(theta, np.float64) - _C)
    tol = 1e-3 if theta.dtype == jnp.float32 else 1e-8
    np.testing.assert_allclose(np.asarray(info.grad), analytic, rtol=tol, atol=tol)
    assert float(info.ret) == pytest.approx(float(_quadratic_return(theta)), rel=1e-6)


def test_one_sided_fd_gradient_error_is_first_order_in_the_perturbation():
    theta = jnp.asarray([1.0, 0.0, -1.0, 0.5, 0.2])
    analytic = -2.0 * _H @ (np.asarray(theta, np.float64) - _C)
    errs = []
    for scale in (0.02, 0.002):
        cfg = pg.FDConfig(n_rollouts=41, perturbation=scale, step_size=0.0)
        _, info = pg.fd_step(jax.random.key(1), theta, _episode, cfg)  # same key each scale
        errs.append(np.linalg.norm(np.asarray(info.grad) - analytic) / np.linalg.norm(analytic))
    # Same key, so the perturbations are scale * z with the same z: the only bias is the
    # curvature term -d^T H d = -scale^2 z^T H z, whose regression onto d is scale * (...),
    # so the relative error is linear in the scale: a 10x smaller scale gives 10x less.
    assert errs[0] < 0.1
    assert 0.08 < errs[1] / errs[0] < 0.12


@pytest.mark.parametrize("antithetic,atol", [(True, 1e-3), (False, 0.1)])
def test_fd_learn_converges_on_the_quadratic(antithetic, atol):
    # antithetic pairs: exact gradient, so plain gradient ascent with contraction <= 0.88 per
    # step; one-sided: the curvature bias makes the iterates jitter around the optimum.
    cfg = pg.FDConfig(n_rollouts=15, perturbation=0.05, step_size=0.1, antithetic=antithetic)
    step = lambda k, th: pg.fd_step(k, th, _episode, cfg)  # noqa: E731
    theta, info = jax.jit(lambda k: pg.learn(k, jnp.zeros(D), step, 60))(jax.random.key(2))
    np.testing.assert_allclose(np.asarray(theta), _C, atol=atol)
    rets = np.asarray(info.ret)
    assert rets[-1] > 0.5 * rets[0]


def test_fd_step_vmaps_across_robots_like_separate_calls():
    cfg = pg.FDConfig(n_rollouts=9, perturbation=0.05, step_size=0.1)
    thetas = jax.random.normal(jax.random.key(3), (4, D))
    keys = jax.random.split(jax.random.key(4), 4)
    batched, _ = jax.jit(jax.vmap(lambda k, th: pg.fd_step(k, th, _episode, cfg)))(keys, thetas)
    keys_again = jax.random.split(jax.random.key(4), 4)   # the same keys, not reused ones
    for i in range(4):
        single, _ = pg.fd_step(keys_again[i], thetas[i], _episode, cfg)
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single), rtol=1e-5, atol=1e-6)


def test_linear_gaussian_score_matches_autodiff_of_log_density():
    key_f, key_e = jax.random.split(jax.random.key(5))
    feats = jax.random.normal(key_f, (7, 4))
    theta = jnp.arange(8.0).reshape(4, 2) / 10.0
    actions = feats @ theta + 0.3 * jax.random.normal(key_e, (7, 2))
    sigma = 0.3

    def logp(th):
        mean = feats @ jnp.reshape(th, (4, 2))
        return jnp.sum(-0.5 * jnp.square((actions - mean) / sigma))

    auto = jax.grad(logp)(theta.reshape(-1))
    ours = pg.linear_gaussian_score(feats, actions - feats @ theta, sigma)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(auto), rtol=1e-5, atol=1e-5)


def _bandit_episode(sigma):
    # one-step linear-Gaussian bandit: a = theta + eps, R = -(a - c)^2 summed over D actions
    # J(theta) = -|theta - c|^2 - D sigma^2, grad J = -2 (theta - c), Fisher F = I / sigma^2
    def fn(key, theta):
        eps = sigma * jax.random.normal(key, theta.shape)
        a = theta + eps
        ret = -jnp.sum(jnp.square(a - jnp.asarray(_C, theta.dtype)))
        return ret, pg.linear_gaussian_score(jnp.ones((1, 1)), eps[None], sigma)
    return fn


def test_reinforce_optimal_baseline_matches_float64_formula_and_analytic_gradient():
    sigma, theta = 0.5, jnp.zeros(D)
    keys = jax.random.split(jax.random.key(6), 20000)
    rets, scores = jax.vmap(_bandit_episode(sigma), in_axes=(0, None))(keys, theta)
    ours = np.asarray(pg.reinforce_gradient(scores, rets))
    s, r = np.asarray(scores, np.float64), np.asarray(rets, np.float64)
    b = (s**2 * r[:, None]).mean(0) / (s**2).mean(0)
    ref = (s * (r[:, None] - b)).mean(0)
    np.testing.assert_allclose(ours, ref, rtol=1e-3, atol=1e-3)
    analytic = -2.0 * (0.0 - _C)
    np.testing.assert_allclose(ours, analytic, atol=0.05)


def test_enac_returns_the_natural_gradient_on_the_bandit():
    sigma, theta = 0.5, jnp.zeros(D)
    keys = jax.random.split(jax.random.key(7), 20000)
    rets, scores = jax.vmap(_bandit_episode(sigma), in_axes=(0, None))(keys, theta)
    w = np.asarray(pg.enac_gradient(scores, rets))
    # natural gradient F^-1 grad J = sigma^2 * (-2 (theta - c))
    np.testing.assert_allclose(w, sigma**2 * (-2.0) * (0.0 - _C), atol=0.01)


def test_reinforce_and_enac_steps_improve_the_bandit_return():
    sigma = 0.2
    ep = _bandit_episode(sigma)
    for step_fn, lr in ((pg.reinforce_step, 0.05), (pg.enac_step, 1.0)):
        cfg = pg.LRConfig(n_rollouts=200, step_size=lr)
        step = lambda k, th, f=step_fn, c=cfg: f(k, th, ep, c)  # noqa: E731
        theta, _ = jax.jit(lambda k, s=step: pg.learn(k, jnp.zeros(D), s, 30))(jax.random.key(8))
        assert np.linalg.norm(np.asarray(theta) - _C) < 0.1 * np.linalg.norm(_C)
