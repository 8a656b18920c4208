"""PG-ELLA against scikit-learn's Lasso and a NumPy float64 transcription of Algorithm 1,
its fixed-capacity task table, and the seed's positive transfer at CI size."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.linear_model import Lasso

from jaxmdrl.methods import pgella as P


def _psd(rng, d):
    m = rng.normal(size=(d, d))
    return m @ m.T / d + 0.1 * np.eye(d)


def _sk_lasso(L, alpha, gamma, mu):
    # ours: ||alpha - L s||^2_Gamma + mu |s|_1 ; sklearn: 1/(2n) ||y - X w||^2 + a |w|_1
    # with X = Gamma^1/2 L, y = Gamma^1/2 alpha, n = D rows: a = mu / (2 D).
    w, v = np.linalg.eigh(gamma)
    root = v @ np.diag(np.sqrt(np.maximum(w, 0))) @ v.T
    d = L.shape[0]
    model = Lasso(alpha=mu / (2 * d), fit_intercept=False, tol=1e-14, max_iter=200000)
    model.fit(root @ L, root @ alpha)
    return model.coef_


@pytest.mark.x64
@pytest.mark.parametrize("mu", [1e-3, 3.0])
def test_lasso_matches_scikit_learn(x64, mu):
    rng = np.random.default_rng(0)
    for trial in range(3):
        d, k = 8, 5
        L = rng.normal(size=(d, k))
        alpha = rng.normal(size=d)
        gamma = np.eye(d) if trial == 0 else _psd(rng, d)
        ours = np.asarray(jax.jit(lambda *a: P.lasso_cd(*a, n_sweeps=2000))(
            jnp.asarray(L), jnp.asarray(alpha), jnp.asarray(gamma), mu))
        ref = _sk_lasso(L, alpha, gamma, mu)
        np.testing.assert_allclose(ours, ref, atol=1e-8)
        if mu == 3.0:
            assert np.sum(ours == 0.0) >= 1    # the L1 term produces exact zeros


def _numpy_algorithm1(L0, alphas, gammas, order, mu, lam):
    """Algorithm 1 of seed 001 in float64 NumPy, line by line (vec is column-major)."""
    d, k = L0.shape
    A = np.zeros((k * d, k * d))
    b = np.zeros(k * d)
    L = L0.copy()
    s_of, seen, T, history = {}, set(), 0, []
    for t in order:
        if t not in seen:                                   # lines 5-7
            T += 1
            seen.add(t)
        else:                                               # lines 8-11
            s = s_of[t]
            A -= np.kron(np.outer(s, s), gammas[t])
            b -= np.kron(s[None, :], alphas[t][None, :] @ gammas[t]).ravel()
        s = _sk_lasso(L, alphas[t], gammas[t], mu)          # line 13
        A += np.kron(np.outer(s, s), gammas[t])             # line 14
        b += np.kron(s[None, :], alphas[t][None, :] @ gammas[t]).ravel()  # line 15
        vec_l = np.linalg.solve(A / T + lam * np.eye(k * d), b / T)      # line 16
        L = vec_l.reshape(k, d).T                           # mat(): column-major
        s_of[t] = s
        history.append((L.copy(), {u: v.copy() for u, v in s_of.items()}))
    return history


@pytest.mark.x64
def test_basis_update_matches_numpy_transcription_of_algorithm_1(x64):
    rng = np.random.default_rng(1)
    d, k, n, mu, lam = 4, 3, 5, 1e-3, 1e-3
    alphas = rng.normal(size=(n, d))
    gammas = np.stack([_psd(rng, d) for _ in range(n)])
    order = [0, 1, 2, 1, 3, 0, 4, 2, 4]                     # with repetitions
    L0 = rng.normal(size=(d, k))
    history = _numpy_algorithm1(L0, alphas, gammas, order, mu, lam)

    cfg = P.PGELLAConfig(dim=d, k=k, capacity=8, mu=mu, lam=lam, lasso_sweeps=3000,
                         reinit_zero_columns=False)
    state = P.pgella_init(jax.random.key(0), cfg, jnp.float64).replace(L=jnp.asarray(L0))
    observe = jax.jit(lambda key, st, t, a, g: P.pgella_observe(key, st, cfg, t, a, g))
    keys = jax.random.split(jax.random.key(1), len(order))
    for i, t in enumerate(order):
        state = observe(keys[i], state, t, jnp.asarray(alphas[t]), jnp.asarray(gammas[t]))
        L_ref, codes_ref = history[i]
        np.testing.assert_allclose(np.asarray(state.L), L_ref, rtol=1e-6, atol=1e-7)
        for u, s_ref in codes_ref.items():
            np.testing.assert_allclose(np.asarray(state.codes[u]), s_ref, atol=1e-7)
    assert int(state.n_tasks) == n
    # theta^(t) = L s^(t) for the tasks seen, zeros for the empty rows of the table
    theta = np.asarray(P.pgella_policies(state))
    np.testing.assert_allclose(theta[:n], np.stack([history[-1][0] @ history[-1][1][u]
                                                     for u in range(n)]), atol=1e-7)
    assert np.all(theta[n:] == 0.0)


def test_seen_again_subtracts_then_adds():
    # the same task observed twice must hold ONE contribution in A and b, with T = 1
    d, k = 3, 2
    cfg = P.PGELLAConfig(dim=d, k=k, capacity=4, mu=1e-3, lam=1e-6)
    state = P.pgella_init(jax.random.key(0), cfg)
    alpha, gamma = jnp.array([0.5, -1.0, 2.0]), jnp.eye(d)
    k1, k2 = jax.random.split(jax.random.key(1))
    state = P.pgella_observe(k1, state, cfg, 2, alpha, gamma)
    state = P.pgella_observe(k2, state, cfg, 2, alpha, gamma)
    A_one, b_one = P.task_contribution(state.codes[2], alpha, gamma)
    np.testing.assert_allclose(np.asarray(state.A), np.asarray(A_one), atol=1e-5)
    np.testing.assert_allclose(np.asarray(state.b), np.asarray(b_one), atol=1e-5)
    assert int(state.n_tasks) == 1
    # one task: L s reproduces alpha up to the Lasso's shrinkage
    np.testing.assert_allclose(np.asarray(P.pgella_policies(state)[2]), np.asarray(alpha), atol=2e-3)


def test_new_task_never_recompiles():
    cfg = P.PGELLAConfig(dim=4, k=3, capacity=16)
    traces = []

    def observe(key, state, task, alpha, gamma):
        traces.append(1)                                   # runs once per compilation
        return P.pgella_observe(key, state, cfg, task, alpha, gamma)

    fn = jax.jit(observe)
    state = P.pgella_init(jax.random.key(0), cfg)
    keys = jax.random.split(jax.random.key(1), 12)
    rng = np.random.default_rng(2)
    for i, task in enumerate([0, 1, 5, 1, 9, 15, 0, 3, 12, 7, 2, 9]):
        state = fn(keys[i], state, jnp.int32(task), jnp.asarray(rng.normal(size=4), jnp.float32),
                   jnp.eye(4))
    assert len(traces) == 1
    assert int(state.n_tasks) == 9 and int(jnp.sum(state.seen)) == 9   # 9 distinct ids


def test_task_schedule_draws_with_repetition_until_all_seen():
    order, valid = jax.jit(P.task_schedule, static_argnums=(1, 2))(jax.random.key(3), 20, 200)
    order, valid = np.asarray(order), np.asarray(valid)
    used = order[valid]
    assert set(used.tolist()) == set(range(20))
    assert len(used) > 20                                  # repetitions happen
    # the last valid draw is the first time the final unseen task appears
    assert used[-1] not in used[:-1]


def test_paired_t_test_matches_scipy():
    from scipy import stats

    rng = np.random.default_rng(4)
    for shift in (0.0, 0.3, -0.2):
        diff = rng.normal(loc=shift, size=40)
        t, p = P.paired_t_test(jnp.asarray(diff, jnp.float32))
        ref = stats.ttest_rel(diff, np.zeros_like(diff), alternative="greater")
        assert float(t) == pytest.approx(ref.statistic, rel=1e-4)
        assert float(p) == pytest.approx(ref.pvalue, rel=1e-3, abs=1e-6)


def test_pg_hessian_is_psd_and_block_structured():
    rng = np.random.default_rng(5)
    feats = jnp.asarray(rng.normal(size=(6, 10, 4)), jnp.float32)
    rets = jnp.asarray(-np.abs(rng.normal(size=6)), jnp.float32)
    g = np.asarray(P.policy_gradient_hessian(feats, rets, 2), np.float64)
    assert np.all(np.linalg.eigvalsh(g) > -1e-5)
    f, w = np.asarray(feats, np.float64), np.abs(np.asarray(rets, np.float64))
    m = np.einsum("n,nth,ntg->hg", w, f, f) / 6
    ref = np.kron(m, np.eye(2))
    np.testing.assert_allclose(g, ref / np.mean(np.diag(ref)), rtol=1e-4, atol=1e-5)


def test_positive_transfer_at_ci_size():
    # The seed's comparison at CI size on the unicycle: PG-ELLA's reconstructed policies
    # (which, as Algorithm 1 prescribes, also got a base-learner pass on every revisit)
    # start above the PG policies, significantly in a paired test across robots.
    from jaxmdrl.commands.pgella import ci_experiment

    res, summary = ci_experiment(jax.random.key(0))
    assert summary["p_values"]["0"] < 0.05 and summary["p_values"]["20"] < 0.05
    curve_pg, curve_ella = np.asarray(summary["pg_curve"]), np.asarray(summary["pgella_curve"])
    assert np.all(curve_ella >= curve_pg) and summary["never_below"]
    assert summary["reconstruction_error"] < 0.05
    # a robot never seen before starts far better from the basis than from theta0
    assert summary["jumpstart_new_task"] > 0.1
    assert os.environ.get("JAXMDRL_SMALL") == "1"
