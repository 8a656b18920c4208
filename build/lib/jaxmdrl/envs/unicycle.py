"""Kinematic unicycle driving to a goal, seen in polar coordinates (rho, gamma, psi).

The go-to-goal task of seed 001 (Fig. 2) on the kinematic model of Aicardi, Casalino,
Balestrino & Bicchi (1995):

    x' = u cos(phi),   y' = u sin(phi),   phi' = omega + w_d

with a constant disturbance ``w_d`` [rad/s] added to the commanded angular velocity
(drawn per robot uniformly from [-0.1, 0.1], seed §4). The robot sees the goal in
polar coordinates (reference/pgella-discrepancy.md A.4):

- ``rho``   [m]   distance robot -> goal (Aicardi's e),
- ``psi``   [rad] direction of the robot->goal vector in the goal frame (Aicardi's theta),
- ``gamma`` [rad] that direction in the robot frame, psi + goal_heading - phi
  (Aicardi's alpha, the bearing error).

The policy is linear in the seed's nonlinear features (equation 3), derived from the
Aicardi steering law u = k1 rho cos(gamma), omega = k2 gamma + k1 (cos g sin g / g)(g + h psi):

    phi(x) = (rho cos gamma,  gamma,  cos(gamma) sin(gamma) / gamma * (gamma + psi),  1)
    a = (u, omega) = theta^T phi(x),    theta in R^{F x A}, F = 4, A = 2 (D = 8).

The constant feature lets the policy cancel the disturbance (omega bias = -w_d).

Reward per step is ``-rho`` after the step (metres); a rollout's return is the average
per-step reward (seed eq. 1). The state is integrated in Cartesian coordinates (midpoint
heading, ``dt`` seconds per step) so nothing is singular at the goal; the observation is
the polar triple. Commands saturate smoothly (tanh) at Turtlebot-2-like limits
(|u| < 0.7 m/s, |omega| < pi rad/s), which keeps the return smooth in theta for finite
differences.

Every function is pure and jittable; batches are a ``jax.vmap`` away.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxmdrl.utils import dataclass, static_field

N_FEATURES = 4
N_ACTIONS = 2


@dataclass
class UnicycleConfig:
    """Static settings of the go-to-goal task (changing one recompiles)."""

    dt: float = static_field(default=0.1)          # s per control step
    horizon: int = static_field(default=50)        # steps per rollout (seed §4.1)
    u_max: float = static_field(default=0.7)       # m/s
    omega_max: float = static_field(default=3.14159)  # rad/s
    goal_low: tuple = static_field(default=(1.0, -1.0))   # m, goal box (x, y)
    goal_high: tuple = static_field(default=(2.0, 1.0))
    disturbance_max: float = static_field(default=0.1)    # rad/s, |w_d| bound (seed §4)


@dataclass
class GoToGoalTask:
    """One robot's task: its goal and its constant angular-velocity disturbance.

    ``goal`` (2,) [m], ``goal_heading`` () [rad], ``disturbance`` () [rad/s]; ``start``
    (3,) start pose (x [m], y [m], phi [rad]). Batched tasks have a leading axis.
    """

    goal: jax.Array
    goal_heading: jax.Array
    disturbance: jax.Array
    start: jax.Array


def sample_tasks(key: jax.Array, n: int, cfg: UnicycleConfig = UnicycleConfig()) -> GoToGoalTask:
    """``n`` robots, each with a goal uniform in the goal box and a disturbance uniform
    in [-disturbance_max, disturbance_max]; all start at the origin facing +x (seed §4.1)."""
    key_goal, key_dist = jax.random.split(key)
    lo, hi = jnp.asarray(cfg.goal_low), jnp.asarray(cfg.goal_high)
    goal = jax.random.uniform(key_goal, (n, 2), minval=lo, maxval=hi)
    dist = jax.random.uniform(key_dist, (n,), minval=-cfg.disturbance_max,
                              maxval=cfg.disturbance_max)
    return GoToGoalTask(goal=goal, goal_heading=jnp.zeros((n,)), disturbance=dist,
                        start=jnp.zeros((n, 3)))


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle wrapped to [-pi, pi)."""
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def polar_state(pose: jax.Array, goal: jax.Array, goal_heading: jax.Array) -> jax.Array:
    """(rho [m], gamma [rad], psi [rad]) of a pose (x, y, phi) relative to the goal."""
    delta = goal - pose[..., :2]
    rho = jnp.sqrt(jnp.sum(delta**2, axis=-1) + 1e-12)
    bearing = jnp.arctan2(delta[..., 1], delta[..., 0])
    psi = wrap_angle(bearing - goal_heading)
    gamma = wrap_angle(bearing - pose[..., 2])
    return jnp.stack([rho, gamma, psi], axis=-1)


def aicardi_features(obs: jax.Array) -> jax.Array:
    """The seed's nonlinear features (eq. 3) of a polar state ``obs`` (..., 3) -> (..., 4)."""
    rho, gamma, psi = obs[..., 0], obs[..., 1], obs[..., 2]
    small = jnp.abs(gamma) < 1e-6
    sinc = jnp.where(small, 1.0, jnp.sin(gamma) / jnp.where(small, 1.0, gamma))
    return jnp.stack([rho * jnp.cos(gamma), gamma, jnp.cos(gamma) * sinc * (gamma + psi),
                      jnp.ones_like(rho)], axis=-1)


def aicardi_theta(k1: float = 1.0, k2: float = 3.0, h: float = 1.0, bias: float = 0.0) -> jax.Array:
    """theta (F, A) = (4, 2) reproducing the Aicardi law with gains k1 (Aicardi's gamma),
    k2 (Aicardi's k) and h = 1 (the seed's feature fixes h), plus an omega bias [rad/s].
    ``h`` other than 1 is not representable with eq. 3 and is rejected."""
    if h != 1.0:
        raise ValueError("the seed's features fix h = 1")
    return jnp.array([[k1, 0.0], [0.0, k2], [0.0, k1], [0.0, bias]])


def step(cfg: UnicycleConfig, pose: jax.Array, action: jax.Array,
         disturbance: jax.Array) -> jax.Array:
    """Pose (3,) after one control period with command ``action`` = (u [m/s], omega [rad/s]).

    The command saturates smoothly at the robot's limits (c_max tanh(c / c_max)), then the
    disturbance is added to omega.
    """
    u = cfg.u_max * jnp.tanh(action[..., 0] / cfg.u_max)
    omega = cfg.omega_max * jnp.tanh(action[..., 1] / cfg.omega_max) + disturbance
    phi_mid = pose[..., 2] + 0.5 * cfg.dt * omega
    return jnp.stack([pose[..., 0] + cfg.dt * u * jnp.cos(phi_mid),
                      pose[..., 1] + cfg.dt * u * jnp.sin(phi_mid),
                      wrap_angle(pose[..., 2] + cfg.dt * omega)], axis=-1)


@dataclass
class Rollout:
    """One rollout of T = horizon steps.

    ``features`` (T, F) phi(x_h); ``noise`` (T, A) the Gaussian action noise eps_h
    (a_h = theta^T phi + eps_h); ``rewards`` (T,) [-m]; ``poses`` (T+1, 3);
    ``ret`` () average per-step reward (seed eq. 1).
    """

    features: jax.Array
    noise: jax.Array
    rewards: jax.Array
    poses: jax.Array
    ret: jax.Array


def rollout(key: jax.Array, cfg: UnicycleConfig, task: GoToGoalTask, theta: jax.Array,
            action_noise: float | jax.Array = 0.0) -> Rollout:
    """Roll the linear-Gaussian policy a = theta^T phi(x) + N(0, action_noise^2) out from
    the task's start for ``cfg.horizon`` steps. ``theta`` is (F, A) or flat (F*A,)."""
    theta = jnp.reshape(theta, (N_FEATURES, N_ACTIONS))
    noise = action_noise * jax.random.normal(key, (cfg.horizon, N_ACTIONS))

    def body(pose, eps):
        feats = aicardi_features(polar_state(pose, task.goal, task.goal_heading))
        action = feats @ theta + eps
        new_pose = step(cfg, pose, action, task.disturbance)
        rho = polar_state(new_pose, task.goal, task.goal_heading)[0]
        return new_pose, (feats, -rho, new_pose)

    _, (feats, rewards, poses) = jax.lax.scan(body, task.start, noise)
    poses = jnp.concatenate([task.start[None], poses], axis=0)
    return Rollout(features=feats, noise=noise, rewards=rewards, poses=poses,
                   ret=jnp.mean(rewards))
