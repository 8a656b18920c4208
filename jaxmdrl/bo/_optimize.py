"""Maximising an acquisition: over a finite candidate set or over a box.

Candidates (``points [M, D]``, e.g. the thousands of cells of a MAP-Elites archive): one
fused pass predicts every candidate and takes a masked argmax (empty cells masked out).
Box: ``num_samples`` uniform samples, the best ``num_starts`` refined in parallel by
projected Adam ascent on the acquisition (gradients through the GP posterior), best kept.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from jaxmdrl.gp import GPPosterior, predict
from jaxmdrl.utils import dataclass


@dataclass
class Box:
    """A box search space: ``lower [D]``, ``upper [D]`` (traced)."""

    lower: jnp.ndarray
    upper: jnp.ndarray

    @property
    def dim(self) -> int:
        return self.lower.shape[0]


@dataclass
class Candidates:
    """A finite search space: ``points [M, D]``, ``mask [M]`` (False = empty cell, never
    chosen), ``prior_mean [M]`` added to the GP mean (0 for a GP on raw targets; an
    archive's fitness for a GP on ``y - prior``: :func:`bo_tell` subtracts it from the
    measured ``y`` of the chosen candidate)."""

    points: jnp.ndarray
    mask: jnp.ndarray
    prior_mean: jnp.ndarray

    @classmethod
    def create(cls, points, mask=None, prior_mean=None) -> Candidates:
        points = jnp.asarray(points)
        M = points.shape[0]
        mask = jnp.ones(M, bool) if mask is None else jnp.asarray(mask, bool)
        prior = jnp.zeros(M, points.dtype) if prior_mean is None else jnp.asarray(
            prior_mean, points.dtype)
        return cls(points, mask, prior)

    @property
    def dim(self) -> int:
        return self.points.shape[1]


def candidate_scores(post: GPPosterior, acquisition, space: Candidates, best, t, output=0):
    """Acquisition of every candidate ``[M]`` (-inf on masked candidates), and the
    posterior mean ``[M]`` (``prior_mean`` included)."""
    mean, var = predict(post, space.points)
    mean = mean[:, output] + space.prior_mean
    acq = acquisition(mean, var[:, output], best, t, space.dim)
    return jnp.where(space.mask, acq, -jnp.inf), mean


def argmax_candidates(post: GPPosterior, acquisition, space: Candidates, best, t, output=0):
    """``(index [], value [], max_mean [])``: the best candidate by acquisition, its value,
    and the largest posterior mean over the valid candidates (for stopping rules)."""
    acq, mean = candidate_scores(post, acquisition, space, best, t, output)
    idx = jnp.argmax(acq)
    max_mean = jnp.max(jnp.where(space.mask, mean, -jnp.inf))
    return idx, acq[idx], max_mean


def argmax_box(key, post: GPPosterior, acquisition, space: Box, best, t, output=0,
               num_samples: int = 1000, num_starts: int = 8, steps: int = 30,
               learning_rate: float = 0.02):
    """``(x [D], value [], max_mean [])`` maximising ``acquisition`` over the box.

    ``num_samples`` uniform samples, the top ``num_starts`` refined by ``steps`` of Adam
    (in unit-cube coordinates, step ``learning_rate``, clipped to the box). ``max_mean``
    is the largest posterior mean seen among samples and refined points (an estimate of
    the maximum of the mean, for stopping rules).
    """
    lo, hi = space.lower, space.upper
    D = space.dim
    U = jax.random.uniform(key, (num_samples, D), lo.dtype)

    def to_x(u):
        return lo + jnp.clip(u, 0.0, 1.0) * (hi - lo)

    mean, var = predict(post, to_x(U))
    acq = acquisition(mean[:, output], var[:, output], best, t, D)
    _, top = jax.lax.top_k(acq, num_starts)
    U0 = U[top]

    def acq_one(u):
        m, v = predict(post, to_x(u)[None])
        return acquisition(m[:, output], v[:, output], best, t, D)[0]

    opt = optax.adam(learning_rate)

    def refine(u0):
        def step(carry, _):
            u, s = carry
            g = jax.grad(lambda z: -acq_one(z))(u)
            upd, s = opt.update(g, s, u)
            return (jnp.clip(optax.apply_updates(u, upd), 0.0, 1.0), s), None

        (u, _), _ = jax.lax.scan(step, (u0, opt.init(u0)), None, length=steps)
        return u

    Ur = jax.vmap(refine)(U0) if steps > 0 else U0
    Xall = to_x(jnp.concatenate([U0, Ur]))
    m_all, v_all = predict(post, Xall)
    acq_all = acquisition(m_all[:, output], v_all[:, output], best, t, D)
    i = jnp.argmax(acq_all)
    max_mean = jnp.maximum(jnp.max(mean[:, output]), jnp.max(m_all[:, output]))
    return Xall[i], acq_all[i], max_mean
