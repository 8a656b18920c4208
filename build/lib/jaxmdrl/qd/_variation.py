"""Variation operators and selection for MAP-Elites.

Glossary: B batch, D genotype dims, C cells.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def uniform_genotypes(key: jax.Array, batch_size: int, genotype_dim: int, low=0.0, high=1.0,
                      dtype=jnp.float32) -> jax.Array:
    """``[B, D]`` genotypes drawn uniformly in the box ``[low, high]`` (24-bit uniforms
    from :func:`fast_bits`)."""
    u = (fast_bits(key, (batch_size, genotype_dim)) >> 8).astype(jnp.float32) * 2.0**-24
    return (low + (high - low) * u).astype(dtype)


def _triple32(x: jax.Array) -> jax.Array:
    """The 'triple32' integer hash (C. Wellons, hash-prospector; near-minimal bias)."""
    x = x ^ (x >> 17)
    x = x * jnp.uint32(0xED5AD4BB)
    x = x ^ (x >> 11)
    x = x * jnp.uint32(0xAC4C1B51)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x31848BAB)
    return x ^ (x >> 14)


def fast_bits(key: jax.Array, shape: tuple) -> jax.Array:
    """``uint32`` random words of ``shape`` from a counter-based hash keyed by ``key``.

    Two threefry words are drawn from ``key`` (which is consumed) as a seed; word ``i``
    is ``triple32(triple32(i ^ s0) + s1)``. On a CPU, XLA's threefry costs ~20 ns per
    word, which is most of a MAP-Elites iteration on a cheap task; the hash is a few
    fused integer ops per word. Its output is deterministic given ``key``, uniform and
    uncorrelated to the precision variation operators need (tests/test_qd.py checks
    moments, a chi-square and lag correlations); it is not a cryptographic generator.
    """
    seed = jax.random.bits(key, (2,), jnp.uint32)
    i = jax.lax.iota(jnp.uint32, math.prod(shape))
    return _triple32(_triple32(i ^ seed[0]) + seed[1]).reshape(shape)


def _sincos_pi(v: jax.Array):
    """(sin(pi v), cos(pi v)) for v in [-1, 1] by Taylor polynomials of the half angle
    t = pi v / 2 in [-pi/2, pi/2] (truncation error < 4e-8), then the double-angle
    formulas; XLA's CPU sin/cos with general range reduction cost ~5x more."""
    t = (0.5 * math.pi) * v
    t2 = t * t
    s = t * (1.0 + t2 * (-1 / 6 + t2 * (1 / 120 + t2 * (-1 / 5040 + t2 * (
        1 / 362880 + t2 * (-1 / 39916800))))))
    c = 1.0 + t2 * (-0.5 + t2 * (1 / 24 + t2 * (-1 / 720 + t2 * (1 / 40320 + t2 * (
        -1 / 3628800 + t2 * (1 / 479001600))))))
    return 2.0 * s * c, 1.0 - 2.0 * s * s


def normal16(key: jax.Array, shape: tuple, dtype=jnp.float32) -> jax.Array:
    """Standard normal samples of ``shape`` by Box-Muller on 16-bit uniforms.

    Each 32-bit word of :func:`fast_bits` gives two 16-bit uniforms u1, u2 and one
    normal ``sqrt(-2 ln u1) cos(2 pi u2)`` (Box & Muller 1958): one fused elementwise
    pass with no inverse error function, several times cheaper than
    ``jax.random.normal`` on a CPU. The tails stop at 4.9 sigma (u1 >= 2^-17); for
    mutation noise that is immaterial, for anything else use ``jax.random.normal``.
    """
    bits = fast_bits(key, shape)
    u1 = ((bits >> 16).astype(jnp.float32) + 0.5) * (1.0 / 65536.0)
    v2 = (bits & 0xFFFF).astype(jnp.float32) * (2.0 / 65536.0) - 1.0  # angle / pi
    _, cos = _sincos_pi(v2)
    return (jnp.sqrt(-2.0 * jnp.log(u1)) * cos).astype(dtype)


def isoline_variation(key: jax.Array, x1: jax.Array, x2: jax.Array, iso_sigma: float,
                      line_sigma: float, low=None, high=None) -> jax.Array:
    """Iso+line-DD (Vassiliades & Mouret, GECCO 2018, Eq. 1); normals from normal16.

    child = x1 + iso_sigma * N(0, I) + line_sigma * N(0, 1) * (x2 - x1), one line
    coefficient per child; x1, x2 ``[B, D]``; clipped to ``[low, high]`` when given.
    """
    key_iso, key_line = jax.random.split(key)
    iso = normal16(key_iso, x1.shape, x1.dtype)
    line = normal16(key_line, x1.shape[:-1] + (1,), x1.dtype)
    child = x1 + iso_sigma * iso + line_sigma * line * (x2 - x1)
    return _clip(child, low, high)


def gaussian_mutation(key: jax.Array, x: jax.Array, sigma: float, low=None,
                      high=None) -> jax.Array:
    """child = x + sigma * N(0, I) (normal16), ``[B, D]``, clipped to ``[low, high]``."""
    return _clip(x + sigma * normal16(key, x.shape, x.dtype), low, high)


def _grid_values(index: jax.Array, num_values: int, low, high, dtype) -> jax.Array:
    """Value ``low + index * (high - low) / (num_values - 1)`` of the grid index."""
    step = (high - low) / (num_values - 1)
    return (low + index.astype(jnp.float32) * step).astype(dtype)


def _grid_index(bits: jax.Array, num_values: int) -> jax.Array:
    """An index in ``[0, num_values)`` from the low 16 bits of ``bits`` (multiply-shift:
    each index gets ``floor`` or ``ceil`` of ``65536 / num_values`` of the 16-bit words)."""
    return ((bits & 0xFFFF) * jnp.uint32(num_values)) >> 16


def sampled_genotypes(key: jax.Array, batch_size: int, genotype_dim: int, num_values: int,
                      low=0.0, high=1.0, dtype=jnp.float32) -> jax.Array:
    """``[B, D]`` genotypes whose genes are drawn uniformly among ``num_values`` evenly
    spaced values of ``[low, high]`` (Sferes2's ``gen::Sampled`` initialisation)."""
    bits = fast_bits(key, (batch_size, genotype_dim))
    return _grid_values(_grid_index(bits, num_values), num_values, low, high, dtype)


def sampled_mutation(key: jax.Array, x: jax.Array, rate: float, num_values: int, low=0.0,
                     high=1.0) -> jax.Array:
    """Sferes2's ``gen::Sampled`` mutation, the operator of Cully et al. 2015's hexapod
    maps (21 values, rate 0.05, no crossover): each gene of ``x [B, D]`` independently,
    with probability ``rate``, takes a value drawn uniformly among the ``num_values``
    evenly spaced values of ``[low, high]`` (possibly its own); the other genes are kept
    bit for bit. One :func:`fast_bits` word per gene: the high 16 bits decide whether it
    mutates (probability ``round(rate * 65536) / 65536``), the low 16 bits pick the value.
    """
    bits = fast_bits(key, x.shape)
    threshold = jnp.uint32(min(65536, max(0, round(rate * 65536))))
    mutate = (bits >> 16) < threshold
    value = _grid_values(_grid_index(bits, num_values), num_values, low, high, x.dtype)
    return jnp.where(mutate, value, x)


def _clip(x, low, high):
    if low is None and high is None:
        return x
    return jnp.clip(x, low, high)


def select_uniform(key: jax.Array, filled: jax.Array, shape: tuple) -> jax.Array:
    """Cell ids (int32, ``shape``) drawn uniformly among the filled cells ``filled [C]``.

    Draws the rank r of a filled cell (``fast_bits mod n``; the modulo bias is below
    n / 2^32) and maps it to its id by a binary search in the running count of filled
    cells: O(C + B log C), no [B, C] intermediate. With no filled cell every draw is 0
    (the caller then ignores the parents).
    """
    count = jnp.cumsum(filled.astype(jnp.int32))
    n = count[-1]
    r = (fast_bits(key, shape) % jnp.maximum(n, 1).astype(jnp.uint32)).astype(jnp.int32)
    return jnp.searchsorted(count, r, side="right", method="compare_all"
                            if filled.shape[0] <= 256 else "scan").astype(jnp.int32)
