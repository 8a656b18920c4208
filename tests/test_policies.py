"""Policies: NumPy float64 reference formulas, bounds, flat-parameter layouts, vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl.policies import LinearPolicy, NNPolicy, RBFPolicy, gsat, make_policy
from jaxmdrl.utils import UsageError

LIMITS = (5.0, 5.0, 10.0, 1.0, 1.0)


def _np_nn(params, x, i, h, a, af, umax, lim):
    p = np.asarray(params, np.float64)
    w1 = p[:h * i].reshape(h, i)
    b1 = p[h * i:h * i + h]
    w2 = p[h * i + h:h * i + h + a * h].reshape(a, h)
    b2 = p[h * i + h + a * h:]
    z = np.asarray(x, np.float64) / np.asarray(lim)
    return umax * np.tanh(af * (w2 @ np.tanh(af * (w1 @ z + b1)) + b2))


def test_nn_policy_matches_numpy_and_is_bounded():
    pol = NNPolicy(input_dim=5, action_dim=1, hidden=10, max_u=(10.0,), input_limits=LIMITS,
                   af=1.0)
    assert pol.num_params == 6 * 10 + 11 * 1  # (I + 1) H + (H + 1) A = 71
    k1, k2 = jax.random.split(jax.random.key(0))
    params = pol.random_params(k1, 5.0)
    x = 20.0 * jax.random.normal(k2, (64, 5))
    u = jax.jit(pol.apply)(params, x)
    ref = np.stack([_np_nn(params, xi, 5, 10, 1, 1.0, 10.0, LIMITS) for xi in np.asarray(x)])
    np.testing.assert_allclose(u, ref, rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(u))) <= 10.0
    assert float(jnp.min(params)) >= -5.0 and float(jnp.max(params)) <= 5.0


def test_rbf_policy_matches_numpy_gp_mean_with_gsat():
    pol = RBFPolicy(input_dim=3, action_dim=2, num_basis=4, max_u=(2.0, 3.0),
                    input_limits=(1.0, 2.0, 4.0), noise=1e-2)
    assert pol.num_params == 4 * 3 + 4 * 2 + 2 * 3
    k1, k2 = jax.random.split(jax.random.key(1))
    params = pol.random_params(k1, 1.0)
    x = jax.random.normal(k2, (7, 3))
    u = np.asarray(pol.apply(params, x), np.float64)
    p = np.asarray(params, np.float64)
    c, y, log_ell = p[:12].reshape(4, 3), p[12:20].reshape(4, 2), p[20:].reshape(2, 3)
    z = np.asarray(x, np.float64) / np.array([1.0, 2.0, 4.0])
    for j, umax in enumerate((2.0, 3.0)):
        ell = np.exp(log_ell[j])
        kcc = np.exp(-0.5 * (((c[:, None] - c[None]) / ell) ** 2).sum(-1)) + 1e-2 * np.eye(4)
        kxc = np.exp(-0.5 * (((z[:, None] - c[None]) / ell) ** 2).sum(-1))
        a = kxc @ np.linalg.solve(kcc, y[:, j])
        np.testing.assert_allclose(u[:, j], umax * (9 * np.sin(a) + np.sin(3 * a)) / 8,
                                   rtol=1e-4, atol=1e-5)


def test_all_policies_bounded_for_extreme_params_and_inputs():
    key_p, key_x = jax.random.split(jax.random.key(2))
    for kind in ("nn", "rbf", "linear"):
        pol = make_policy(kind, 5, 1, max_u=3.5, input_limits=LIMITS)
        params = 50.0 * jax.random.normal(jax.random.fold_in(key_p, pol.num_params),
                                          (8, pol.num_params))
        x = 1e3 * jax.random.normal(jax.random.fold_in(key_x, pol.num_params), (8, 16, 5))
        u = jax.vmap(pol.apply)(params, x)  # a population of policies, one vmapped call
        assert u.shape == (8, 16, 1)
        assert bool(jnp.all(jnp.isfinite(u))) and float(jnp.max(jnp.abs(u))) <= 3.5 + 1e-6
    with pytest.raises(UsageError):
        make_policy("cnn", 5)


def test_rbf_policy_finite_for_log_lengthscales_beyond_float32_exp_range():
    """log ell = -100 gives exp = 0 in float32 and C / ell = inf (NaN actions before the
    clip; JAX's classic threefry layout drew such values in the test above); log ell
    beyond +/- 30 acts as +/- 30."""
    pol = RBFPolicy(input_dim=3, action_dim=1, num_basis=4, max_u=(2.0,))
    base = 0.5 * jax.random.normal(jax.random.key(5), (pol.num_params,))
    x = 3.0 * jax.random.normal(jax.random.key(6), (16, 3))
    ell_at = slice(pol.num_params - 3, pol.num_params)  # log_ell [A = 1, I = 3] comes last
    for far, edge in ((-100.0, -30.0), (100.0, 30.0), (-1e30, -30.0)):
        u_far = pol.apply(base.at[ell_at].set(jnp.array([far, 0.0, 0.0])), x)
        u_edge = pol.apply(base.at[ell_at].set(jnp.array([edge, 0.0, 0.0])), x)
        assert bool(jnp.all(jnp.isfinite(u_far))) and float(jnp.max(jnp.abs(u_far))) <= 2.0
        np.testing.assert_array_equal(u_far, u_edge)


def test_linear_policy_and_gsat_by_hand():
    pol = LinearPolicy(input_dim=2, action_dim=1, max_u=(2.0,), input_limits=(2.0, 4.0))
    params = jnp.array([1.0, -0.5, 0.25])  # W = (1, -0.5), b = 0.25
    # x = (0.4, 0.8): z = (0.2, 0.2) -> 0.2 - 0.1 + 0.25 = 0.35 -> u = 0.7
    # x = (10, 0): z = (5, 0) -> 5.25, clipped to 1 -> u = 2
    np.testing.assert_allclose(pol.apply(params, jnp.array([[0.4, 0.8], [10.0, 0.0]])),
                               [[0.7], [2.0]], rtol=1e-6)
    # gSat(pi/2) = (9 - 1) / 8 = 1, gSat(0) = 0, odd, |gSat| <= 1
    a = jnp.linspace(-10, 10, 1001)
    np.testing.assert_allclose(gsat(jnp.array([np.pi / 2, 0.0])), [1.0, 0.0], atol=1e-6)
    assert float(jnp.max(jnp.abs(gsat(a)))) <= 1.0 + 1e-6
