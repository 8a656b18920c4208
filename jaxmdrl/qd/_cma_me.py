"""CMA-ME: MAP-Elites whose candidates come from a set of CMA-ES emitters.

Fontaine, Togelius, Nikolaidis & Hoover, "Covariance Matrix Adaptation for the Rapid
Illumination of Behavior Space", GECCO 2020. Each of E emitters is a CMA-ES
(:mod:`jaxmdrl.cmaes`) that samples lam candidates per iteration; the archive is the
same fixed-capacity grid / CVT archive as MAP-Elites'. What an emitter learns from is
its candidates' effect on the archive, not their fitness:

- ``ranker="improvement"`` (the paper's improvement emitter; pyribs' ``"2imp"``):
  candidates that found an empty cell come first, ordered by fitness; then those that
  beat their cell's elite, by the gain ``f - f_elite``; then the rest, by the same
  (negative) gain; invalid candidates last.
- ``ranker="improvement_value"`` (pyribs' ``"imp"``, CMA-MAE's): by ``f - t`` alone,
  where ``t`` is the cell's threshold (below).
- ``ranker="optimizing"`` (the paper's optimizing emitter): by fitness alone.

CMA-MAE (Fontaine & Nikolaidis, "Covariance Matrix Adaptation MAP-Annealing", GECCO 2023)
is the same loop with ``learning_rate < 1`` and a finite ``threshold_min``: the emitters
see a second archive whose cells hold an acceptance threshold ``t`` (``threshold_min`` while
empty) instead of the elite's fitness; a candidate enters it when ``f > t``, and the
threshold of a cell that ``n`` candidates of the batch entered moves towards their mean,
``t <- (1 - a)^n t + (1 - (1 - a)^n) mean(f)`` (the paper's batch rule, as in pyribs).
So a cell stops attracting an emitter gradually, not at its first elite. The archive the
run returns (``state.archive``) keeps the best candidate per cell, as in CMA-ME; restarts
draw from the threshold archive, as pyribs' emitters draw from the archive they rank
against. ``learning_rate = 1`` with ``threshold_min = -inf`` is CMA-ME itself;
``CMAMEConfig.cma_mae(threshold_min)`` is the paper's CMA-MAE.

The CMA-ES update sees only these ranks (rank-based weights, the top half recombined).
An emitter restarts from a uniformly chosen elite with step size ``sigma0`` when none of
its candidates found an empty cell or beat its cell's elite as the archive stood before
the batch (``restart="no_improvement"``, the paper's rule; several candidates may beat one
elite, only the best of them is kept) or when one of CMA-ES' own stopping criteria fires
(both rules; ``"basic"``: only those).

Glossary: E emitters, L candidates per emitter (lam), B = E L batch, D genotype dims.
Everything is pure: ``cma_me_init``, ``cma_me_ask``, ``cma_me_tell``, ``cma_me_step``
(a ``lax.scan`` body) and ``cma_me_run_chunk`` (K iterations in one compiled call);
``vmap`` over keys runs replicates. A vmapped replicate is a valid run of its key, not a
bit-for-bit copy of that key run alone: after CMA-ES's first update an emitter's
covariance has many equal eigenvalues, and the batched eigendecomposition returns another,
equally valid, eigenbasis of them (measured on the arm: the same eigenvalues, eigenvectors
apart by up to 1.1), so the emitters sample other candidates of the same distribution.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxmdrl import cmaes
from jaxmdrl.qd._archive import (MapElitesArchive, archive_init, archive_insert,
                                 archive_metrics, eligible)
from jaxmdrl.qd._map_elites import scan_steps
from jaxmdrl.qd._variation import select_uniform
from jaxmdrl.utils import check, dataclass, static_field


RANKERS = ("improvement", "improvement_value", "optimizing")


@dataclass
class CMAMEConfig:
    """Static configuration (changing any field recompiles).

    num_emitters: E. emitter_batch: L, candidates per emitter per iteration (CMA-ES
    lambda). sigma0: initial / restart step size (genotype units). low,
    high: genotype box (CMA-ES' smooth bound transformation keeps candidates inside).
    ranker: ``"improvement"``, ``"improvement_value"`` or ``"optimizing"``. restart:
    ``"no_improvement"`` (the paper's) or ``"basic"`` (only CMA-ES' stopping criteria;
    pyribs' names). qd_offset: as :class:`MapElitesConfig`. learning_rate, threshold_min:
    CMA-MAE's archive learning rate ``a`` in [0, 1] and the threshold of an empty cell
    (the defaults, 1 and -inf, are CMA-ME; :meth:`cma_mae` gives the paper's CMA-MAE).
    """

    num_emitters: int = static_field(default=5)
    emitter_batch: int = static_field(default=37)
    sigma0: float = static_field(default=0.1)
    low: float = static_field(default=0.0)
    high: float = static_field(default=1.0)
    ranker: str = static_field(default="improvement")
    restart: str = static_field(default="no_improvement")
    qd_offset: float = static_field(default=0.0)
    learning_rate: float = static_field(default=1.0)
    threshold_min: float = static_field(default=-float("inf"))

    @classmethod
    def cma_mae(cls, threshold_min: float, learning_rate: float = 0.01,
                **kwargs) -> CMAMEConfig:
        """The paper's CMA-MAE: ``threshold_min`` (the lowest fitness of the domain),
        ``learning_rate`` 0.01, the single-stage improvement ranking and the basic restart
        rule; ``kwargs``: the other fields."""
        return cls(learning_rate=learning_rate, threshold_min=threshold_min,
                   ranker="improvement_value", restart="basic", **kwargs)

    @property
    def batch_size(self) -> int:
        return self.num_emitters * self.emitter_batch

    @property
    def annealing(self) -> bool:
        """CMA-MAE: a threshold archive beside the elites (``threshold_min`` finite)."""
        return self.threshold_min > -float("inf")

    def validate(self) -> CMAMEConfig:
        check(self.num_emitters >= 1, f"num_emitters must be >= 1, got {self.num_emitters}")
        check(self.emitter_batch >= 2, f"emitter_batch must be >= 2, got {self.emitter_batch}")
        check(self.sigma0 > 0, f"sigma0 must be > 0, got {self.sigma0}")
        check(self.high > self.low, f"need high > low, got {self.low}, {self.high}")
        check(self.ranker in RANKERS, f"ranker must be one of {RANKERS}, got {self.ranker!r}")
        check(0.0 <= self.learning_rate <= 1.0,
              f"learning_rate must be in [0, 1], got {self.learning_rate}")
        check(self.annealing or self.learning_rate == 1.0,
              f"learning_rate {self.learning_rate} < 1 is CMA-MAE and needs a finite "
              "threshold_min (e.g. the lowest fitness the task can give)")
        check(self.threshold_min < float("inf"), "threshold_min must be < inf")
        check(self.restart in ("no_improvement", "basic"),
              f"restart must be 'no_improvement' or 'basic', got {self.restart!r}")
        return self


def _es_config(config: CMAMEConfig, dim: int) -> cmaes.CMAESConfig:
    # The emitters' "fitness" is a rank, so the criteria that watch f values (tolfun,
    # tolfunhist, stagnation) would fire on ranks that never change; they are off. The
    # ones on the distribution itself (tolx, condition, no effect, maxiter) stay.
    # Plain (not active) CMA-ES, as in the paper and pyribs: negative weights on the worst
    # ranks push an emitter away from the candidates that merely failed to improve their
    # cells; measured on the 10-D arm (40 x 40 grid, 5 x 37 per iteration, 61,050
    # evaluations, 2 seeds) active weights gave QD scores of -73.6 / -71.1, plain ones
    # -65.3 / -62.4 (pyribs' CMA-ME: -57.9 / -59.3, with 1 % less coverage).
    return cmaes.CMAESConfig(dim=dim, popsize=config.emitter_batch, restarts="none",
                             active=False, stagnation=False, tolfun=-1.0, tolfunhist=-1.0)


@dataclass
class ThresholdArchive:
    """CMA-MAE's archive: ``cells`` (a :class:`MapElitesArchive` whose ``fitness [C]``
    holds each cell's threshold, ``threshold_min`` while empty, and whose genotypes are
    the best candidates of the batches that crossed it) and ``occupied [C]`` bool."""

    cells: MapElitesArchive
    occupied: jax.Array


@dataclass
class CMAMEState:
    """archive (the best candidate per cell); emitters (a :class:`jaxmdrl.cmaes.CMAESState`
    with leaves ``[E, ...]``); iteration, evals (int32); restarts ``[E]`` int32 (restarts
    of each emitter so far); thresholds: a :class:`ThresholdArchive` (CMA-MAE) or None."""

    archive: MapElitesArchive
    emitters: cmaes.CMAESState
    iteration: jax.Array
    evals: jax.Array
    restarts: jax.Array
    thresholds: ThresholdArchive | None = None


def _fresh_emitters(x0, config: CMAMEConfig):
    """E CMA-ES states, one per row of ``x0 [E, D]``, C = I, sigma = sigma0."""
    es = _es_config(config, x0.shape[-1])
    return jax.vmap(lambda x: cmaes.init(x, config.sigma0, es, config.low, config.high))(x0)


def cma_me_init(tessellation, x0, config: CMAMEConfig) -> CMAMEState:
    """An empty archive over ``tessellation`` and E emitters centred on ``x0 [D]``
    (inside the box)."""
    config = config.validate()
    x0 = jnp.asarray(x0)
    check(x0.ndim == 1, f"x0 must be one genotype [D], got shape {tuple(x0.shape)}")
    archive = archive_init(tessellation, x0.shape[0], x0.dtype)
    emitters = _fresh_emitters(jnp.broadcast_to(x0, (config.num_emitters,) + x0.shape), config)
    zero = jnp.zeros((), jnp.int32)
    thresholds = None
    if config.annealing:
        cells = archive.replace(fitness=jnp.full_like(archive.fitness, config.threshold_min))
        thresholds = ThresholdArchive(cells, jnp.zeros(archive.fitness.shape, bool))
    return CMAMEState(archive, emitters, zero, zero,
                      jnp.zeros((config.num_emitters,), jnp.int32), thresholds)


def cma_me_ask(key: jax.Array, state: CMAMEState, config: CMAMEConfig):
    """``(genotypes [B, D], state)``: L candidates from each emitter, emitter-major."""
    es = _es_config(config, state.archive.genotypes.shape[-1])
    keys = jax.random.split(key, config.num_emitters)
    X, emitters = jax.vmap(lambda k, s: cmaes.ask(k, s, es))(keys, state.emitters)
    return X.reshape(-1, X.shape[-1]), state.replace(emitters=emitters)


def _statuses(fitness, threshold, occupied, ok, config: CMAMEConfig):
    """pyribs' add statuses and values of candidates ``[B]`` against their cells' current
    ``threshold`` (the elite's fitness in CMA-ME) and ``occupied``: status 2 = a new cell,
    1 = beats the threshold, 0 = does not, -1 = not eligible; value ``f - t``, with ``t``
    of a new cell 0 in CMA-ME (the value is ``f``) and ``threshold_min`` in CMA-MAE."""
    t_new = config.threshold_min if config.annealing else 0.0
    t = jnp.where(occupied, threshold, config.threshold_min)
    crosses = ok & (fitness > t)
    status = jnp.where(~ok, -1, jnp.where(crosses & ~occupied, 2, jnp.where(crosses, 1, 0)))
    value = jnp.where(ok, fitness - jnp.where(occupied, threshold, t_new), -jnp.inf)
    return status, value


def _ranks(status, value, fitness, config: CMAMEConfig):
    """CMA-ES 'fitness' of each candidate ``[E, L]``: its rank, 0 = best (minimised)."""
    ok = status >= 0
    if config.ranker == "optimizing":
        stage, value = jnp.where(ok, 0, 1), jnp.where(ok, fitness, -jnp.inf)
    elif config.ranker == "improvement_value":
        stage = jnp.where(ok, 0, 1)
    else:  # two stages: new cells, then improvements, then the rest, then invalid
        stage = 2 - status
    # lexicographic: stage ascending, then value descending (the last key is the primary)
    order = jax.vmap(lambda v, s: jnp.lexsort((-v, s)))(value, stage)
    return jnp.argsort(order, axis=-1).astype(fitness.dtype)  # rank = inverse permutation


def _anneal(thresholds: ThresholdArchive, genotypes, fitness, descriptors, cell, crosses,
            config: CMAMEConfig) -> ThresholdArchive:
    """Insert the candidates that cross their cell's threshold (the best per cell keeps
    its genotype) and move each threshold by the batch rule."""
    cells = thresholds.cells
    c = cells.num_cells
    target = jnp.where(crosses, cell, c)
    n = jnp.zeros((c,), fitness.dtype).at[target].add(1.0, mode="drop")
    total = jnp.zeros((c,), fitness.dtype).at[target].add(fitness, mode="drop")
    # archive_insert with the thresholds as fitness keeps the best crossing candidate
    inserted_cells, _ = archive_insert(cells, genotypes, fitness, descriptors, crosses)
    ratio = (1.0 - jnp.asarray(config.learning_rate, fitness.dtype)) ** n
    t = jnp.where(n > 0, ratio * cells.fitness + (1.0 - ratio) * total / jnp.maximum(n, 1.0),
                  cells.fitness)
    return ThresholdArchive(inserted_cells.replace(fitness=t), thresholds.occupied | (n > 0))


def cma_me_tell(key: jax.Array, state: CMAMEState, genotypes: jax.Array, fitness: jax.Array,
                descriptors: jax.Array, valid: jax.Array | None, config: CMAMEConfig):
    """Insert the evaluated batch, update every emitter from its candidates' ranks and
    restart the emitters that are due; returns ``(state, metrics)`` (coverage, qd_score,
    max_fitness, inserted, restarts: emitters restarted this iteration)."""
    E, L = config.num_emitters, config.emitter_batch
    check((state.thresholds is not None) == config.annealing,
          "this state and config disagree on CMA-MAE's thresholds: build the state with "
          "cma_me_init(..., config) of the same config")
    archive = state.archive
    fitness = fitness.astype(archive.fitness.dtype)
    ok = eligible(fitness, descriptors, valid)
    cell = archive.tessellation.index(descriptors)
    inside = jnp.clip(cell, 0, archive.num_cells - 1)
    # CMA-ME ranks against the elites, CMA-MAE against its threshold archive
    ranked, occupied = ((archive.fitness, archive.filled) if state.thresholds is None else
                        (state.thresholds.cells.fitness, state.thresholds.occupied))
    status, value = _statuses(fitness, ranked[inside], occupied[inside], ok, config)
    new_archive, inserted = archive_insert(archive, genotypes, fitness, descriptors, ok)
    thresholds = None if state.thresholds is None else _anneal(
        state.thresholds, genotypes, fitness, descriptors, cell, status > 0, config)
    improves = (status > 0).reshape(E, L)  # a new cell or above its cell's threshold
    ranks = _ranks(status.reshape(E, L), value.reshape(E, L), fitness.reshape(E, L), config)
    es = _es_config(config, genotypes.shape[-1])
    # On a CPU, lax.map, not vmap: CMA-ES refreshes the eigendecomposition of C only every
    # few generations (a lax.cond), and under vmap that cond becomes a select that computes
    # it for every emitter every generation (100-D arm: 5x slower than pyribs). On a GPU a
    # batched eigh of all emitters costs about one, and E sequential tells would not.
    one = lambda a: cmaes.tell(a[0], a[1], es)  # noqa: E731
    if jax.default_backend() == "cpu":
        emitters = jax.lax.map(one, (state.emitters, ranks))
    else:
        emitters = jax.vmap(one)((state.emitters, ranks))
    due = emitters.stop != 0
    if config.restart == "no_improvement":
        due = due | ~jnp.any(improves, axis=1)
    pool, pool_filled = ((new_archive, new_archive.filled) if thresholds is None
                         else (thresholds.cells, thresholds.occupied))
    parents = select_uniform(key, pool_filled, (E,))
    x0 = jnp.where(jnp.any(pool_filled), pool.genotypes[parents], state.emitters.x0)
    fresh = _fresh_emitters(x0, config)
    emitters = jax.tree.map(
        lambda a, b: jnp.where(due.reshape((E,) + (1,) * (a.ndim - 1)), a, b), fresh, emitters)
    metrics = archive_metrics(new_archive, config.qd_offset)
    metrics["inserted"] = jnp.sum(inserted.astype(jnp.int32))
    metrics["restarts"] = jnp.sum(due.astype(jnp.int32))
    new = CMAMEState(new_archive, emitters, state.iteration + 1,
                     state.evals + jnp.int32(genotypes.shape[0]),
                     state.restarts + due.astype(jnp.int32), thresholds)
    return new, metrics


def cma_me_step(state: CMAMEState, key: jax.Array, config: CMAMEConfig, evaluate):
    """One iteration, ``(state, key) -> (state, metrics)``."""
    key_ask, key_tell = jax.random.split(key)
    genotypes, state = cma_me_ask(key_ask, state, config)
    fitness, descriptors, valid = evaluate(genotypes)
    return cma_me_tell(key_tell, state, genotypes, fitness, descriptors, valid, config)


@functools.partial(jax.jit, static_argnames=("config", "evaluate", "num_iterations"))
def cma_me_run_chunk(key: jax.Array, state: CMAMEState, config: CMAMEConfig, evaluate,
                     num_iterations: int):
    """``num_iterations`` (K) iterations as one ``lax.scan``; metrics stacked ``[K]``.
    Iteration i uses ``sub`` of ``key, sub = split(key)``, as :func:`run_chunk`."""
    return scan_steps(lambda s, k: cma_me_step(s, k, config, evaluate), key, state,
                      num_iterations)
