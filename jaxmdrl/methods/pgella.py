"""PG-ELLA: lifelong policy-gradient learning with a shared basis (Bou Ammar et al., ICML 2014).

Task policies are theta^(t) = L s^(t) with a shared basis L (D, k) and sparse codes s^(t)
(k,). Each task enters through a second-order expansion of its objective around its
single-task policy alpha^(t) (D,) with Hessian Gamma^(t) (D, D), and Algorithm 1 of seed 001
(reference/pgella-discrepancy.md A.1-A.2) updates, on each encounter of task t:

    if task t was seen:  A -= (s s^T) kron Gamma,   b -= vec(s^T kron (alpha^T Gamma))
    s^(t) = argmin_s ||alpha - L s||^2_Gamma + mu ||s||_1          (Lasso, eq. 5)
    A += (s s^T) kron Gamma,   b += vec(s^T kron (alpha^T Gamma))
    vec(L) = (A / T + lambda I_{kD})^-1 b / T                         (eq. 6, closed form)

with T the number of distinct tasks seen, vec() column-major. The Lasso is solved by cyclic
coordinate descent in a ``lax.fori_loop``. All state is fixed-capacity (a task table of C
rows with a ``seen`` mask): meeting a new task is an index into traced arrays, so it never
recompiles.

Numerics: with the seed's lambda = 1e-8 the system A/T + lambda I is singular to float32
precision whenever fewer than k independent codes have been seen. The solve is done by an
eigendecomposition of the symmetric A that drops eigen-directions below float precision
(b lies in the range of A in exact arithmetic, so this is the lambda -> 0 limit of the same
formula, and equals it to O(lambda) in float64).

``make_experiment`` builds the seed's experiment end to end (20 robots, 20 FD iterations to
get alpha, PG-ELLA over a random schedule with repetition, 80 more FD iterations from the PG
and from the PG-ELLA policy) plus a warm start of robots never seen before from the basis,
as one pure function of a key (vmap it over trials, jit the whole).

Choices where the seed is silent or cannot be followed literally (measured in the report
of issue 7):

- Revisits. Algorithm 1 samples trajectories from alpha^(t) when a task is drawn again and
  recomputes alpha^(t) and Gamma^(t) from them: one base-learner (FD) pass. With
  ``revisit_pass=True`` (default) that is what happens, so PG-ELLA's policies have had, on
  average, ~2.6 more FD passes than the 20-iteration PG policies they are compared with
  (coupon collector over 20 tasks). ``pg_matched_curve`` is PG given the same passes; the
  seed's settings k = 8 = D (the basis spans the whole policy space) leave the basis itself
  nothing to pool, and the transfer measured against the budget-matched PG is nil.
- The learning rate. The seed's delta = 1e-6 moves theta by ~1e-5 in 100 iterations for
  returns in metres (flat curves); the FD step is 0.02 with perturbations of std 0.05, and
  sigma = 0.001 is the Gaussian policy (action) noise of every rollout.
- The continuations from the PG and the PG-ELLA policy of a robot share their random numbers
  (perturbations and action noise): a paired design that removes the FD noise common to both.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxmdrl.methods import pg as _pg
from jaxmdrl.utils import dataclass, static_field


# --------------------------------------------------------------------------------------
# Lasso (coordinate descent) and the Algorithm-1 state
# --------------------------------------------------------------------------------------

def lasso_cd(L: jax.Array, alpha: jax.Array, gamma: jax.Array, mu, n_sweeps: int = 200,
             s0: jax.Array | None = None) -> jax.Array:
    """argmin_s ||alpha - L s||^2_Gamma + mu ||s||_1 by cyclic coordinate descent.

    ``L`` (D, k), ``alpha`` (D,), ``gamma`` (D, D) PSD. With G = L^T Gamma L and
    c = L^T Gamma alpha, coordinate j solves G_jj s_j = soft(c_j - sum_{i!=j} G_ji s_i, mu/2)
    (zero where G_jj = 0). Equals scikit-learn's Lasso(alpha = mu / (2 n)) on
    X = Gamma^1/2 L, y = Gamma^1/2 alpha with n = D rows, no intercept.
    """
    G = L.T @ gamma @ L
    c = L.T @ (gamma @ alpha)
    k = L.shape[1]
    s = jnp.zeros((k,), L.dtype) if s0 is None else s0
    half_mu = 0.5 * mu
    diag = jnp.diagonal(G)

    def coord(j, s):
        r = c[j] - (G[j] @ s - diag[j] * s[j])
        soft = jnp.sign(r) * jnp.maximum(jnp.abs(r) - half_mu, 0.0)
        return s.at[j].set(jnp.where(diag[j] > 0, soft / jnp.where(diag[j] > 0, diag[j], 1.0), 0.0))

    def sweep(_, s):
        return jax.lax.fori_loop(0, k, coord, s)

    return jax.lax.fori_loop(0, n_sweeps, sweep, s)


@dataclass
class PGELLAConfig:
    """Static sizes and traced coefficients of PG-ELLA(k, lambda, mu).

    ``dim`` D policy parameters, ``k`` basis columns, ``capacity`` C task-table rows.
    ``mu`` the Lasso sparsity weight, ``lam`` the ridge on L (seed: k = 8, mu = 1e-3,
    lambda = 1e-8). ``reinit_zero_columns``: columns of L that are exactly zero are
    redrawn from N(0, 1) before encoding (the ELLA reference code does this).
    """

    dim: int = static_field(default=8)
    k: int = static_field(default=8)
    capacity: int = static_field(default=32)
    mu: float = 1e-3
    lam: float = 1e-8
    lasso_sweeps: int = static_field(default=200)
    reinit_zero_columns: bool = static_field(default=True)


@dataclass
class PGELLAState:
    """Algorithm-1 state with a fixed-capacity task table.

    ``L`` (D, k); ``A`` (kD, kD); ``b`` (kD,); ``codes`` (C, k) s^(t); ``alpha`` (C, D);
    ``hessian`` (C, D, D) Gamma^(t); ``seen`` (C,) bool; ``n_tasks`` () int, T.
    """

    L: jax.Array
    A: jax.Array
    b: jax.Array
    codes: jax.Array
    alpha: jax.Array
    hessian: jax.Array
    seen: jax.Array
    n_tasks: jax.Array


def pgella_init(key: jax.Array, cfg: PGELLAConfig, dtype=jnp.float32) -> PGELLAState:
    """T = 0, A = 0, b = 0, L = RandomMatrix (standard normal), empty task table."""
    d, k, c = cfg.dim, cfg.k, cfg.capacity
    return PGELLAState(
        L=jax.random.normal(key, (d, k), dtype),
        A=jnp.zeros((k * d, k * d), dtype), b=jnp.zeros((k * d,), dtype),
        codes=jnp.zeros((c, k), dtype), alpha=jnp.zeros((c, d), dtype),
        hessian=jnp.zeros((c, d, d), dtype), seen=jnp.zeros((c,), bool),
        n_tasks=jnp.zeros((), jnp.int32))


def task_contribution(s: jax.Array, alpha: jax.Array, gamma: jax.Array):
    """One task's terms of A and b: ((s s^T) kron Gamma (kD, kD),
    vec(Gamma alpha s^T) = s kron (Gamma alpha) (kD,))."""
    return jnp.kron(jnp.outer(s, s), gamma), jnp.kron(s, gamma @ alpha)


def solve_basis(A: jax.Array, b: jax.Array, n_tasks, lam, d: int, k: int) -> jax.Array:
    """L = mat((A/T + lambda I)^-1 b/T), column-major mat, by a truncated eigen-solve (D, k)."""
    t = jnp.maximum(n_tasks, 1).astype(A.dtype)
    w, v = jnp.linalg.eigh(0.5 * (A + A.T) / t)
    tol = jnp.finfo(A.dtype).eps * A.shape[0] * jnp.maximum(jnp.max(jnp.abs(w)), 1e-30)
    inv = jnp.where(w > tol, 1.0 / (jnp.where(w > tol, w, 1.0) + lam), 0.0)
    vec_l = v @ (inv * (v.T @ (b / t)))
    return jnp.reshape(vec_l, (k, d)).T


def pgella_observe(key: jax.Array, state: PGELLAState, cfg: PGELLAConfig, task: jax.Array,
                   alpha: jax.Array, gamma: jax.Array) -> PGELLAState:
    """One encounter of task ``task`` (int index < C) with its alpha (D,) and Gamma (D, D).

    Subtract-then-add for a task seen before, Lasso for its code, closed-form L update."""
    seen = state.seen[task]
    old_A, old_b = task_contribution(state.codes[task], state.alpha[task], state.hessian[task])
    A = state.A - jnp.where(seen, old_A, 0.0)
    b = state.b - jnp.where(seen, old_b, 0.0)
    n_tasks = state.n_tasks + jnp.where(seen, 0, 1).astype(jnp.int32)
    L = state.L
    if cfg.reinit_zero_columns:
        zero = jnp.all(L == 0.0, axis=0)
        L = jnp.where(zero[None, :], jax.random.normal(key, L.shape, L.dtype), L)
    s = lasso_cd(L, alpha, gamma, cfg.mu, cfg.lasso_sweeps)
    add_A, add_b = task_contribution(s, alpha, gamma)
    A, b = A + add_A, b + add_b
    L = solve_basis(A, b, n_tasks, cfg.lam, cfg.dim, cfg.k)
    return PGELLAState(L=L, A=A, b=b, codes=state.codes.at[task].set(s),
                       alpha=state.alpha.at[task].set(alpha),
                       hessian=state.hessian.at[task].set(gamma),
                       seen=state.seen.at[task].set(True), n_tasks=n_tasks)


def pgella_policies(state: PGELLAState) -> jax.Array:
    """theta^(t) = L s^(t) for every row of the task table: (C, D) (Algorithm 1, line 18)."""
    return state.codes @ state.L.T


def task_schedule(key: jax.Array, n_tasks: int, max_draws: int) -> tuple[jax.Array, jax.Array]:
    """Tasks drawn uniformly at random with repetition until each has been seen once.

    Returns ``order`` (max_draws + n_tasks,) int and ``valid`` (same,) bool: the random draws
    count until the draw that completes the set; a tail 0..n-1 adds (valid only for them) any
    task the random draws missed, so every task is seen whatever ``max_draws`` is.
    """
    draws = jax.random.randint(key, (max_draws,), 0, n_tasks)

    def body(seen, t):
        done_before = jnp.all(seen)
        return seen.at[t].set(True), ~done_before

    seen, valid = jax.lax.scan(body, jnp.zeros((n_tasks,), bool), draws)
    tail = jnp.arange(n_tasks)
    return jnp.concatenate([draws, tail]), jnp.concatenate([valid, ~seen])


def pgella_run(key: jax.Array, state: PGELLAState, cfg: PGELLAConfig, order: jax.Array,
               valid: jax.Array, alphas: jax.Array, hessians: jax.Array,
               refine: Callable | None = None) -> tuple[PGELLAState, jax.Array, jax.Array]:
    """Algorithm 1 over a schedule: ``order`` (M,) task ids, ``valid`` (M,) mask;
    ``alphas`` (N, D) and ``hessians`` (N, D, D) of the N <= C tasks. One ``lax.scan``.

    ``refine(key, task, alpha) -> (alpha, gamma)``, if given, is the base learner's pass on
    a task seen again (Algorithm 1 lines 8-12: trajectories from alpha^(t), then alpha^(t)
    and Gamma^(t) recomputed from them); without it a revisit re-encodes the stored alpha.
    Returns the state, the final alphas (N, D) and the revisit count per task (N,).
    """
    n = alphas.shape[0]

    def body(carry, x):
        st, al, he, visits, k = carry
        t, ok = x
        k, k_refine, k_obs = jax.random.split(k, 3)
        a, g = al[t], he[t]
        if refine is not None:
            a_new, g_new = refine(k_refine, t, a)
            revisit = st.seen[t]
            a = jnp.where(revisit, a_new, a)
            g = jnp.where(revisit, g_new, g)
        new = pgella_observe(k_obs, st, cfg, t, a, g)
        new_carry = (new, al.at[t].set(a), he.at[t].set(g),
                     visits.at[t].add(st.seen[t].astype(visits.dtype)))
        kept = jax.tree.map(lambda u, v: jnp.where(ok, u, v), new_carry, carry[:4])
        return kept + (k,), None

    init = (state, alphas, hessians, jnp.zeros((n,), jnp.int32), key)
    (state, alphas, _, visits, _), _ = jax.lax.scan(body, init, (order, valid))
    return state, alphas, visits


def policy_gradient_hessian(features: jax.Array, rets: jax.Array, n_actions: int,
                            weighted: bool = True) -> jax.Array:
    """PSD policy-gradient Hessian of a linear-Gaussian policy (reference A.2, §5.1).

    ``features`` (N, T, F) over N rollouts, ``rets`` (N,). Gamma = mean_i w_i sum_h phi phi^T
    kron I_A (theta (F, A) flattened row-major), with w_i = |R_i| (the reward-weighted PSD form)
    or 1 (the Fisher form). The 1/sigma^2 factor is a constant scale; Gamma is normalised to
    mean diagonal 1 so that mu and lambda weigh the same as with the identity.
    """
    w = jnp.abs(rets) if weighted else jnp.ones_like(rets)
    m = jnp.einsum("n,nth,ntg->hg", w, features, features) / features.shape[0]
    g = jnp.kron(m, jnp.eye(n_actions, dtype=features.dtype))
    return g / jnp.maximum(jnp.mean(jnp.diagonal(g)), 1e-30)


# --------------------------------------------------------------------------------------
# The seed's experiment
# --------------------------------------------------------------------------------------

@dataclass
class ExperimentConfig:
    """The seed's experiment (§4.1) and the warm start beyond it.

    ``n_robots`` tasks per trial (20); ``pg_iters`` FD iterations that give alpha (20);
    ``more_iters`` FD iterations after transfer (80); ``fd`` the FD settings (15 rollouts of
    the env's horizon, 50 steps); ``action_noise`` sigma of the Gaussian policy [action units]
    (seed: 0.001); ``ella`` PG-ELLA(k = 8, mu = 1e-3, lambda = 1e-8); ``hessian``
    'identity' (seed) or 'pg' (the PSD policy-gradient Hessian from ``hessian_rollouts``
    rollouts at alpha); ``max_draws`` random draws of the schedule; ``revisit_pass``: a task
    drawn again gets one base-learner (FD) pass from its alpha (Algorithm 1 line 8), else
    its stored alpha is only re-encoded; ``match_extra`` the largest number of revisits the
    budget-matched PG baseline can absorb; ``warm_iters`` FD iterations in span(L) for a new
    robot.
    """

    n_robots: int = static_field(default=20)
    pg_iters: int = static_field(default=20)
    more_iters: int = static_field(default=80)
    fd: _pg.FDConfig = _pg.FDConfig(n_rollouts=15, perturbation=0.05, step_size=0.02)
    action_noise: float = 1e-3
    ella: PGELLAConfig = PGELLAConfig(dim=8, k=8, capacity=20)
    hessian: str = static_field(default="identity")
    hessian_rollouts: int = static_field(default=15)
    max_draws: int = static_field(default=200)
    revisit_pass: bool = static_field(default=True)
    match_extra: int = static_field(default=16)
    warm_iters: int = static_field(default=5)


@dataclass
class ExperimentResult:
    """One trial. R = n_robots; curves hold the return of the policy at each iteration
    (its unperturbed reference rollout), in the env's reward units.

    ``alpha_curve`` (R, pg_iters) the first PG phase; ``pg_curve`` / ``pgella_curve``
    (R, more_iters) FD continued from alpha and from L s; ``pg_matched_curve`` (R, more_iters)
    the PG curve shifted by each robot's revisit count (PG given the same number of base-learner
    passes as PG-ELLA spent on revisits); ``revisits`` (R,); ``alpha`` / ``theta_pgella``
    (R, D); ``recon_error`` (R,) ||L s - alpha|| / ||alpha|| with the final alpha;
    ``L`` (D, k); ``codes`` (R, k); ``warm_curve`` / ``scratch_curve`` (R, warm_iters + 1)
    new robots warm-started in span(L) vs FD from theta0 (index 0: the starting policy);
    ``theta0`` (D,); ``tasks`` and ``new_tasks`` the robots' tasks.
    """

    alpha_curve: jax.Array
    pg_curve: jax.Array
    pgella_curve: jax.Array
    pg_matched_curve: jax.Array
    revisits: jax.Array
    alpha: jax.Array
    theta_pgella: jax.Array
    recon_error: jax.Array
    L: jax.Array
    codes: jax.Array
    warm_curve: jax.Array
    scratch_curve: jax.Array
    theta0: jax.Array
    tasks: Any
    new_tasks: Any


def make_experiment(sample_tasks: Callable, rollout: Callable, theta0: jax.Array,
                    cfg: ExperimentConfig, n_actions: int = 2) -> Callable:
    """Build ``experiment(key) -> ExperimentResult`` for one trial; vmap it over keys for trials.

    ``sample_tasks(key, n) -> tasks`` (a pytree with leading axis n); ``rollout(key, task,
    theta, action_noise) -> Rollout`` with ``ret`` (), ``features`` (T, F), ``noise`` (T, A).
    ``theta0`` (D,) the policy every robot starts PG from.

    New robots (step 5): the policies L s of the R known codes and of their mean are each run
    once on the new robot (R + 1 rollouts) and the best is the warm start; FD then searches
    theta = theta_start + Q z in span(L) (Q an orthonormal basis of L's columns, z (k,)).
    """
    sigma = cfg.action_noise
    n = cfg.n_robots

    def episode(task):
        def fn(key, theta):
            r = rollout(key, task, theta, sigma)
            return r.ret, _pg.linear_gaussian_score(r.features, r.noise, sigma)
        return fn

    def fd_curve(key, task, theta, n_iter):
        step = lambda k, th: _pg.fd_step(k, th, episode(task), cfg.fd)  # noqa: E731
        theta_end, info = _pg.learn(key, theta, step, n_iter)
        return theta_end, info.ret

    def hessian_at(key, task, a):
        if cfg.hessian == "identity":
            return jnp.eye(a.shape[0], dtype=a.dtype)
        rs = jax.vmap(lambda kk: rollout(kk, task, a, sigma))(
            jax.random.split(key, cfg.hessian_rollouts))
        return policy_gradient_hessian(rs.features, rs.ret, n_actions)

    def take(tree, i):
        return jax.tree.map(lambda x: x[i], tree)

    def experiment(key: jax.Array) -> ExperimentResult:
        (key_tasks, key_pg, key_hess, key_init, key_sched, key_ella, key_more,
         key_new, key_warm, key_scratch) = jax.random.split(key, 10)
        tasks = sample_tasks(key_tasks, n)
        th0 = jnp.broadcast_to(theta0, (n,) + theta0.shape)
        batch_curve = jax.vmap(fd_curve, in_axes=(0, 0, 0, None))
        # 1. single-task PG: alpha^(t) after pg_iters FD iterations (seed §4.1)
        alpha0, alpha_curve = batch_curve(jax.random.split(key_pg, n), tasks, th0, cfg.pg_iters)
        # 2. Hessians Gamma^(t) at alpha^(t)
        hess = jax.vmap(hessian_at)(jax.random.split(key_hess, n), tasks, alpha0)

        # 3. PG-ELLA over a random schedule with repetition until every task is seen
        def refine(k, t, a):
            task = take(tasks, t)
            k_fd, k_h = jax.random.split(k)
            a_new, _ = _pg.fd_step(k_fd, a, episode(task), cfg.fd)
            return a_new, hessian_at(k_h, task, a_new)

        order, valid = task_schedule(key_sched, n, cfg.max_draws)
        state = pgella_init(key_init, cfg.ella, alpha0.dtype)
        state, alpha, revisits = pgella_run(key_ella, state, cfg.ella, order, valid, alpha0,
                                            hess, refine if cfg.revisit_pass else None)
        theta_ella = pgella_policies(state)[:n]
        recon = (jnp.linalg.norm(theta_ella - alpha, axis=1)
                 / jnp.maximum(jnp.linalg.norm(alpha, axis=1), 1e-12))
        # 4. more FD iterations from the PG policy (alpha after pg_iters) and from L s, with
        #    common random numbers: robot t's two continuations share perturbations and noise
        n_more = cfg.more_iters + cfg.match_extra
        keys_more = jax.random.split(key_more, n)
        keys_twin = jax.random.clone(keys_more)     # the same keys, deliberately (paired design)
        _, curves = batch_curve(jnp.concatenate([keys_more, keys_twin]),
                                jax.tree.map(lambda x: jnp.concatenate([x, x]), tasks),
                                jnp.concatenate([alpha0, theta_ella]), n_more)
        pg_long, ella_curve = curves[:n], curves[n:, :cfg.more_iters]
        shift = (jnp.minimum(revisits, cfg.match_extra) if cfg.revisit_pass
                 else jnp.zeros_like(revisits))
        idx = shift[:, None] + jnp.arange(cfg.more_iters)[None]
        pg_matched = jnp.take_along_axis(pg_long, idx, axis=1)
        # 5. new robots: warm start in span(L) vs PG from scratch
        new_tasks = sample_tasks(key_new, n)
        L = state.L
        cand = jnp.concatenate([theta_ella, jnp.mean(state.codes[:n], 0, keepdims=True) @ L.T])
        q, _ = jnp.linalg.qr(L)

        def warm(k, task):
            k_sel, k_learn = jax.random.split(k)
            rets = jax.vmap(lambda kk, th: rollout(kk, task, th, sigma).ret)(
                jax.random.split(k_sel, cand.shape[0]), cand)
            start = cand[jnp.argmax(rets)]
            ep = episode(task)
            fn = lambda kk, z: ep(kk, start + q @ z)  # noqa: E731
            step = lambda kk, z: _pg.fd_step(kk, z, fn, cfg.fd)  # noqa: E731
            _, info = _pg.learn(k_learn, jnp.zeros((q.shape[1],), L.dtype), step, cfg.warm_iters)
            return jnp.concatenate([jnp.max(rets)[None], info.ret])

        def scratch(k, task):
            k_first, k_learn = jax.random.split(k)
            first = rollout(k_first, task, theta0, sigma).ret
            _, curve = fd_curve(k_learn, task, theta0, cfg.warm_iters)
            return jnp.concatenate([first[None], curve])

        warm_curve = jax.vmap(warm)(jax.random.split(key_warm, n), new_tasks)
        scratch_curve = jax.vmap(scratch)(jax.random.split(key_scratch, n), new_tasks)
        return ExperimentResult(
            alpha_curve=alpha_curve, pg_curve=pg_long[:, :cfg.more_iters],
            pgella_curve=ella_curve, pg_matched_curve=pg_matched, revisits=revisits,
            alpha=alpha, theta_pgella=theta_ella, recon_error=recon, L=L,
            codes=state.codes[:n], warm_curve=warm_curve, scratch_curve=scratch_curve,
            theta0=theta0, tasks=tasks, new_tasks=new_tasks)

    return experiment


def paired_t_test(diff: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One-sided paired t-test of mean(diff) > 0 over the last axis: (t statistic, p value).

    p = P(T_{n-1} >= t) from the regularised incomplete beta function (Student's t)."""
    n = diff.shape[-1]
    mean = jnp.mean(diff, axis=-1)
    sd = jnp.std(diff, axis=-1, ddof=1)
    t = mean / jnp.maximum(sd / jnp.sqrt(n), 1e-30)
    df = n - 1.0
    tail = 0.5 * jax.scipy.special.betainc(0.5 * df, 0.5, df / (df + t * t))
    return t, jnp.where(t > 0, tail, 1.0 - tail)
