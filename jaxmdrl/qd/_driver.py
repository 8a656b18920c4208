"""The MAP-Elites driver: K iterations per compiled call, a progress bar, an atomic
checkpoint (archive, state, key, metric history) after every chunk, bit-for-bit resume,
and a host-evaluation path (ask in jit, evaluate on the host, tell in jit). It drives
MAP-Elites (a :class:`MapElitesConfig` and :class:`MapElitesState`) and CMA-ME (a
:class:`CMAMEConfig` and :class:`CMAMEState`, whose emitters are checkpointed too, as a
``flax.serialization`` blob).

Determinism: chunk j draws ``key, key_chunk = split(key)`` and the chunk's iterations
use the successive ``sub`` of ``key_chunk, sub = split(key_chunk)``; the checkpoint stores the carried ``key`` and the chunk
size, so a resumed run replays exactly the keys of the run that was never stopped.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import flax.serialization

from jaxmdrl.qd._archive import CVTTessellation, GridTessellation, MapElitesArchive
from jaxmdrl.qd._cma_me import (CMAMEConfig, CMAMEState, cma_me_ask, cma_me_run_chunk,
                                cma_me_tell)
from jaxmdrl.qd._map_elites import (MapElitesConfig, MapElitesState, ask, make_run_chunk,
                                    tell)
from jaxmdrl.parallel import batch_mesh, shard_batch
from jaxmdrl.replicates import StopFlag
from jaxmdrl.utils import UsageError, check, dataclass, load_npz, save_npz_atomic

METRICS = ("coverage", "qd_score", "max_fitness", "inserted")


@dataclass
class MapElitesResult:
    """state: final MapElitesState (CMAMEState for CMA-ME); metrics: dict name ->
    ``np.ndarray [iterations]`` (per iteration, over the whole run including resumed
    parts); interrupted: stopped by SIGTERM/SIGINT before the end (the checkpoint holds
    the last finished chunk)."""

    state: MapElitesState
    metrics: dict
    interrupted: bool = False


def _tessellation_meta(tess) -> dict:
    if isinstance(tess, GridTessellation):
        return {"kind": "grid", "shape": list(tess.shape), "low": list(tess.low),
                "high": list(tess.high)}
    if isinstance(tess, CVTTessellation):
        return {"kind": "cvt", "num_cells": tess.num_cells, "block": tess.block}
    raise TypeError(f"unknown tessellation {type(tess).__name__}")


def _state_arrays(state: MapElitesState) -> dict:
    a = state.archive
    out = {"genotypes": a.genotypes, "fitness": a.fitness, "descriptors": a.descriptors,
           "iteration": state.iteration, "evals": state.evals}
    if isinstance(a.tessellation, CVTTessellation):
        out["centroids"] = a.tessellation.centroids
    return out


def save_archive(path: str, state_or_archive, meta: dict | None = None, **extra) -> None:
    """Write an archive (or a MapElitesState) atomically to ``path`` (.npz).

    Arrays: ``genotypes [C, D]``, ``fitness [C]`` (-inf = empty), ``descriptors [C, E]``,
    ``centroids [C, E]`` (CVT only), ``iteration``, ``evals``; ``meta`` (a JSON string)
    holds the tessellation and whatever the caller adds; ``extra`` arrays are stored too.
    """
    if isinstance(state_or_archive, MapElitesArchive):
        state = MapElitesState(archive=state_or_archive, iteration=jnp.zeros((), jnp.int32),
                               evals=jnp.zeros((), jnp.int32))
    else:
        state = state_or_archive
    info = dict(meta or {})
    info["tessellation"] = _tessellation_meta(state.archive.tessellation)
    arrays = {k: np.asarray(v) for k, v in _state_arrays(state).items()}
    arrays.update({k: np.asarray(v) for k, v in extra.items()})
    arrays["meta"] = np.asarray(json.dumps(info, sort_keys=True))
    save_npz_atomic(path, **arrays)


def load_archive(path: str):
    """``(state, meta, arrays)`` from a file written by :func:`save_archive`."""
    arrays = load_npz(path, required=("genotypes", "fitness", "descriptors", "meta"))
    try:
        meta = json.loads(str(arrays["meta"]))
        t = meta["tessellation"]
        if t["kind"] == "grid":
            tess = GridTessellation(shape=tuple(t["shape"]), low=tuple(t["low"]),
                                    high=tuple(t["high"]))
        else:
            tess = CVTTessellation(centroids=jnp.asarray(arrays["centroids"]),
                                   block=int(t["block"]))
    except (KeyError, ValueError, TypeError) as exc:
        raise UsageError(f"{path!r} is not a jaxmdrl MAP-Elites archive ({exc})") from None
    check(arrays["fitness"].shape[0] == tess.num_cells,
          f"{path!r}: fitness has {arrays['fitness'].shape[0]} cells, tessellation "
          f"{tess.num_cells}")
    archive = MapElitesArchive(genotypes=jnp.asarray(arrays["genotypes"]),
                               fitness=jnp.asarray(arrays["fitness"]),
                               descriptors=jnp.asarray(arrays["descriptors"]),
                               tessellation=tess)
    state = MapElitesState(archive=archive,
                           iteration=jnp.asarray(arrays.get("iteration", 0), jnp.int32),
                           evals=jnp.asarray(arrays.get("evals", 0), jnp.int32))
    return state, meta, arrays


def run_map_elites(key: jax.Array, state: MapElitesState, config: MapElitesConfig,
                   evaluate: Callable, iterations: int, *, chunk: int = 100,
                   checkpoint: str | None = None, resume: bool = False,
                   host_evaluate: bool = False, progress: bool = True,
                   on_chunk: Callable | None = None, meta: dict | None = None,
                   desc: str = "map-elites", devices="auto") -> MapElitesResult:
    """Run ``iterations`` MAP-Elites (or CMA-ME) iterations of ``config.batch_size``
    evaluations.

    key: a PRNG key (consumed). state: from :func:`map_elites_init` (or
    :func:`cma_me_init` with a :class:`CMAMEConfig`; the template of a resumed run too).
    evaluate: ``genotypes [B, D] -> (fitness [B], descriptors [B, E], valid [B])``;
    jittable unless ``host_evaluate=True`` (then it gets and may return NumPy arrays, and
    ask/tell are jitted around it). chunk: K iterations per compiled
    call and per checkpoint. checkpoint: path of the .npz written atomically after every
    chunk (also the final archive file); with ``resume=True`` and an existing file the
    run continues from it (chunk, config and tessellation must match). ``iterations``
    may be larger than the saved run's: a finished map is then extended to the new total,
    and the result is the map of one run asked for that total from the start whenever the
    saved iterations are a whole number of chunks (the checkpoint's ``driver`` metadata
    records ``iterations_asked`` and ``same_as_one_run``).
    SIGTERM / SIGINT stop the run after the current chunk (checkpoint written);
    ``on_chunk(done, metrics_of_chunk)`` is called after each chunk.
    devices: where a jittable ``evaluate`` runs: ``"auto"`` (all visible devices; the
    batch is split over them with :func:`jaxmdrl.parallel.shard_batch` and the archive
    stays whole, inserted once per iteration), ``"one"``, an int or a device list. The
    archive is the same as on one device for the same seed.
    """
    config = config.validate()
    cma = isinstance(config, CMAMEConfig)
    check(cma == isinstance(state, CMAMEState),
          f"a {type(config).__name__} needs the state of its own init "
          f"({'cma_me_init' if cma else 'map_elites_init'}), got {type(state).__name__}")
    check(iterations >= 1 and chunk >= 1, "iterations and chunk must be >= 1")
    run_meta = {"config": repr(config), "chunk": int(chunk), "iterations": int(iterations),
                "batch_size": config.batch_size}
    history = {m: np.full(iterations, np.nan, np.float64) for m in METRICS}
    done = 0
    if resume and checkpoint and os.path.exists(checkpoint):
        loaded, saved_meta, arrays = load_archive(checkpoint)
        driver = saved_meta.get("driver", {})
        for k in ("config", "chunk"):
            check(driver.get(k) == run_meta[k],
                  f"cannot resume {checkpoint!r}: it was written with {k}={driver.get(k)!r}, "
                  f"this run has {run_meta[k]!r} (use the same settings or a new --out)")
        done = int(driver["done"])
        check(iterations >= done,
              f"cannot resume {checkpoint!r}: it already holds {done} iterations "
              f"({done * config.batch_size} evaluations), more than the {iterations} asked "
              f"(ask for at least that many, or use a new --out)")
        asked = list(driver.get("iterations_asked", [driver["iterations"]]))
        run_meta["iterations_asked"] = asked if asked[-1] == iterations else asked + [iterations]
        # a short last chunk of the earlier run is not where a longer run would have split
        run_meta["same_as_one_run"] = bool(driver.get("same_as_one_run", True)) and (
            iterations == driver["iterations"] or done % chunk == 0)
        check(saved_meta["tessellation"] == _tessellation_meta(state.archive.tessellation),
              f"cannot resume {checkpoint!r}: its tessellation differs from this run's")
        check(loaded.archive.genotypes.shape == state.archive.genotypes.shape,
              f"cannot resume {checkpoint!r}: genotype shape differs")
        if cma:
            check("state_blob" in arrays,
                  f"cannot resume {checkpoint!r}: it holds no CMA-ME emitter state")
            state = flax.serialization.from_bytes(state, arrays["state_blob"].tobytes())
        else:
            state = MapElitesState(
                archive=state.archive.replace(
                    genotypes=loaded.archive.genotypes.astype(state.archive.genotypes.dtype),
                    fitness=loaded.archive.fitness.astype(state.archive.fitness.dtype),
                    descriptors=loaded.archive.descriptors.astype(
                        state.archive.descriptors.dtype)),
                iteration=loaded.iteration, evals=loaded.evals)
        key = jax.random.wrap_key_data(jnp.asarray(arrays["key"]))
        for m in METRICS:
            history[m][:done] = arrays[f"history_{m}"][:done]

    def save(state, key, done):
        if not checkpoint:
            return
        info = dict(meta or {})
        info["driver"] = dict(run_meta, done=done)
        extra = {f"history_{m}": history[m] for m in METRICS}
        if cma:
            extra["state_blob"] = np.frombuffer(flax.serialization.to_bytes(state), np.uint8)
        save_archive(checkpoint, state, info, key=jax.random.key_data(key), **extra)

    state = jax.tree.map(jnp.copy, state)  # the compiled chunk donates its state argument
    if host_evaluate:
        split = jax.jit(jax.random.split)

        def evaluated(genotypes):
            fitness, descriptors, valid = evaluate(np.asarray(genotypes))
            return jnp.asarray(fitness), jnp.asarray(descriptors), jnp.asarray(valid, bool)

        if cma:  # the keys of cma_me_step
            ask_fn = jax.jit(lambda k, s: cma_me_ask(k, s, config))
            tell_fn = jax.jit(lambda k, s, g, f, d, v: cma_me_tell(k, s, g, f, d, v, config))

            def host_step(key, state):
                key_ask, key_tell = split(key)
                genotypes, state = ask_fn(key_ask, state)
                return tell_fn(key_tell, state, genotypes, *evaluated(genotypes))
        else:
            ask_fn = jax.jit(lambda k, s: ask(k, s, config))
            tell_fn = jax.jit(lambda s, g, f, d, v: tell(s, g, f, d, v, config))

            def host_step(key, state):
                genotypes = ask_fn(key, state)
                return tell_fn(state, genotypes, *evaluated(genotypes))

        def chunk_fn(key, state, n):  # the keys of scan_steps
            ms = []
            for _ in range(n):
                key, key_step = split(key)
                state, m = host_step(key_step, state)
                ms.append(m)
            return state, jax.tree.map(lambda *x: jnp.stack(x), *ms)
    else:
        evaluate = shard_batch(evaluate, batch_mesh(devices))
        compiled = {}

        def chunk_fn(key, state, n):
            if n not in compiled:  # the last chunk may be shorter: one more compile
                compiled[n] = jax.jit(
                    lambda k, s, n=n: cma_me_run_chunk(k, s, config, evaluate, n),
                    donate_argnums=(1,)) if cma else make_run_chunk(config, evaluate, n)
            return compiled[n](key, state)

    from tqdm.auto import tqdm

    interrupted = False
    with StopFlag() as flag, tqdm(total=iterations, initial=done, desc=desc,
                                   disable=not progress, unit="it") as bar:
        while done < iterations:
            if flag.stop:
                interrupted = True
                break
            n = min(chunk, iterations - done)
            key, key_chunk = jax.random.split(key)
            state, m = chunk_fn(key_chunk, state, n)
            m = jax.device_get(m)
            for name in METRICS:
                history[name][done:done + n] = np.asarray(m[name], np.float64)
            done += n
            save(state, key, done)
            bar.update(n)
            bar.set_postfix(coverage=f"{history['coverage'][done - 1]:.3f}",
                            max=f"{history['max_fitness'][done - 1]:.3g}")
            if on_chunk is not None:
                on_chunk(done, m)
    return MapElitesResult(state=state, metrics=history, interrupted=interrupted)
