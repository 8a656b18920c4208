"""Fixed-capacity MAP-Elites archives: a grid (arithmetic indexing) and a CVT (centroids
computed once, nearest centroid by one fused distance reduction).

Glossary: B batch, D genotype dims, E descriptor dims, C cells.

An archive holds ``C`` cells whatever it contains: ``genotypes [C, D]``, ``fitness [C]``
(``-inf`` in an empty cell) and ``descriptors [C, E]`` (the descriptor of the elite).
Insertion keeps, per cell, the best candidate of the batch if it beats the elite
(Mouret & Clune 2015, "Illuminating search spaces by mapping elites", Alg. 1); a
rejected or invalid candidate gets the out-of-range index ``C`` so that the scatter
drops it (the QDax repertoire's trick), and nothing ever changes shape.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl.utils import check, dataclass, full_precision, static_field


@dataclass
class GridTessellation:
    """A regular grid over the box ``[low, high]`` of descriptor space (E dims).

    ``shape[e]`` bins along descriptor ``e``; cell ids are row-major (C-order) over
    ``shape``. Descriptors outside the box fall into the edge cells (as pyribs'
    ``GridArchive`` does). Cell index: ``q_e = floor((d_e - low_e) / (high_e - low_e) *
    shape_e)``, clipped to ``[0, shape_e - 1]``, then ``sum_e q_e * stride_e`` -- no
    search.
    """

    shape: tuple = static_field()
    low: tuple = static_field()
    high: tuple = static_field()

    @property
    def num_cells(self) -> int:
        return int(math.prod(self.shape))

    @property
    def num_descriptors(self) -> int:
        return len(self.shape)

    def index(self, descriptors: jax.Array) -> jax.Array:
        """Cell ids ``[B] int32`` of ``descriptors [B, E]``."""
        low = jnp.asarray(self.low, descriptors.dtype)
        high = jnp.asarray(self.high, descriptors.dtype)
        shape = jnp.asarray(self.shape, jnp.int32)
        scaled = (descriptors - low) / (high - low) * jnp.asarray(self.shape, descriptors.dtype)
        q = jnp.clip(jnp.floor(scaled).astype(jnp.int32), 0, shape - 1)
        return jnp.sum(q * jnp.asarray(self._strides()), axis=-1)

    def centers(self, dtype=jnp.float32) -> jax.Array:
        """Cell centres ``[C, E]`` (in cell-id order)."""
        axes = [
            lo + (hi - lo) * (np.arange(n) + 0.5) / n
            for n, lo, hi in zip(self.shape, self.low, self.high)
        ]
        mesh = np.meshgrid(*axes, indexing="ij")
        return jnp.asarray(np.stack([m.ravel() for m in mesh], axis=-1), dtype)

    def _strides(self) -> np.ndarray:
        """Row-major strides of the cell id over ``shape``."""
        return np.cumprod((1,) + tuple(self.shape[:0:-1]))[::-1].astype(np.int32)

    def cell_centers(self, cells: jax.Array, dtype=jnp.float32) -> jax.Array:
        """Centres ``[B, E]`` of the cells ``cells [B]`` (ids are unravelled, no table)."""
        q = (cells[..., None] // jnp.asarray(self._strides())) % jnp.asarray(self.shape, jnp.int32)
        low = jnp.asarray(self.low, dtype)
        width = (jnp.asarray(self.high, dtype) - low) / jnp.asarray(self.shape, dtype)
        return low + (q.astype(dtype) + 0.5) * width


@dataclass
class CVTTessellation:
    """A centroidal Voronoi tessellation: ``centroids [C, E]``, nearest centroid wins.

    Vassiliades, Chatzilygeroudis & Mouret 2018, "Using centroidal Voronoi tessellations
    to scale up the MAP-Elites algorithm". The nearest centroid is found with one fused
    reduction, ``argmin_c (|c|^2 - 2 d.c)`` (a matrix product), in row blocks of
    ``block`` descriptors so memory stays ``O(block * C)``.
    """

    centroids: jax.Array
    block: int = static_field(default=4096)

    @property
    def num_cells(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def num_descriptors(self) -> int:
        return int(self.centroids.shape[1])

    @full_precision  # TensorFloat-32 distances put 0.4 % of samples in a farther cell (H100)
    def index(self, descriptors: jax.Array) -> jax.Array:
        """Cell ids ``[B] int32`` of ``descriptors [B, E]``: the nearest centroid."""
        c = self.centroids.astype(descriptors.dtype)
        c2 = jnp.sum(c * c, axis=-1)

        def nearest(d):
            return jnp.argmin(c2[None, :] - 2.0 * d @ c.T, axis=-1).astype(jnp.int32)

        b = descriptors.shape[0]
        if b <= self.block:
            return nearest(descriptors)
        pad = (-b) % self.block
        padded = jnp.concatenate([descriptors, jnp.zeros((pad,) + descriptors.shape[1:],
                                                         descriptors.dtype)])
        out = jax.lax.map(nearest, padded.reshape(-1, self.block, descriptors.shape[-1]))
        return out.reshape(-1)[:b]

    def centers(self, dtype=jnp.float32) -> jax.Array:
        return self.centroids.astype(dtype)

    def cell_centers(self, cells: jax.Array, dtype=jnp.float32) -> jax.Array:
        """Centroids ``[B, E]`` of the cells ``cells [B]``."""
        return self.centroids.astype(dtype)[cells]


def grid_tessellation(shape, low, high) -> GridTessellation:
    """A grid with ``shape[e]`` bins over ``[low[e], high[e]]`` (scalars broadcast)."""
    shape = tuple(int(s) for s in np.atleast_1d(shape))
    low = tuple(float(x) for x in np.broadcast_to(np.asarray(low, float), (len(shape),)))
    high = tuple(float(x) for x in np.broadcast_to(np.asarray(high, float), (len(shape),)))
    check(all(s >= 1 for s in shape), f"grid shape must be positive, got {shape}")
    check(all(h > lo for lo, h in zip(low, high)), f"grid needs high > low, got {low}, {high}")
    return GridTessellation(shape=shape, low=low, high=high)


def cvt_tessellation(key: jax.Array, num_cells: int, low, high, num_descriptors: int,
                     num_samples: int = 25_000, iterations: int = 30,
                     block: int = 4096) -> CVTTessellation:
    """Centroids ``[C, E]`` by Lloyd's k-means on ``num_samples`` uniform samples of the box.

    Computed once (jitted; ``iterations`` Lloyd steps from ``C`` random samples), as in
    Vassiliades et al. 2018 (they use 25,000-100,000 samples).
    """
    check(num_samples >= num_cells, "cvt needs num_samples >= num_cells")
    low = jnp.broadcast_to(jnp.asarray(low, jnp.float32), (num_descriptors,))
    high = jnp.broadcast_to(jnp.asarray(high, jnp.float32), (num_descriptors,))
    centroids = _lloyd(key, low, high, num_cells, num_samples, iterations, block)
    return CVTTessellation(centroids=centroids, block=block)


def _lloyd(key, low, high, num_cells, num_samples, iterations, block):
    @jax.jit
    def run(key, low, high):
        e = low.shape[0]
        x = jax.random.uniform(key, (num_samples, e), minval=low, maxval=high)
        c0 = x[:num_cells]

        def body(c, _):
            idx = CVTTessellation(centroids=c, block=block).index(x)
            s = jax.ops.segment_sum(x, idx, num_segments=num_cells)
            n = jax.ops.segment_sum(jnp.ones(num_samples), idx, num_segments=num_cells)
            return jnp.where(n[:, None] > 0, s / jnp.maximum(n, 1.0)[:, None], c), None

        c, _ = jax.lax.scan(body, c0, None, length=iterations)
        return c

    return run(key, low, high)


@dataclass
class MapElitesArchive:
    """A fixed-capacity archive of ``C`` cells.

    genotypes [C, D]; fitness [C] (``-inf`` = empty); descriptors [C, E];
    tessellation: a :class:`GridTessellation` or :class:`CVTTessellation`.
    """

    genotypes: jax.Array
    fitness: jax.Array
    descriptors: jax.Array
    tessellation: Any

    @property
    def num_cells(self) -> int:
        return int(self.fitness.shape[0])

    @property
    def filled(self) -> jax.Array:
        """``[C] bool``: the cell holds an elite."""
        return self.fitness > -jnp.inf


def archive_init(tessellation, genotype_dim: int, dtype=jnp.float32) -> MapElitesArchive:
    """An empty archive: fitness ``-inf``, genotypes and descriptors zero."""
    c = tessellation.num_cells
    return MapElitesArchive(
        genotypes=jnp.zeros((c, genotype_dim), dtype),
        fitness=jnp.full((c,), -jnp.inf, dtype),
        descriptors=jnp.zeros((c, tessellation.num_descriptors), dtype),
        tessellation=tessellation,
    )


def eligible(fitness: jax.Array, descriptors: jax.Array, valid: jax.Array | None) -> jax.Array:
    """``[B] bool``: valid (None = all) with finite fitness and descriptors -- the
    candidates :func:`archive_insert` may insert."""
    ok = jnp.isfinite(fitness) & jnp.all(jnp.isfinite(descriptors), axis=-1)
    return ok if valid is None else ok & valid.astype(bool)


@functools.partial(jax.jit, static_argnames=("epsilon",))
def archive_insert(archive: MapElitesArchive, genotypes: jax.Array, fitness: jax.Array,
                   descriptors: jax.Array, valid: jax.Array | None = None,
                   epsilon: float | None = None):
    """Insert a batch; returns ``(archive, inserted [B] bool)``.

    genotypes [B, D], fitness [B], descriptors [B, E], valid [B] bool (None = all).
    A candidate is eligible iff it is valid and its fitness and descriptors are finite.

    ``epsilon=None`` (MAP-Elites, Mouret & Clune 2015): an eligible candidate enters cell
    ``c`` iff it has the highest fitness among the batch's candidates for ``c`` (ties:
    lowest batch index) and it beats the elite strictly (an empty cell holds -inf).

    ``epsilon >= 0`` (the rule of Cully et al. 2015's hexapod map, ``mole_grid``: a
    newcomer replaces the elite if it is better by more than epsilon, or within epsilon of
    it and closer to the cell centre): among the elite and the batch's candidates for
    ``c``, those within ``epsilon`` of the best fitness compete, and the one whose
    descriptor lies closest to the cell centre wins (ties: the elite, then the lowest
    batch index). With a batch of one this is exactly the sequential rule; fitness may
    drift down by up to ``epsilon`` per replacement, as in the original.

    Jitted (``epsilon`` static): called eagerly it is one compiled program, not one per
    operation; inside a caller's ``jit`` nothing changes.
    """
    c = archive.num_cells
    b = fitness.shape[0]
    fitness = fitness.astype(archive.fitness.dtype)
    ok = eligible(fitness, descriptors, valid)
    cell = jnp.where(ok, archive.tessellation.index(descriptors), c)
    # best of the batch per cell (out-of-range cell c is dropped by the scatter)
    best = jnp.full((c,), -jnp.inf, fitness.dtype).at[cell].max(fitness, mode="drop")
    elite = archive.fitness.at[cell].get(mode="fill", fill_value=jnp.inf)
    if epsilon is None:
        candidate = ok & (fitness >= best.at[cell].get(mode="fill", fill_value=jnp.inf)) \
            & (fitness > elite)
    else:
        eps = jnp.asarray(epsilon, fitness.dtype)
        top = jnp.maximum(best, archive.fitness).at[cell].get(mode="fill", fill_value=jnp.inf)
        inside = jnp.minimum(cell, c - 1)
        dtype = archive.descriptors.dtype
        centre = archive.tessellation.cell_centers(inside, dtype)
        dist = jnp.linalg.norm(descriptors.astype(dtype) - centre, axis=-1)
        elite_dist = jnp.linalg.norm(archive.descriptors[inside] - centre, axis=-1)
        elite_competes = elite >= top - eps  # False for an empty cell (-inf)
        competes = ok & (fitness >= top - eps)
        nearest = jnp.full((c,), jnp.inf, dist.dtype).at[jnp.where(competes, cell, c)].min(
            dist, mode="drop")
        candidate = competes & (dist <= nearest.at[cell].get(mode="fill", fill_value=-1.0)) \
            & (~elite_competes | (dist < elite_dist))
    # ties inside the batch: the lowest batch index wins (deterministic on every device)
    rank = jnp.arange(b, dtype=jnp.int32)
    first = jnp.full((c,), b, jnp.int32).at[jnp.where(candidate, cell, c)].min(rank, mode="drop")
    inserted = candidate & (first.at[cell].get(mode="fill", fill_value=-1) == rank)
    target = jnp.where(inserted, cell, c)
    new = archive.replace(
        genotypes=archive.genotypes.at[target].set(
            genotypes.astype(archive.genotypes.dtype), mode="drop"),
        fitness=archive.fitness.at[target].set(fitness, mode="drop"),
        descriptors=archive.descriptors.at[target].set(
            descriptors.astype(archive.descriptors.dtype), mode="drop"),
    )
    return new, inserted


@jax.jit
def archive_metrics(archive: MapElitesArchive, qd_offset: float = 0.0) -> dict:
    """``coverage`` (fraction of cells filled, in [0, 1]), ``qd_score`` (sum over filled
    cells of ``fitness + qd_offset``), ``max_fitness`` (-inf when empty)."""
    filled = archive.filled
    return {
        "coverage": jnp.mean(filled.astype(jnp.float32)),
        "qd_score": jnp.sum(jnp.where(filled, archive.fitness + qd_offset, 0.0)),
        "max_fitness": jnp.max(archive.fitness),
    }
