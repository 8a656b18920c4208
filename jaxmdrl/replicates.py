"""Replicates run a few per compiled call, with a progress bar, a checkpoint and resume.

An experiment that vmaps a whole method over replicate keys (PG-ELLA's trials, say) is one
compiled call: on a GPU that is the fast way, on a laptop CPU it is 50 minutes with
nothing on the screen and nothing kept if it stops. :func:`run_replicates` runs the same
vmapped function on ``per_call`` keys at a time, writes every finished replicate to an
atomic ``.npz`` checkpoint, and ``resume=True`` continues from it.

Determinism: every call sees exactly ``per_call`` keys (the last chunk is padded with
copies of the last key, whose results are dropped), so one program is compiled and a
replicate's result does not depend on where the run was stopped: a resumed run returns
the arrays of a run that was never stopped, bit for bit.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from jaxmdrl.utils import check, dataclass, load_npz, save_npz_atomic


class StopFlag:
    """Turns SIGTERM / SIGINT into a flag checked between chunks (main thread only)."""

    def __init__(self):
        self.stop = False
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        self.stop = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


@dataclass
class ReplicateRun:
    """``out``: the stacked results of the finished replicates (NumPy leaves, leading axis
    = replicate, ``done`` long); ``done``: replicates finished (resumed ones included);
    ``interrupted``: stopped by SIGTERM / SIGINT before the end; ``compile_s`` / ``run_s``:
    compile time and run time of this process (0 run time when all came from the
    checkpoint)."""

    out: Any
    done: int
    interrupted: bool
    compile_s: float
    run_s: float


def _meta_json(meta: dict) -> str:
    return json.dumps(meta, sort_keys=True, default=str)


def check_same_settings(checkpoint: str, saved: dict, current: dict) -> None:
    """Refuse to resume ``checkpoint`` (written with settings ``saved``) with other
    settings: one line naming every setting that differs, old and new value."""
    diff = sorted(k for k in set(saved) | set(current)
                  if _meta_json({"v": saved.get(k)}) != _meta_json({"v": current.get(k)}))
    check(not diff, f"cannot resume {checkpoint!r}: it was written with "
          + ", ".join(f"{k}={saved.get(k)!r}" for k in diff) + " but this run has "
          + ", ".join(f"{k}={current.get(k)!r}" for k in diff)
          + "; rerun with the same settings or drop --resume")


def run_replicates(fn: Callable, keys, per_call: int, *, checkpoint: str | None = None,
                   resume: bool = False, meta: dict | None = None, progress: bool = True,
                   desc: str = "replicates",
                   on_chunk: Callable[[int], None] | None = None) -> ReplicateRun:
    """Run ``fn`` (vmapped: ``keys [k] -> pytree`` with leading axis k) over ``keys [N]``,
    ``per_call`` keys per compiled call.

    checkpoint: ``.npz`` path written atomically after every call (the finished replicates
    and ``meta``). resume: continue from an existing checkpoint; refused, with the setting
    that differs, when it was written with other ``meta``, another N or another
    ``per_call``. ``meta``: JSON-able settings that must match on resume (the seed, the
    experiment's config). SIGTERM / SIGINT stop the run after the current call, checkpoint
    written. ``on_chunk(done)`` is called after every call.
    """
    n = int(keys.shape[0])
    check(n >= 1, "no replicates to run (the number of keys must be at least 1)")
    check(per_call >= 1, f"replicates per call must be at least 1, not {per_call}")
    per_call = min(int(per_call), n)
    chunks = -(-n // per_call)
    pad = chunks * per_call - n
    # the calls take raw key data: padding copies keys, which the key-reuse checker (rightly,
    # for typed keys) would refuse; the copies' results are dropped
    if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        impl = jax.random.key_impl(keys)
        data = np.asarray(jax.random.key_data(keys))

        def call(d):
            return fn(jax.random.wrap_key_data(d, impl=impl))
    else:
        data, call = np.asarray(keys), fn
    keys_p = np.concatenate([data, np.repeat(data[-1:], pad, axis=0)]) if pad else data
    full_meta = dict(meta or {}, replicates=n, per_call=per_call)
    meta_s = _meta_json(full_meta)

    jitted = jax.jit(call)
    template = jax.eval_shape(jitted, keys_p[:per_call])
    leaves_t, treedef = jax.tree.flatten(template)
    buffers = [np.zeros((chunks * per_call,) + tuple(leaf.shape[1:]), leaf.dtype)
               for leaf in leaves_t]

    done_chunks = 0
    if resume and checkpoint and os.path.exists(checkpoint):
        saved = load_npz(checkpoint, required=("meta", "done_chunks"))
        check_same_settings(checkpoint, json.loads(str(saved["meta"])), full_meta)
        done_chunks = int(saved["done_chunks"])
        for i, buf in enumerate(buffers):
            buf[:done_chunks * per_call] = saved[f"leaf{i}"]

    compile_s = 0.0
    if done_chunks < chunks:  # the checkpoint is checked before anything compiles
        t0 = time.perf_counter()
        compiled = jitted.lower(keys_p[:per_call]).compile()
        compile_s = time.perf_counter() - t0

    def save():
        if checkpoint:
            m = done_chunks * per_call
            save_npz_atomic(checkpoint, meta=np.asarray(meta_s), done_chunks=done_chunks,
                            **{f"leaf{i}": b[:m] for i, b in enumerate(buffers)})

    from tqdm.auto import tqdm

    interrupted = False
    t0 = time.perf_counter()
    with StopFlag() as flag, tqdm(total=n, initial=min(done_chunks * per_call, n), desc=desc,
                                  disable=not progress, unit="replicate") as bar:
        while done_chunks < chunks:
            if flag.stop:
                interrupted = True
                break
            start = done_chunks * per_call
            out = jax.device_get(compiled(keys_p[start:start + per_call]))
            for buf, leaf in zip(buffers, jax.tree.leaves(out)):
                buf[start:start + per_call] = np.asarray(leaf)
            done_chunks += 1
            save()
            bar.update(min(per_call, n - start))
            if on_chunk is not None:
                on_chunk(min(done_chunks * per_call, n))
    run_s = time.perf_counter() - t0
    done = min(done_chunks * per_call, n)
    out = jax.tree.unflatten(treedef, [b[:done] for b in buffers])
    return ReplicateRun(out=out, done=done, interrupted=interrupted, compile_s=compile_s,
                        run_s=run_s)
