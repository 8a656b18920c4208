"""Prior mean functions of a (multi-output) GP, as pytrees.

A mean maps inputs ``X [N, D]`` to prior means ``[N, E]`` (E outputs). It has a
*fixed* part (not fitted: zero, the data mean, a user callable) and a *trainable* part
(a constant per output, or a parameterised callable ``m(x, phi)`` whose ``phi`` is fitted
together with the kernels, as GP-MI needs — Chatzilygeroudis & Mouret, ICRA 2018).

``shared`` tells the fitter whether the trainable leaves are shared by all outputs
(``ParametricMean``: one ``phi`` for all E) or have a leading ``[E]`` axis (``ConstantMean``).
Outputs are then fitted jointly (shared) or as E independent problems (per output).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxmdrl.utils import dataclass, static_field


def _as_columns(values, n: int, num_outputs: int):
    """Reshape per-point mean values (``[N]`` or ``[N, E]``) to ``[N, E]``."""
    values = jnp.asarray(values)
    if values.ndim == 1:
        values = values[:, None]
    return jnp.broadcast_to(values, (n, num_outputs))


class Mean:
    """Base class. ``fixed(X, ymean) + trainable(X, E)`` is the prior mean ``[N, E]``."""

    shared = False

    def fixed(self, X, ymean):
        """The non-fitted part ``[N, E]``; ``ymean [E]`` is the mean of the observed targets."""
        return jnp.zeros((X.shape[0], ymean.shape[0]), X.dtype)

    def trainable(self, X, num_outputs: int):
        """The fitted part ``[N, E]`` (zero for means without parameters)."""
        return jnp.zeros((X.shape[0], num_outputs), X.dtype)

    def __call__(self, X, ymean):
        return self.fixed(X, ymean) + self.trainable(X, ymean.shape[0])


@dataclass
class ZeroMean(Mean):
    """``m(x) = 0``."""


@dataclass
class DataMean(Mean):
    """``m(x) = mean of the observed targets`` (per output; Limbo's default ``mean::Data``)."""

    def fixed(self, X, ymean):
        return jnp.broadcast_to(ymean[None, :], (X.shape[0], ymean.shape[0])).astype(X.dtype)


@dataclass
class ConstantMean(Mean):
    """``m(x) = c_e``, one fitted constant per output. Leaf ``value [E]``."""

    value: jnp.ndarray

    @classmethod
    def create(cls, num_outputs: int = 1, value=0.0, dtype=None) -> ConstantMean:
        return cls(jnp.broadcast_to(jnp.asarray(value, dtype=dtype or jnp.zeros(()).dtype), (num_outputs,)))

    def trainable(self, X, num_outputs: int):
        return jnp.broadcast_to(self.value[None, :], (X.shape[0], num_outputs)).astype(X.dtype)


@dataclass
class FunctionMean(Mean):
    """``m(x) = fn(x)`` for a fixed jittable callable ``fn(x [D]) -> [E] or []``
    (an archive's fitness, a simulator's prediction). Not fitted. ``fn`` is static:
    pass the same function object to avoid recompiling.
    """

    fn: Callable = static_field()

    def fixed(self, X, ymean):
        return _as_columns(jax.vmap(self.fn)(X), X.shape[0], ymean.shape[0]).astype(X.dtype)


@dataclass
class ParametricMean(Mean):
    """``m(x) = fn(x, phi)`` with ``phi`` (any pytree) fitted jointly with the kernels of
    all outputs (GP-MI). ``fn(x [D], phi) -> [E] or []`` must be jittable and differentiable
    in ``phi``.
    """

    phi: object
    fn: Callable = static_field()

    shared = True

    def trainable(self, X, num_outputs: int):
        vals = jax.vmap(self.fn, in_axes=(0, None))(X, self.phi)
        return _as_columns(vals, X.shape[0], num_outputs).astype(X.dtype)
