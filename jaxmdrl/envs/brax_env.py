"""Wrap any MJCF model plus a reward as a brax ``Env`` stepping MJX, so brax's own trainers
(PPO, SAC, ...) and wrappers (``brax.envs.wrappers.training``) run on it.

Generic on purpose (the hexapod uses it through ``jaxmdrl.envs.hexapod.brax_env``; the
cart-pole / pendubot helpers can reuse it as is)::

    env = MJXEnv(mujoco.MjModel.from_xml_path("cartpole.xml"),
                 reward_fn=lambda d0, d1, a: -jnp.cos(d1.qpos[1]),
                 n_frames=10)                       # control period = 10 physics steps
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, jnp.zeros(env.action_size))

Conventions:

- ``pipeline_state`` is the ``mjx.Data``; ``obs`` is ``obs_fn(data)`` (default: qpos then
  qvel, [nq + nv]).
- An action [A = nu] sets ``ctrl`` for ``n_frames`` physics steps. ``action_mode="ctrl"``
  passes it through (MuJoCo clamps to ``ctrlrange`` where the actuator is ctrllimited);
  ``"unit"`` maps [-1, 1] affinely onto each actuator's ``ctrlrange``.
- ``ctrl_fn(qpos, qvel, ctrl) -> ctrl`` (optional) filters that ctrl at every physics step
  from the state of that step, e.g. a torque limit emulated by keeping a position servo's
  target near its joint (``jaxmdrl.envs.hexapod.brax_env(max_torque=...)``).
- ``reward = reward_fn(data_before, data_after, action)`` and ``done = done_fn(data_after)``
  (default never done), both float32 scalars; ``metrics`` holds ``reward`` too.
- ``reset(rng)`` starts from ``qpos0`` / ``qvel0`` (default: the model's ``qpos0`` and
  zeros) plus uniform noise of half-width ``reset_noise`` on every qpos and qvel entry
  (keep it 0 for models with free or ball joints: it would denormalise their quaternions).
- On a CPU, jit a batch of these envs (``jax.jit(jax.vmap(env.step))``) with its first call
  inside :func:`jaxmdrl.utils.unbatched_cpu_linalg` (``trainer_compat`` does it for brax's
  trainers): jaxlib 0.10 spreads MJX's batched Cholesky factorisations over XLA's thread
  pool, which can then wait on itself for good (the hexapod at 48 envs, 2 cores).

brax's trainers under JAX >= 0.10: brax 0.14 (the newest release) still calls
``jax.device_put_replicated`` (and, on some paths, ``jax.device_put_sharded``), which JAX
0.10 removed, so ``ppo.train`` and ``sac.train`` stop with an ``AttributeError`` on any
environment (google/brax#671, where the advice is to downgrade JAX). Run them inside
:func:`trainer_compat` instead (tests/test_brax_training.py: PPO and SAC learn on an MJX
cart-pole task, PPO also pmapped over two CPU devices; ``bench/brax_ppo.py``: PPO on the
hexapod)::

    from brax.training.agents.ppo import train as ppo
    with trainer_compat():
        make_policy, params, metrics = ppo.train(environment=env, num_timesteps=...)
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State

from jaxmdrl.utils import check, full_precision, unbatched_cpu_linalg

ACTION_MODES = ("ctrl", "unit")


def _device_put_sharded(shards, devices):
    """What ``jax.device_put_sharded(shards, devices)`` did: the i-th pytree of ``shards`` on
    the i-th device, stacked along a new leading axis (the replacement JAX's pmap migration
    guide gives), over the project's batch mesh."""
    from jaxmdrl import parallel

    devices = list(devices)
    check(len(shards) == len(devices) >= 1,
          f"device_put_sharded needs one shard per device, got {len(shards)} for {len(devices)}")
    mesh = parallel.batch_mesh(devices)
    where = devices[0] if mesh is None else jax.sharding.NamedSharding(
        mesh, jax.sharding.PartitionSpec(parallel.BATCH_AXIS))
    return jax.tree.map(lambda *a: jax.device_put(jnp.stack(a), where), *shards)


def _device_put_replicated(x, devices):
    """What ``jax.device_put_replicated(x, devices)`` did: ``x`` on every device, stacked
    along a new leading axis."""
    devices = list(devices)
    return _device_put_sharded([x] * len(devices), devices)


_REMOVED = {"device_put_replicated": _device_put_replicated,
            "device_put_sharded": _device_put_sharded}


@contextlib.contextmanager
def trainer_compat():
    """Inside this block brax's trainers run under JAX >= 0.10 (see the module docstring):
    ``jax.device_put_replicated`` and ``jax.device_put_sharded`` are provided for the
    duration and removed again on exit. Names this JAX still has are left alone.

    The trainers compile their programs inside the block, so it also lowers them without
    batched LAPACK calls on a CPU (:func:`jaxmdrl.utils.unbatched_cpu_linalg`): MJX's
    vmapped Cholesky factorisations otherwise wedge XLA:CPU's thread pool for good under
    jaxlib 0.10 (the known issue of :mod:`jaxmdrl.envs.backends`). The hexapod's
    ``jit(vmap(env.step))`` hung 3 times out of 3 at 48 environments on the 2-core CPU
    (2026-12-24), and so did PPO on it, which had been taken for a compilation of more than
    15 minutes; other platforms are untouched."""
    added = [name for name in _REMOVED if name not in vars(jax)]
    for name in added:
        setattr(jax, name, _REMOVED[name])
    try:
        with unbatched_cpu_linalg():
            yield
    finally:
        for name in added:
            delattr(jax, name)


def _default_obs(d) -> jax.Array:
    return jnp.concatenate([d.qpos, d.qvel])


class MJXEnv(Env):
    """A brax ``Env`` over an MJX model (see the module docstring for the conventions).

    Args:
      model: a ``mujoco.MjModel`` or a path to an MJCF file.
      reward_fn: ``(data_before, data_after, action [A]) -> scalar``.
      obs_fn: ``data -> [O]``; default ``concat(qpos, qvel)``.
      done_fn: ``data -> bool scalar``; default never done.
      ctrl_fn: ``(qpos, qvel, ctrl) -> ctrl`` applied at every physics step; default none.
      n_frames: physics steps per env step (control period = n_frames * timestep [s]).
      action_mode: "ctrl" (action = ctrl) or "unit" ([-1, 1] onto ctrlrange).
      qpos0, qvel0: initial state [nq], [nv].
      reset_noise: half-width of the uniform noise added to qpos0 and qvel0 at reset.
    """

    def __init__(self, model: mujoco.MjModel | str, reward_fn: Callable, *,
                 obs_fn: Callable | None = None, done_fn: Callable | None = None,
                 ctrl_fn: Callable | None = None, n_frames: int = 1, action_mode: str = "ctrl",
                 qpos0=None, qvel0=None, reset_noise: float = 0.0):
        from mujoco import mjx

        if isinstance(model, str):
            model = mujoco.MjModel.from_xml_path(model)
        check(n_frames >= 1, f"n_frames must be >= 1, got {n_frames}")
        check(action_mode in ACTION_MODES, f"action_mode must be one of {ACTION_MODES}")
        self.mj_model = model
        self.sys = mjx.put_model(model)
        self._mjx = mjx
        self._reward_fn = reward_fn
        self._obs_fn = obs_fn or _default_obs
        self._done_fn = done_fn
        self.ctrl_fn = ctrl_fn
        self._n_frames = int(n_frames)
        self._action_mode = action_mode
        self._qpos0 = np.array(model.qpos0 if qpos0 is None else qpos0, np.float32)
        self._qvel0 = np.zeros(model.nv, np.float32) if qvel0 is None else np.array(qvel0,
                                                                                   np.float32)
        check(self._qpos0.shape == (model.nq,), f"qpos0 must have shape ({model.nq},)")
        check(self._qvel0.shape == (model.nv,), f"qvel0 must have shape ({model.nv},)")
        self._reset_noise = float(reset_noise)
        lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
        self._ctrl_mid = np.asarray((lo + hi) / 2, np.float32)
        self._ctrl_half = np.asarray((hi - lo) / 2, np.float32)

    # -- brax Env interface
    @full_precision  # no TensorFloat-32 in the physics on GPUs
    def reset(self, rng: jax.Array) -> State:
        key_q, key_v = jax.random.split(rng)
        n = self._reset_noise
        qpos = jnp.asarray(self._qpos0) + n * jax.random.uniform(key_q, self._qpos0.shape,
                                                                 minval=-1.0, maxval=1.0)
        qvel = jnp.asarray(self._qvel0) + n * jax.random.uniform(key_v, self._qvel0.shape,
                                                                 minval=-1.0, maxval=1.0)
        d = self._mjx.make_data(self.sys).replace(qpos=qpos, qvel=qvel)
        d = self._mjx.forward(self.sys, d)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=d, obs=self._obs_fn(d), reward=zero, done=zero,
                     metrics={"reward": zero}, info={})

    @full_precision
    def step(self, state: State, action: jax.Array) -> State:
        d0 = state.pipeline_state
        ctrl = self.ctrl_from_action(action).astype(d0.ctrl.dtype)

        def frame(d, _):
            c = ctrl if self.ctrl_fn is None else self.ctrl_fn(d.qpos, d.qvel, ctrl)
            return self._mjx.step(self.sys, d.replace(ctrl=c)), None

        d1, _ = jax.lax.scan(frame, d0, None, length=self._n_frames)
        reward = jnp.asarray(self._reward_fn(d0, d1, action), jnp.float32)
        done = (jnp.asarray(self._done_fn(d1), jnp.float32) if self._done_fn is not None
                else jnp.zeros((), jnp.float32))
        metrics = dict(state.metrics)
        metrics["reward"] = reward
        return state.replace(pipeline_state=d1, obs=self._obs_fn(d1), reward=reward, done=done,
                             metrics=metrics)

    def observation(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """The observation of a state given as qpos [nq], qvel [nv] (e.g. one stepped by
        MuJoCo C), as ``reset``/``step`` compute it."""
        return self._obs_fn(self._mjx.make_data(self.sys).replace(qpos=qpos, qvel=qvel))

    def ctrl_from_action(self, action: jax.Array) -> jax.Array:
        """ctrl [nu] from an action [A = nu] (see ``action_mode``)."""
        if self._action_mode == "unit":
            return jnp.asarray(self._ctrl_mid) + jnp.asarray(self._ctrl_half) * action
        return action

    @property
    def observation_size(self) -> int:
        d = jax.eval_shape(lambda: self._obs_fn(self._mjx.make_data(self.sys)))
        return int(np.prod(d.shape))

    @property
    def n_frames(self) -> int:
        """Physics steps per env step."""
        return self._n_frames

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return float(self.mj_model.opt.timestep) * self._n_frames
