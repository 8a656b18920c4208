"""One evaluation interface over two simulation backends of the same MJCF model.

A batch of B open-loop rollouts of T steps is described by

- ``ctrl_fn(params [P], t) -> ctrl [nu]``: the control applied during step ``t`` (an int32
  scalar, 0 <= t < T) of one rollout, from that rollout's parameters (a pytree whose leaves
  have a leading batch axis B when passed to :func:`rollout_summary`);
- ``edit_fn(fields, edit) -> fields``: an array-valued edit of model fields (a dict name ->
  array, see ``edit_fields``), written with ``jnp`` so that it runs inside ``vmap`` (MJX) and
  on NumPy-valued fields (native; each distinct edit is applied once to a copy of the model);
- ``feature_fn(qpos [nq], qvel [nv], sensordata [ns]) -> dict name -> array``: what is kept of
  the state after each step, reduced over time by ``reductions[name]`` in
  ``{"mean", "min", "max", "last", "any_nonfinite"}``.

Backends:

- ``"mjx"``: ``mujoco.mjx`` stepping inside ``lax.scan`` (features reduced on the fly, so
  memory is O(B), not O(B T)), vmapped over the batch and jitted. The fast path on a GPU,
  with batches of 10^4 or more. Compiled functions are cached per (spec, batch shape).
- ``"native"``: MuJoCo C through ``mujoco.rollout`` (a thread pool, one ``MjData`` per thread),
  in chunks of the batch; the features and reductions are then the same JAX functions applied
  to the recorded trajectories. The fast path on a CPU.
- ``"auto"``: ``"native"`` when JAX's default device is a CPU, ``"mjx"`` otherwise.

Both backends see the same model numbers (edits are applied to the same fields, and derived
constants are not recomputed in either), start from the same state and apply the same
controls, so they agree up to the float32 (MJX) vs float64 (MuJoCo C) arithmetic and the
solver's early exit; ``tests/test_hexapod.py`` states the tolerance.

Known issue (jaxlib 0.10.2, XLA:CPU, 2 cores): the MJX program at B = 256 can wedge for good
(every thread idle, the caller blocked in ``block_until_ready``): both intra-op threads sit in
the batched LAPACK Cholesky's ``ParallelBatchMap`` waiting for batch tasks that only they
could run. First seen under heavy load, then 3 times out of 3 on an idle machine (1-s
episodes); never at B <= 64 nor on the native path. ``xla_cpu_multi_thread_eigen=False`` (as a
jit compiler option or in ``XLA_FLAGS``) does not prevent it. What does is lowering without
batched LAPACK calls (:func:`jaxmdrl.utils.unbatched_cpu_linalg`): the MJX path here lowers
with HLO triangular solves and LAPACK's Cholesky called on one matrix at a time (B = 256,
1-s episodes: 2 runs of 2 finished, 46-50 evals/s; at B = 64 it is faster than the batched
calls, 1.26 s against 1.54 s; XLA's HLO Cholesky also prevents the wedge but took 5.5 s).
``jaxmdrl map-elites --backend mjx``, whose driver traces MJX into its own compiled chunks,
lowers them the same way. A program of yours that jits :func:`mjx_rollout_fn` (or
``hexapod.evaluate_fn``) into its own function should make its first call inside
``unbatched_cpu_linalg()`` on a CPU; traced outside it at a batch that can wedge, it warns
(``RuntimeWarning``; a jit of ``hexapod.evaluate_fn(backend="mjx")`` at B = 600 hung for
25 minutes at 1 % CPU on 2026-12-24 before this warning existed). On a CPU the native
backend (the default, ``"auto"``) is faster anyway: 8.7-14x MJX at B = 64..4096 (bench/results/cpu-2026-12-22/).

Time convention (both backends): the features of step ``t`` are computed from the state
*after* step ``t`` (qpos, qvel) and from the sensors of the forward pass *of* step ``t``
(``sensordata`` after ``mj_step`` / ``mjx.step``, i.e. evaluated at the state before it).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass as _frozen_dataclass
from dataclasses import field as _field
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxmdrl.utils import (check, full_precision, unbatched_cpu_linalg,
                           warn_if_batched_cholesky_may_wedge)

BACKENDS = ("auto", "mjx", "native")
REDUCTIONS = ("mean", "min", "max", "last", "any_nonfinite")


@_frozen_dataclass(frozen=True, eq=False)
class RolloutSpec:
    """Static description of a batch of open-loop rollouts (hashed by identity).

    Attributes:
      model: the base ``mujoco.MjModel`` (never modified).
      nstep: T, the number of physics steps of one rollout.
      ctrl_fn: ``(params, t) -> ctrl [nu]`` (see module docstring).
      feature_fn: ``(qpos [nq], qvel [nv], sensordata [ns]) -> dict`` of per-step features.
      reductions: feature name -> reduction over the T steps.
      edit_fn: ``(fields, edit) -> fields`` or None (no model edits).
      edit_fields: names of the ``MjModel`` fields ``edit_fn`` reads and writes.
      qpos0, qvel0: initial state [nq], [nv]; default the model's ``qpos0`` and zeros.
      chunk: native backend: rollouts per ``mujoco.rollout`` call (bounds host memory).
      unroll: MJX backend: physics steps per ``lax.scan`` iteration (``mjx-testspeed
        --unroll``); the same arithmetic, but XLA may fuse it differently, and float32
        rounding differences grow through contacts over a long episode.
    """

    model: mujoco.MjModel
    nstep: int
    ctrl_fn: Callable
    feature_fn: Callable
    reductions: Mapping[str, str]
    edit_fn: Callable | None = None
    edit_fields: tuple[str, ...] = ()
    qpos0: np.ndarray | None = None
    qvel0: np.ndarray | None = None
    chunk: int = 256
    unroll: int = 1
    _cache: dict = _field(default_factory=dict, repr=False)

    def __post_init__(self):
        bad = {k: v for k, v in self.reductions.items() if v not in REDUCTIONS}
        check(not bad, f"unknown reductions {bad}; use one of {REDUCTIONS}")
        check(self.nstep >= 1, f"nstep must be >= 1, got {self.nstep}")

    def initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        qpos = self.model.qpos0.copy() if self.qpos0 is None else np.asarray(self.qpos0, float)
        qvel = np.zeros(self.model.nv) if self.qvel0 is None else np.asarray(self.qvel0, float)
        return qpos, qvel


def resolve_backend(backend: str) -> str:
    """``"auto"`` -> ``"native"`` on a CPU default device, ``"mjx"`` otherwise."""
    check(backend in BACKENDS, f"unknown backend {backend!r}; use one of {BACKENDS}")
    if backend == "auto":
        return "native" if jax.default_backend() == "cpu" else "mjx"
    return backend


def rollout_summary(spec: RolloutSpec, params: Any, edit: Any = None, backend: str = "auto",
                    batch_edit: bool | None = None) -> dict[str, jax.Array]:
    """Run B rollouts and return the reduced features, each of shape [B, ...].

    Args:
      spec: the static rollout description.
      params: pytree of arrays with leading axis B (the ``ctrl_fn`` parameters).
      edit: pytree of arrays for ``spec.edit_fn`` (one edit for all rollouts), or with a leading
        axis B (one edit per rollout, ``batch_edit=True``), or None.
      backend: "auto" | "mjx" | "native".
      batch_edit: whether ``edit`` has a leading batch axis B (None: False).
    Returns:
      dict feature name -> reduced array [B, ...] (float32 on MJX, float32 from native too so
      that both backends return the same dtypes).
    """
    backend = resolve_backend(backend)
    batch_edit = bool(batch_edit)
    if edit is None and spec.edit_fn is not None:
        check(False, "this RolloutSpec has an edit_fn: pass an edit (use the identity edit)")
    if backend == "mjx":
        return _mjx_summary(spec, params, edit, batch_edit)
    return _native_summary(spec, params, edit, batch_edit)


# ----------------------------------------------------------------------------------------------
# reductions shared by both backends


def _reduce_init(spec: RolloutSpec, feats: dict) -> dict:
    out = {}
    for k, v in feats.items():
        r = spec.reductions[k]
        if r == "mean":
            out[k] = jnp.zeros_like(v)
        elif r == "min":
            out[k] = jnp.full_like(v, jnp.inf)
        elif r == "max":
            out[k] = jnp.full_like(v, -jnp.inf)
        elif r == "last":
            out[k] = jnp.zeros_like(v)
        else:  # any_nonfinite
            out[k] = jnp.zeros(v.shape, bool)
    return out


def _reduce_step(spec: RolloutSpec, acc: dict, feats: dict) -> dict:
    out = {}
    for k, v in feats.items():
        r = spec.reductions[k]
        if r == "mean":
            out[k] = acc[k] + v
        elif r == "min":
            out[k] = jnp.minimum(acc[k], v)
        elif r == "max":
            out[k] = jnp.maximum(acc[k], v)
        elif r == "last":
            out[k] = v
        else:
            out[k] = acc[k] | ~jnp.isfinite(v)
    return out


def _reduce_finish(spec: RolloutSpec, acc: dict) -> dict:
    return {k: (v / spec.nstep if spec.reductions[k] == "mean" else v) for k, v in acc.items()}


def _reduce_traj(spec: RolloutSpec, feats: dict) -> dict:
    """Reduce features of a whole trajectory, leaves [T, ...]."""
    out = {}
    for k, v in feats.items():
        r = spec.reductions[k]
        if r == "mean":
            out[k] = jnp.sum(v, axis=0) / spec.nstep
        elif r == "min":
            out[k] = jnp.min(v, axis=0)
        elif r == "max":
            out[k] = jnp.max(v, axis=0)
        elif r == "last":
            out[k] = v[-1]
        else:
            out[k] = jnp.any(~jnp.isfinite(v), axis=0)
    return out


# ----------------------------------------------------------------------------------------------
# MJX backend


def _mjx():
    from mujoco import mjx  # imported lazily: it prints a harmless warp line

    return mjx


def _mjx_base(spec: RolloutSpec):
    if "mjx_model" not in spec._cache:
        mjx = _mjx()
        # concrete arrays even when first asked for inside a trace (a cached tracer leaks)
        with jax.ensure_compile_time_eval():
            spec._cache["mjx_model"] = mjx.put_model(spec.model)
    return spec._cache["mjx_model"]


def mjx_rollout_fn(spec: RolloutSpec, batch_edit: bool = False) -> Callable:
    """The jittable batched MJX evaluation ``(params [B...], edit) -> dict [B, ...]``.

    Pure and traceable: it can be called inside another ``jit`` (e.g. an adaptation loop that
    uses the simulator as its "robot"), and vmapped further over leading axes.
    """
    key = ("mjx_fn", batch_edit)
    if key in spec._cache:
        return spec._cache[key]
    mjx = _mjx()
    m_base = _mjx_base(spec)
    qpos0, qvel0 = spec.initial_state()

    def one(params, edit):
        m = m_base
        if spec.edit_fn is not None:
            fields = {name: getattr(m_base, name) for name in spec.edit_fields}
            m = m_base.replace(**spec.edit_fn(fields, edit))
        d = mjx.make_data(m)
        d = d.replace(qpos=jnp.asarray(qpos0, d.qpos.dtype), qvel=jnp.asarray(qvel0, d.qvel.dtype))

        def body(carry, t):
            d, acc = carry
            d = d.replace(ctrl=spec.ctrl_fn(params, t).astype(d.ctrl.dtype))
            d = mjx.step(m, d)
            feats = spec.feature_fn(d.qpos, d.qvel, d.sensordata)
            return (d, _reduce_step(spec, acc, feats)), None

        feats0 = jax.eval_shape(lambda: spec.feature_fn(d.qpos, d.qvel, d.sensordata))
        acc0 = _reduce_init(spec, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), feats0))
        (_, acc), _ = jax.lax.scan(body, (d, acc0), jnp.arange(spec.nstep, dtype=jnp.int32),
                                   unroll=spec.unroll)
        return _reduce_finish(spec, acc)

    # physics at full float32 precision on GPUs: TensorFloat-32 products moved the hexapod's
    # 5-s distances by up to 5 % on an H100 (tests/test_ite.py's shipped-map check)
    batched = full_precision(jax.vmap(one, in_axes=(0, 0 if batch_edit else None)))

    def fn(params, edit):
        warn_if_batched_cholesky_may_wedge(  # the known issue above
            jax.tree.leaves(params)[0].shape[0], m_base.nv, "MJX environments",
            " (or use the native backend, faster on a CPU)")
        return batched(params, edit)

    spec._cache[key] = fn
    return fn


def _mjx_summary(spec, params, edit, batch_edit):
    key = ("mjx_jit", batch_edit)
    if key not in spec._cache:
        spec._cache[key] = jax.jit(mjx_rollout_fn(spec, batch_edit))
    with unbatched_cpu_linalg():  # the known issue above; lowers at a first call
        return spec._cache[key](params, edit)


# ----------------------------------------------------------------------------------------------
# native backend (MuJoCo C, thread pool)

_POOL_LOCK = threading.Lock()


def native_threads() -> int:
    """Threads of the native backend: $JAXMDRL_NATIVE_THREADS, else the CPU count."""
    env = os.environ.get("JAXMDRL_NATIVE_THREADS")
    return max(1, int(env)) if env else max(1, os.cpu_count() or 1)


def edited_model(spec: RolloutSpec, edit: Any) -> mujoco.MjModel:
    """A copy of ``spec.model`` with ``spec.edit_fn`` applied (one unbatched edit)."""
    m = _copy_model(spec.model)
    if spec.edit_fn is None:
        return m
    fields = {name: np.array(getattr(m, name)) for name in spec.edit_fields}
    new = spec.edit_fn({k: jnp.asarray(v) for k, v in fields.items()}, edit)
    for name in spec.edit_fields:
        getattr(m, name)[...] = np.asarray(new[name], dtype=np.float64).reshape(fields[name].shape)
    return m


def _copy_model(m: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.copy(m)


def _native_fns(spec: RolloutSpec):
    if "native_fns" in spec._cache:
        return spec._cache["native_fns"]
    nq, nv = spec.model.nq, spec.model.nv
    ts = jnp.arange(spec.nstep, dtype=jnp.int32)

    @jax.jit
    def controls(params):  # [b, T, nu]
        return jax.vmap(lambda p: jax.vmap(lambda t: spec.ctrl_fn(p, t))(ts))(params)

    @jax.jit
    def summarise(state, sensordata):  # state [b, T, nstate] (FULLPHYSICS), sensordata [b, T, ns]
        qpos = state[..., 1:1 + nq]
        qvel = state[..., 1 + nq:1 + nq + nv]

        def one(qp, qv, sd):
            feats = jax.vmap(spec.feature_fn)(qp, qv, sd)
            return _reduce_traj(spec, feats)

        return jax.vmap(one)(qpos.astype(jnp.float32), qvel.astype(jnp.float32),
                             sensordata.astype(jnp.float32))

    spec._cache["native_fns"] = (controls, summarise)
    return controls, summarise


def _edit_key(edit) -> bytes:
    return b"".join(np.ascontiguousarray(np.asarray(x, np.float64)).tobytes()
                    for x in jax.tree.leaves(edit))


def _native_summary(spec, params, edit, batch_edit):
    controls, summarise = _native_fns(spec)
    leaves = jax.tree.leaves(params)
    check(len(leaves) > 0, "params must hold at least one array with a leading batch axis")
    B = int(np.shape(leaves[0])[0])
    nthread = native_threads()
    if "native_models" not in spec._cache:
        spec._cache["native_models"] = {}
    models_cache = spec._cache["native_models"]

    def model_for(e):
        k = _edit_key(e)
        if k not in models_cache:
            if len(models_cache) > 64:
                models_cache.clear()
            models_cache[k] = edited_model(spec, e)
        return models_cache[k]

    if batch_edit:
        edit_np = jax.tree.map(np.asarray, edit)
        models_all = [model_for(jax.tree.map(lambda x, i=i: x[i], edit_np)) for i in range(B)]
    else:
        m_one = model_for(edit) if spec.edit_fn is not None else spec.model
        models_all = None

    qpos0, qvel0 = spec.initial_state()
    m0 = spec.model
    state0 = np.zeros(mujoco.mj_stateSize(m0, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    d0 = mujoco.MjData(m0)
    d0.qpos[:] = qpos0
    d0.qvel[:] = qvel0
    mujoco.mj_getState(m0, d0, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)

    key = ("native_data", nthread)
    if key not in spec._cache:
        spec._cache[key] = [mujoco.MjData(m0) for _ in range(nthread)]
    datas = spec._cache[key]
    if "native_pool" not in spec._cache:
        from mujoco import rollout as _rollout

        spec._cache["native_pool"] = _rollout.Rollout(nthread=nthread)
    pool = spec._cache["native_pool"]

    outs = []
    for start in range(0, B, spec.chunk):
        stop = min(B, start + spec.chunk)
        p_chunk = jax.tree.map(lambda x: x[start:stop], params)
        ctrl = np.asarray(controls(p_chunk), dtype=np.float64)
        models = models_all[start:stop] if batch_edit else [m_one] * (stop - start)
        init = np.broadcast_to(state0, (stop - start, state0.size)).copy()
        with _POOL_LOCK:
            state, sens = pool.rollout(models, datas, init, ctrl, nstep=spec.nstep)
        outs.append(summarise(state, sens))
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *outs)


# ----------------------------------------------------------------------------------------------
# the native backend inside jit (host callback)


def _summary_shapes(spec: RolloutSpec, B: int) -> dict:
    m = spec.model
    feats = jax.eval_shape(spec.feature_fn, jnp.zeros(m.nq, jnp.float32),
                           jnp.zeros(m.nv, jnp.float32), jnp.zeros(m.nsensordata, jnp.float32))
    return {k: jax.ShapeDtypeStruct((B,) + v.shape,
                                    bool if spec.reductions[k] == "any_nonfinite" else jnp.float32)
            for k, v in feats.items()}


def native_callback_fn(spec: RolloutSpec, batch_edit: bool = False) -> Callable:
    """``(params [B...], edit) -> dict [B, ...]`` running the native backend from inside ``jit``.

    Uses ``jax.pure_callback``: the simulation runs on the host's thread pool while the
    surrounding program waits (no gradients). Under ``vmap`` the extra leading axes of the
    arguments are looped over on the host, one batched native call each.
    """
    def run(params, edit):
        leaves = jax.tree.leaves(params)
        B = int(leaves[0].shape[0])
        shapes = _summary_shapes(spec, B)

        def host(params, edit):
            lead = np.shape(jax.tree.leaves(params)[0])[:-np.ndim(leaves[0])]
            n = int(np.prod(lead)) if lead else 1
            flat_p = jax.tree.map(lambda x: np.reshape(x, (n,) + np.shape(x)[len(lead):]), params)
            flat_e = jax.tree.map(lambda x: np.reshape(np.broadcast_to(
                x, lead + np.shape(x)[len(lead):]), (n,) + np.shape(x)[len(lead):]), edit)
            outs = []
            for i in range(n):
                p_i = jax.tree.map(lambda x: x[i], flat_p)
                e_i = jax.tree.map(lambda x: x[i], flat_e)
                outs.append(jax.tree.map(np.asarray,
                                         _native_summary(spec, p_i, e_i, batch_edit)))
            return {k: np.reshape(np.stack([o[k] for o in outs]), lead + shapes[k].shape)
                    .astype(shapes[k].dtype) for k in shapes}

        return jax.pure_callback(host, shapes, params, edit, vmap_method="broadcast_all")

    return run


def rollout_fn(spec: RolloutSpec, backend: str = "auto", batch_edit: bool = False) -> Callable:
    """The traceable batched evaluation of either backend (see :func:`mjx_rollout_fn` and
    :func:`native_callback_fn`); ``backend`` is resolved now ("auto": native on CPU)."""
    if resolve_backend(backend) == "mjx":
        return mjx_rollout_fn(spec, batch_edit)
    return native_callback_fn(spec, batch_edit)
