"""A dynamic differential-drive robot in MJX: the go-to-goal task on wheels, mass and friction.

The role Gazebo's Turtlebot 2 played in seed 001: the same task, observation, features,
reward and disturbance as :mod:`jaxmdrl.envs.unicycle`, but the motion comes from rigid-body
dynamics (``assets/wheeled.xml``: a 6.3 kg chassis on two sphere wheels with friction and two
frictionless casters). The policy's command (u [m/s], omega [rad/s]) saturates smoothly at
the same limits as the unicycle's, the constant disturbance ``w_d`` [rad/s] is added to
omega, and the differential-drive kinematics turn it into wheel-speed targets for the two
velocity servos:

    w_left = (u - omega b / 2) / r,    w_right = (u + omega b / 2) / r,

r = 0.035 m, b = 0.23 m. The servos' torque limit, the wheels' inertia and the chassis's
mass make the response lag and saturate, which the kinematic model ignores. Each control
period (``dt`` = 0.1 s) runs ``dt / timestep`` MJX steps. The chassis pose (x, y, phi) is
read from the free joint.

CLI name: ``diffdrive`` (``jaxmdrl pgella --model diffdrive``); not to be confused with
:mod:`jaxmdrl.envs.diffdrive` (the RTE arena robot).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from jaxmdrl.envs import unicycle as _uni
from jaxmdrl.utils import dataclass, full_precision, static_field

ASSET = os.path.join(os.path.dirname(__file__), "assets", "wheeled.xml")
WHEEL_RADIUS = 0.035   # m
WHEEL_BASE = 0.23      # m


@dataclass
class WheeledConfig:
    """Static settings; the task box, limits, horizon and dt mirror :class:`UnicycleConfig`."""

    dt: float = static_field(default=0.1)
    horizon: int = static_field(default=50)
    u_max: float = static_field(default=0.7)
    omega_max: float = static_field(default=3.14159)
    goal_low: tuple = static_field(default=(1.0, -1.0))
    goal_high: tuple = static_field(default=(2.0, 1.0))
    disturbance_max: float = static_field(default=0.1)


_MODELS: dict = {}


def load_model() -> tuple[mujoco.MjModel, mjx.Model]:
    """(MuJoCo C model, MJX model) of ``assets/wheeled.xml``, loaded once (at import, so that
    no jit trace ever builds the device copy)."""
    if not _MODELS:
        m = mujoco.MjModel.from_xml_path(ASSET)
        _MODELS["m"], _MODELS["mx"] = m, mjx.put_model(m)
    return _MODELS["m"], _MODELS["mx"]


load_model()


def sample_tasks(key: jax.Array, n: int, cfg: WheeledConfig = WheeledConfig()) -> _uni.GoToGoalTask:
    """The unicycle's task distribution (goal box, disturbance in [-0.1, 0.1] rad/s)."""
    return _uni.sample_tasks(key, n, cfg)


def wheel_targets(cfg: WheeledConfig, action: jax.Array, disturbance: jax.Array) -> jax.Array:
    """Wheel-speed targets (left, right) [rad/s] for a command (u, omega) plus disturbance."""
    u = cfg.u_max * jnp.tanh(action[..., 0] / cfg.u_max)
    omega = cfg.omega_max * jnp.tanh(action[..., 1] / cfg.omega_max) + disturbance
    half = 0.5 * WHEEL_BASE * omega
    return jnp.stack([(u - half) / WHEEL_RADIUS, (u + half) / WHEEL_RADIUS], axis=-1)


def pose_of(d: mjx.Data) -> jax.Array:
    """Chassis pose (x [m], y [m], yaw [rad]) from the free joint's qpos."""
    qw, qx, qy, qz = d.qpos[3], d.qpos[4], d.qpos[5], d.qpos[6]
    yaw = jnp.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return jnp.stack([d.qpos[0], d.qpos[1], yaw])


def reset(m: mjx.Model, start: jax.Array) -> mjx.Data:
    """MJX data at rest at the start pose (x, y, phi)."""
    d = mjx.make_data(m)
    half = 0.5 * start[2]
    qpos = d.qpos.at[0].set(start[0]).at[1].set(start[1]).at[2].set(WHEEL_RADIUS)
    qpos = qpos.at[3].set(jnp.cos(half)).at[4:6].set(0.0).at[6].set(jnp.sin(half))
    return d.replace(qpos=qpos)


@full_precision  # no TensorFloat-32 in the physics on GPUs
def control_step(cfg: WheeledConfig, m: mjx.Model, d: mjx.Data, action: jax.Array,
                 disturbance: jax.Array) -> mjx.Data:
    """One control period: hold the wheel targets for ``dt / timestep`` MJX steps."""
    n_sub = max(1, int(round(cfg.dt / float(load_model()[0].opt.timestep))))
    d = d.replace(ctrl=wheel_targets(cfg, action, disturbance))
    return jax.lax.fori_loop(0, n_sub, lambda _, dd: mjx.step(m, dd), d)


def rollout(key: jax.Array, cfg: WheeledConfig, task: _uni.GoToGoalTask, theta: jax.Array,
            action_noise: float | jax.Array = 0.0) -> _uni.Rollout:
    """Roll a = theta^T phi(x) + N(0, action_noise^2) out for ``cfg.horizon`` control steps.

    Same outputs as :func:`jaxmdrl.envs.unicycle.rollout` (features (T, 4), noise (T, 2),
    rewards (T,) = -rho [m], poses (T+1, 3), ret)."""
    _, m = load_model()
    theta = jnp.reshape(theta, (_uni.N_FEATURES, _uni.N_ACTIONS))
    noise = action_noise * jax.random.normal(key, (cfg.horizon, _uni.N_ACTIONS))

    def body(d, eps):
        pose = pose_of(d)
        feats = _uni.aicardi_features(_uni.polar_state(pose, task.goal, task.goal_heading))
        d = control_step(cfg, m, d, feats @ theta + eps, task.disturbance)
        new_pose = pose_of(d)
        rho = _uni.polar_state(new_pose, task.goal, task.goal_heading)[0]
        return d, (feats, -rho, new_pose)

    d0 = reset(m, task.start)
    _, (feats, rewards, poses) = jax.lax.scan(body, d0, noise)
    poses = jnp.concatenate([task.start[None], poses], axis=0)
    return _uni.Rollout(features=feats, noise=noise, rewards=rewards, poses=poses,
                        ret=jnp.mean(rewards))
