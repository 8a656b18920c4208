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

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxmdrl.qd._archive import MapElitesArchive, archive_init, archive_insert, archive_metrics
from jaxmdrl.qd._variation import (gaussian_mutation, isoline_variation, sampled_genotypes,
                                   sampled_mutation, select_uniform, uniform_genotypes)
from jaxmdrl.utils import check, dataclass, static_field

Evaluate = Callable[[jax.Array], tuple]


@dataclass
class MapElitesConfig:
    """Static configuration (changing any field recompiles).

    batch_size: B candidates per iteration. low, high: genotype bounds (children are
    clipped). variation: ``"isoline"`` (iso+line-DD, iso_sigma / line_sigma),
    ``"gaussian"`` (sigma) or ``"sampled"`` (Sferes2's ``gen::Sampled``, the operator of
    Cully et al. 2015's maps: genes take ``num_values`` evenly spaced values of
    ``[low, high]``, initial genotypes are drawn among them, and each gene of a child
    is redrawn with probability ``mutation_rate``; their hexapod: 21 values, 0.05).
    init_batches: number of uniform-random batches first.
    qd_offset: added to every filled cell's fitness in the QD score. epsilon: None for
    MAP-Elites' strict-improvement replacement, or the fitness tolerance of Cully et al.
    2015's rule (within epsilon of the best, the most central descriptor wins; see
    :func:`archive_insert`).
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
    epsilon: float | None = static_field(default=None)
    mutation_rate: float = static_field(default=0.05)
    num_values: int = static_field(default=21)

    def validate(self) -> MapElitesConfig:
        check(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        check(self.variation in ("isoline", "gaussian", "sampled"),
              f"variation must be 'isoline', 'gaussian' or 'sampled', got {self.variation!r}")
        check(0.0 < self.mutation_rate <= 1.0,
              f"mutation_rate must be in (0, 1], got {self.mutation_rate}")
        check(2 <= self.num_values <= 65536,
              f"num_values must be in [2, 65536], got {self.num_values}")
        check(self.high > self.low, f"need high > low, got {self.low}, {self.high}")
        check(self.init_batches >= 1, "init_batches must be >= 1")
        check(self.epsilon is None or self.epsilon >= 0,
              f"epsilon must be None or >= 0, got {self.epsilon}")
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

    if config.variation == "sampled":
        random = sampled_genotypes(key_init, b, d, config.num_values, config.low, config.high,
                                   dtype)
    else:
        random = uniform_genotypes(key_init, b, d, config.low, config.high, dtype)
    if config.variation == "isoline":
        parents = select_uniform(key_select, filled, (2, b))
        children = isoline_variation(key_vary, archive.genotypes[parents[0]],
                                     archive.genotypes[parents[1]], config.iso_sigma,
                                     config.line_sigma, config.low, config.high)
    elif config.variation == "sampled":
        parents = select_uniform(key_select, filled, (b,))
        children = sampled_mutation(key_vary, archive.genotypes[parents], config.mutation_rate,
                                    config.num_values, config.low, config.high)
    else:
        parents = select_uniform(key_select, filled, (b,))
        children = gaussian_mutation(key_vary, archive.genotypes[parents], config.sigma,
                                     config.low, config.high)
    # a select, not a cond: vmap over seeds turns a cond into a select anyway, and with
    # the counter-based generator both batches cost a few microseconds
    use_random = (state.iteration < config.init_batches) | ~jnp.any(filled)
    return jnp.where(use_random, random, children)


def tell(state: MapElitesState, genotypes: jax.Array, fitness: jax.Array,
         descriptors: jax.Array, valid: jax.Array | None, config: MapElitesConfig):
    """Insert the evaluated batch; returns ``(state, metrics)`` where metrics holds
    coverage, qd_score, max_fitness (after insertion) and inserted (count)."""
    archive, inserted = archive_insert(state.archive, genotypes, fitness, descriptors, valid,
                                       config.epsilon)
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


def run_chunk(key: jax.Array, state: MapElitesState, config: MapElitesConfig,
              evaluate: Evaluate, num_iterations: int):
    """``num_iterations`` (K, static) iterations as one ``lax.scan``; returns ``(state,
    metrics)`` with each metric stacked ``[K]``.

    The key is carried: iteration i uses ``sub`` of ``key, sub = split(key)`` (so a
    host loop can replay the same keys, and ``vmap`` over keys runs replicates).
    """
    return scan_steps(lambda s, k: step(s, k, config, evaluate), key, state, num_iterations)


def scan_steps(step_fn, key: jax.Array, state, num_iterations: int):
    """``num_iterations`` calls of ``step_fn(state, key) -> (state, metrics)`` as one
    ``lax.scan``, iteration i with ``sub`` of ``key, sub = split(key)``; metrics ``[K]``."""
    def body(carry, _):
        state, key = carry
        key, key_step = jax.random.split(key)
        state, metrics = step_fn(state, key_step)
        return (state, key), metrics

    (state, _), metrics = jax.lax.scan(body, (state, key), None, length=num_iterations)
    return state, metrics


def make_run_chunk(config: MapElitesConfig, evaluate: Evaluate, num_iterations: int,
                   donate: bool = True):
    """``jit(run_chunk)`` as ``fn(key, state)`` with ``config``, ``evaluate`` and K bound;
    the state is donated (updated in place) unless ``donate=False``."""
    fn = lambda key, state: run_chunk(key, state, config, evaluate, num_iterations)  # noqa
    return jax.jit(fn, donate_argnums=(1,) if donate else ())
