"""Exact GP regression over a fixed-capacity data set, one independent GP per output.

Rasmussen & Williams (2006), Algorithm 2.1: ``L = chol(K + s2_n I)``,
``alpha = L^T \\ (L \\ (y - m))``, mean ``m(x*) + k*^T alpha``, variance
``k(x*, x*) - v^T v`` with ``v = L \\ k*``, and
``log p(y|X) = -1/2 (y-m)^T alpha - sum_i log L_ii - n/2 log 2 pi``.

Padding: rows ``>= count`` of the data set enter the Gram matrix as identity rows and
columns with zero residual, so they add ``log 1 = 0`` to the log-determinant, zero to
the quadratic form and zero to every cross-covariance: predictions never see them.

Multi-output (E outputs): the kernel's leaves and ``log_noise`` carry a leading ``[E]``
axis and everything is vmapped over it; the factor is ``chol [E, C, C]``.

The log marginal likelihood has a hand-written reverse-mode rule
(R&W eq. 5.9: ``d/dK = 1/2 (alpha alpha^T - K^-1)``, ``d/dr = -alpha``): autodiff through
the Cholesky was the dominant cost, the rule costs one triangular inverse.

Only Cholesky and matrix products are used (see ``_linalg``): the posterior keeps the
inverse factor ``L^-1`` so that predictions and updates are matrix products.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from jaxmdrl.gp._data import GPData, data_add, data_head
from jaxmdrl.gp._kernels import Kernel
from jaxmdrl.gp._linalg import cholesky, tril_inverse
from jaxmdrl.gp._means import DataMean, Mean
from jaxmdrl.utils import dataclass, full_precision, static_field


@dataclass
class GPParams:
    """Hyper-parameters of an E-output GP (all traced, all in log space where positive).

    ``kernel``: a :class:`Kernel` whose leaves have a leading ``[E]`` axis;
    ``mean``: a :class:`Mean` (leaves ``[E, ...]`` unless ``mean.shared``);
    ``log_noise [E]``: log of the observation-noise *variance* per output.
    """

    kernel: Kernel
    mean: Mean
    log_noise: jnp.ndarray

    @property
    def num_outputs(self) -> int:
        return self.log_noise.shape[0]


def init_params(kernel: Kernel, mean: Mean | None = None, num_outputs: int = 1,
                noise=1e-2) -> GPParams:
    """GP hyper-parameters for E = ``num_outputs`` outputs from a one-output ``kernel``
    template (its leaves are broadcast to ``[E, ...]``), a ``mean`` (default
    :class:`DataMean`) and an initial noise variance (scalar or ``[E]``)."""
    mean = DataMean() if mean is None else mean
    kern = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (num_outputs,) + jnp.shape(a)), kernel)
    dtype = jax.tree_util.tree_leaves(kernel)[0].dtype if jax.tree_util.tree_leaves(kernel) \
        else jnp.zeros(()).dtype
    log_noise = jnp.log(jnp.broadcast_to(jnp.asarray(noise, dtype), (num_outputs,)))
    return GPParams(kern, mean, log_noise)


def default_jitter(dtype) -> float:
    """Diagonal jitter added to every Gram matrix: 1e-10 in float64, 1e-6 in float32."""
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-6


def _jitter(jitter, dtype) -> float:
    return default_jitter(dtype) if jitter is None else float(jitter)


def _masked_inputs(data: GPData):
    mask = data.mask
    return jnp.where(mask[:, None], data.X, 0.0), mask


def data_mean(data: GPData):
    """Mean of the valid targets per output ``[E]`` (0 when the data set is empty)."""
    mask = data.mask
    n = jnp.maximum(data.count, 1).astype(data.Y.dtype)
    return jnp.sum(jnp.where(mask[:, None], data.Y, 0.0), axis=0) / n


def _gram(kernel: Kernel, log_noise, X, mask, jitter):
    """``K + (s2_n + jitter) I`` with padded rows/columns replaced by identity ``[C, C]``."""
    C = X.shape[0]
    K = kernel(X, X) + (jnp.exp(log_noise) + jitter) * jnp.eye(C, dtype=X.dtype)
    both = mask[:, None] & mask[None, :]
    return jnp.where(both, K, jnp.eye(C, dtype=X.dtype))


def _residuals(params: GPParams, X, Y, mask, ymean):
    """``Y - m(X)``, zero on padded rows, ``[C, E]``."""
    return jnp.where(mask[:, None], Y - params.mean(X, ymean), 0.0)


def _cholesky(K):
    """Cholesky factor of ``K [C, C]``; when it fails (float32, near-singular K), retried
    with diagonal jitter ``1e-6 * mean(diag K) * 10^j``, j = 0..5, until it succeeds."""
    L = cholesky(K)
    scale = 1e-6 * jnp.mean(jnp.diagonal(K))
    eye = jnp.eye(K.shape[0], dtype=K.dtype)

    def failed(c):
        return (~jnp.all(jnp.isfinite(jnp.diagonal(c[0])))) & (c[1] < 6)

    def retry(c):
        _, j = c
        return cholesky(K + scale * (10.0 ** j) * eye), j + 1

    L, _ = jax.lax.while_loop(failed, retry, (L, jnp.asarray(0, jnp.int32)))
    return L


def _factor(K):
    """``L = chol(K)``, ``L^-1``."""
    L = _cholesky(K)
    return L, tril_inverse(L)


def _lml_value(L, Linv, r, n):
    alpha = Linv.T @ (Linv @ r)
    val = (-0.5 * jnp.dot(r, alpha) - jnp.sum(jnp.log(jnp.diagonal(L)))
           - 0.5 * n * math.log(2.0 * math.pi))
    return val, alpha


@jax.custom_vjp
@full_precision
def _lml_gram(K, r, n):
    """Log marginal likelihood from a Gram matrix ``K [C, C]`` and residual ``r [C]``."""
    L, Linv = _factor(K)
    return _lml_value(L, Linv, r, n)[0]


@full_precision
def _lml_gram_fwd(K, r, n):
    L, Linv = _factor(K)
    val, alpha = _lml_value(L, Linv, r, n)
    return val, (Linv, alpha, n)


@full_precision
def _lml_gram_bwd(res, g):
    Linv, alpha, n = res
    Kinv = Linv.T @ Linv
    dK = 0.5 * g * (jnp.outer(alpha, alpha) - Kinv)  # R&W eq. 5.9
    dK = jnp.where(jnp.isfinite(dK), dK, 0.0)
    return dK, -g * alpha, jnp.zeros_like(n)


_lml_gram.defvjp(_lml_gram_fwd, _lml_gram_bwd)


def _per_output(score_gram, params: GPParams, X, R, mask, count, jitter):
    """``score_gram(K, r, n)`` of every output ``[E]`` for residuals ``R [C, E]``."""
    n = count.astype(X.dtype)

    def one(kernel, log_noise, r):
        return score_gram(_gram(kernel, log_noise, X, mask, jitter), r, n)

    return jax.vmap(one, in_axes=(0, 0, 1))(params.kernel, params.log_noise, R)


# per-output log marginal likelihood [E]
_lml_outputs = functools.partial(_per_output, _lml_gram)


def _loo_value(Linv, r, n):
    """Leave-one-out log predictive probability (R&W eqs. 5.10-5.12) and what its
    gradient needs: ``A = K^-1``, ``alpha = A r``, ``a = diag A``. Padded rows (identity
    in K, zero residual) have ``a = 1``, ``alpha = 0`` and add nothing."""
    A = Linv.T @ Linv
    alpha = A @ r
    a = jnp.diagonal(A)
    val = jnp.sum(0.5 * jnp.log(a) - 0.5 * alpha * alpha / a) - 0.5 * n * math.log(2.0 * math.pi)
    return val, (A, alpha, a)


@jax.custom_vjp
@full_precision
def _loo_gram(K, r, n):
    """Sum over points of ``log p(y_i | X, y_-i)`` from ``K [C, C]``, ``r [C]``."""
    _, Linv = _factor(K)
    return _loo_value(Linv, r, n)[0]


@full_precision
def _loo_gram_fwd(K, r, n):
    _, Linv = _factor(K)
    val, res = _loo_value(Linv, r, n)
    return val, res + (n,)


@full_precision
def _loo_gram_bwd(res, g):
    # L = sum_i 1/2 log a_i - alpha_i^2 / (2 a_i); with dA = -A dK A, d alpha = A dr - A dK alpha:
    # dL/dK = -A diag(c) A + (A beta) alpha^T, dL/dr = -A beta, where beta = alpha / a and
    # c = 1/(2a) + alpha^2 / (2 a^2) (the matrix form of R&W eq. 5.13).
    A, alpha, a, n = res
    beta = alpha / a
    c = 0.5 / a + 0.5 * beta * beta
    Abeta = A @ beta
    dK = g * (jnp.outer(Abeta, alpha) - (A * c[None, :]) @ A)
    dK = jnp.where(jnp.isfinite(dK), dK, 0.0)
    return dK, -g * Abeta, jnp.zeros_like(n)


_loo_gram.defvjp(_loo_gram_fwd, _loo_gram_bwd)


# per-output leave-one-out log predictive probability [E]
_loo_outputs = functools.partial(_per_output, _loo_gram)


@functools.partial(jax.jit, static_argnames=("jitter",))
@full_precision
def loo_log_predictive(params: GPParams, data: GPData, jitter: float | None = None):
    """Leave-one-out cross-validation: ``sum_i log p(y_i | X, y_-i, params)`` for each
    output, ``[E]`` (R&W eqs. 5.10-5.12: ``mu_i = y_i - [K^-1 y]_i / [K^-1]_ii``,
    ``s2_i = 1 / [K^-1]_ii``, all points from one factorisation; the predictive includes
    the observation noise). Limbo's ``compute_log_loo_cv``; ``gp.fit`` maximises it with
    ``FitConfig(objective="loo")``. Differentiable in ``params`` with an analytic
    reverse-mode rule (the matrix form of R&W eq. 5.13).
    """
    jitter = _jitter(jitter, data.X.dtype)
    X, mask = _masked_inputs(data)
    R = _residuals(params, X, data.Y, mask, data_mean(data))
    return _loo_outputs(params, X, R, mask, data.count, jitter)


@functools.partial(jax.jit, static_argnames=("jitter",))
@full_precision
def log_marginal_likelihood(params: GPParams, data: GPData, jitter: float | None = None):
    """``log p(Y[:, e] | X, params)`` for each output, ``[E]`` (R&W Alg. 2.1, line 8).

    Differentiable in ``params`` with an analytic reverse-mode rule (R&W eq. 5.9).
    """
    jitter = _jitter(jitter, data.X.dtype)
    X, mask = _masked_inputs(data)
    R = _residuals(params, X, data.Y, mask, data_mean(data))
    return _lml_outputs(params, X, R, mask, data.count, jitter)


@dataclass
class GPPosterior:
    """A GP conditioned on a data set: everything a prediction needs.

    ``params``: :class:`GPParams`; ``data``: :class:`GPData` (capacity C);
    ``chol [E, C, C]``: lower Cholesky factors of ``K + (s2_n + jitter) I`` (identity on
    padding); ``chol_inv [E, C, C]``: their inverses; ``alpha [E, C]``: ``K^-1 (y - m)``; ``ymean [E]``: data mean of the targets;
    ``jitter``: static diagonal jitter.
    """

    params: GPParams
    data: GPData
    chol: jnp.ndarray
    chol_inv: jnp.ndarray
    alpha: jnp.ndarray
    ymean: jnp.ndarray
    jitter: float = static_field()


@functools.partial(jax.jit, static_argnames=("jitter",))
@full_precision
def condition(params: GPParams, data: GPData, jitter: float | None = None) -> GPPosterior:
    """Condition the GP on ``data`` (a full refit of the factor, O(C^3) per output)."""
    jitter = _jitter(jitter, data.X.dtype)
    X, mask = _masked_inputs(data)
    ymean = data_mean(data)
    R = _residuals(params, X, data.Y, mask, ymean)
    K = jax.vmap(_gram, in_axes=(0, 0, None, None, None))(
        params.kernel, params.log_noise, X, mask, jitter)
    L, Linv = jax.vmap(_factor)(K)
    alpha = _alpha(Linv, R)
    return GPPosterior(params, data, L, Linv, alpha, ymean, jitter)


def _alpha(Linv, R):
    """``K^-1 r`` per output from ``Linv [E, C, C]`` and ``R [C, E]`` -> ``[E, C]``."""
    return jax.vmap(lambda li, r: li.T @ (li @ r), in_axes=(0, 1))(Linv, R)


def _refresh_alpha(post: GPPosterior, data: GPData, chol, chol_inv) -> GPPosterior:
    X, mask = _masked_inputs(data)
    ymean = data_mean(data)
    R = _residuals(post.params, X, data.Y, mask, ymean)
    return GPPosterior(post.params, data, chol, chol_inv, _alpha(chol_inv, R), ymean,
                       post.jitter)


@jax.jit
@full_precision
def append(post: GPPosterior, x, y) -> GPPosterior:
    """Add one observation ``x [D]``, ``y [E]`` and update the factor in O(C^2) per output
    (one new row of the Cholesky factor: ``l = L \\ k(X, x)``, ``d = sqrt(k(x,x) + s2_n - l.l)``).
    Equal to :func:`condition` on the enlarged data set. Dropped when the data set is full.
    """
    data = post.data
    n = data.count
    x = jnp.asarray(x, data.X.dtype)
    X, mask = _masked_inputs(data)

    def new_factor(kernel, log_noise, L, Linv):
        k = jnp.where(mask, kernel(X, x[None])[:, 0], 0.0)
        kss = kernel.diag(x[None])[0] + jnp.exp(log_noise) + post.jitter
        l = Linv @ k  # L^-1 k (zero beyond row n: L is the identity there)
        d = jnp.sqrt(jnp.maximum(kss - jnp.dot(l, l), post.jitter))
        L = L.at[n].set(l.at[n].set(d, mode="drop"), mode="drop")
        # row n of the new inverse: [-(l^T L^-1) / d, 1 / d, 0 ...]
        row = (-(l @ Linv) / d).at[n].set(1.0 / d, mode="drop")
        Linv = Linv.at[n].set(row, mode="drop")
        return L, Linv

    chol, chol_inv = jax.vmap(new_factor)(post.params.kernel, post.params.log_noise,
                                          post.chol, post.chol_inv)
    return _refresh_alpha(post, data_add(data, x, y), chol, chol_inv)


@jax.jit
def append_batch(post: GPPosterior, X, Y, valid=None) -> GPPosterior:
    """Add ``X [B, D]``, ``Y [B, E]`` one row at a time with :func:`append` (``valid [B]``
    masks rows out). O(B C^2) per output."""
    valid = jnp.ones(X.shape[0], bool) if valid is None else jnp.asarray(valid, bool)

    def body(p, xyv):
        x, y, v = xyv
        p_new = append(p, x, y)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(v, a, b), p_new, p), None

    Y = jnp.asarray(Y, post.data.Y.dtype).reshape(X.shape[0], post.data.Y.shape[1])
    post, _ = jax.lax.scan(body, post, (jnp.asarray(X, post.data.X.dtype), Y, valid))
    return post


@functools.partial(jax.jit, static_argnames=("full_cov", "include_noise"))
@full_precision
def predict(post: GPPosterior, Xs, full_cov: bool = False, include_noise: bool = False):
    """Posterior of the latent function at ``Xs [M, D]``.

    Returns ``(mean [M, E], var [M, E])``, or ``(mean [M, E], cov [E, M, M])`` when
    ``full_cov``. ``include_noise`` adds the observation-noise variance (predictive of y).
    Differentiable in ``Xs`` (``jax.grad`` of mean and variance w.r.t. inputs).
    """
    Xs = jnp.asarray(Xs, post.data.X.dtype)
    X, mask = _masked_inputs(post.data)
    mean0 = post.params.mean(Xs, post.ymean)  # [M, E]

    def one(kernel, log_noise, Linv, alpha):
        Ks = jnp.where(mask[None, :], kernel(Xs, X), 0.0)  # [M, C]
        mu = Ks @ alpha
        V = Linv @ Ks.T  # L^-1 k*, [C, M]
        noise = jnp.exp(log_noise) if include_noise else 0.0
        if full_cov:
            cov = kernel(Xs, Xs) - V.T @ V
            return mu, cov + noise * jnp.eye(Xs.shape[0], dtype=Xs.dtype)
        var = kernel.diag(Xs) - jnp.sum(V * V, axis=0)
        return mu, jnp.maximum(var, 0.0) + noise

    mu, second = jax.vmap(one)(post.params.kernel, post.params.log_noise, post.chol_inv,
                               post.alpha)
    mean = mean0 + mu.T
    if full_cov:
        return mean, second
    return mean, second.T


@jax.jit
@full_precision
def predict_mean(post: GPPosterior, Xs):
    """Posterior mean only ``[M, E]`` (no triangular solve: O(M C) per output)."""
    Xs = jnp.asarray(Xs, post.data.X.dtype)
    X, mask = _masked_inputs(post.data)

    def one(kernel, alpha):
        return jnp.where(mask[None, :], kernel(Xs, X), 0.0) @ alpha

    mu = jax.vmap(one)(post.params.kernel, post.alpha)
    return post.params.mean(Xs, post.ymean) + mu.T


def predict_one(post: GPPosterior, x, include_noise: bool = False):
    """Posterior at one input ``x [D]`` -> ``(mean [E], var [E])``; handy under ``jax.grad``."""
    m, v = predict(post, jnp.asarray(x)[None], include_noise=include_noise)
    return m[0], v[0]


@jax.jit
@full_precision
def posterior_log_marginal_likelihood(post: GPPosterior):
    """``[E]`` log marginal likelihood from the stored factor (no refactorisation)."""
    X, mask = _masked_inputs(post.data)
    R = _residuals(post.params, X, post.data.Y, mask, post.ymean)
    n = post.data.count.astype(X.dtype)
    quad = jnp.sum(R.T * post.alpha, axis=1)
    logdet = jnp.sum(jnp.log(jnp.diagonal(post.chol, axis1=1, axis2=2)), axis=1)
    return -0.5 * quad - logdet - 0.5 * n * math.log(2.0 * math.pi)


def posterior_head(post: GPPosterior, rows: int) -> GPPosterior:
    """The posterior on the first ``rows`` data rows only (static; ``rows`` >= the data
    count, ``>= capacity``: unchanged). The Cholesky factor is the identity on padding,
    so the leading blocks of the factor, its inverse and ``alpha`` are the posterior of
    the valid rows: predictions are unchanged (to rounding) while a query costs
    O(rows^2) instead of O(C^2)."""
    if rows >= post.data.capacity:
        return post
    return post.replace(data=data_head(post.data, rows), chol=post.chol[:, :rows, :rows],
                        chol_inv=post.chol_inv[:, :rows, :rows], alpha=post.alpha[:, :rows])
