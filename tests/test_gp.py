"""jaxmdrl.gp against float64 references: a NumPy transcription of Rasmussen & Williams
Algorithm 2.1 and scikit-learn's GaussianProcessRegressor; invariants of the
fixed-capacity data set (padding, no recompilation, incremental append)."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, Matern, WhiteKernel
from sklearn.gaussian_process.kernels import ConstantKernel as SkConstant

from jaxmdrl import gp


# --------------------------------------------------------------------------- references
def np_se_ard(A, B, ls, var):
    d = (A[:, None, :] - B[None, :, :]) / ls
    return var * np.exp(-0.5 * np.sum(d * d, -1))


def np_matern52(A, B, ls, var):
    d = (A[:, None, :] - B[None, :, :]) / ls
    r = np.sqrt(np.sum(d * d, -1))
    return var * (1 + np.sqrt(5) * r + 5.0 / 3.0 * r ** 2) * np.exp(-np.sqrt(5) * r)


def rw_alg21(K, y, Ks, kss, noise):
    """Rasmussen & Williams (2006) Algorithm 2.1, in NumPy float64."""
    n = len(y)
    L = np.linalg.cholesky(K + noise * np.eye(n))                   # line 2
    alpha = np.linalg.solve(L.T, np.linalg.solve(L, y))             # line 3
    mean = Ks @ alpha                                               # line 4
    v = np.linalg.solve(L, Ks.T)                                    # line 5
    var = kss - np.sum(v * v, 0)                                    # line 6
    lml = -0.5 * y @ alpha - np.sum(np.log(np.diag(L))) - 0.5 * n * np.log(2 * np.pi)  # line 8
    return mean, var, lml


def _problem(seed, N=25, D=3, M=9):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, (N, D))
    Y = np.stack([np.sin(X).sum(1), np.cos(X[:, 0]) * X[:, 1]], 1) + 0.1 * rng.normal(size=(N, 2))
    Xs = rng.uniform(-2.5, 2.5, (M, D))
    return X, Y, Xs


# --------------------------------------------------------------------------- exactness
@pytest.mark.x64
@pytest.mark.parametrize("kind", ["se", "matern"])
def test_posterior_and_lml_match_rw_and_sklearn(x64, kind):
    X, Y, Xs = _problem(0)
    ls = np.array([[0.7, 1.3, 2.0], [1.1, 0.5, 0.9]])  # per output
    var = np.array([1.5, 0.8])
    noise = np.array([0.05, 0.02])
    cls = gp.SquaredExpARD if kind == "se" else gp.Matern52ARD
    npk = np_se_ard if kind == "se" else np_matern52
    kernel = cls(jnp.log(jnp.asarray(ls)), jnp.log(jnp.asarray(var)))
    params = gp.GPParams(kernel, gp.ZeroMean(), jnp.log(jnp.asarray(noise)))
    data = gp.data_from_arrays(X, Y, capacity=40)  # 15 padded rows
    jitter = 1e-10
    post = jax.jit(gp.condition, static_argnums=2)(params, data, jitter)
    mean, v = jax.jit(gp.predict)(post, Xs)
    _, cov = jax.jit(gp.predict, static_argnums=2)(post, Xs, True)
    lml = jax.jit(gp.log_marginal_likelihood, static_argnums=2)(params, data, jitter)
    for e in range(2):
        K = npk(X, X, ls[e], var[e])
        Ks = npk(Xs, X, ls[e], var[e])
        m_ref, v_ref, lml_ref = rw_alg21(K, Y[:, e], Ks, np.full(len(Xs), var[e]),
                                         noise[e] + jitter)
        np.testing.assert_allclose(mean[:, e], m_ref, rtol=1e-6)
        np.testing.assert_allclose(v[:, e], v_ref, rtol=1e-6)
        np.testing.assert_allclose(np.diag(cov[e]), v_ref, rtol=1e-6)
        np.testing.assert_allclose(lml[e], lml_ref, rtol=1e-6)
        np.testing.assert_allclose(gp.posterior_log_marginal_likelihood(post)[e], lml_ref,
                                   rtol=1e-6)
        sk_base = RBF(ls[e], "fixed") if kind == "se" else Matern(ls[e], "fixed", nu=2.5)
        sk = GaussianProcessRegressor(SkConstant(var[e], "fixed") * sk_base,
                                      alpha=noise[e] + jitter, optimizer=None).fit(X, Y[:, e])
        m_sk, c_sk = sk.predict(Xs, return_cov=True)
        np.testing.assert_allclose(mean[:, e], m_sk, rtol=1e-6)
        np.testing.assert_allclose(cov[e], c_sk, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(lml[e], sk.log_marginal_likelihood_value_, rtol=1e-6)


def test_sum_and_product_kernels_match_sklearn(x64):
    X, _, Xs = _problem(1)
    se = gp.SquaredExpARD.create(3, lengthscale=jnp.array([0.5, 1.0, 2.0]), variance=2.0)
    ma = gp.Matern52ARD.create(3, lengthscale=jnp.array([1.5, 0.7, 1.0]), variance=0.5)
    sk_se = SkConstant(2.0) * RBF([0.5, 1.0, 2.0])
    sk_ma = SkConstant(0.5) * Matern([1.5, 0.7, 1.0], nu=2.5)
    np.testing.assert_allclose((se + ma)(Xs, X), (sk_se + sk_ma)(Xs, X), rtol=1e-10)
    np.testing.assert_allclose((se * ma)(Xs, X), (sk_se * sk_ma)(Xs, X), rtol=1e-10)
    np.testing.assert_allclose((se * ma).diag(X), np.diag((sk_se * sk_ma)(X)), rtol=1e-10)
    c = gp.ConstantKernel.create(0.3)
    np.testing.assert_allclose((se + c)(X, X), sk_se(X) + 0.3, rtol=1e-10)


def test_lml_gradient_matches_autodiff_through_cholesky(x64):
    """The hand-written reverse rule (R&W eq. 5.9) equals plain autodiff of Alg. 2.1."""
    X, Y, _ = _problem(2)
    kernel = (gp.Matern52ARD.create(3, lengthscale=jnp.array([0.8, 1.2, 0.6]), variance=1.3)
              + gp.SquaredExpARD.create(3, lengthscale=2.0, variance=0.4))
    params = gp.init_params(kernel, gp.ConstantMean.create(2, 0.3), 2, noise=0.03)
    data = gp.data_from_arrays(X, Y, capacity=32)

    def reference(p):
        out = 0.0
        for e in range(2):
            k = jax.tree_util.tree_map(lambda a: a[e], p.kernel)
            K = k(jnp.asarray(X), jnp.asarray(X)) + (jnp.exp(p.log_noise[e]) + 1e-10) * jnp.eye(25)
            L = jnp.linalg.cholesky(K)
            r = jnp.asarray(Y[:, e]) - p.mean.value[e]
            a = jax.scipy.linalg.cho_solve((L, True), r)
            out += -0.5 * r @ a - jnp.sum(jnp.log(jnp.diag(L))) - 12.5 * jnp.log(2 * jnp.pi)
        return out

    ours = jax.jit(jax.grad(lambda p: gp.log_marginal_likelihood(p, data, 1e-10).sum()))(params)
    ref = jax.jit(jax.grad(reference))(params)
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("optimized", [True, False], ids=["xla-optimized", "xla-O0"])
@pytest.mark.parametrize("dim", [1, 3])
def test_matern_lml_and_gradient_under_jit_match_float64(dim, optimized):
    """float32, jit of value-and-gradient, data as a closed-over constant and as an
    argument, with XLA's optimisations on and off: the Matérn 5/2 log likelihood and its
    gradient match a NumPy float64 transcription (central differences). Without a zero
    diagonal for r2 (gp._kernels._scaled_sqdist), the optimised build computed k(x, x) =
    1.002 s2 here (1-D) and a length-scale gradient of -1,728 vs 0.72; with r2 behind an
    optimisation barrier instead, the O0 build returned NaN for both."""
    from jaxmdrl.utils import xla_optimizations

    with xla_optimizations(optimized):
        _check_matern_lml_and_gradient(dim)


def _check_matern_lml_and_gradient(dim):
    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, (25, dim))
    y = np.sin(2 * X[:, 0]) + 0.3 * X.sum(1) + 0.1 * rng.normal(size=25)
    jitter = 1e-6
    theta0 = np.array([0.0] * dim + [0.0, np.log(0.1)])  # log l_d, log s2, log noise

    def np_lml(theta):
        K = np_matern52(X, X, np.exp(theta[:dim]), np.exp(theta[dim]))
        return rw_alg21(K, y, K[:1], K[:1, :1], np.exp(theta[dim + 1]) + jitter)[2]

    h = 1e-5
    ref_grad = np.array([(np_lml(theta0 + h * e) - np_lml(theta0 - h * e)) / (2 * h)
                         for e in np.eye(dim + 2)])
    params = gp.init_params(gp.Matern52ARD.create(dim, lengthscale=1.0), gp.ZeroMean(), 1,
                            noise=0.1)
    data = gp.data_from_arrays(jnp.asarray(X, jnp.float32), jnp.asarray(y[:, None], jnp.float32))

    def lml(p, d):
        return gp.log_marginal_likelihood(p, d, jitter).sum()

    def flat(g):
        return np.concatenate([np.ravel(g.kernel.log_lengthscale), np.ravel(g.kernel.log_variance),
                               np.ravel(g.log_noise)])

    for value, grad in (jax.jit(lambda p: jax.value_and_grad(lml)(p, data))(params),
                        jax.jit(jax.value_and_grad(lml))(params, data)):
        np.testing.assert_allclose(float(value), np_lml(theta0), rtol=2e-6)
        np.testing.assert_allclose(flat(grad), ref_grad, rtol=2e-3, atol=2e-3)


# --------------------------------------------------------------------------- data set
def test_padding_never_changes_predictions():
    X, Y, Xs = _problem(3)
    params = gp.init_params(gp.SquaredExpARD.create(3), gp.DataMean(), 2, noise=0.1)
    tight = gp.data_from_arrays(X, Y)
    padded = gp.data_from_arrays(X, Y, capacity=48)
    # garbage in the padding rows must not matter either
    padded = padded.replace(X=padded.X.at[25:].set(1e3), Y=padded.Y.at[25:].set(-7e2))
    for d in (tight, padded):
        assert int(d.count) == 25
    cond_predict = jax.jit(lambda p, d: gp.predict(gp.condition(p, d), Xs))
    m1, v1 = cond_predict(params, tight)
    m2, v2 = cond_predict(params, padded)
    np.testing.assert_allclose(m1, m2, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v1, v2, rtol=1e-5, atol=1e-6)
    f = jax.jit(lambda p, d: gp.log_marginal_likelihood(p, d).sum())
    np.testing.assert_allclose(f(params, tight), f(params, padded), rtol=1e-5)
    g = jax.jit(jax.grad(lambda p, d: gp.log_marginal_likelihood(p, d).sum()))
    g1, g2 = g(params, tight), g(params, padded)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_adding_data_never_recompiles():
    traces = {"add": 0, "add_batch": 0, "append": 0, "predict": 0, "lml": 0}

    def counted(name, fn):
        def wrapper(*args):
            traces[name] += 1  # runs only while tracing, i.e. once per compilation
            return fn(*args)
        return jax.jit(wrapper)

    add = counted("add", gp.data_add)
    add_batch = counted("add_batch", gp.data_add_batch)
    append = counted("append", gp.append)
    predict = counted("predict", gp.predict)
    lml = counted("lml", gp.log_marginal_likelihood)
    rng = np.random.default_rng(4)
    params = gp.init_params(gp.Matern52ARD.create(2), gp.DataMean(), 1, noise=0.01)
    data = gp.data_init(16, 2, 1)
    for i in range(3):
        data = add(data, jnp.asarray(rng.uniform(size=2), jnp.float32), jnp.ones(1) * i)
    data = add_batch(data, jnp.asarray(rng.uniform(size=(4, 2)), jnp.float32), jnp.ones((4, 1)))
    data = add_batch(data, jnp.asarray(rng.uniform(size=(4, 2)), jnp.float32), jnp.ones((4, 1)))
    post = gp.condition(params, data)
    Xs = jnp.asarray(rng.uniform(size=(5, 2)), jnp.float32)
    for i in range(4):
        post = append(post, jnp.asarray(rng.uniform(size=2), jnp.float32), jnp.ones(1))
        predict(post, Xs)
        lml(params, post.data)
    assert int(post.data.count) == 15
    assert traces == {"add": 1, "add_batch": 1, "append": 1, "predict": 1, "lml": 1}


def test_full_data_set_drops_extra_points():
    data = gp.data_init(3, 1, 1)
    data = gp.data_add_batch(data, jnp.arange(5.0)[:, None], jnp.arange(5.0)[:, None],
                             valid=jnp.array([True, False, True, True, True]))
    assert int(data.count) == 3
    np.testing.assert_array_equal(data.X[:, 0], [0.0, 2.0, 3.0])
    data = gp.data_add(data, jnp.array([9.0]), 9.0)
    np.testing.assert_array_equal(data.X[:, 0], [0.0, 2.0, 3.0])


@pytest.mark.x64
def test_incremental_append_equals_refit(x64):
    X, Y, Xs = _problem(5, N=30)
    params = gp.init_params(gp.Matern52ARD.create(3, lengthscale=0.9), gp.DataMean(), 2,
                            noise=0.01)
    condition = jax.jit(gp.condition)
    post = condition(params, gp.data_from_arrays(X[:12], Y[:12], capacity=40))
    post = jax.jit(gp.append)(post, X[12], Y[12])
    post = jax.jit(gp.append_batch)(post, X[13:], Y[13:])
    ref = condition(params, gp.data_from_arrays(X, Y, capacity=40))
    np.testing.assert_allclose(post.chol, ref.chol, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(post.chol_inv, ref.chol_inv, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(post.alpha, ref.alpha, rtol=1e-6, atol=1e-10)
    m1, v1 = jax.jit(gp.predict)(post, Xs)
    m2, v2 = jax.jit(gp.predict)(ref, Xs)
    np.testing.assert_allclose(m1, m2, rtol=1e-6)
    np.testing.assert_allclose(v1, v2, rtol=1e-6)


# --------------------------------------------------------------------------- gradients
def test_gradients_wrt_inputs_match_closed_form(x64):
    """d mean / dx = sum_i alpha_i dk(x, x_i)/dx with dk/dx = -k (x - x_i) / l^2 (SE);
    d var / dx = -2 k*^T K^-1 dk*/dx."""
    X, Y, Xs = _problem(6)
    ls = np.array([0.8, 1.1, 1.6])
    params = gp.init_params(gp.SquaredExpARD.create(3, lengthscale=jnp.asarray(ls),
                                                    variance=1.2), gp.ZeroMean(), 1, noise=0.05)
    post = jax.jit(gp.condition)(params, gp.data_from_arrays(X, Y[:, :1]))
    x = Xs[0]
    gm = jax.jit(jax.grad(lambda z: gp.predict_one(post, z)[0][0]))(jnp.asarray(x))
    gv = jax.jit(jax.grad(lambda z: gp.predict_one(post, z)[1][0]))(jnp.asarray(x))
    K = np_se_ard(X, X, ls, 1.2) + (0.05 + gp.default_jitter(jnp.float64)) * np.eye(25)
    ks = np_se_ard(x[None], X, ls, 1.2)[0]
    dks = -ks[:, None] * (x[None] - X) / ls ** 2  # [N, D]
    alpha = np.linalg.solve(K, Y[:, 0])
    np.testing.assert_allclose(gm, dks.T @ alpha, rtol=1e-7)
    np.testing.assert_allclose(gv, -2 * dks.T @ np.linalg.solve(K, ks), rtol=1e-6)


# --------------------------------------------------------------------------- fitting
@pytest.mark.x64
def test_fit_reaches_sklearn_log_marginal_likelihood(x64, allow_key_reuse):
    rng = np.random.default_rng(7)
    X = rng.uniform(-3, 3, (40, 3))
    y = np.sin(X[:, 0]) * np.cos(0.5 * X[:, 1]) + 0.2 * X[:, 2] + 0.05 * rng.normal(size=40)
    sk = GaussianProcessRegressor(SkConstant(1.0) * RBF(np.ones(3)) + WhiteKernel(0.1),
                                  n_restarts_optimizer=4, random_state=0).fit(X, y)
    params = gp.init_params(gp.SquaredExpARD.create(3), gp.ZeroMean(), 1, noise=0.1)
    data = gp.data_from_arrays(X, y, capacity=48)
    fitted, info = jax.jit(gp.fit, static_argnums=3)(jax.random.key(0), params, data,
                                                      gp.FitConfig(restarts=5))
    lml = float(gp.log_marginal_likelihood(fitted, data)[0])
    np.testing.assert_allclose(lml, float(info.lml[0]), rtol=1e-9)
    assert lml >= sk.log_marginal_likelihood_value_ - 1e-6, (lml, sk.log_marginal_likelihood_value_)


def test_fit_multi_output_matches_independent_fits(x64):
    """E outputs fitted in one vmapped call = each output fitted alone (both converged).

    Both outputs have an identifiable optimum. (Until session 8 the second output was
    ``x1 x2``: its fit runs to a signal variance of ~300 with length-scales of 6-1e5, where
    the constant mean is not identified -- the LML moves by < 1e-6 over a 1e-2 range of it
    -- so whether the two runs agreed on the mean to 1e-3 depended on float rounding.)"""
    rng = np.random.default_rng(8)
    X = rng.uniform(-2, 2, (40, 3))
    Y = np.stack([np.sin(2 * X[:, 0]), np.cos(1.5 * X[:, 1]) * np.sin(X[:, 2])], 1)
    Y = Y + 0.05 * rng.normal(size=Y.shape)
    params = gp.init_params(gp.SquaredExpARD.create(3), gp.ConstantMean.create(2), 2, noise=0.1)
    data = gp.data_from_arrays(X, Y, capacity=48)
    config = gp.FitConfig(restarts=1, max_steps=300, tol=1e-7)
    fit = jax.jit(gp.fit, static_argnums=3)
    joint, info = fit(jax.random.key(1), params, data, config)
    assert np.all(info.lml > gp.log_marginal_likelihood(params, data) + 1.0)
    for e in range(2):
        p_e = gp.init_params(gp.SquaredExpARD.create(3), gp.ConstantMean.create(1), 1, noise=0.1)
        alone, info_e = fit(jax.random.key(1), p_e, gp.data_from_arrays(X, Y[:, e:e + 1], 48),
                            config)
        np.testing.assert_allclose(info.lml[e], info_e.lml[0], rtol=1e-6)
        np.testing.assert_allclose(joint.kernel.log_lengthscale[e],
                                   alone.kernel.log_lengthscale[0], atol=1e-3)
        np.testing.assert_allclose(joint.mean.value[e], alone.mean.value[0], atol=1e-3)


def test_fit_float32_stays_finite_on_a_near_noiseless_function():
    """float32: the optimum wants a noise far below what a float32 Cholesky can take; the
    relative noise floor and the jitter retry keep every start finite."""
    rng = np.random.default_rng(10)
    X = rng.uniform(0, 1, (120, 6)).astype(np.float32)
    y = np.sin(3 * X).sum(1).astype(np.float32)  # no noise at all
    params = gp.init_params(gp.Matern52ARD.create(6), gp.DataMean(), 1, noise=1e-2)
    fitted, info = jax.jit(gp.fit, static_argnums=3)(
        jax.random.key(3), params, gp.data_from_arrays(X, y), gp.FitConfig(restarts=2))
    assert np.all(np.isfinite(info.objective)) and np.all(np.isfinite(info.lml))
    assert info.lml[0] > gp.log_marginal_likelihood(params, gp.data_from_arrays(X, y))[0] + 50


def test_parametric_mean_is_fitted_jointly():
    """GP-MI style: y_e = phi_0 sin(phi_1 x) + e-dependent offset; phi shared by outputs."""
    rng = np.random.default_rng(9)
    X = rng.uniform(-3, 3, (50, 1)).astype(np.float32)
    phi_true = np.array([1.7, 1.3], np.float32)
    base = phi_true[0] * np.sin(phi_true[1] * X[:, 0])
    Y = np.stack([base, base + 0.3 * X[:, 0]], 1) + 0.02 * rng.normal(size=(50, 2))

    def fn(x, phi):
        return jnp.full((2,), phi[0] * jnp.sin(phi[1] * x[0]))

    mean = gp.ParametricMean(jnp.array([1.0, 1.0]), fn)
    params = gp.init_params(gp.SquaredExpARD.create(1, lengthscale=3.0, variance=0.1), mean, 2,
                            noise=0.01)
    data = gp.data_from_arrays(X, Y.astype(np.float32))
    fitted, info = jax.jit(gp.fit, static_argnums=3)(jax.random.key(2), params, data,
                                                      gp.FitConfig(restarts=3, restart_scale=0.5))
    np.testing.assert_allclose(fitted.mean.phi, phi_true, rtol=0.05)
    assert info.lml.sum() > gp.log_marginal_likelihood(params, data).sum()


def test_function_mean_predicts_prior_far_from_data():
    fn = lambda x: jnp.sin(x[0]) + x[1]  # noqa: E731
    params = gp.init_params(gp.Matern52ARD.create(2, lengthscale=0.3), gp.FunctionMean(fn), 1,
                            noise=1e-4)
    X = jnp.array([[0.0, 0.0], [0.2, 0.1]])
    post = jax.jit(gp.condition)(params, gp.data_from_arrays(X, jnp.array([1.0, 2.0])))
    far = jnp.array([[4.0, -3.0]])
    predict = jax.jit(gp.predict)
    np.testing.assert_allclose(predict(post, far)[0][0, 0], np.sin(4.0) - 3.0, rtol=1e-4)
    np.testing.assert_allclose(predict(post, X)[0][:, 0], [1.0, 2.0], atol=1e-2)


def test_pilco_penalty_hand_computed():
    """l = e (log 1), std_x = 1: ((1 - 0)/log 100)^2; s_f = 1, s_n = e^-1: (1/log 500)^2."""
    params = gp.init_params(gp.SquaredExpARD.create(1, lengthscale=np.e, variance=1.0), None, 1,
                            noise=np.exp(-2.0))
    val = gp.pilco_penalty(params, jnp.ones(1), power=2.0)
    np.testing.assert_allclose(val, 1 / np.log(100) ** 2 + 1 / np.log(500) ** 2, rtol=1e-5)


def test_lbfgs_vmapped_starts_follow_their_own_iterates_and_reach_the_minimum(x64):
    """Rosenbrock from 6 starts: the vmapped run (one function evaluation per loop pass, so
    each start pays only for its own line searches) gives every start exactly the iterates
    of its own unbatched run, and each reaches scipy's L-BFGS-B minimum (1, 1)."""
    from scipy.optimize import minimize

    from jaxmdrl.gp._lbfgs import lbfgs_minimise

    def rosen(x):
        return 100.0 * (x[1] - x[0] ** 2) ** 2 + (1.0 - x[0]) ** 2

    starts = jnp.array([[-1.2, 1.0], [2.0, 2.0], [0.0, 0.0], [-0.5, 2.5], [1.5, -1.0],
                        [3.0, 9.5]])
    run = jax.jit(lambda x0: lbfgs_minimise(rosen, x0, 300, 1e-10))
    xs, fs, steps = jax.vmap(run)(starts)
    for i, x0 in enumerate(starts):
        x1, f1, s1 = run(x0)
        np.testing.assert_allclose(xs[i], x1, rtol=0, atol=1e-12)
        assert int(steps[i]) == int(s1)
        ref = minimize(lambda z: float(rosen(jnp.asarray(z))), np.asarray(x0), method="L-BFGS-B")
        assert float(fs[i]) <= ref.fun + 1e-10, (float(fs[i]), ref.fun)
        np.testing.assert_allclose(xs[i], [1.0, 1.0], atol=1e-4)
    assert len(set(np.asarray(steps).tolist())) > 1  # the starts really took different paths


def test_lbfgs_stops_when_float32_rounding_stops_the_decrease():
    """A start at its float32 optimum (f no longer changes by rounding, gradient norm still
    above tol = 0) stops there, like L-BFGS-B's relative-reduction test, instead of
    accepting rounding-level no-op steps until max_steps: under vmap such a member made
    its whole batch of GP fits wait (bench/gp.py N=50 D=2 E=4: 0.09 -> 0.79 s in session 8)."""
    from jaxmdrl.gp._lbfgs import lbfgs_minimise

    c = jnp.array([0.3, -1.7, 2.2], jnp.float32)
    w = jnp.array([1.0, 30.0, 1e3], jnp.float32)

    def fun(x):  # ill-scaled quadratic on top of a constant of 1e3 (float32 ulp 6e-5)
        return 1e3 + jnp.sum(w * (x - c) ** 2)

    x, f, steps = jax.jit(lambda x0: lbfgs_minimise(fun, x0, 1000, 0.0))(jnp.zeros(3, jnp.float32))
    assert float(f) == 1e3  # the float32 minimum value
    np.testing.assert_allclose(x, c, atol=1e-2)  # within f's resolution: w (x - c)^2 < 6e-5
    assert int(steps) < 100, int(steps)  # 1000 (max_steps) before the fix


def test_gamma_lengthscale_prior_gives_the_map_estimate(x64):
    """FitConfig(lengthscale_prior=(a, b)) maximises LML + log Gamma(l; a, b): compared
    with scipy's L-BFGS-B on a NumPy float64 transcription (R&W eq. 5.8 + the prior), from
    several starts; the prior moves the length-scale towards its mode (a - 1) / b."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(11)
    X = rng.uniform(0, 1, (25, 1))
    y = np.sin(6 * X[:, 0]) + 0.1 * rng.normal(size=25)
    a, b = 3.0, 6.0

    def np_objective(theta, prior=True):
        ls, var, noise = np.exp(theta)
        K = np_se_ard(X, X, ls, var) + noise * np.eye(25)
        L = np.linalg.cholesky(K)
        alpha = np.linalg.solve(L.T, np.linalg.solve(L, y))
        lml = -0.5 * y @ alpha - np.sum(np.log(np.diag(L))) - 12.5 * np.log(2 * np.pi)
        return -lml + (((1 - a) * theta[0] + b * ls) if prior else 0.0)

    refs = [minimize(np_objective, t0, method="L-BFGS-B")
            for t0 in ([0.0, 0.0, -2.0], [-2.0, 1.0, -4.0], [1.0, -1.0, -1.0])]
    ref = min(refs, key=lambda r: r.fun)
    params = gp.init_params(gp.SquaredExpARD.create(1), gp.ZeroMean(), 1, noise=0.1)
    data = gp.data_from_arrays(X, y, capacity=32)
    config = gp.FitConfig(restarts=4, max_steps=300, tol=1e-9, lengthscale_prior=(a, b))
    fitted, info = jax.jit(gp.fit, static_argnums=3)(jax.random.key(0), params, data, config)
    theta = np.array([float(fitted.kernel.log_lengthscale[0, 0]),
                      float(fitted.kernel.log_variance[0]), float(fitted.log_noise[0])])
    assert np_objective(theta) <= ref.fun + 1e-6, (np_objective(theta), ref.fun)
    np.testing.assert_allclose(theta, ref.x, atol=2e-3)
    plain, _ = jax.jit(gp.fit, static_argnums=3)(jax.random.key(0), params, data,
                                                 gp.FitConfig(restarts=4, max_steps=300))
    ls_map, ls_ml = np.exp(theta[0]), float(np.exp(plain.kernel.log_lengthscale[0, 0]))
    assert abs(ls_map - (a - 1) / b) < abs(ls_ml - (a - 1) / b), (ls_map, ls_ml)


# --------------------------------------------------------------------------- Matérn 3/2, LOO-CV
def np_matern32(A, B, ls, var):
    d = (A[:, None, :] - B[None, :, :]) / ls
    r = np.sqrt(np.sum(d * d, -1))
    return var * (1 + np.sqrt(3) * r) * np.exp(-np.sqrt(3) * r)


def np_loo(K, y):
    """sum_i log p(y_i | y_-i) by conditioning on the other N - 1 points, one at a time
    (K includes the noise: the predictive is of a noisy observation)."""
    total = 0.0
    for i in range(len(y)):
        o = np.arange(len(y)) != i
        k = K[o, i]
        mu = k @ np.linalg.solve(K[np.ix_(o, o)], y[o])
        s2 = K[i, i] - k @ np.linalg.solve(K[np.ix_(o, o)], k)
        total += -0.5 * np.log(2 * np.pi * s2) - 0.5 * (y[i] - mu) ** 2 / s2
    return total


@pytest.mark.x64
def test_matern32_matches_sklearn(x64):
    X, Y, Xs = _problem(3)
    ls, var, noise = np.array([0.7, 1.3, 2.0]), 1.5, 0.05
    k = gp.Matern32ARD.create(3, lengthscale=jnp.asarray(ls), variance=var)
    sk_k = SkConstant(var, "fixed") * Matern(ls, "fixed", nu=1.5)
    np.testing.assert_allclose(k(jnp.asarray(Xs), jnp.asarray(X)), sk_k(Xs, X), rtol=1e-10)
    np.testing.assert_allclose(k(jnp.asarray(X), jnp.asarray(X)), np_matern32(X, X, ls, var),
                               rtol=1e-10)
    params = gp.init_params(k, gp.ZeroMean(), 1, noise=noise)
    data = gp.data_from_arrays(X, Y[:, :1], capacity=32)
    sk = GaussianProcessRegressor(sk_k, alpha=noise + 1e-10, optimizer=None).fit(X, Y[:, 0])
    np.testing.assert_allclose(gp.log_marginal_likelihood(params, data, 1e-10)[0],
                               sk.log_marginal_likelihood_value_, rtol=1e-9)
    mean, v = gp.predict(gp.condition(params, data, 1e-10), jnp.asarray(Xs))
    m_sk, s_sk = sk.predict(Xs, return_std=True)
    np.testing.assert_allclose(mean[:, 0], m_sk, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(np.sqrt(v[:, 0]), s_sk, rtol=1e-7)
    # the length-scale gradient of k(x, x) is 0 (not NaN) at r = 0
    g = jax.grad(lambda p: p(jnp.asarray(X[:3]), jnp.asarray(X[:3])).trace())(k)
    np.testing.assert_allclose(g.log_lengthscale, 0.0, atol=1e-12)


@pytest.mark.x64
def test_loo_matches_brute_force_and_autodiff(x64):
    """R&W eqs. 5.10-5.12 from one factorisation = N separate conditionings, padding
    included; the hand-written gradient = autodiff of a plain inverse-based formula."""
    X, Y, _ = _problem(4)
    kernel = (gp.Matern52ARD.create(3, lengthscale=jnp.array([0.8, 1.2, 0.6]), variance=1.3)
              + gp.SquaredExpARD.create(3, lengthscale=2.0, variance=0.4))
    params = gp.init_params(kernel, gp.ConstantMean.create(2, 0.3), 2, noise=0.03)
    data = gp.data_from_arrays(X, Y, capacity=32)  # 7 padded rows
    loo = gp.loo_log_predictive(params, data, 1e-10)
    for e in range(2):
        k = jax.tree_util.tree_map(lambda a: a[e], params.kernel)
        K = np.asarray(k(jnp.asarray(X), jnp.asarray(X))) + (0.03 + 1e-10) * np.eye(25)
        np.testing.assert_allclose(loo[e], np_loo(K, Y[:, e] - 0.3), rtol=1e-9)

    def reference(p):
        out = 0.0
        for e in range(2):
            k = jax.tree_util.tree_map(lambda a: a[e], p.kernel)
            K = k(jnp.asarray(X), jnp.asarray(X)) + (jnp.exp(p.log_noise[e]) + 1e-10) * jnp.eye(25)
            A = jnp.linalg.inv(K)
            r = jnp.asarray(Y[:, e]) - p.mean.value[e]
            mu_err = (A @ r) / jnp.diag(A)                  # y_i - mu_i
            s2 = 1.0 / jnp.diag(A)
            out += jnp.sum(-0.5 * jnp.log(2 * jnp.pi * s2) - 0.5 * mu_err ** 2 / s2)
        return out

    ours = jax.jit(jax.grad(lambda p: gp.loo_log_predictive(p, data, 1e-10).sum()))(params)
    ref = jax.jit(jax.grad(reference))(params)
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


@pytest.mark.x64
def test_fit_loo_reaches_scipy_optimum(x64, allow_key_reuse):
    """FitConfig(objective="loo") reaches the LOO optimum that scipy's L-BFGS-B finds on
    the brute-force NumPy LOO, and scores better on LOO than the maximum-likelihood fit."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(11)
    X = rng.uniform(-2, 2, (30, 2))
    y = np.sin(2 * X[:, 0]) + 0.3 * X[:, 1] ** 2 + 0.05 * rng.normal(size=30)
    y = y - y.mean()

    def neg_loo(theta):  # log ls1, log ls2, log var, log noise
        ls, var, noise = np.exp(theta[:2]), np.exp(theta[2]), np.exp(theta[3])
        return -np_loo(np_se_ard(X, X, ls, var) + (noise + 1e-10) * np.eye(30), y)

    best = min((minimize(neg_loo, x0, method="L-BFGS-B", bounds=[(-11.5, 11.5)] * 4)
                for x0 in ([0.0, 0.0, 0.0, -2.3], [-1.0, 1.0, 1.0, -4.0], [1.0, -0.5, -1.0, -1.0])),
               key=lambda r: r.fun)
    params = gp.init_params(gp.SquaredExpARD.create(2), gp.ZeroMean(), 1, noise=0.1)
    data = gp.data_from_arrays(X, y, capacity=40)
    fit = jax.jit(gp.fit, static_argnums=3)
    loo_fit, _ = fit(jax.random.key(2), params, data, gp.FitConfig(objective="loo", restarts=5))
    ml_fit, _ = fit(jax.random.key(2), params, data, gp.FitConfig(restarts=5))
    ours = float(gp.loo_log_predictive(loo_fit, data, 1e-10)[0])
    assert ours >= -best.fun - 1e-5 * abs(best.fun), (ours, -best.fun)
    assert ours >= float(gp.loo_log_predictive(ml_fit, data, 1e-10)[0])
    with pytest.raises(ValueError, match="objective"):
        fit(jax.random.key(2), params, data, gp.FitConfig(objective="cv"))


def test_posterior_and_bo_state_save_and_load_with_flax_serialization(tmp_path):
    """Limbo's GP serialisation is flax.serialization here (every GP object is a flax
    struct): a posterior written to a file and read into a template of the same
    structure predicts bit for bit, and so does a point appended after loading."""
    import flax.serialization

    rng = np.random.default_rng(12)
    X, y = rng.uniform(size=(10, 2)), rng.normal(size=10)
    make = lambda: gp.init_params(gp.Matern52ARD.create(2, 0.3), gp.ConstantMean.create(1), 1)  # noqa
    post = gp.condition(make(), gp.data_from_arrays(X, y, capacity=16))
    path = tmp_path / "gp.msgpack"
    path.write_bytes(flax.serialization.to_bytes(post))
    template = gp.condition(make(), gp.data_init(16, 2, 1))
    loaded = flax.serialization.from_bytes(template, path.read_bytes())
    Xs = jnp.asarray(rng.uniform(size=(5, 2)))
    for a, b in zip(gp.predict(post, Xs), gp.predict(loaded, Xs)):
        np.testing.assert_array_equal(a, b)
    x_new, y_new = jnp.asarray([0.5, 0.5]), jnp.asarray([0.2])
    np.testing.assert_array_equal(gp.predict(gp.append(post, x_new, y_new), Xs)[0],
                                  gp.predict(gp.append(loaded, x_new, y_new), Xs)[0])
    assert int(loaded.data.count) == 10
    # a BO run stopped after 6 trials and resumed from the file continues identically
    from jaxmdrl import bo

    space = bo.Box(jnp.zeros(2), jnp.ones(2))
    config = bo.BOConfig(max_trials=8, num_init=3, num_samples=64, num_starts=2, steps=5)
    step = jax.jit(lambda k, s: bo.bo_step(k, s, bo.branin, space, config)[0])
    state = bo.bo_init(make(), space, config)
    for i in range(6):
        state = step(jax.random.key(i), state)
    path.write_bytes(flax.serialization.to_bytes(state))
    resumed = flax.serialization.from_bytes(bo.bo_init(make(), space, config), path.read_bytes())
    for a, b in zip(jax.tree.leaves(step(jax.random.key(6), state)),
                    jax.tree.leaves(step(jax.random.key(6), resumed))):
        np.testing.assert_array_equal(a, b)


@pytest.mark.x64
def test_tril_inverse_matches_numpy_for_every_padding(x64):
    """The blocked triangular inverse (padded to b 2^k, base blocks b <= 8) equals
    ``np.linalg.inv`` in float64, for sizes that are powers of two, one off them, at the
    base-block limit and in between (150 -> 160 = 5 x 32)."""
    from jaxmdrl.gp._linalg import tril_inverse

    rng = np.random.default_rng(3)
    inverse = jax.jit(tril_inverse)  # one compilation per size (eagerly, every op compiles)
    for C in (1, 2, 3, 7, 8, 9, 16, 17, 31, 150, 257):
        A = rng.normal(size=(C, C))
        L = np.linalg.cholesky(A @ A.T + C * np.eye(C))
        ref = np.linalg.inv(L)
        got = np.asarray(inverse(jnp.asarray(L)))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.abs(ref).max(), err_msg=str(C))


def test_cpu_linalg_lowering_without_batched_lapack_matches_numpy():
    """``utils.unbatched_cpu_linalg`` (the guard against the batched-LAPACK wedge of XLA:CPU)
    must not change results: batches [3, 2] of SPD matrices factorised and solved inside
    it, with LAPACK's Cholesky called per matrix or with the HLO one, equal NumPy's float64
    Cholesky and solve; per matrix, the compiled program has only unbatched LAPACK calls,
    with the HLO one none. Each mode gets matrices of its own size: JAX caches the lowering
    of jnp.linalg.cholesky's inner jit by shapes. A misspelt mode is refused."""
    from jaxmdrl.utils import UsageError, unbatched_cpu_linalg

    def factor_solve(m, r):
        chol = jnp.linalg.cholesky(m)
        return chol, jax.scipy.linalg.solve_triangular(chol, r, lower=True)

    rng = np.random.default_rng(0)
    for mode, n in (("lapack-per-matrix", 5), ("hlo", 7)):
        a = rng.normal(size=(3, 2, n, n))
        spd = a @ np.swapaxes(a, -1, -2) + n * np.eye(n)
        b = rng.normal(size=(3, 2, n, 1))
        want_l = np.linalg.cholesky(spd)
        want_x = np.linalg.solve(want_l, b)
        with unbatched_cpu_linalg(mode):
            fn = jax.jit(factor_solve)
            text = fn.lower(spd.astype(np.float32), b.astype(np.float32)).as_text()
            chol, x = fn(spd.astype(np.float32), b.astype(np.float32))
        np.testing.assert_allclose(chol, want_l, rtol=0, atol=2e-5)
        np.testing.assert_allclose(x, want_x, rtol=0, atol=2e-5)
        if jax.default_backend() == "cpu":
            assert "lapack_strsm" not in text and "triangular_solve" in text
            batch_dims = re.findall(r'lapack_spotrf_ffi.*?num_batch_dims = "(\d+)"', text)
            assert batch_dims == (["0"] if mode == "lapack-per-matrix" else []), batch_dims
    with pytest.raises(UsageError, match="cholesky must be"), unbatched_cpu_linalg("per-matrix"):
        pass
