"""Covariance functions (kernels) as immutable pytrees with log-space hyper-parameters.

A kernel is a ``flax.struct`` dataclass whose leaves are the *logarithms* of its
hyper-parameters; its class (and, for sums and products, its children) is the static
structure. So a kernel can be differentiated, vmapped (over outputs or restarts: give
its leaves a leading axis) and passed through ``jit`` like any array pytree.

Shapes: ``X1 [N, D]``, ``X2 [M, D]`` -> ``K [N, M]``; ``diag(X) [N]``.
Formulas follow Rasmussen & Williams (2006), *Gaussian Processes for Machine Learning*,
eq. 4.9 (squared exponential) and eq. 4.17 (Matérn, nu = 5/2 and 3/2), with one length-scale
per input dimension (ARD, R&W eq. 5.2).
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxmdrl.utils import dataclass, full_precision

_SQRT5 = 5.0 ** 0.5
_SQRT3 = 3.0 ** 0.5


class Kernel:
    """Base class: ``k(X1, X2) -> [N, M]``; ``k + k2`` and ``k * k2`` build sums and products."""

    def __call__(self, X1, X2):  # pragma: no cover - abstract
        raise NotImplementedError

    def diag(self, X):
        """``k(x_i, x_i)`` for each row of ``X [N, D]`` -> ``[N]``."""
        return jnp.diagonal(self(X, X))

    def __add__(self, other: Kernel) -> Sum:
        return Sum(self, other)

    def __mul__(self, other: Kernel) -> Product:
        return Product(self, other)

    def stationary_parts(self) -> list:
        """The (log_lengthscale, log_variance) pairs of the stationary parts (for penalties)."""
        return []


@full_precision
def _scaled_sqdist(log_lengthscale, X1, X2):
    """Squared distance ``sum_d ((x1_d - x2_d) / l_d)^2`` -> ``[N, M]``, exactly 0 where the
    expansion |a|^2 + |b|^2 - 2 a.b cannot tell it from 0.

    That expansion (a matrix product, fast) cancels: for equal rows it leaves a rounding
    residue of up to about D eps (|a|^2 + |b|^2), and XLA may compute it once per fusion
    that reads it, with another residue each time. Under jit of a gradient on a CPU the
    Matérn 5/2 polynomial once saw r ~ 1e-3 where exp(-sqrt5 r) saw r = 0, so k(x, x) was
    1.002 s2 and the length-scale gradient of the log likelihood -1,728 instead of 0.72
    (tests/test_gp.py). Values below ``(D + 8) eps (|a|^2 + |b|^2)`` are therefore set to 0:
    every fusion then agrees on the diagonal, and a distance that small changes a kernel
    by a relative r^2, below float32's resolution of it.
    """
    inv = jnp.exp(-log_lengthscale)
    A = X1 * inv
    B = X2 * inv
    norms = jnp.sum(A * A, -1)[:, None] + jnp.sum(B * B, -1)[None, :]
    d2 = norms - 2.0 * A @ B.T
    resolution = (A.shape[-1] + 8) * jnp.finfo(d2.dtype).eps * norms
    return jnp.where(d2 > resolution, d2, 0.0)


class _StationaryARD(Kernel):
    """What the ARD kernels share: leaves ``log_lengthscale [D]`` (log l_d, same units as
    x) and ``log_variance []`` (log s2, the signal variance, in squared output units);
    ``k(x, x) = s2``; ``create`` from length-scales and variance in natural units."""

    @classmethod
    def create(cls, dim: int, lengthscale=1.0, variance=1.0, dtype=None):
        ls = jnp.broadcast_to(jnp.asarray(lengthscale, dtype=dtype or jnp.zeros(()).dtype), (dim,))
        return cls(jnp.log(ls), jnp.log(jnp.asarray(variance, dtype=ls.dtype)))

    def diag(self, X):
        return jnp.broadcast_to(jnp.exp(self.log_variance), X.shape[:1]).astype(X.dtype)

    def stationary_parts(self) -> list:
        return [(self.log_lengthscale, self.log_variance)]

    def _distance(self, X1, X2):
        """``(r, r^2)`` of the scaled distance, ``[N, M]`` each, for the Matérn kernels.

        The double-where: r = sqrt(r2) has an infinite derivative at 0, k(r) does not.
        Until 2026-12-21 r2 went through ``lax.optimization_barrier`` so that every use
        read one copy; with XLA's optimisations off (``JAX_DISABLE_MOST_OPTIMIZATIONS=1``,
        jaxlib 0.10.2, CPU) that barrier made the value and gradient of the 1-D log
        likelihood NaN. :func:`_scaled_sqdist`'s threshold makes the copies agree instead.
        """
        r2 = _scaled_sqdist(self.log_lengthscale, X1, X2)
        pos = r2 > 0
        return jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0), r2


@dataclass
class SquaredExpARD(_StationaryARD):
    """Squared exponential with ARD: ``s2 * exp(-0.5 * sum_d ((x_d - x'_d) / l_d)^2)``.
    R&W eq. 4.9 / 5.2; leaves and ``create`` as :class:`_StationaryARD`.
    """

    log_lengthscale: jnp.ndarray
    log_variance: jnp.ndarray

    def __call__(self, X1, X2):
        d2 = _scaled_sqdist(self.log_lengthscale, X1, X2)
        return jnp.exp(self.log_variance - 0.5 * d2)


@dataclass
class Matern52ARD(_StationaryARD):
    """Matérn nu=5/2 with ARD: ``s2 * (1 + sqrt5 r + 5/3 r^2) exp(-sqrt5 r)``,
    ``r^2 = sum_d ((x_d - x'_d) / l_d)^2``. R&W eq. 4.17. Leaves as :class:`SquaredExpARD`.
    """

    log_lengthscale: jnp.ndarray
    log_variance: jnp.ndarray

    def __call__(self, X1, X2):
        r, r2 = self._distance(X1, X2)
        return jnp.exp(self.log_variance) * (1.0 + _SQRT5 * r + (5.0 / 3.0) * r2) * jnp.exp(
            -_SQRT5 * r)


@dataclass
class Matern32ARD(_StationaryARD):
    """Matérn nu=3/2 with ARD: ``s2 * (1 + sqrt3 r) exp(-sqrt3 r)``,
    ``r^2 = sum_d ((x_d - x'_d) / l_d)^2``. R&W eq. 4.17. Leaves as :class:`SquaredExpARD`.
    Once differentiable sample paths (rougher than Matérn 5/2); Limbo's ``MaternThreeHalves``.
    """

    log_lengthscale: jnp.ndarray
    log_variance: jnp.ndarray

    def __call__(self, X1, X2):
        r, _ = self._distance(X1, X2)
        return jnp.exp(self.log_variance) * (1.0 + _SQRT3 * r) * jnp.exp(-_SQRT3 * r)


@dataclass
class ConstantKernel(Kernel):
    """``k(x, x') = c`` (leaf ``log_value []``): a bias term, useful in sums."""

    log_value: jnp.ndarray

    @classmethod
    def create(cls, value=1.0, dtype=None) -> ConstantKernel:
        return cls(jnp.log(jnp.asarray(value, dtype=dtype or jnp.zeros(()).dtype)))

    def __call__(self, X1, X2):
        return jnp.full((X1.shape[0], X2.shape[0]), jnp.exp(self.log_value), dtype=X1.dtype)

    def diag(self, X):
        return jnp.full(X.shape[:1], jnp.exp(self.log_value), dtype=X.dtype)


@dataclass
class Sum(Kernel):
    """``k1 + k2``."""

    k1: Kernel
    k2: Kernel

    def __call__(self, X1, X2):
        return self.k1(X1, X2) + self.k2(X1, X2)

    def diag(self, X):
        return self.k1.diag(X) + self.k2.diag(X)

    def stationary_parts(self) -> list:
        return self.k1.stationary_parts() + self.k2.stationary_parts()


@dataclass
class Product(Kernel):
    """``k1 * k2`` (elementwise product of the two covariance matrices)."""

    k1: Kernel
    k2: Kernel

    def __call__(self, X1, X2):
        return self.k1(X1, X2) * self.k2(X1, X2)

    def diag(self, X):
        return self.k1.diag(X) * self.k2.diag(X)

    def stationary_parts(self) -> list:
        return self.k1.stationary_parts() + self.k2.stationary_parts()
