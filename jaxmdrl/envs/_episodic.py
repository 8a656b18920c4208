"""Shared machinery of the episodic control tasks (cart-pole, pendubot).

A task is a static, hashable config object (a subclass of :class:`EpisodicTask`) that
describes one MJCF system of ``jaxmdrl/envs/assets``: its control period, horizon,
torque/force limit, observation noise, initial state, reward, and an analytic model of
the same equations (used as a differentiable, parameterised prior by GP-MI).

The "real" system is stepped by MJX (``backend="mjx"``, the MJCF model, physics
sub-steps inside each control period, RK4 like the asset's ``<option>``) or, for fast
tests and ablations, by the analytic model with the true parameters
(``backend="analytic"``, the same RK4 sub-steps). A learner touches the system only
episode by episode through :meth:`EpisodicTask.run_episode`.

States are ``s = (qpos, qvel)`` of shape ``(S,) = (2 nq,)`` in the MJCF's units.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl.utils import dataclass, full_precision, static_field

_ASSETS = os.path.join(os.path.dirname(__file__), "assets")


@functools.cache
def mj_model(asset: str):
    """The native ``mujoco.MjModel`` of ``assets/<asset>.xml`` (cached)."""
    import mujoco

    return mujoco.MjModel.from_xml_path(os.path.join(_ASSETS, f"{asset}.xml"))


@functools.cache
def _mjx_model(asset: str):
    from mujoco import mjx

    # may be first called inside a jit trace: build concrete arrays, never cache tracers
    with jax.ensure_compile_time_eval():
        return mjx.put_model(mj_model(asset))


def rk4(f: Callable, s: jax.Array, h: float) -> jax.Array:
    """One classical Runge-Kutta-4 step of ds/dt = f(s) with step ``h`` (MuJoCo's RK4)."""
    k1 = f(s)
    k2 = f(s + 0.5 * h * k1)
    k3 = f(s + 0.5 * h * k2)
    k4 = f(s + h * k3)
    return s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@dataclass
class Episode:
    """One episode on the system.

    ``obs [T+1, S]`` observed (noisy) states, ``states [T+1, S]`` true states,
    ``actions [T, A]`` the commanded (clipped) actions, ``rewards [T]`` the reward of
    the true state reached after each step.
    """

    obs: jax.Array
    states: jax.Array
    actions: jax.Array
    rewards: jax.Array


@dataclass
class EpisodicTask:
    """Static config common to the episodic tasks (all fields static, hashable).

    Subclasses set the class-level constants ``ASSET``, ``NQ``, ``ANGLE_QPOS`` (indices
    of qpos entries that are angles), ``MAX_U`` and ``PHI_NAMES``/``PHI_TRUE``, and
    implement :meth:`qacc` (the analytic equations), :meth:`reward`, :meth:`init_qpos`
    and :meth:`policy_input_limits`.
    """

    control_dt: float = static_field(default=0.1)
    horizon_s: float = static_field(default=4.0)
    obs_noise: float = static_field(default=0.01)
    init_std: float = static_field(default=0.001)
    backend: str = static_field(default="mjx")

    ASSET: ClassVar[str] = ""
    NQ: ClassVar[int] = 0
    ANGLE_QPOS: ClassVar[tuple] = ()
    MAX_U: ClassVar[float] = 1.0
    PHI_NAMES: ClassVar[tuple] = ()
    PHI_TRUE: ClassVar[tuple] = ()

    # ---- sizes -----------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return 2 * self.NQ

    @property
    def action_dim(self) -> int:
        return 1

    @property
    def horizon(self) -> int:
        """Number of control steps T of an episode."""
        return int(round(self.horizon_s / self.control_dt))

    @property
    def physics_dt(self) -> float:
        return float(mj_model(self.ASSET).opt.timestep)

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        n = int(round(self.control_dt / self.physics_dt))
        assert abs(n * self.physics_dt - self.control_dt) < 1e-9, "control_dt must be a multiple"
        return n

    @property
    def model_input_dim(self) -> int:
        """Size of :meth:`model_input` (each angle becomes a (cos, sin) pair)."""
        return self.state_dim + len(self.ANGLE_QPOS)

    @property
    def phi_true(self) -> jax.Array:
        return jnp.asarray(self.PHI_TRUE, dtype=jnp.result_type(float))

    # ---- the task --------------------------------------------------------------
    def init_qpos(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def reward(self, s: jax.Array) -> jax.Array:  # pragma: no cover - abstract
        """Saturating reward of the state ``s [..., S]`` (in [0, 1])."""
        raise NotImplementedError

    def qacc(self, q: jax.Array, qd: jax.Array, u: jax.Array, phi: jax.Array) -> jax.Array:
        """Analytic joint accelerations [NQ] for parameters ``phi``.  # pragma: no cover"""
        raise NotImplementedError

    def policy_input_limits(self) -> tuple:  # pragma: no cover - abstract
        raise NotImplementedError

    def reset(self, key: jax.Array) -> jax.Array:
        """Initial true state [S]: ``(init_qpos, 0) + N(0, init_std^2)``."""
        s0 = jnp.concatenate([jnp.asarray(self.init_qpos(), jnp.result_type(float)),
                              jnp.zeros(self.NQ)])
        return s0 + self.init_std * jax.random.normal(key, s0.shape)

    def observe(self, key: jax.Array, s: jax.Array) -> jax.Array:
        """Noisy observation of ``s [..., S]``: ``s + N(0, obs_noise^2)``."""
        return s + self.obs_noise * jax.random.normal(key, s.shape)

    def clip_action(self, u: jax.Array) -> jax.Array:
        return jnp.clip(u, -self.MAX_U, self.MAX_U)

    # ---- models of the state -> features ---------------------------------------
    def model_input(self, s: jax.Array) -> jax.Array:
        """Features [..., model_input_dim] of ``s [..., S]``: non-angle coordinates, then
        (cos, sin) of each angle (Black-DROPS ``transform_state``)."""
        idx = [i for i in range(self.state_dim) if i not in self.ANGLE_QPOS]
        parts = [s[..., jnp.asarray(idx)]]
        ang = s[..., jnp.asarray(self.ANGLE_QPOS)]
        parts += [jnp.cos(ang), jnp.sin(ang)]
        return jnp.concatenate(parts, axis=-1)

    def state_from_input(self, z: jax.Array) -> jax.Array:
        """Inverse of :meth:`model_input` (angles by atan2), ``z [..., F] -> s [..., S]``."""
        idx = [i for i in range(self.state_dim) if i not in self.ANGLE_QPOS]
        na = len(self.ANGLE_QPOS)
        nz = len(idx)
        ang = jnp.arctan2(z[..., nz + na: nz + 2 * na], z[..., nz: nz + na])
        s = jnp.zeros(z.shape[:-1] + (self.state_dim,), z.dtype)
        s = s.at[..., jnp.asarray(idx)].set(z[..., :nz])
        return s.at[..., jnp.asarray(self.ANGLE_QPOS)].set(ang)

    # ---- dynamics --------------------------------------------------------------
    def analytic_step(self, s: jax.Array, u: jax.Array, phi: jax.Array | None = None) -> jax.Array:
        """One control period of the analytic model: ``substeps`` RK4 steps of
        ds/dt = (qd, qacc(q, qd, clip(u), phi)). ``s [S]``, ``u [A]``, ``phi [len(PHI_NAMES)]``
        (default: the true parameters). Differentiable in ``s``, ``u`` and ``phi``."""
        phi = self.phi_true if phi is None else phi
        u = self.clip_action(u)
        nq = self.NQ

        def f(x):
            return jnp.concatenate([x[nq:], self.qacc(x[:nq], x[nq:], u, phi)])

        h = self.physics_dt
        return jax.lax.fori_loop(0, self.substeps, lambda i, x: rk4(f, x, h), s)

    @full_precision  # no TensorFloat-32 in the physics on GPUs
    def mjx_step(self, s: jax.Array, u: jax.Array) -> jax.Array:
        """One control period stepped by MJX on the MJCF model (``substeps`` mjx.step)."""
        from mujoco import mjx

        m = _mjx_model(self.ASSET)
        nq = self.NQ
        d = mjx.make_data(m)
        d = d.replace(qpos=s[:nq].astype(d.qpos.dtype), qvel=s[nq:].astype(d.qvel.dtype),
                      ctrl=self.clip_action(u).astype(d.ctrl.dtype))
        d = jax.lax.fori_loop(0, self.substeps, lambda i, dd: mjx.step(m, dd), d)
        return jnp.concatenate([d.qpos, d.qvel]).astype(s.dtype)

    def step(self, s: jax.Array, u: jax.Array) -> jax.Array:
        """One control period of the "real" system (the configured backend)."""
        if self.backend == "mjx":
            return self.mjx_step(s, u)
        return self.analytic_step(s, u)

    # ---- one episode on the system ---------------------------------------------
    def run_episode(self, key: jax.Array, policy: Callable, params=None) -> Episode:
        """Run the policy ``policy(key, params, obs [S]) -> u [A]`` for ``horizon``
        steps from :meth:`reset`; the policy sees noisy observations only."""
        key_reset, key_obs0, key_steps = jax.random.split(key, 3)
        s0 = self.reset(key_reset)
        o0 = self.observe(key_obs0, s0)

        # the key travels in the carry (scanning over split keys trips the key-reuse
        # checker under vmap)
        def body(carry, _):
            s, o, k = carry
            k, key_pol, key_obs = jax.random.split(k, 3)
            u = self.clip_action(policy(key_pol, params, o))
            s1 = self.step(s, u)
            o1 = self.observe(key_obs, s1)
            return (s1, o1, k), (s1, o1, u, self.reward(s1))

        _, (ss, oo, uu, rr) = jax.lax.scan(body, (s0, o0, key_steps), None, length=self.horizon)
        return Episode(obs=jnp.concatenate([o0[None], oo]),
                       states=jnp.concatenate([s0[None], ss]), actions=uu, rewards=rr)

    def random_action(self, key: jax.Array, params=None, obs=None) -> jax.Array:
        """Uniform action in [-MAX_U, MAX_U] (the random first episode)."""
        return jax.random.uniform(key, (self.action_dim,), minval=-self.MAX_U, maxval=self.MAX_U)

    def solved(self, rewards: jax.Array, tol: float = 0.1) -> jax.Array:
        """Acceptance criterion on rewards ``[..., T]``: the mean reward over the last second
        is within ``tol`` of the best achievable (1 per step, pole/tip at the target)."""
        k = max(1, int(round(1.0 / self.control_dt)))
        return jnp.mean(rewards[..., -k:], axis=-1) >= 1.0 - tol

    def as_brax_env(self):
        """This task as a ``brax.envs.base.Env`` (actions in [-1, 1], scaled by MAX_U)."""
        return BraxTaskEnv(self)


def _brax_env_class():
    from brax.envs.base import Env, State

    class _BraxTaskEnv(Env):
        """A thin brax ``Env`` around an :class:`EpisodicTask` (MJX backend).

        Observations are the noisy model features (angles as cos/sin); actions in
        [-1, 1] are scaled by the force/torque limit; ``done`` is never set (wrap with
        brax's episode wrapper using ``episode_length = task.horizon``).
        """

        def __init__(self, task):
            self.task = task

        def reset(self, rng):
            key_reset, key_obs, key_next = jax.random.split(rng, 3)
            s = self.task.reset(key_reset)
            obs = self.task.model_input(self.task.observe(key_obs, s))
            zero = jnp.zeros(())
            return State(pipeline_state=s, obs=obs, reward=zero, done=zero, metrics={},
                         info={"rng": key_next})

        def step(self, state, action):
            key_obs, key_next = jax.random.split(state.info["rng"])
            u = self.task.MAX_U * jnp.clip(action, -1.0, 1.0)
            s1 = self.task.step(state.pipeline_state, u)
            obs = self.task.model_input(self.task.observe(key_obs, s1))
            info = dict(state.info)
            info["rng"] = key_next
            return state.replace(pipeline_state=s1, obs=obs, reward=self.task.reward(s1),
                                 info=info)

        @property
        def observation_size(self):
            return self.task.model_input_dim

        @property
        def action_size(self):
            return self.task.action_dim

        @property
        def backend(self):
            return "mjx"

    return _BraxTaskEnv


def BraxTaskEnv(task):  # noqa: N802 - a factory that looks like a class
    """Build the brax ``Env`` of ``task`` (brax is imported lazily)."""
    return _brax_env_class()(task)
