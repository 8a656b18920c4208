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
from collections.abc import Sequence
from typing import NamedTuple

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


# ---------------------------------------------------------------------------------
# Derivative-free screening and 1-D refinement, for losses that are not smooth in the
# parameter: with many intermittent contacts (a legged robot on a floor) a small change
# of a mass or gain moves contact onsets, so the multi-step loss is piecewise with jumps,
# its JVP (exact for the current contact set) says little about a finite step, and the
# linearised screen above sees no gain even where the true value roughly halves the loss.
# ---------------------------------------------------------------------------------

MULTIPLICATIVE = ("body_mass", "actuator_gain")
SIGNED = ("actuator_bias", "gravity_offset")


def probe_grid(c: Candidate) -> np.ndarray:
    """Trial values of candidate ``c`` (sorted, nominal excluded, inside its bounds):
    factors 0.5..2 of the nominal for masses and gains, nominal +- scale x (0.1..3) for
    signed offsets, fractions 0.3..0.9 of the largest command for a saturation, and
    nominal + scale x 10^(-1.5..2) (log-spaced) for the non-negative rest."""
    if c.name in MULTIPLICATIVE:
        v = c.nominal * np.array([0.5, 0.65, 0.8, 1.25, 1.55, 2.0])
    elif c.name in SIGNED:
        f = np.array([0.1, 0.3, 1.0, 3.0])
        v = c.nominal + c.scale * np.concatenate([-f[::-1], f])
    elif c.name == "actuator_saturation":
        v = c.scale * np.array([0.3, 0.5, 0.7, 0.9])
    else:
        v = c.nominal + c.scale * np.logspace(-1.5, 2.0, 8)
    v = np.unique(np.clip(v, c.lower, c.upper))
    return v[~np.isclose(v, c.nominal)]


def _loss(sim, theta, chunks) -> float:
    return float(sum(0.5 * np.sum(np.asarray(sim.predict(theta, dev)[2], float) ** 2)
                     for _, dev in chunks))


def grid_screen(sim, theta: np.ndarray, cands: Sequence[Candidate], chunk) -> list[Screen]:
    """Each candidate alone at every value of :func:`probe_grid` on one training chunk
    (no derivative); the ratio is the best RSS over the base RSS, ``theta_init`` holds
    the best value, ``column`` the change of the residual it makes (for collinearity)."""
    _, dev = chunk
    base = np.asarray(sim.predict(theta, dev)[2], float).ravel()
    rss_base = float(base @ base)
    out = []
    for c in cands:
        best, best_r = None, None
        for v in probe_grid(c):
            th = theta.copy()
            th[c.index] = v
            r = np.asarray(sim.predict(th, dev)[2], float).ravel()
            if best is None or r @ r < best_r @ best_r:
                best, best_r = th, r
        if best is None:
            continue
        out.append(Screen(c, float(best_r @ best_r) / max(rss_base, 1e-30), best, best_r - base))
    return out


def fit_line(sim, theta_start: np.ndarray, active: Sequence[Candidate], chunks: list,
             n_eval: int = 10, polish_iters: int = 2) -> FitResult:
    """Fit the last of ``active`` (the others are kept at ``theta_start``) without
    derivatives, then polish all of them with :func:`fit`.

    The bracket is formed by the neighbours of the start value in the grid (nominal and
    :func:`probe_grid` values); the training loss is evaluated at 5 evenly spaced points
    of it, then golden-section search (Kiefer 1953) runs between the neighbours of the
    best, up to ``n_eval`` evaluations in all. The interval of the searched parameter is
    the larger of :func:`fit`'s and the profile one from a parabola through the lowest
    evaluated losses, ``sd^2 = sigma^2 / L''`` (L = 0.5 RSS), and at least +- the final
    bracket width."""
    active = tuple(active)
    c = active[-1]
    x0 = float(theta_start[c.index])
    grid = np.unique(np.concatenate([[c.nominal, x0], probe_grid(c)]))
    i = int(np.argmin(np.abs(grid - x0)))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    evals: dict[float, float] = {}

    def f(x):
        if x not in evals:
            th = theta_start.copy()
            th[c.index] = x
            evals[x] = _loss(sim, th, chunks)
        return evals[x]

    f(x0)
    # a uniform pass over the bracket first (the loss has jumps and local dips), then
    # golden section between the neighbours of the best point
    n_uni = min(5, max(n_eval // 2, 3))
    pts = np.linspace(a, b, n_uni)
    j = int(np.argmin([f(float(x)) for x in pts]))
    a, b = float(pts[max(j - 1, 0)]), float(pts[min(j + 1, n_uni - 1)])
    g = (np.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = b - g * (b - a), a + g * (b - a)
    for _ in range(2 * n_eval):  # one new evaluation per reduction after the first
        if len(evals) >= n_eval or b - a <= 1e-9 * max(abs(a), abs(b), 1e-12):
            break
        if f(x1) < f(x2):
            b, x2 = x2, x1
            x1 = b - g * (b - a)
        else:
            a, x1 = x1, x2
            x2 = a + g * (b - a)
    xbest = min(evals, key=evals.get)
    theta = theta_start.copy()
    theta[c.index] = xbest
    res = fit(sim, theta, active, chunks, max_iter=polish_iters)
    res.loss_start = evals[x0]
    # profile sd of the searched parameter: parabola through the lowest losses
    xs = np.array(sorted(evals, key=evals.get)[:5])
    ys = np.array([evals[x] for x in xs])
    n_res = sum(int(ch["mask"].sum()) for ch, _ in chunks) * sim.cfg.H * 2 * sim.m.nv
    sigma2 = 2.0 * res.loss / max(n_res - len(active), 1)
    sd_prof = 0.0
    if len(xs) >= 3 and np.ptp(xs) > 0:
        a2 = np.polyfit(xs - xs.mean(), ys, 2)[0]
        sd_prof = float(np.sqrt(sigma2 / (2.0 * a2))) if a2 > 0 else float(np.ptp(xs))
    sd_prof = max(sd_prof, (b - a) / 1.96)  # never finer than the search's final bracket
    k = len(active) - 1
    if sd_prof > res.sd[k]:
        res.sd[k] = sd_prof
        v = res.values[k]
        res.interval[k] = [max(v - 1.96 * sd_prof, c.lower), min(v + 1.96 * sd_prof, c.upper)]
    return res
