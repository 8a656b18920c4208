"""Every matrix product the GP, CMA-ES, the MJX physics, the CVT search and the PG
estimators trace runs at full float32 precision.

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


def test_physics_cvt_and_pg_products_are_traced_at_full_precision():
    """The MJX rollout (the hexapod's, one damage edit: controller table, physics, features),
    the CVT nearest-centroid search and the FD / eNAC regressions. On an H100 TensorFloat-32
    moved the shipped map's 5-s distances by up to 5 % and put 13 of 3,000 samples in a
    farther CVT cell."""
    from jaxmdrl import qd
    from jaxmdrl.envs import backends, hexapod
    from jaxmdrl.methods import pg

    spec = hexapod.rollout_spec(hexapod.HexapodConfig(episode_s=0.05))
    rollout = backends.mjx_rollout_fn(spec)
    tables = jax.vmap(hexapod.joint_table)(hexapod.random_genotypes(jax.random.key(0), 2))
    cvt = qd.cvt_tessellation(jax.random.key(1), 16, 0.0, 1.0, 3, num_samples=64, iterations=1)
    d = jax.random.normal(jax.random.key(2), (9, 4))
    cases = {
        "MJX rollout": (lambda t: rollout(t, hexapod.intact()), tables),
        "controller table": (jax.vmap(hexapod.joint_table), hexapod.random_genotypes(
            jax.random.key(3), 2)),
        "CVT index": (cvt.index, jnp.full((5, 3), 0.3)),
        "FD regression": (pg.fd_gradient, d, d[:, 0]),
        "eNAC regression": (pg.enac_gradient, d, d[:, 0]),
    }
    for name, (fn, *args) in cases.items():
        dots, low = _dot_precisions(fn, *args)
        assert dots, f"{name}: no matrix product traced (the check would be vacuous)"
        assert not low, f"{name}: {len(low)} of {len(dots)} products below full precision: {low[0]}"


def test_tril_inverse_gpu_program_keeps_the_block_gathers_out_of_the_products(monkeypatch):
    """As traced for a GPU, the block inverse puts its gathers behind optimisation
    barriers (XLA:GPU aborted the process compiling C = 17 in float64 when they fused into
    the Triton products), and still equals NumPy's inverse; the CPU program has none."""
    from jaxmdrl.gp._linalg import tril_inverse

    rng = np.random.default_rng(0)
    C = 17
    A = rng.normal(size=(C, C))
    L = np.linalg.cholesky(A @ A.T + C * np.eye(C))
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")  # the program run on a CPU
    jax.clear_caches()
    assert "optimization_barrier" not in jax.jit(tril_inverse).lower(jnp.asarray(L, jnp.float32)).as_text()
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    jax.clear_caches()
    program = jax.jit(tril_inverse).lower(jnp.asarray(L, jnp.float32))
    assert program.as_text().count("optimization_barrier") >= 3   # base blocks + 2 merge levels
    got = np.asarray(program.compile()(jnp.asarray(L, jnp.float32)), np.float64)
    ref = np.linalg.inv(L)
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6 * np.abs(ref).max())
