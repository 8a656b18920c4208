"""A fixed-capacity GP data set: preallocated arrays and a count.

Adding a point or a batch writes into preallocated rows, so no shape ever changes and
nothing recompiles as data arrive. Rows ``>= count`` are padding: every GP function
masks them out, so their content never changes a prediction. Points that do not fit
(capacity reached) are dropped, never wrapped around (QDax-style out-of-range scatter).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxmdrl.utils import check, dataclass


@dataclass
class GPData:
    """``X [C, D]`` inputs, ``Y [C, E]`` targets, ``count []`` int32 rows in use (C = capacity)."""

    X: jnp.ndarray
    Y: jnp.ndarray
    count: jnp.ndarray

    @property
    def capacity(self) -> int:
        return self.X.shape[0]

    @property
    def mask(self):
        """``[C]`` bool, True for rows in use."""
        return jnp.arange(self.X.shape[0]) < self.count


def data_init(capacity: int, dim: int, num_outputs: int = 1, dtype=None) -> GPData:
    """An empty data set with room for ``capacity`` points of ``dim`` inputs and E outputs."""
    dtype = dtype or jnp.zeros(()).dtype
    return GPData(jnp.zeros((capacity, dim), dtype), jnp.zeros((capacity, num_outputs), dtype),
                  jnp.zeros((), jnp.int32))


def data_from_arrays(X, Y, capacity: int | None = None) -> GPData:
    """A data set holding ``X [N, D]``, ``Y [N, E]`` (or ``[N]``) with room for ``capacity``."""
    X = jnp.asarray(X)
    Y = jnp.asarray(Y, X.dtype)
    if Y.ndim == 1:
        Y = Y[:, None]
    check(X.ndim == 2 and Y.ndim == 2, f"X must be [N, D] and Y [N, E] or [N]; got X "
                                       f"{tuple(X.shape)}, Y {tuple(Y.shape)}")
    n = X.shape[0]
    check(Y.shape[0] == n, f"X has {n} points but Y has {Y.shape[0]} rows")
    capacity = n if capacity is None else capacity
    check(capacity >= n, f"capacity {capacity} < number of points {n}")
    data = data_init(capacity, X.shape[1], Y.shape[1], X.dtype)
    return data_add_batch(data, X, Y)


@jax.jit
def data_add(data: GPData, x, y) -> GPData:
    """Append one point ``x [D]``, ``y [E]`` (or scalar for E = 1); dropped when full."""
    C = data.X.shape[0]
    y = jnp.broadcast_to(jnp.asarray(y, data.Y.dtype), data.Y.shape[1:])
    idx = jnp.where(data.count < C, data.count, C)  # C = out of range -> dropped
    X = data.X.at[idx].set(jnp.asarray(x, data.X.dtype), mode="drop")
    Y = data.Y.at[idx].set(y, mode="drop")
    return GPData(X, Y, jnp.minimum(data.count + 1, C).astype(jnp.int32))


@jax.jit
def data_add_batch(data: GPData, X, Y, valid=None) -> GPData:
    """Append ``X [B, D]``, ``Y [B, E]``; rows with ``valid [B]`` False are skipped; rows
    that do not fit are dropped."""
    C = data.X.shape[0]
    X = jnp.asarray(X, data.X.dtype)
    Y = jnp.asarray(Y, data.Y.dtype).reshape(X.shape[0], data.Y.shape[1])
    valid = jnp.ones(X.shape[0], bool) if valid is None else jnp.asarray(valid, bool)
    pos = data.count + jnp.cumsum(valid) - 1
    idx = jnp.where(valid & (pos < C), pos, C)
    newX = data.X.at[idx].set(X, mode="drop")
    newY = data.Y.at[idx].set(Y, mode="drop")
    count = jnp.minimum(data.count + jnp.sum(valid), C).astype(jnp.int32)
    return GPData(newX, newY, count)


def data_head(data: GPData, rows: int) -> GPData:
    """The first ``rows`` rows of ``data`` as a data set of capacity ``rows`` (static;
    ``rows >= capacity``: unchanged). Rows past the count are padding, so with
    ``rows >= count`` it is the same data set in smaller arrays (cheaper fits)."""
    if rows >= data.capacity:
        return data
    return GPData(data.X[:rows], data.Y[:rows], jnp.minimum(data.count, rows).astype(data.count.dtype))
