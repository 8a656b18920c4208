"""jaxmdrl.bo: acquisitions against their formulas, the candidate argmax against brute
force, the stopping rules, and convergence on Branin and Hartmann-6 (median of 10 seeds
run as one vmapped call) against random search on the same budget."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from jaxmdrl import bo, gp
from jaxmdrl.utils import UsageError

pytestmark = pytest.mark.xla_optimized  # BO loops run long (O0: 306 -> 610 s)


# --------------------------------------------------------------------------- acquisitions
def test_acquisitions_match_formulas():
    mean = jnp.array([0.0, 1.0, -0.5, 2.0])
    var = jnp.array([1.0, 0.25, 4.0, 1e-4])
    std = np.sqrt(np.asarray(var))
    np.testing.assert_allclose(bo.UCB(0.5)(mean, var, 0.0, 3, 2), mean + 0.5 * std, rtol=1e-5)
    # GP-UCB: kappa = sqrt(2 log(t^(D/2+2) pi^2 / (3 delta))), t = 7, D = 4, delta = 0.1
    kappa = math.sqrt(2 * math.log(7 ** 4 * math.pi ** 2 / 0.3))
    np.testing.assert_allclose(bo.GPUCB(0.1)(mean, var, 0.0, 7, 4), mean + kappa * std, rtol=1e-5)
    best = 0.8
    z = (np.asarray(mean) - best) / std
    ei = (np.asarray(mean) - best) * norm.cdf(z) + std * norm.pdf(z)
    np.testing.assert_allclose(bo.EI()(mean, var, best, 3, 2), ei, rtol=1e-4, atol=1e-7)


def _toy_posterior(seed=0, n=8, D=2):
    rng = np.random.default_rng(seed)
    X = jnp.asarray(rng.uniform(size=(n, D)), jnp.float32)
    y = jnp.sin(4 * X[:, 0]) + X[:, 1]
    params = gp.init_params(gp.SquaredExpARD.create(D, lengthscale=0.3), gp.ZeroMean(), 1,
                            noise=1e-3)
    return gp.condition(params, gp.data_from_arrays(X, y, capacity=16))


def test_candidate_argmax_matches_brute_force_and_respects_mask():
    post = _toy_posterior()
    rng = np.random.default_rng(1)
    pts = rng.uniform(size=(3000, 2)).astype(np.float32)
    mask = rng.uniform(size=3000) < 0.5
    prior = rng.normal(size=3000).astype(np.float32)
    space = bo.Candidates.create(pts, mask, prior)
    acq = bo.UCB(1.0)
    idx, val, max_mean = jax.jit(bo.argmax_candidates, static_argnums=1)(post, acq, space, 0.0, 8)
    m, v = jax.jit(gp.predict)(post, pts)
    m = np.asarray(m[:, 0]) + prior
    scores = np.where(mask, m + np.sqrt(np.asarray(v[:, 0]) + 1e-12), -np.inf)
    assert mask[int(idx)]
    assert int(idx) == int(np.argmax(scores))
    np.testing.assert_allclose(val, scores.max(), rtol=1e-5)
    np.testing.assert_allclose(max_mean, np.max(m[mask]), rtol=1e-5)


def test_box_argmax_beats_its_own_samples():
    post = _toy_posterior(2)
    space = bo.Box(jnp.zeros(2), jnp.ones(2))
    acq = bo.UCB(0.5)
    f = jax.jit(lambda k: bo.argmax_box(k, post, acq, space, 0.0, 8, num_samples=64,
                                        num_starts=4, steps=30))
    x, val, _ = f(jax.random.key(0))
    grid = jnp.stack(jnp.meshgrid(jnp.linspace(0, 1, 101), jnp.linspace(0, 1, 101)), -1)
    m, v = jax.jit(gp.predict)(post, grid.reshape(-1, 2))
    best_grid = float(jnp.max(acq(m[:, 0], v[:, 0], 0.0, 8, 2)))
    assert np.all((np.asarray(x) >= 0) & (np.asarray(x) <= 1))
    assert float(val) >= best_grid - 1e-3


# --------------------------------------------------------------------------- loop
def test_stop_ratio_and_done_state_is_frozen():
    """IT&E rule on an archive: the prior says cell 3 is best (1.0) and it really is 0.95,
    so the first trial already reaches 0.9 x the max predicted mean and the run stops."""
    pts = jnp.linspace(0, 1, 10)[:, None]
    prior = jnp.array([0.1, 0.2, 0.3, 1.0, 0.4, 0.2, 0.1, 0.0, 0.5, 0.3])
    truth = prior.at[3].set(0.95)
    space = bo.Candidates.create(pts, jnp.ones(10, bool), prior)
    params = gp.init_params(gp.Matern52ARD.create(1, lengthscale=0.1, variance=0.05),
                            gp.ZeroMean(), 1, noise=1e-3)
    config = bo.BOConfig(acquisition=bo.UCB(0.05), max_trials=5, num_init=0, stop_ratio=0.9)
    objective = lambda i: truth[i]  # noqa: E731  (the GP models y - prior)
    run = jax.jit(lambda k: bo.bo_run(k, params, objective, space, config))
    state, metrics = run(jax.random.key(0))
    assert bool(state.done) and int(state.num_trials) == 1
    assert int(state.best_index) == 3
    np.testing.assert_allclose(state.best_y, 0.95, rtol=1e-6)
    np.testing.assert_allclose(state.post.data.Y[0, 0], -0.05, rtol=1e-5)  # residual stored
    np.testing.assert_array_equal(metrics["valid"], [True, False, False, False, False])

    # while_loop on ~done gives the same state
    def body(c):
        key, s = c
        key, sub = jax.random.split(key)
        return key, bo.bo_step(sub, s, objective, space, config)[0]

    s0 = bo.bo_init(params, space, config)
    _, s_while = jax.jit(lambda k: jax.lax.while_loop(lambda c: ~c[1].done, body, (k, s0)))(
        jax.random.key(1))
    assert int(s_while.num_trials) == 1 and int(s_while.best_index) == 3


def test_settings_and_data_that_make_no_sense_are_refused_in_one_line():
    space = bo.Box(jnp.zeros(2), jnp.ones(2))
    params = gp.init_params(gp.Matern52ARD.create(2), gp.DataMean(), 1, noise=1e-3)
    for bad in (dict(max_trials=0), dict(num_init=11, max_trials=10), dict(num_init=-1),
                dict(stop_ratio=0.0), dict(hp_period=-1), dict(num_starts=0),
                dict(learning_rate=0.0), dict(output=-1)):
        with pytest.raises(UsageError, match=next(iter(bad))):
            bo.bo_init(params, space, bo.BOConfig(**bad))
    bo.bo_init(params, space, bo.BOConfig(max_trials=10, num_init=10, stop_ratio=0.9))
    # GP data: the rows of X and Y must match
    with pytest.raises(UsageError, match="X has 5 points but Y has 4 rows"):
        gp.data_from_arrays(jnp.zeros((5, 2)), jnp.zeros((4, 1)))
    with pytest.raises(UsageError, match="capacity 3 < number of points 5"):
        gp.data_from_arrays(jnp.zeros((5, 2)), jnp.zeros(5), capacity=3)


def test_bo_step_compiles_once():
    traces = []
    space = bo.Box(jnp.zeros(2), jnp.ones(2))
    params = gp.init_params(gp.Matern52ARD.create(2, lengthscale=0.3), gp.DataMean(), 1,
                            noise=1e-4)
    config = bo.BOConfig(max_trials=8, num_init=2, num_samples=32, num_starts=2, steps=3)

    @jax.jit
    def step(key, s):
        traces.append(1)
        return bo.bo_step(key, s, bo.branin, space, config)[0]

    s = bo.bo_init(params, space, config)
    for k in jax.random.split(jax.random.key(0), 6):
        s = step(k, s)
    assert int(s.num_trials) == 6 and len(traces) == 1
    # the best observation is the largest recorded one, exactly; the records are Branin at
    # the recorded inputs (float32 evaluated inside and outside jit: equal to rounding, a
    # 2e-6 relative difference under XLA's -O1, exact under its default -O2)
    Y = np.asarray(s.post.data.Y[:6, 0])
    assert float(s.best_y) == Y.max() and int(s.post.data.count) == 6
    np.testing.assert_allclose(Y, jax.vmap(bo.branin)(s.post.data.X[:6]), rtol=1e-5)


# --------------------------------------------------------------------------- convergence
def test_vmapped_refit_equals_each_replicate_refitted_alone(x64):
    """bo_tell's hyper-parameter refit under vmap (replicates one after another on a CPU,
    see bo._loop._refit) gives each replicate the fit it gets alone: with replicate
    states batched, and with one state refitted from a batch of keys (the unbatched
    state broadcast). In float64: on a GPU the vmapped L-BFGS runs batched kernels whose
    float32 rounding differs from the unbatched ones, and 30 steps on a flat likelihood
    grow that to 2.4 % of a length-scale; in float64 it stays far below the tolerance."""
    dim = 2
    space = bo.Box(jnp.zeros(dim), jnp.ones(dim))
    params = gp.init_params(gp.Matern52ARD.create(dim, lengthscale=0.3), gp.DataMean(), 1,
                            noise=1e-4)
    config = bo.BOConfig(max_trials=20, num_init=8, hp_period=0,
                         fit=gp.FitConfig(restarts=2, max_steps=30,
                                          lengthscale_bounds=(1e-2, 1e2)))
    refit_config = config.replace(hp_period=1)

    def prepare(key):  # eight random trials, no refit yet
        state, _ = bo.bo_run(key, params, bo.branin, space, config, num_steps=8)
        return state

    states = jax.jit(jax.vmap(prepare))(jax.random.split(jax.random.key(5), 3))
    x = jnp.array([0.3, 0.6])
    y = bo.branin(x)
    def keys():  # the same three keys, as fresh arrays for every use (key-reuse checker)
        return jax.random.split(jax.random.key(6), 3)

    def tell(k, s):
        return bo.bo_tell(k, s, x, y, space, refit_config, refit=jnp.asarray(True)).post.params

    def leaves(p):
        return [np.asarray(a) for a in jax.tree.leaves(p)]

    batched = jax.jit(jax.vmap(tell))(keys(), states)
    alone = jax.jit(tell)
    for r in range(3):
        one = alone(keys()[r], jax.tree.map(lambda a: a[r], states))
        for a, b in zip(leaves(batched), leaves(one)):
            np.testing.assert_allclose(a[r], b, rtol=1e-5, atol=1e-6)
    first = jax.tree.map(lambda a: a[0], states)   # one state, a batch of keys: broadcast
    from_keys = jax.jit(jax.vmap(tell, in_axes=(0, None)))(keys(), first)
    for r in range(3):
        for a, b in zip(leaves(from_keys), leaves(alone(keys()[r], first))):
            np.testing.assert_allclose(a[r], b, rtol=1e-5, atol=1e-6)
    # the refit moved the parameters (the data are Branin's, not the initial guess's)
    assert not np.allclose(leaves(batched)[0][0], leaves(params)[0])


SEEDS = 10


@functools.cache
def _bo_runs(problem: str, acq_name: str):
    fn, dim, budget = {"branin": (bo.branin, 2, 60), "hartmann6": (bo.hartmann6, 6, 150)}[problem]
    # UCB: Limbo's alpha = 0.5 in 2-D; in 6-D it is too greedy (5 of 10 seeds stayed on
    # a local maximum of Hartmann-6), alpha = 2 explores enough.
    acq = {"ucb": bo.UCB(0.5 if dim == 2 else 2.0), "ei": bo.EI()}[acq_name]
    space = bo.Box(jnp.zeros(dim), jnp.ones(dim))
    params = gp.init_params(gp.Matern52ARD.create(dim, lengthscale=0.3), gp.DataMean(), 1,
                            noise=1e-4)
    # Length-scales get BoTorch's Gamma(3, 6) prior (inputs in the unit cube). Maximum
    # likelihood alone lets a run that has only seen the basin of Hartmann-6's 3.20 local
    # maximum fit length-scales of 5-10 on two dimensions and stop exploring them: 4-5 of
    # these 10 seeds end there with it (float32), 4 with the prior (~1 in 3 over seeds 0-2).
    fit = gp.FitConfig(restarts=2, max_steps=30, lengthscale_bounds=(1e-2, 1e2),
                       lengthscale_prior=(3.0, 6.0) if dim == 6 else None)
    config = bo.BOConfig(acquisition=acq, max_trials=budget, num_init=5 if dim == 2 else 10,
                         hp_period=5, fit=fit)
    run = jax.jit(jax.vmap(lambda k: bo.bo_run(k, params, fn, space, config)[0].best_y))
    return np.asarray(run(jax.random.split(jax.random.key(0), SEEDS)))


def _random_search(problem: str):
    fn, dim, budget = {"branin": (bo.branin, 2, 60), "hartmann6": (bo.hartmann6, 6, 150)}[problem]
    U = jax.random.uniform(jax.random.key(1), (SEEDS, budget, dim))
    return np.asarray(jnp.max(jax.vmap(jax.vmap(fn))(U), axis=1))


@pytest.mark.parametrize("acq_name", ["ucb", "ei"])
@pytest.mark.parametrize("problem,optimum,tol", [("branin", bo.BRANIN_MAX, 1e-2),
                                                 ("hartmann6", bo.HARTMANN6_MAX, 5e-2)])
def test_bo_finds_optimum_and_beats_random_search(problem, optimum, tol, acq_name):
    best = _bo_runs(problem, acq_name)
    regret = optimum - best
    rand_regret = optimum - _random_search(problem)
    assert np.all(regret >= -1e-4)  # nobody beats the true optimum
    assert np.median(regret) <= tol, regret
    assert np.median(regret) < np.median(rand_regret), (regret, rand_regret)
