"""Fitting candidate effects by gradient descent through MJX, with uncertainty.

The loss is the multi-step replay error ``0.5 * sum r^2`` over training segments (see
:mod:`._sim`). The derivative is forward-mode through MJX (one JVP per active
parameter: ``J`` columns), and the descent is an optax transformation that
preconditions the gradient ``g = J^T r`` with the Gauss-Newton matrix
``A = J^T J`` (Levenberg-Marquardt damping ``lam diag(A)``; Marquardt 1963), followed
by a projection onto the parameter's bounds; ``lam`` adapts to accepted and rejected
steps.

Uncertainty (Laplace / Gauss-Newton): at the optimum the covariance of the parameters
is ``sigma^2 A^-1`` with ``sigma^2 = RSS / (n - k)``; since residuals of one trajectory
are correlated (overlapping segments, propagated noise) it is combined with the
cluster-robust sandwich ``A^-1 (sum_n g_n g_n^T) A^-1`` (clusters = trajectories) and
the larger variance is kept. Intervals are value +- 1.96 sd, clipped to the bounds.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import numpy as np
import optax

from jaxmdrl.discrepancy._effects import Candidate


class GaussNewtonState(NamedTuple):
    lam: float


def scale_by_gauss_newton() -> optax.GradientTransformationExtraArgs:
    """optax transformation: ``g -> -(A + lam diag A + tiny)^-1 g`` (extra args ``jtj``, ``lam``)."""

    def init(params):
        del params
        return GaussNewtonState(lam=1e-3)

    def update(updates, state, params=None, *, jtj, lam):
        del params
        A = np.asarray(jtj, float)
        reg = lam * np.diag(np.diag(A)) + 1e-12 * np.eye(len(A)) * max(np.trace(A), 1e-12)
        step = -np.linalg.solve(A + reg, np.asarray(updates, float))
        return step, GaussNewtonState(lam=lam)

    return optax.GradientTransformationExtraArgs(init, update)


@dataclasses.dataclass
class FitResult:
    theta: np.ndarray          # [P] full parameter vector at the optimum
    active: tuple[Candidate, ...]
    values: np.ndarray         # [K]
    sd: np.ndarray             # [K]
    interval: np.ndarray       # [K, 2]
    loss: float                # training 0.5 sum r^2
    loss_start: float
    iterations: int
    corr: np.ndarray           # [K, K] parameter correlation
    at_bound: list[bool]


def _accumulate(sim, theta, tangents, chunks, with_jac=True):
    """Sum over chunks: loss, g [K], A [K,K], per-trajectory g_n, n residuals."""
    K = len(tangents)
    loss = 0.0
    g = np.zeros(K)
    A = np.zeros((K, K))
    gn: dict[int, np.ndarray] = {}
    n = 0
    for ch, dev in chunks:
        if not with_jac or K == 0:
            r = np.asarray(sim.predict(theta, dev)[2], float)
            loss += 0.5 * float(np.sum(r ** 2))
            n += int(ch["mask"].sum()) * r.shape[1] * r.shape[2]
            continue
        cols = []
        r = None
        for tan in tangents:
            rr, jr = sim.jvp(theta, tan, dev)
            r = np.asarray(rr, float)
            cols.append(np.asarray(jr, float))
        loss += 0.5 * float(np.sum(r ** 2))
        n += int(ch["mask"].sum()) * r.shape[1] * r.shape[2]
        J = np.stack([c.reshape(c.shape[0], -1) for c in cols], axis=-1)  # [S, HC, K]
        rf = r.reshape(r.shape[0], -1)
        g += np.einsum("sik,si->k", J, rf)
        A += np.einsum("sik,sil->kl", J, J)
        per_seg = np.einsum("sik,si->sk", J, rf)
        for tr in np.unique(ch["_traj"]):
            sel = (ch["_traj"] == tr) & (ch["mask"] > 0)
            gn[int(tr)] = gn.get(int(tr), np.zeros(K)) + per_seg[sel].sum(0)
    return loss, g, A, gn, n


def _project(theta, active):
    th = theta.copy()
    for c in active:
        th[c.index] = np.clip(th[c.index], c.lower, c.upper)
    return th


def fit(sim, theta_start: np.ndarray, active: Sequence[Candidate], chunks: list,
        max_iter: int = 12, rtol: float = 1e-5) -> FitResult:
    """Fit the parameters of ``active`` candidates (others stay at ``theta_start``) on
    training ``chunks`` (list of (host chunk, device chunk)). Returns values and intervals."""
    active = tuple(active)
    K = len(active)
    scale = np.array([c.scale for c in active], float)
    P = len(theta_start)
    tangents = []
    for k, c in enumerate(active):
        t = np.zeros(P)
        t[c.index] = scale[k]
        tangents.append(t)
    opt = scale_by_gauss_newton()
    state = opt.init(np.zeros(K))
    theta = _project(np.asarray(theta_start, float), active)
    loss, g, A, gn, n = _accumulate(sim, theta, tangents, chunks)
    loss0 = loss
    lam = 1e-3
    it = 0
    for it in range(1, max_iter + 1):
        accepted = False
        for _ in range(6):
            step, state = opt.update(g, state, None, jtj=A, lam=lam)
            cand = theta.copy()
            for k, c in enumerate(active):
                cand[c.index] = optax.apply_updates(theta[c.index], step[k] * scale[k])
            cand = _project(cand, active)
            new_loss = _accumulate(sim, cand, tangents, chunks, with_jac=False)[0]
            if np.isfinite(new_loss) and new_loss < loss:
                accepted = True
                break
            lam *= 8.0
        if not accepted:
            break
        rel = (loss - new_loss) / max(loss, 1e-30)
        theta = cand
        lam = max(lam / 4.0, 1e-6)
        loss, g, A, gn, n = _accumulate(sim, theta, tangents, chunks)
        if rel < rtol:
            break
    # uncertainty at the optimum (in scaled units, then back to SI)
    Ainv = np.linalg.pinv(A)
    sigma2 = 2.0 * loss / max(n - K, 1)
    cov_laplace = sigma2 * Ainv
    B = sum(np.outer(v, v) for v in gn.values()) if gn else np.zeros((K, K))
    cov_sand = Ainv @ B @ Ainv
    if len(gn) >= 3:
        cov = np.where(np.diag(cov_sand)[:, None] > np.diag(cov_laplace)[:, None], cov_sand, cov_laplace)
    else:
        cov = cov_laplace * 10.0
    var = np.maximum(np.diag(cov), 0.0)
    sd = np.sqrt(var) * scale
    values = np.array([theta[c.index] for c in active])
    lo = np.array([max(v - 1.96 * s, c.lower) for v, s, c in zip(values, sd, active)])
    hi = np.array([min(v + 1.96 * s, c.upper) for v, s, c in zip(values, sd, active)])
    dinv = 1.0 / np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = cov * dinv[:, None] * dinv[None, :]
    at_bound = [bool(np.isclose(v, c.lower) or np.isclose(v, c.upper)) for v, c in zip(values, active)]
    return FitResult(theta, active, values, sd, np.stack([lo, hi], -1), loss, loss0, it, corr, at_bound)


@dataclasses.dataclass
class Screen:
    cand: Candidate
    ratio: float             # predicted RSS / base RSS after one Gauss-Newton step
    theta_init: np.ndarray   # [P] starting point for the fit
    column: np.ndarray       # flattened J column (for collinearity between candidates)


def screen(sim, theta: np.ndarray, cands: Sequence[Candidate], chunk) -> list[Screen]:
    """Linearised one-shot fit of each candidate alone on one training chunk: from a probe
    point (the current value, or the candidate's probe where its gradient vanishes), one
    Gauss-Newton step; returns the predicted residual ratio (lower is better)."""
    ch, dev = chunk
    base = np.asarray(sim.predict(theta, dev)[2], float)
    rss_base = float(np.sum(base ** 2))
    out = []
    for c in cands:
        th = theta.copy()
        th[c.index] = c.probe
        tan = np.zeros(len(theta))
        tan[c.index] = c.scale
        r, jr = sim.jvp(th, tan, dev)
        r = np.asarray(r, float).ravel()
        jr = np.asarray(jr, float).ravel()
        a, b = float(jr @ r), float(jr @ jr)
        step = -a / b if b > 0 else 0.0
        new = np.clip(c.probe + step * c.scale, c.lower, c.upper)
        st = (new - c.probe) / c.scale
        rss = float(r @ r) + 2 * a * st + b * st ** 2
        th[c.index] = new
        out.append(Screen(c, rss / max(rss_base, 1e-30), th, jr))
    return out
