"""Every matrix product the GP and CMA-ES trace runs at full float32 precision.

On Ampere-and-later NVIDIA GPUs XLA's default precision runs float32 products in
TensorFloat-32, which breaks the GP's squared distances and inverse Cholesky factor.
The precision is a property of the traced program, so it is checked here, on any
backend (with the decorator switched on as for a GPU), in the lowered StableHLO of the
public functions, of their gradients and of a caller's jit that asks for the lowest
precision around them; on a CPU the programs are left as they were.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np

import pytest

from jaxmdrl import gp, utils

DOT = re.compile(r"stablehlo\.dot_general[^\n]*")


@pytest.fixture(autouse=True)
def traced_as_for_a_gpu(monkeypatch):
    """On a CPU the decorator leaves programs unchanged (XLA:CPU ignores the setting);
    here it marks them as it does for a GPU. The flag is read when a function is traced,
    and gp's entry points are jitted (their traces cached), so the caches are cleared
    whenever it changes."""
    jax.clear_caches()
    monkeypatch.setattr(utils, "FULL_PRECISION_ON_CPU", True)
    yield
    jax.clear_caches()


def _dot_precisions(fn, *args):
    text = jax.jit(fn).lower(*args).as_text()
    dots = DOT.findall(text)
    return dots, [d for d in dots if "precision = [HIGHEST, HIGHEST]" not in d]


def _problem(n=12, d=3, e=2):
    rng = np.random.default_rng(0)
    X = jnp.asarray(rng.uniform(-1, 1, (n, d)), jnp.float32)
    Y = jnp.asarray(np.stack([np.sin(3 * X[:, 0]), np.cos(2 * X[:, 1])], 1)[:, :e], jnp.float32)
    kernel = gp.SquaredExpARD.create(d, lengthscale=0.5, variance=1.0)
    params = gp.init_params(kernel, gp.DataMean(), num_outputs=e, noise=1e-3)
    data = gp.data_add_batch(gp.data_init(capacity=16, dim=d, num_outputs=e), X, Y)
    return params, data, X


def test_gp_products_are_traced_at_full_precision():
    params, data, X = _problem()
    Xs = X[:5] + 0.01
    cases = {
        "log_marginal_likelihood": (lambda p, dt: gp.log_marginal_likelihood(p, dt), params, data),
        "grad of the likelihood": (jax.grad(lambda p, dt: jnp.sum(gp.log_marginal_likelihood(p, dt))),
                                   params, data),
        "condition + predict": (lambda p, dt, xs: gp.predict(gp.condition(p, dt), xs), params, data, Xs),
        "predict, full covariance": (lambda p, dt, xs: gp.predict(gp.condition(p, dt), xs, full_cov=True),
                                     params, data, Xs),
        "append + predict_mean": (lambda p, dt, xs: gp.predict_mean(
            gp.append(gp.condition(p, dt), xs[0], jnp.zeros(2)), xs), params, data, Xs),
        "gradient of the mean w.r.t. inputs": (jax.grad(lambda xs, p, dt: jnp.sum(
            gp.predict(gp.condition(p, dt), xs)[0])), Xs, params, data),
        "fit": (lambda k, p, dt: gp.fit(k, p, dt, gp.FitConfig(restarts=2, max_steps=3))[0],
                jax.random.key(0), params, data),
    }
    for name, (fn, *args) in cases.items():
        dots, low = _dot_precisions(fn, *args)
        assert dots, f"{name}: no matrix product traced (the check would be vacuous)"
        assert not low, f"{name}: {len(low)} of {len(dots)} products below full precision: {low[0]}"


def test_full_precision_holds_inside_a_low_precision_caller():
    """A caller's jit traced under jax.default_matmul_precision('bfloat16'): its own
    product stays low, the GP's are full."""
    params, data, X = _problem()

    def caller(p, dt, xs):
        w = xs @ jnp.ones((xs.shape[1], 1), xs.dtype)            # the caller's product
        mean, _ = gp.predict(gp.condition(p, dt), xs)
        return mean + w

    with jax.default_matmul_precision("bfloat16"):
        dots, low = _dot_precisions(caller, params, data, X[:4])
    assert len(low) == 1 and "precision = [DEFAULT, DEFAULT]" in low[0], low
    assert len(dots) >= 4, dots      # the GP's own products (distances, factor, solves) are full


def test_cmaes_products_are_traced_at_full_precision():
    from jaxmdrl import cmaes

    cfg = cmaes.CMAESConfig(dim=5, popsize=8)
    state = cmaes.init(jnp.zeros(5), 0.5, cfg)

    def generation(key, s):
        x, s = cmaes.ask(key, s, cfg)
        return cmaes.tell(s, jnp.sum(x * x, axis=-1), cfg)

    dots, low = _dot_precisions(generation, jax.random.key(0), state)
    assert dots and not low, low[:1]


def test_cpu_programs_are_left_as_they_were(monkeypatch):
    """Off (the default): on a CPU the products keep XLA's default, elsewhere they are full."""
    monkeypatch.setattr(utils, "FULL_PRECISION_ON_CPU", False)
    jax.clear_caches()
    params, data, X = _problem()
    dots, low = _dot_precisions(lambda p, dt, xs: gp.predict(gp.condition(p, dt), xs), params, data, X[:3])
    expected_low = len(dots) if jax.default_backend() == "cpu" else 0
    assert dots and len(low) == expected_low
