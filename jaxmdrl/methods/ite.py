"""Intelligent Trial and Error (IT&E; Cully, Clune, Tarapore & Mouret, Nature 521, 2015).

A MAP-Elites map of gaits (``jaxmdrl.qd``, built in simulation on the intact robot) is
the prior of a Bayesian optimisation on the damaged robot, M-BOA (the Nature paper's
Methods; resibots ``ITE/hexa_bomean.cpp``):

- GP over the map's behaviour descriptors (6-D duty factors): mean = the map's fitness
  at the cell, ``P(x) = map(x)``; Matérn 5/2 kernel, ``sigma^2 = 1``, ``l = 0.4``;
  observation noise variance 0.001.
- Next trial: argmax over every filled cell of UCB = ``mu(x) + kappa sigma(x)``,
  ``kappa = 0.05``.
- Stop after 20 trials, or once the best observation exceeds ``0.9 max_x mu(x)``.
- The answer is the best gait tried.

Every adaptation is one pure jittable function of a key (:func:`adapt`), so replicates
(damages x seeds) are a ``vmap``. The trial's outcome comes from an ``objective(index)``
of the map cell tried: a lookup in the damaged robot's evaluation of the whole map
(:func:`oracle_table`; the simulator is deterministic, so this is exactly what a trial
would measure), or the MJX simulation itself inside jit (:func:`mjx_objective`). With
the native MuJoCo backend, :func:`adapt_host` runs the loop on the host around jitted
BO steps.

Glossary: C cells, E descriptor dims, T trials, R replicates.
Distances are metres covered along +x in ``episode_s`` seconds; speeds are m/s.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl import bo, gp
from jaxmdrl.qd import MapElitesArchive
from jaxmdrl.utils import check, dataclass, load_npz, static_field


@dataclass
class ITEConfig:
    """M-BOA settings (Cully et al. 2015; ``hexa_bomean.cpp``).

    max_trials: trial budget (20); stop_ratio: stop when best >= ratio x max mean (0.9);
    lengthscale: Matérn 5/2 length-scale over descriptors (0.4); noise: observation
    noise variance (0.001); kappa: UCB weight of the posterior std (0.05); obs_noise:
    relative sd of multiplicative noise on each measured distance, ``y (1 + obs_noise
    N(0,1))`` (0 = the deterministic simulator; the replicates' seeds then only matter
    through it); episode_s: length of one trial [s] (speeds = distance / episode_s);
    exclude_tried: never re-try a gait (off, as in the original; see
    :class:`jaxmdrl.bo.BOConfig`).
    """

    max_trials: int = static_field(default=20)
    stop_ratio: float = static_field(default=0.9)
    lengthscale: float = static_field(default=0.4)
    noise: float = static_field(default=1e-3)
    kappa: float = static_field(default=0.05)
    obs_noise: float = static_field(default=0.0)
    episode_s: float = static_field(default=5.0)
    exclude_tried: bool = static_field(default=False)

    def validate(self) -> ITEConfig:
        """One-line :class:`~jaxmdrl.utils.UsageError` for a setting that makes no sense."""
        check(self.max_trials >= 1, f"max_trials must be >= 1, got {self.max_trials}")
        check(self.stop_ratio > 0, f"stop_ratio must be > 0 (0.9 in the paper; above 1 the "
                                   f"stop rule never fires), got {self.stop_ratio}")
        check(self.lengthscale > 0, f"lengthscale must be > 0 (0.4 in the paper), got "
                                    f"{self.lengthscale}")
        check(self.noise > 0, f"noise (a variance) must be > 0, got {self.noise}")
        check(self.kappa >= 0, f"kappa must be >= 0 (0.05 in the paper), got {self.kappa}")
        check(self.obs_noise >= 0, f"obs_noise must be >= 0, got {self.obs_noise}")
        check(self.episode_s > 0, f"episode_s must be > 0, got {self.episode_s}")
        return self


def _bo_setup(archive: MapElitesArchive, config: ITEConfig):
    """GP params (map fitness as prior mean), candidate space (filled cells), BO config."""
    config.validate()
    filled = archive.filled
    prior_table = jnp.where(filled, archive.fitness, 0.0)
    tess = archive.tessellation

    def prior(x):  # the map's fitness at the cell of descriptor x [E]
        return prior_table[tess.index(x[None])[0]]

    E = archive.descriptors.shape[-1]
    kernel = gp.Matern52ARD.create(E, lengthscale=config.lengthscale, variance=1.0,
                                   dtype=archive.descriptors.dtype)
    params = gp.init_params(kernel, gp.FunctionMean(prior), num_outputs=1, noise=config.noise)
    space = bo.Candidates.create(archive.descriptors, filled)
    bo_config = bo.BOConfig(acquisition=bo.UCB(alpha=config.kappa),
                            max_trials=config.max_trials, num_init=0,
                            stop_ratio=config.stop_ratio, hp_period=0,
                            exclude_tried=config.exclude_tried)
    return params, space, bo_config


def adapt(key: jax.Array, archive: MapElitesArchive, objective: Callable,
          config: ITEConfig = ITEConfig()):
    """One IT&E adaptation, jittable and vmappable over ``key`` (and over what
    ``objective`` closes over, e.g. a damage).

    objective(index [] int32) -> distance [] of the map's gait ``index`` on the damaged
    robot. Returns ``(state, trace)``: the final :class:`jaxmdrl.bo.BOState` and per
    trial ``[T]``: ``index``, ``y`` (measured), ``y_true`` (noise-free), ``valid`` (the
    trial was run: False after stopping), ``best_y``; plus ``num_trials`` [],
    ``chosen`` [] (cell of the best measured trial), ``chosen_y_true`` [].
    """
    params, space, bo_config = _bo_setup(archive, config)
    state = bo.bo_init(params, space, bo_config)

    def body(carry, _):
        state, key = carry
        key, key_ask, key_tell, key_noise = jax.random.split(key, 4)
        x, idx = bo.bo_ask(key_ask, state, space, bo_config)
        y_true = jnp.asarray(objective(idx), state.best_y.dtype)
        y = y_true
        if config.obs_noise > 0:
            y = y_true * (1.0 + config.obs_noise * jax.random.normal(key_noise, (),
                                                                     y_true.dtype))
        new = bo.bo_tell(key_tell, state, x, y, space, bo_config, idx)
        out = {"index": idx, "y": y, "y_true": y_true, "valid": ~state.done,
               "best_y": new.best_y}
        return (new, key), out

    (state, _), trace = jax.lax.scan(body, (state, key), None, length=config.max_trials)
    score = jnp.where(trace["valid"], trace["y"], -jnp.inf)
    best_t = jnp.argmax(score)  # first trial with the best measurement
    trace["num_trials"] = state.num_trials
    trace["chosen"] = trace["index"][best_t]
    trace["chosen_y_true"] = trace["y_true"][best_t]
    return state, trace


def table_objective(table: jax.Array) -> Callable:
    """objective(index) = ``table[index]``: the damaged robot's distance for every cell
    ``[C]`` (from :func:`oracle_table`)."""
    return lambda idx: table[idx]


def adapt_table(key: jax.Array, archive: MapElitesArchive, table: jax.Array,
                config: ITEConfig = ITEConfig()):
    """:func:`adapt` with the trials read from ``table [C]`` (vmappable over key, table)."""
    return adapt(key, archive, table_objective(table), config)


def adapt_replicates(keys: jax.Array, archive: MapElitesArchive, tables: jax.Array,
                     config: ITEConfig = ITEConfig()):
    """All replicates in one compiled call: ``keys [K, S]`` (K damages x S seeds) and
    ``tables [K, C]``; returns the trace of :func:`adapt` with leading axes ``[K, S]``."""
    def per_damage(keys_k, table_k):
        return jax.vmap(lambda k: adapt_table(k, archive, table_k, config)[1])(keys_k)

    return jax.jit(jax.vmap(per_damage))(keys, tables)


def mjx_objective(genotypes: jax.Array, damage, episode_s: float = 5.0) -> Callable:
    """objective(index) = distance of ``genotypes[index]`` on the robot with ``damage``,
    simulated by MJX inside the caller's jit (an invalid episode counts as 0 m)."""
    from jaxmdrl.envs import hexapod

    run = hexapod.evaluate_fn(hexapod.HexapodConfig(episode_s=episode_s))

    def objective(idx):
        o = run(genotypes[idx][None], damage)
        return jnp.where(o.valid[0], o.forward[0], 0.0)

    return objective


def adapt_replicates_mjx(keys: jax.Array, archive: MapElitesArchive, damages,
                         config: ITEConfig = ITEConfig()):
    """All replicates with the trials simulated by MJX inside the one compiled call:
    ``keys [K, S]``, ``damages`` a batch of K :class:`jaxmdrl.envs.hexapod.Damage`
    (``stack_damages``); each trial step simulates the K x S chosen gaits as one batch.
    Returns the trace of :func:`adapt` with leading axes ``[K, S]``."""
    def one(key, damage):
        return adapt(key, archive, mjx_objective(archive.genotypes, damage, config.episode_s),
                     config)[1]

    per_damage = lambda keys_k, damage_k: jax.vmap(one, in_axes=(0, None))(  # noqa: E731
        keys_k, damage_k)
    return jax.jit(jax.vmap(per_damage))(keys, damages)


def adapt_host(key: jax.Array, archive: MapElitesArchive, evaluate: Callable,
               config: ITEConfig = ITEConfig(), on_trial: Callable | None = None):
    """IT&E with a host-side trial ``evaluate(genotype [36] np.ndarray) -> distance``
    (the native MuJoCo backend, or a real robot): ask and tell are jitted, the loop runs
    in Python and stops as soon as the rule fires. Returns the same trace as :func:`adapt`
    (only the trials actually run). ``on_trial(t, index, y, best_y, max_mean)`` is called
    after each trial."""
    params, space, bo_config = _bo_setup(archive, config)
    ask = jax.jit(lambda k, s: bo.bo_ask(k, s, space, bo_config))
    tell = jax.jit(lambda k, s, x, y, i: bo.bo_tell(k, s, x, y, space, bo_config, i))
    split = jax.jit(lambda k: jax.random.split(k, 4))
    state = jax.jit(lambda: bo.bo_init(params, space, bo_config))()
    genotypes = np.asarray(archive.genotypes)
    rows = []
    while not bool(state.done):
        key, key_ask, key_tell, key_noise = split(key)
        x, idx = ask(key_ask, state)
        y_true = float(evaluate(genotypes[int(idx)]))
        y = y_true
        if config.obs_noise > 0:
            y = y_true * (1.0 + config.obs_noise * float(jax.random.normal(key_noise, ())))
        state = tell(key_tell, state, x, jnp.asarray(y, state.best_y.dtype), idx)
        rows.append((int(idx), y, y_true, float(state.best_y)))
        if on_trial is not None:
            on_trial(len(rows), int(idx), y, float(state.best_y), float(state.max_mean))
    trace = {k: np.asarray([r[i] for r in rows]) for i, k in
             enumerate(("index", "y", "y_true", "best_y"))}
    best_t = int(np.argmax(trace["y"]))
    trace.update(num_trials=len(rows), chosen=trace["index"][best_t],
                 chosen_y_true=trace["y_true"][best_t])
    return state, trace


def oracle_table(archive: MapElitesArchive, damage, backend: str = "auto",
                 episode_s: float = 5.0, batch: int | None = None,
                 physics: str = "default") -> np.ndarray:
    """Distance ``[C]`` of every filled cell's gait on the robot with ``damage`` (empty
    cells -inf, invalid episodes 0 m): the oracle and the trial lookup table. ``physics``:
    the hexapod preset the map was built with (``hexapod.PHYSICS``)."""
    return oracle_tables(archive, [damage], backend, episode_s, batch, physics)[0]


def oracle_tables(archive: MapElitesArchive, damages: Sequence, backend: str = "auto",
                  episode_s: float = 5.0, batch: int | None = None,
                  physics: str = "default", progress: bool = False) -> list[np.ndarray]:
    """:func:`oracle_table` of several damages (names or ``hexapod.Damage``), one per damage.

    On MJX every (damage, gait) pair is one row of a batch of damaged robots, in calls of
    ``batch`` rows (default 16,384 on a GPU, 1,024 on a CPU), the last one padded, so the
    whole oracle compiles once and fills the GPU: on one H100 (``--physics fast``), 6 damages
    x 12,120 gaits take 41 s, 31 s of it compiling, where calls of 1,024 per damage took 85 s
    for 6 x 11,325. Native MuJoCo evaluates each damage in turn (one model per damage).
    ``progress``: a bar over the evaluations.
    """
    from tqdm.auto import tqdm

    from jaxmdrl.envs import backends, hexapod

    backend = backends.resolve_backend(backend)
    if batch is None:
        batch = 16384 if backend == "mjx" and jax.default_backend() != "cpu" else 1024
    check(batch >= 1, f"batch must be >= 1, got {batch}")
    dmg = [hexapod.damage_from_name(d) if isinstance(d, str) else d for d in damages]
    filled = np.flatnonzero(np.asarray(archive.filled))
    genotypes = np.asarray(archive.genotypes)[filled]
    n, rows = len(filled), len(dmg) * len(filled)

    def distance(g, d):  # invalid episodes count 0 m
        f, _, v = hexapod.evaluate(g, d, backend=backend, episode_s=episode_s, physics=physics)
        return np.where(np.asarray(v), np.asarray(f, np.float64), 0.0)

    # row r = k * n + i: damage k, gait i
    vals = np.zeros(rows, np.float64)
    with tqdm(total=rows, disable=not progress, desc="oracle", unit="eval") as bar:
        if backend == "mjx" and rows:
            stacked = hexapod.stack_damages(dmg)
            size = min(batch, rows)  # one shape: the last call is padded to it
            for s in range(0, rows, size):
                r = np.arange(s, s + size) % rows
                take = min(size, rows - s)
                vals[s:s + take] = distance(genotypes[r % n],
                                            jax.tree.map(operator.itemgetter(r // n), stacked))[:take]
                bar.update(take)
        else:
            for k, d in enumerate(dmg):
                for s in range(0, n, batch):
                    g = genotypes[s:s + batch]
                    vals[k * n + s:k * n + s + len(g)] = distance(g, d)
                    bar.update(len(g))
    tables = np.full((len(dmg), archive.num_cells), -np.inf, np.float64)
    tables[:, filled] = vals.reshape(len(dmg), n)
    return list(tables)


def summarize(damage: str, trace: dict, table: np.ndarray, archive: MapElitesArchive,
              config: ITEConfig) -> tuple[dict, list]:
    """The CONTRACTS.md summary of one damage from the traces of its seeds ``[S, ...]``,
    and one replicate dict per seed."""
    T = config.episode_s
    oracle = float(np.max(table))
    best_intact = int(np.argmax(np.asarray(archive.fitness)))
    baseline = float(table[best_intact])
    trials = np.asarray(trace["num_trials"])
    found = np.asarray(trace["chosen_y_true"], np.float64)
    reps = [{"seed": s, "trials": int(trials[s]), "chosen_cell": int(trace["chosen"][s]),
             "distance_found": float(found[s]), "speed_found": float(found[s] / T),
             "ratio_to_oracle": float(found[s] / oracle) if oracle > 0 else None,
             "trial_distances": [float(y) for y, v in zip(trace["y"][s], trace["valid"][s])
                                 if v]}
            for s in range(len(trials))]
    summary = {"damage": damage, "trials_median": float(np.median(trials)),
               "speed_found_median": float(np.median(found) / T),
               "oracle_speed": oracle / T,
               "ratio_to_oracle_median": float(np.median(found / oracle)) if oracle > 0 else None,
               "baseline_speed": baseline / T,
               "beats_baseline": bool(np.median(found) > baseline),
               "percentile_in_map_median": float(np.mean(table[np.isfinite(table)]
                                                         < np.median(found))),
               "random_search_15_speed_median": _random_search(table, 15) / T,
               "seeds": len(trials), "map_filled_cells": int(np.isfinite(table).sum()),
               "intact_best_speed": float(np.asarray(archive.fitness)[best_intact]) / T,
               **prior_diagnostics(np.asarray(archive.fitness), table)}
    return summary, reps


def prior_diagnostics(prior: np.ndarray, table: np.ndarray, band: float = 0.9) -> dict:
    """How well a map's intact fitness ``prior [C]`` points at the damaged robot's good
    gaits ``table [C]`` (empty cells -inf in both): the number of gaits within ``band`` of
    the oracle, the prior rank (0 = the map's best intact gait) of the first of them, and
    the Pearson correlation of prior and damaged distance over the filled cells. Over the
    recorded hexapod maps, IT&E reaches 90 % of the oracle mostly where that rank is below
    10 (``python bench/ite_tally.py`` counts it; docs/ite_findings.md)."""
    filled = np.isfinite(prior) & np.isfinite(table)
    oracle = np.max(np.where(filled, table, -np.inf))
    in_band = filled & (table >= band * oracle)
    order = np.argsort(-np.where(filled, prior, -np.inf), kind="stable")
    corr = np.corrcoef(prior[filled], table[filled])[0, 1] if filled.sum() > 1 else np.nan
    return {"oracle_band_size": int(in_band.sum()),
            "oracle_band_first_prior_rank": int(np.flatnonzero(in_band[order])[0])
            if in_band.any() else None,
            "prior_damaged_corr": float(corr) if np.isfinite(corr) else None}


def _random_search(table: np.ndarray, trials: int, draws: int = 1000) -> float:
    """Median over ``draws`` of the best of ``trials`` map gaits drawn at random
    (without replacement) and tried on the damaged robot: the no-model baseline."""
    vals = table[np.isfinite(table)]
    rng = np.random.default_rng(0)
    k = min(trials, len(vals))
    return float(np.median([vals[rng.choice(len(vals), k, replace=False)].max()
                            for _ in range(draws)]))


def run_ite(key: jax.Array, archive: MapElitesArchive, damages: Sequence[str], seeds: int,
            config: ITEConfig = ITEConfig(), backend: str = "auto",
            tables: dict | None = None, physics: str = "default") -> tuple[list, list, dict]:
    """IT&E on each damage x ``seeds`` seeds (one vmapped, jitted call for all).

    tables: optional cached oracle tables by damage name (computed with
    :func:`oracle_tables` when missing, with the hexapod preset ``physics`` the map was
    built with). Returns ``(summaries, replicates, tables)``.
    """
    check(seeds >= 1, f"seeds must be >= 1, got {seeds}")
    tables = dict(tables or {})
    missing = [d for d in damages if d not in tables]
    if missing:
        tables.update(zip(missing, oracle_tables(archive, missing, backend=backend,
                                                 episode_s=config.episode_s, physics=physics)))
    stacked = jnp.asarray(np.stack([tables[d] for d in damages]), archive.fitness.dtype)
    keys = jax.random.split(key, len(damages) * seeds).reshape(len(damages), seeds)
    traces = jax.device_get(adapt_replicates(keys, archive, stacked, config))
    summaries, replicates = [], []
    for k, d in enumerate(damages):
        tr = {name: np.asarray(v[k]) for name, v in traces.items()}
        s, reps = summarize(d, tr, tables[d], archive, config)
        summaries.append(s)
        replicates.extend(dict(r, damage=d) for r in reps)
    return summaries, replicates, tables


def expand_damages(spec: str) -> list[str]:
    """``"leg-0..leg-5"`` -> ``["leg-0", ..., "leg-5"]``; commas separate several."""
    out = []
    for part in spec.split(","):
        part = part.strip()
        if ".." in part:
            a, b = part.split("..")
            ka, _, na = a.rpartition("-")
            kb, _, nb = b.rpartition("-")
            check(ka == kb and na.isdigit() and nb.isdigit() and int(na) <= int(nb),
                  f"bad damage range {part!r}; write e.g. leg-0..leg-5")
            out.extend(f"{ka}-{i}" for i in range(int(na), int(nb) + 1))
        elif part:
            out.append(part)
    check(out, "no damage given; e.g. --damage leg-0..leg-5")
    return out


def map_fingerprint(archive: MapElitesArchive) -> str:
    """A short hash of a map's genotypes and fitness (keys the oracle cache)."""
    import hashlib

    h = hashlib.sha1(np.asarray(archive.genotypes, np.float32).tobytes())
    h.update(np.asarray(archive.fitness, np.float32).tobytes())
    return h.hexdigest()[:16]


def _read_oracle_cache(path: str | None, archive: MapElitesArchive, episode_s: float) -> dict:
    """``{backend: {damage: [C]}}`` cached in ``path`` for this map and episode length.

    Files hold ``oracle/<backend>/<damage>``; the first ones (the shipped cache) hold
    ``oracle/<damage>`` for the one ``backend`` their meta names."""
    import json
    import os

    if not path or not os.path.exists(path):
        return {}
    f = load_npz(path)   # one line for a folder or a file that is no .npz
    names = sorted(f)
    try:
        meta = json.loads(str(f["meta"]))
    except (KeyError, ValueError):
        meta = None
    # never overwrite what is not an oracle cache (a map given in the wrong place, say)
    check(isinstance(meta, dict) and "fingerprint" in meta
          and all(k == "meta" or k.startswith("oracle/") for k in names),
          f"{path!r} is not an oracle cache (it holds {', '.join(names[:5])}"
          f"{', ...' if len(names) > 5 else ''}); give the oracle tables another file")
    if meta.get("fingerprint") != map_fingerprint(archive) or meta.get("episode_s") != episode_s:
        return {}   # another map's (or episode length's) tables: replaced when saved
    out: dict = {}
    for k, v in f.items():
        if k.startswith("oracle/"):
            parts = k.split("/")
            b, d = (meta.get("backend"), parts[1]) if len(parts) == 2 else parts[1:]
            out.setdefault(b, {})[d] = np.asarray(v)
    return out


def load_oracle_cache(path: str | None, archive: MapElitesArchive, backend: str,
                      episode_s: float) -> dict:
    """Oracle tables ``{damage: [C]}`` cached in ``path`` for this very map, backend and
    episode length (an empty dict when there is none or it belongs to another map)."""
    return _read_oracle_cache(path, archive, episode_s).get(backend, {})


def save_oracle_cache(path: str, archive: MapElitesArchive, tables: dict, backend: str,
                      episode_s: float) -> None:
    """Write the oracle tables of this map (atomically) for :func:`load_oracle_cache`.

    Tables of other backends already in ``path`` for the same map and episode length are
    kept: MJX and native MuJoCo give different (chaotic, 5-s) distances, and each backend's
    run is compared with its own oracle."""
    import json

    from jaxmdrl.utils import save_npz_atomic

    per_backend = _read_oracle_cache(path, archive, episode_s)
    per_backend[backend] = {**per_backend.get(backend, {}), **tables}
    meta = {"fingerprint": map_fingerprint(archive), "episode_s": episode_s,
            "backends": sorted(per_backend)}
    save_npz_atomic(path, meta=np.asarray(json.dumps(meta)),
                    **{f"oracle/{b}/{k}": np.asarray(v, np.float64)
                       for b, tab in per_backend.items() for k, v in tab.items()})
