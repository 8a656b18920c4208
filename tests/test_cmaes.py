"""Tests of jaxmdrl.cmaes: Hansen's tutorial equations (NumPy float64), pycma side by
side (evaluations to f < 1e-8), pycma's bound transformation, UH-CMA-ES on a noisy
sphere, restarts, elitism and a 64-replicate vmap that compiles once."""

from __future__ import annotations

import functools
import math
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmaes_reference import NP_FUNCS, SIGMA0, jax_funcs, pycma_evals, x0_for
from jaxmdrl import cmaes
from jaxmdrl.utils import UsageError

FUNCS = jax_funcs()
SEEDS = 5

# --- pycma runs in two worker processes, started once, overlapping with our compiles ----
PYCMA_CASES = [("sphere", 10), ("ellipsoid", 10), ("rosenbrock", 10), ("sphere", 40),
               ("rastrigin", 10), ("ellipsoid", 40), ("rosenbrock", 40)]
_pool = None
_futures: dict = {}


def _pycma_median(name, D):
    _start_pycma()
    evals = [fut.result() for fut in _futures[(name, D)]]
    return float(np.median(evals)), evals


def _start_pycma():
    """The pycma reference runs in two spawned workers; they inherit the suite's one BLAS
    thread (tests/conftest.py: several OpenBLAS threads per worker spin-waited on 2 cores,
    381 s for these runs instead of 30 s, with the same evaluation counts)."""
    global _pool
    if _pool is None:
        _pool = ProcessPoolExecutor(2, mp_context=mp.get_context("spawn"))
        for case in PYCMA_CASES:  # in the order the tests below consume them
            _futures[case] = [_pool.submit(pycma_evals, case[0], case[1], s) for s in range(SEEDS)]


@pytest.fixture(scope="module", autouse=True)
def _pycma_pool(request):
    """pycma runs start with the module and overlap with the JAX compiles of the tests."""
    if any("pycma" in item.name and "linquad" not in item.name for item in request.session.items):
        _start_pycma()
    yield
    if _pool is not None:
        _pool.shutdown(cancel_futures=True)


# --- NumPy float64 transcription of the tutorial (arXiv:1604.00772, Table 1, eqs. 38-47) -

def tutorial_generation(m, sigma, C, p_s, p_c, g, X, f, lam, active=True):
    """One generation of Hansen's tutorial CMA-ES, written from the paper in NumPy."""
    n = len(m)
    mu = lam // 2
    wp = np.array([math.log((lam + 1) / 2) - math.log(i) for i in range(1, lam + 1)])
    mueff = wp[:mu].sum() ** 2 / (wp[:mu] ** 2).sum()
    mueff_m = wp[mu:].sum() ** 2 / (wp[mu:] ** 2).sum()
    c_s = (mueff + 2) / (n + mueff + 5)
    d_s = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + c_s
    c_c = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + 2 * mueff / 2))
    a_mu = 1 + c1 / cmu
    a_mueff = 1 + 2 * mueff_m / (mueff + 2)
    a_posdef = (1 - c1 - cmu) / (n * cmu)
    w = np.where(wp >= 0, wp / wp[wp >= 0].sum(),
                 wp * min(a_mu, a_mueff, a_posdef) / np.abs(wp[wp < 0]).sum())
    if not active:
        w = np.where(wp >= 0, w, 0.0)
    chi = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n ** 2))
    # sort, eq. (41)
    idx = np.argsort(f, kind="stable")[:lam]
    y = (X[idx] - m) / sigma
    yw = (w[:mu, None] * y[:mu]).sum(0)
    m_new = m + 1.0 * sigma * yw                                   # (42)
    ev, B = np.linalg.eigh(C)
    C_isqrt = B @ np.diag(ev ** -0.5) @ B.T
    p_s_new = (1 - c_s) * p_s + math.sqrt(c_s * (2 - c_s) * mueff) * C_isqrt @ yw  # (43)
    sigma_new = sigma * math.exp(c_s / d_s * (np.linalg.norm(p_s_new) / chi - 1))  # (44)
    h = float(np.linalg.norm(p_s_new) / math.sqrt(1 - (1 - c_s) ** (2 * (g + 1)))
              < (1.4 + 2 / (n + 1)) * chi)
    p_c_new = (1 - c_c) * p_c + h * math.sqrt(c_c * (2 - c_c) * mueff) * yw  # (45)
    w_o = np.array([w[i] if w[i] >= 0 else w[i] * n / np.sum((C_isqrt @ y[i]) ** 2)
                    for i in range(lam)])                          # (46)
    dh = (1 - h) * c_c * (2 - c_c)
    C_new = ((1 + c1 * dh - c1 - cmu * w.sum()) * C + c1 * np.outer(p_c_new, p_c_new)
             + cmu * sum(w_o[i] * np.outer(y[i], y[i]) for i in range(lam)))  # (47)
    return m_new, sigma_new, C_new, p_s_new, p_c_new


def test_test_functions_match_their_numpy_formulas():
    """cmaes.sphere / ellipsoid / rosenbrock / rastrigin on a batch [P, D] equal the float64
    NumPy formulas row by row, and each is 0 at its optimum."""
    X = np.random.default_rng(0).uniform(-3, 3, (7, 10))
    for name, fun in FUNCS.items():
        got = np.asarray(jax.jit(fun)(jnp.asarray(X, jnp.float32)))
        want = np.array([NP_FUNCS[name](x) for x in X])
        np.testing.assert_allclose(got, want, rtol=2e-6, err_msg=name)
        opt = jnp.ones((1, 10)) if name == "rosenbrock" else jnp.zeros((1, 10))
        assert float(fun(opt)[0]) == 0.0, name


@pytest.mark.parametrize("active", [pytest.param(True, marks=pytest.mark.x64), False])
def test_one_generation_matches_tutorial_numpy(active):
    """tell() after a few generations (C != I, paths != 0) equals the NumPy transcription."""
    D, lam = 6, 11
    cfg = cmaes.CMAESConfig(dim=D, popsize=lam, eigen_every=1, active=active)
    R = np.linalg.qr(np.random.default_rng(0).normal(size=(D, D)))[0]

    def rotated_ellipsoid(X):
        Z = X @ jnp.asarray(R, X.dtype).T
        return jnp.sum(10.0 ** (3 * jnp.arange(D) / (D - 1)) * Z ** 2, axis=-1)

    ask = jax.jit(lambda k, s: cmaes.ask(k, s, cfg))
    tell = jax.jit(lambda s, f: cmaes.tell(s, f, cfg))
    state = cmaes.init(jnp.full(D, 1.0), 0.7, cfg)
    for k in jax.random.split(jax.random.key(1), 7):
        X, state = ask(k, state)
        state = tell(state, rotated_ellipsoid(X))
    X, state_asked = ask(jax.random.key(2), state)
    fit = rotated_ellipsoid(X)
    new = tell(state_asked, fit)

    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    ref = tutorial_generation(f64(state.mean), float(state.sigma), f64(state.C),
                              f64(state.p_sigma), f64(state.p_c), int(state.gen),
                              f64(state_asked.population), f64(fit), lam, active)
    rtol = 1e-9 if state.mean.dtype == jnp.float64 else 2e-4
    for got, want, what in zip((new.mean, new.sigma, new.C, new.p_sigma, new.p_c), ref,
                               ("mean", "sigma", "C", "p_sigma", "p_c")):
        scale = np.max(np.abs(want))
        np.testing.assert_allclose(f64(got), want, rtol=rtol, atol=rtol * scale, err_msg=what)
    assert int(new.gen) == int(state.gen) + 1 and int(new.evals) == int(state.evals) + lam


@pytest.mark.x64
def test_bound_transform_equals_pycma_linquad():
    from cma.transformations import BoxConstraintsLinQuadTransformation

    rng = np.random.default_rng(0)
    lower = np.array([-5.0, -5.0, 0.0, -0.1, -np.inf, 2.0])
    upper = np.array([5.0, 5.0, 1.0, 0.1, np.inf, np.inf])
    pycma_tf = BoxConstraintsLinQuadTransformation(
        [[lo if np.isfinite(lo) else None, up if np.isfinite(up) else None]
         for lo, up in zip(lower, upper)])
    G = rng.normal(scale=8.0, size=(300, 6))
    got = np.asarray(jax.jit(cmaes.to_bounds)(jnp.asarray(G), jnp.asarray(lower), jnp.asarray(upper)))
    both = np.isfinite(lower) & np.isfinite(upper)
    want = np.array([pycma_tf.transform(g.copy()) for g in G])
    tol = 1e-9 if got.dtype == np.float64 else 1e-4
    np.testing.assert_allclose(got[:, both], want[:, both], rtol=tol, atol=tol * 10)
    assert np.all(got[:, both] >= lower[both]) and np.all(got[:, both] <= upper[both])
    np.testing.assert_array_equal(got[:, ~both], G[:, ~both].astype(got.dtype))  # free coords


def test_bounded_optimum_on_the_boundary():
    """Sphere centred at 7 with bounds [-5, 5]: the solution is x = 5 in every coordinate."""
    D = 5
    res = jax.jit(lambda k: cmaes.minimize(lambda X: jnp.sum((X - 7.0) ** 2, -1), jnp.zeros(D),
                                           1.0, k, lower=-5.0, upper=5.0, max_evals=4000))(
        jax.random.key(0))
    np.testing.assert_allclose(np.asarray(res.best_x), 5.0, atol=1e-3)
    assert float(res.best_f) == pytest.approx(D * 4.0, rel=1e-3)


# --- side by side with pycma --------------------------------------------------------------

@functools.cache
def _ours_runner(name, D, restarts="none"):
    # notebooks/cmaes.ipynb runs the IPOP program of this runner, code for code, so that the
    # suite compiles it once (the shared cache): change both together
    fun = FUNCS[name]
    kw = dict(restarts="ipop", max_restarts=6, restart_low=-4.0, restart_high=4.0) \
        if restarts == "ipop" else {}

    def one(key, x0):
        return cmaes.minimize(fun, x0, SIGMA0[name], key, ftarget=1e-8, max_evals=10 ** 6, **kw)

    return jax.jit(jax.vmap(one))


# the plain runs of these share one program per dimension, the function's index traced:
# each function would otherwise compile the same CMA-ES again (4-10 s a program)
_SWITCHED = ("sphere", "ellipsoid", "rosenbrock")
assert len({SIGMA0[n] for n in _SWITCHED}) == 1


@functools.cache
def _switched_runner(D):
    fns = [FUNCS[n] for n in _SWITCHED]

    def one(key, x0, which):
        return cmaes.minimize(lambda X: jax.lax.switch(which, fns, X), x0, SIGMA0[_SWITCHED[0]],
                              key, ftarget=1e-8, max_evals=10 ** 6)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None)))


def _ours_evals(name, D, restarts="none"):
    keys = jax.random.split(jax.random.key(D), SEEDS)
    x0 = jnp.asarray(np.stack([x0_for(name, D, s) for s in range(SEEDS)]), jnp.float32)
    if restarts == "none" and name in _SWITCHED:
        res = _switched_runner(D)(keys, x0, jnp.int32(_SWITCHED.index(name)))
    else:
        res = _ours_runner(name, D, restarts)(keys, x0)
    reached = np.asarray(res.reached)
    evals = np.where(reached, np.asarray(res.evals), np.inf)
    return float(np.median(evals)), evals


@pytest.mark.parametrize("name,D", [("sphere", 10), ("ellipsoid", 10), ("rosenbrock", 10),
                                    ("sphere", 40)])
def test_evaluations_to_target_within_1p5x_of_pycma(name, D):
    ours, ours_all = _ours_evals(name, D)
    peer, peer_all = _pycma_median(name, D)
    assert np.isfinite(ours), ours_all
    assert peer / 1.5 <= ours <= 1.5 * peer, (ours_all, peer_all)


def test_ipop_rastrigin_within_1p5x_of_pycma():
    """IPOP-CMA-ES on Rastrigin D = 10 from U[-4, 4]^10: every seed finds the global
    optimum (f < 1e-8) and the expected running time (COCO's ERT: evaluations over
    successes, here the mean) is within 1.5x of pycma's IPOP. Not the median: each restart
    doubles the population, so the evaluations a run needs fall in clusters, one per number
    of restarts (about 37k, 61k and 94k here), and the median of 5 seeds jumps between
    them (on an H100 ours drew three seeds from the first cluster: median 39k against
    pycma's 60k, means 51k and 62k)."""
    _, ours_all = _ours_evals("rastrigin", 10, restarts="ipop")
    _, peer_all = _pycma_median("rastrigin", 10)
    assert np.all(np.isfinite(ours_all)), ours_all
    ours, peer = float(np.mean(ours_all)), float(np.mean(peer_all))
    assert peer / 1.5 <= ours <= 1.5 * peer, (ours_all, peer_all)


# --- restarts ------------------------------------------------------------------------------

def test_nonpositive_step_size_is_refused_in_one_line():
    with pytest.raises(UsageError, match="sigma0 must be > 0, got -1.0"):
        cmaes.minimize(lambda X: jnp.sum(X ** 2, -1), jnp.zeros(3), -1.0, jax.random.key(0))
    with pytest.raises(UsageError, match="sigma0 must be > 0"):
        cmaes.init(jnp.zeros(3), 0.0, cmaes.CMAESConfig(dim=3))


def test_ipop_restarts_double_population_on_flat_function():
    """f = 0: every restart ends by tolfun after exactly L = 10 + ceil(30 D / lam)
    generations; IPOP doubles lam each time. Evaluations = sum over restarts of lam L."""
    D, lam0, R = 4, 6, 2
    res = jax.jit(lambda k: cmaes.minimize(lambda X: jnp.zeros(X.shape[0]), jnp.zeros(D), 1.0, k,
                                           popsize=lam0, restarts="ipop", max_restarts=R))(
        jax.random.key(0))
    lams = [lam0 * 2 ** r for r in range(R + 1)]
    want = sum(lam * (10 + math.ceil(30 * D / lam)) for lam in lams)
    assert int(res.restarts) == R
    assert int(res.state.popsize) == lams[-1]
    assert int(res.evals) == want
    assert "tolfun" in cmaes.stop_names(res.stop)


def test_bipop_regimes():
    """BIPOP: first restart doubles lam (large regime); once the large budget exceeds the
    small one, a small run with lam_s <= lam_l / 2 and sigma_s <= sigma0 follows."""
    D = 5
    cfg = cmaes.CMAESConfig(dim=D, restarts="bipop", max_restarts=5)
    lam0 = cfg.lam0
    st = cmaes.init(jnp.zeros(D), 2.0, cfg).replace(evals=jnp.asarray(1000, jnp.int32))
    k1, k2 = jax.random.split(jax.random.key(0))
    restart = jax.jit(lambda k, s: cmaes.restart(k, s, cfg))
    st1 = restart(k1, st)
    assert int(st1.popsize) == 2 * lam0 and float(st1.sigma) == 2.0
    assert int(st1.evals_large) == 1000 and int(st1.evals_small) == 0
    st1 = st1.replace(evals=st1.evals + 2000)
    st2 = restart(k2, st1)
    assert int(st2.evals_large) == 3000
    # lam_s = floor(lam0 (lam_l / (2 lam0)) ** (U ** 2)) = lam0 for lam_l = 2 lam0;
    # sigma_s = sigma0 10 ** (-2 U) in [0.02, 2]
    assert int(st2.popsize) == lam0 and int(st2.large_popsize) == 2 * lam0
    assert 0.02 <= float(st2.sigma) <= 2.0 and int(st2.restarts) == 2


# --- elitism -------------------------------------------------------------------------------

def test_elitism_injects_best_ever_with_clipped_length():
    D = 4
    cfg = cmaes.CMAESConfig(dim=D, elitism=True)
    lam = cfg.lam0
    far = jnp.full(D, 50.0)  # a far-away best-ever genotype
    st = cmaes.init(jnp.zeros(D), 0.1, cfg).replace(best_geno=far, best_f=jnp.asarray(-1.0))
    key_ask = jax.random.key(3)
    X, st_asked = jax.jit(lambda k, s: cmaes.ask(k, s, cfg))(key_ask, st)
    np.testing.assert_allclose(np.asarray(X[lam - 1]), np.asarray(far))
    # give the injected member the best rank: the mean moves towards it, but by at most
    # w_1 * sigma * c_y with c_y = sqrt(D) + 2 D / (D + 2) (Mahalanobis clipping)
    fit = jnp.arange(X.shape[0], dtype=X.dtype).at[lam - 1].set(-10.0)
    st_new = jax.jit(lambda s, f: cmaes.tell(s, f, cfg))(st_asked, fit)
    w1 = float(cmaes.strategy_params(cfg)["weights"][0])
    step = np.asarray(st_new.mean - st.mean)
    cy = math.sqrt(D) + 2 * D / (D + 2)
    others = np.sum(np.maximum(np.asarray(cmaes.strategy_params(cfg)["weights"][1:]), 0.0))
    assert np.dot(step, np.asarray(far)) > 0
    assert np.linalg.norm(step) <= 0.1 * (w1 * cy + others * 4.0 * math.sqrt(D))


# --- uncertainty handling --------------------------------------------------------------------

def np_rank_change(f_old, f_new, reev, theta):
    """Hansen et al. 2009, eq. (2) / Alg. 1, transcribed with NumPy (ranks 1-based)."""
    lam = len(f_old)
    joint = np.concatenate([f_old, f_new])
    ranks = np.empty(2 * lam, int)
    ranks[np.argsort(joint, kind="stable")] = np.arange(1, 2 * lam + 1)
    r_old, r_new = ranks[:lam], ranks[lam:]

    def lim(r, other):
        rr = r - (1 if r > other else 0)
        return np.percentile(np.abs(np.arange(1, 2 * lam) - rr), theta * 50)

    s = [2 * (abs(r_new[i] - r_old[i]) - 1) - lim(r_new[i], r_old[i]) - lim(r_old[i], r_new[i])
         for i in np.flatnonzero(reev)]
    return float(np.mean(s))


@pytest.mark.x64
def test_rank_change_measure_equals_numpy_transcription():
    rng = np.random.default_rng(0)
    fn = jax.jit(cmaes.rank_change, static_argnums=4)
    for lam, n_re, noise in [(10, 2, 0.0), (10, 3, 5.0), (16, 3, 0.3), (7, 2, 100.0)]:
        f_old = rng.uniform(0, 10, lam)
        reev = np.arange(lam) < n_re
        f_new = np.where(reev, f_old + noise * rng.normal(size=lam), f_old)
        got = fn(jnp.asarray(f_old), jnp.asarray(f_new), jnp.ones(lam, bool), jnp.asarray(reev), 0.2)
        assert float(got) == pytest.approx(np_rank_change(f_old, f_new, reev, 0.2), abs=1e-4)


def test_uncertainty_handling_lowers_true_f_on_noisy_sphere():
    """Sphere D = 10 + N(0, 0.01^2) (the noise is as large as f near the optimum), 20,000
    evaluations, 16 replicates: the median true f of the final mean is lower with
    UH-CMA-ES than without (measured: ~0.0013 vs ~0.0055; averaging t_eval evaluations
    lowers the noise floor that plain CMA-ES stalls at)."""
    D, budget, noise, reps = 10, 20000, 0.01, 16

    def noisy_sphere(key, X):
        return jnp.sum(X ** 2, -1) + noise * jax.random.normal(key, (X.shape[0],), X.dtype)

    def run(uh):
        fn = jax.jit(jax.vmap(lambda k: cmaes.minimize(
            noisy_sphere, jnp.ones(D), 0.5, k, noisy=True, uncertainty=uh, max_evals=budget,
            stagnation=False)))
        res = fn(jax.random.split(jax.random.key(42), reps))
        true_f = np.asarray(jnp.sum(res.mean_x ** 2, -1))
        return np.median(true_f), true_f, np.asarray(res.evals)

    f_uh, all_uh, ev_uh = run(True)
    f_plain, all_plain, ev_plain = run(False)
    assert np.all(ev_uh <= budget + 200) and np.all(ev_plain <= budget + 200)
    assert f_uh < 0.5 * f_plain, (all_uh, all_plain)


# --- API ---------------------------------------------------------------------------------

def test_maximize_switch():
    res = jax.jit(lambda k: cmaes.minimize(lambda X: 3.0 - jnp.sum((X - 1.0) ** 2, -1),
                                           jnp.zeros(6), 0.5, k, maximize=True,
                                           ftarget=3.0 - 1e-8))(jax.random.key(0))
    assert bool(res.reached) and float(res.best_f) >= 3.0 - 1e-8
    np.testing.assert_allclose(np.asarray(res.best_x), 1.0, atol=1e-3)


def test_64_replicates_vmapped_compile_once():
    """64 replicates of a whole run in one vmapped call; new keys do not recompile."""
    fn = _ours_runner("sphere", 10)
    x0 = jnp.full((64, 10), 0.5)
    res1 = fn(jax.random.split(jax.random.key(10), 64), x0)
    res2 = fn(jax.random.split(jax.random.key(11), 64), x0)
    assert fn._cache_size() == 1
    assert bool(jnp.all(res1.reached)) and bool(jnp.all(res2.reached))
    # the replicates are independent runs: other keys, other runs, and no two runs alike
    assert not np.array_equal(np.asarray(res1.best_x), np.asarray(res2.best_x))
    assert len({tuple(x) for x in np.asarray(res1.best_x).tolist()}) == 64
    # and each is a faithful CMA-ES: the median over the 64 against pycma's on the same case
    med = float(np.median(np.asarray(res1.evals)))
    peer, peer_all = _pycma_median("sphere", 10)
    assert peer / 1.5 <= med <= 1.5 * peer, (med, peer_all)


# --- the long pycma references last (they run in the workers meanwhile) ------------------

@pytest.mark.slow
@pytest.mark.parametrize("name", ["ellipsoid", "rosenbrock"])
def test_evaluations_to_target_within_1p5x_of_pycma_d40(name):
    ours, ours_all = _ours_evals(name, 40)
    peer, peer_all = _pycma_median(name, 40)
    assert np.isfinite(ours), ours_all
    assert peer / 1.5 <= ours <= 1.5 * peer, (ours_all, peer_all)


def test_black_drops_configuration_noisy_maximisation():
    """The Black-DROPS set-up in one jitted, vmapped call: maximise a noisy reward with
    bounds [-5, 5], IPOP (1 restart), elitism and uncertainty handling."""
    D = 6
    target = jnp.linspace(-4.0, 4.0, D)

    def reward(key, X):  # [P, D] -> [P], noise std 0.05
        return -jnp.sum((X - target) ** 2, -1) + 0.05 * jax.random.normal(key, (X.shape[0],))

    fn = jax.jit(jax.vmap(lambda k: cmaes.minimize(
        reward, jnp.zeros(D), 1.0, k, maximize=True, noisy=True, lower=-5.0, upper=5.0,
        restarts="ipop", max_restarts=1, elitism=True, uncertainty=True, max_evals=3000)))
    res = fn(jax.random.split(jax.random.key(5), 4))
    assert fn._cache_size() == 1
    # the budget is checked once per generation: at most one generation (UH averages up
    # to 16 evaluations of lam + R candidates) beyond it
    assert np.all(np.asarray(res.evals) <= 3000 + 16 * (10 + 3))
    assert np.all(np.abs(np.asarray(res.best_x)) <= 5.0)
    # no early stop: the default ftarget (None) is no target, also when maximising
    assert np.all(np.asarray(res.evals) >= 3000)
    # the best-ever candidate is close to the optimum (inside the identity region of the
    # bound transformation, |x| <= 4.75)
    np.testing.assert_allclose(np.asarray(res.best_x), np.broadcast_to(target, (4, D)), atol=0.3)
    assert np.all(np.asarray(res.best_f) > -0.1)
