"""MAP-Elites as pure functions: ``init``, ``ask``, ``tell``, a ``step`` for ``lax.scan``
and ``run_chunk`` (K iterations in one compiled call).

Mouret & Clune 2015 (Alg. 1): the first ``init_batches`` batches are uniform random
genotypes; later ones are variations of elites picked uniformly among the filled cells.

Glossary: B batch, D genotype dims, E descriptor dims, C cells, K iterations per chunk.

``evaluate(genotypes [B, D]) -> (fitness [B], descriptors [B, E], valid [B] bool)`` is
any jittable function (e.g. the MJX hexapod, the planar arm); for a host-side
evaluator (native MuJoCo) use ``ask`` / ``tell`` around it, as
:func:`jaxmdrl.qd.run_map_elites` does with ``host_evaluate=True``.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from jaxmdrl.qd._archive import MapElitesArchive, archive_init, archive_insert, archive_metrics
from jaxmdrl.qd._variation import (gaussian_mutation, isoline_variation, select_uniform,
                                   uniform_genotypes)
from jaxmdrl.utils import check, dataclass, static_field

Evaluate = Callable[[jax.Array], tuple]


@dataclass
class MapElitesConfig:
    """Static configuration (changing any field recompiles).

    batch_size: B candidates per iteration. low, high: genotype bounds (children are
    clipped). variation: ``"isoline"`` (iso+line-DD, iso_sigma / line_sigma) or
    ``"gaussian"`` (sigma). init_batches: number of uniform-random batches first.
    qd_offset: added to every filled cell's fitness in the QD score.
    """

    batch_size: int = static_field(default=1024)
    low: float = static_field(default=0.0)
    high: float = static_field(default=1.0)
    variation: str = static_field(default="isoline")
    iso_sigma: float = static_field(default=0.01)
    line_sigma: float = static_field(default=0.2)
    sigma: float = static_field(default=0.05)
    init_batches: int = static_field(default=1)
    qd_offset: float = static_field(default=0.0)

    def validate(self) -> "MapElitesConfig":
        check(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        check(self.variation in ("isoline", "gaussian"),
              f"variation must be 'isoline' or 'gaussian', got {self.variation!r}")
        check(self.high > self.low, f"need high > low, got {self.low}, {self.high}")
        check(self.init_batches >= 1, "init_batches must be >= 1")
        return self


@dataclass
class MapElitesState:
    """archive; iteration (int32, batches told so far); evals (int32, candidates told)."""

    archive: MapElitesArchive
    iteration: jax.Array
    evals: jax.Array


def map_elites_init(tessellation, genotype_dim: int, dtype=jnp.float32) -> MapElitesState:
    """An empty archive over ``tessellation`` for genotypes of ``genotype_dim`` (D)."""
    return MapElitesState(archive=archive_init(tessellation, genotype_dim, dtype),
                          iteration=jnp.zeros((), jnp.int32), evals=jnp.zeros((), jnp.int32))


def ask(key: jax.Array, state: MapElitesState, config: MapElitesConfig) -> jax.Array:
    """The next batch of genotypes ``[B, D]`` (uniform while ``iteration < init_batches``
    or the archive is empty; otherwise variations of uniformly selected elites)."""
    archive = state.archive
    b, d = config.batch_size, archive.genotypes.shape[-1]
    dtype = archive.genotypes.dtype
    key_init, key_select, key_vary = jax.random.split(key, 3)
    filled = archive.filled

    def random(_):
        return uniform_genotypes(key_init, b, d, config.low, config.high, dtype)

    def vary(_):
        if config.variation == "isoline":
            parents = select_uniform(key_select, filled, (2, b))
            return isoline_variation(key_vary, archive.genotypes[parents[0]],
                                     archive.genotypes[parents[1]], config.iso_sigma,
                                     config.line_sigma, config.low, config.high)
        parents = select_uniform(key_select, filled, (b,))
        return gaussian_mutation(key_vary, archive.genotypes[parents], config.sigma,
                                 config.low, config.high)

    # a cond, not a where: only one branch runs (random numbers dominate the CPU cost)
    use_random = (state.iteration < config.init_batches) | ~jnp.any(filled)
    return jax.lax.cond(use_random, random, vary, None)


def tell(state: MapElitesState, genotypes: jax.Array, fitness: jax.Array,
         descriptors: jax.Array, valid: jax.Array | None, config: MapElitesConfig):
    """Insert the evaluated batch; returns ``(state, metrics)`` where metrics holds
    coverage, qd_score, max_fitness (after insertion) and inserted (count)."""
    archive, inserted = archive_insert(state.archive, genotypes, fitness, descriptors, valid)
    metrics = archive_metrics(archive, config.qd_offset)
    metrics["inserted"] = jnp.sum(inserted.astype(jnp.int32))
    new = MapElitesState(archive=archive, iteration=state.iteration + 1,
                         evals=state.evals + jnp.int32(genotypes.shape[0]))
    return new, metrics


def step(state: MapElitesState, key: jax.Array, config: MapElitesConfig,
         evaluate: Evaluate):
    """One iteration, ``(state, key) -> (state, metrics)``: a ``lax.scan`` body once
    ``config`` and ``evaluate`` are bound (``functools.partial``)."""
    genotypes = ask(key, state, config)
    fitness, descriptors, valid = evaluate(genotypes)
    return tell(state, genotypes, fitness, descriptors, valid, config)


def run_chunk(keys: jax.Array, state: MapElitesState, config: MapElitesConfig,
              evaluate: Evaluate):
    """K iterations as one ``lax.scan``: ``keys [K]`` (one per iteration); returns
    ``(state, metrics)`` with each metric stacked ``[K]``. Jit with ``config`` and
    ``evaluate`` static (see :func:`make_run_chunk`)."""
    return jax.lax.scan(lambda s, k: step(s, k, config, evaluate), state, keys)


def make_run_chunk(config: MapElitesConfig, evaluate: Evaluate, donate: bool = True):
    """``jit(run_chunk)`` with ``config`` and ``evaluate`` bound; the state is donated
    (updated in place) unless ``donate=False``."""
    fn = lambda keys, state: run_chunk(keys, state, config, evaluate)  # noqa: E731
    return jax.jit(fn, donate_argnums=(1,) if donate else ())
