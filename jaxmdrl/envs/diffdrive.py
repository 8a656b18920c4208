"""Velocity-controlled differential-drive robot in a walled 2-D arena (MJX).

The mobile robot of RTE (Chatzilygeroudis, Vassiliades & Mouret, RAS 2018, "a
velocity-controlled differential drive robot has to learn to navigate again after one of
the motors only achieves half of the desired velocity"), here in MuJoCo/MJX:
``assets/diffdrive.xml`` (its header comment gives every number).

An *action* is a pair of wheel commands ``w = (w_left, w_right)`` in [-1, 1], held for
``action_s`` seconds (default 1 s). Wheel angular speed = ``MAX_WHEEL_SPEED * gain * w``
[rad/s], where ``gain`` [2] is 1 for a healthy motor; the seed's damage is a motor that
delivers half the commanded velocity (``gain = 0.5``). Body velocity:
``v = r (wl + wr) / 2`` [m/s], ``omega = r (wr - wl) / axle`` [rad/s]; the env commands the
world-frame velocity ``(v cos theta, v sin theta, omega)`` to the model's velocity servos at
every physics step (0.02 s). Contacts with walls and obstacles are detected by MJX; a
rollout reports whether the robot's hull touched any of them.

Poses are ``(x [m], y [m], theta [rad])``. The outcome of an action from pose ``p0`` to
``p1`` is expressed in the robot frame at ``p0``: ``(dx, dy, dtheta)`` with dtheta wrapped to
(-pi, pi] (:func:`relative_outcome`).

Public API: :func:`load_model`, :func:`arena` (the planner's map read from the MJCF),
:func:`wheel_gains` (damages), :func:`rollout` (pure, jittable, one action from a pose),
:func:`evaluate` (MAP-Elites evaluation from the origin: fitness, descriptor, valid),
:func:`kinematic_rollout` (the same Euler recursion without contacts, a reference).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxmdrl.utils import check, dataclass, full_precision, static_field

XML_PATH = os.path.join(os.path.dirname(__file__), "assets", "diffdrive.xml")
WHEEL_RADIUS = 0.05      # [m]
AXLE = 0.35              # [m], distance between the wheels
MAX_WHEEL_SPEED = 10.0   # [rad/s] at command 1: 0.5 m/s straight, 2.86 rad/s on the spot
ACTION_S = 1.0           # [s], default duration of one action
DAMAGES = ("none", "left_half", "right_half")


@functools.cache
def load_model() -> mujoco.MjModel:
    """The native ``mujoco.MjModel`` of ``assets/diffdrive.xml`` (cached)."""
    return mujoco.MjModel.from_xml_path(XML_PATH)


@functools.cache
def _mjx_model():
    from mujoco import mjx

    with jax.ensure_compile_time_eval():
        return mjx.put_model(load_model())


@dataclass
class Arena:
    """The planner's map: axis-aligned boxes (walls and obstacles) and the robot's size.

    Attributes:
      boxes: [O, 4] (cx, cy, hx, hy) [m]: centre and half sizes of each box.
      low, high: [2] the free rectangle inside the walls [m].
      robot_radius: hull radius [m].
    """

    boxes: jax.Array
    low: jax.Array
    high: jax.Array
    robot_radius: float = static_field(default=0.15)


def arena() -> Arena:
    """The arena of ``diffdrive.xml``: every ``wall_*`` and ``obstacle_*`` geom as a box."""
    m = load_model()
    boxes = []
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.startswith(("wall_", "obstacle_")):
            check(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX, f"geom {name} must be a box")
            boxes.append([m.geom_pos[g, 0], m.geom_pos[g, 1], m.geom_size[g, 0], m.geom_size[g, 1]])
    boxes = np.asarray(boxes, np.float32)
    walls = boxes[:4]
    low = np.array([walls[:, 0].min() + walls[:, 2].min(), walls[:, 1].min() + walls[:, 3].min()])
    high = -low
    hull = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "hull")
    return Arena(jnp.asarray(boxes), jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32),
                 robot_radius=float(m.geom_size[hull, 0]))


def wheel_gains(damage: str = "none") -> jax.Array:
    """[2] motor gains (left, right): ``"left_half"`` = the left motor delivers half the
    commanded velocity (the seed's damage)."""
    check(damage in DAMAGES, f"unknown damage {damage!r}; choose one of {', '.join(DAMAGES)}")
    return jnp.asarray({"none": (1.0, 1.0), "left_half": (0.5, 1.0),
                        "right_half": (1.0, 0.5)}[damage], jnp.float32)


def body_velocity(wheels: jax.Array, gains: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(v [m/s], omega [rad/s]) of wheel commands [..., 2] in [-1, 1] with motor gains [2]."""
    w = jnp.clip(wheels, -1.0, 1.0) * gains * MAX_WHEEL_SPEED
    return WHEEL_RADIUS * (w[..., 0] + w[..., 1]) / 2.0, WHEEL_RADIUS * (w[..., 1] - w[..., 0]) / AXLE


def num_steps(action_s: float = ACTION_S) -> int:
    dt = float(load_model().opt.timestep)
    n = int(round(action_s / dt))
    check(n >= 1 and abs(n * dt - action_s) < 1e-9,
          f"action_s={action_s} must be a positive multiple of the timestep {dt} s")
    return n


@dataclass
class Rollout:
    """One action on the robot. ``pose`` [T, 3] after each physics step (T = action_s / dt),
    ``collided``: the hull touched a wall or an obstacle at some step."""

    pose: jax.Array
    collided: jax.Array

    @property
    def final(self) -> jax.Array:
        return self.pose[..., -1, :]


@full_precision  # no TensorFloat-32 in the physics on GPUs
def rollout(pose: jax.Array, wheels: jax.Array, gains: jax.Array,
            action_s: float = ACTION_S) -> Rollout:
    """Simulate one action in MJX from ``pose`` [3]. Pure and jittable; vmap for batches.

    Args:
      pose: [3] (x, y, theta) start pose.
      wheels: [2] wheel commands in [-1, 1] (clipped).
      gains: [2] motor gains (:func:`wheel_gains`).
      action_s: duration [s] (static).
    """
    from mujoco import mjx

    mx = _mjx_model()
    d0 = mjx.make_data(mx).replace(qpos=jnp.asarray(pose, jnp.float32))
    v, omega = body_velocity(wheels, gains)

    def step(d, _):
        th = d.qpos[2]
        d = d.replace(ctrl=jnp.stack([v * jnp.cos(th), v * jnp.sin(th), omega]))
        d = mjx.step(mx, d)
        hit = jnp.min(d._impl.contact.dist) < 0.0
        return d, (d.qpos, hit)

    _, (poses, hits) = jax.lax.scan(step, d0, None, length=num_steps(action_s))
    return Rollout(poses, jnp.any(hits))


def kinematic_rollout(pose: jax.Array, wheels: jax.Array, gains: jax.Array,
                      action_s: float = ACTION_S) -> jax.Array:
    """The model's motion without contacts: semi-implicit Euler of the unicycle,
    ``theta_{k+1} = theta_k + dt omega``, ``x_{k+1} = x_k + dt v cos(theta_k)`` (MuJoCo's
    Euler with deadbeat velocity servos). Returns poses [T, 3]."""
    dt = float(load_model().opt.timestep)
    v, omega = body_velocity(wheels, gains)

    def step(p, _):
        p = p + dt * jnp.stack([v * jnp.cos(p[2]), v * jnp.sin(p[2]), omega])
        return p, p

    return jax.lax.scan(step, jnp.asarray(pose, jnp.float32), None,
                        length=num_steps(action_s))[1]


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def relative_outcome(pose0: jax.Array, pose1: jax.Array) -> jax.Array:
    """(dx, dy, dtheta) [..., 3] of ``pose1`` in the robot frame at ``pose0``."""
    c, s = jnp.cos(pose0[..., 2]), jnp.sin(pose0[..., 2])
    d = pose1[..., :2] - pose0[..., :2]
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                      wrap_angle(pose1[..., 2] - pose0[..., 2])], axis=-1)


def arc_fitness(outcome: jax.Array) -> jax.Array:
    """RTE's repertoire fitness: -|wrap(dtheta - 2 atan2(dy, dx))|, minus the angle between
    the final heading and the tangent of the circular arc leaving the start along the
    heading and passing through the end point (0 is best)."""
    return -jnp.abs(wrap_angle(outcome[..., 2] - 2.0 * jnp.arctan2(outcome[..., 1], outcome[..., 0])))


@functools.cache
def descriptor_bounds(action_s: float = ACTION_S) -> tuple[np.ndarray, np.ndarray]:
    """Bounds (low [3], high [3]) of the (dx, dy, dtheta) descriptor: the extremes over a
    dense 61 x 61 sweep of wheel commands of the kinematic model, widened by 5%."""
    w = np.linspace(-1.0, 1.0, 61)
    g = np.stack(np.meshgrid(w, w, indexing="ij"), -1).reshape(-1, 2)
    with jax.ensure_compile_time_eval():
        ends = jax.vmap(lambda c: kinematic_rollout(jnp.zeros(3), c, jnp.ones(2), action_s)[-1])(
            jnp.asarray(g, jnp.float32))
        out = np.asarray(relative_outcome(jnp.zeros(3), ends))
    lo, hi = out.min(0), out.max(0)
    pad = 0.05 * (hi - lo)
    return (lo - pad).astype(np.float32), (hi + pad).astype(np.float32)


def evaluate_fn(genotypes: jax.Array, gains: jax.Array | None = None,
                action_s: float = ACTION_S, backend: str = "mjx"):
    """Pure jittable MAP-Elites evaluation of wheel commands [B, 2] from the origin
    (0, 0, 0): returns (fitness [B] = :func:`arc_fitness`, descriptors [B, 3] =
    (dx, dy, dtheta), valid [B]: finite and collision-free).

    ``backend``: ``"mjx"`` (the MJCF model) or ``"kinematic"`` (:func:`kinematic_rollout`,
    the same motion without contacts; exact from the origin, where nothing is in reach).
    """
    gains = wheel_gains("none") if gains is None else gains
    if backend == "kinematic":
        finals = jax.vmap(lambda w: kinematic_rollout(jnp.zeros(3), w, gains, action_s)[-1])(
            genotypes)
        collided = jnp.zeros(genotypes.shape[0], bool)
    else:
        check(backend == "mjx", f"backend must be 'mjx' or 'kinematic', got {backend!r}")
        ro = jax.vmap(lambda w: rollout(jnp.zeros(3), w, gains, action_s))(genotypes)
        finals, collided = ro.final, ro.collided
    desc = relative_outcome(jnp.zeros(3), finals)
    valid = jnp.all(jnp.isfinite(desc), axis=-1) & ~collided
    return arc_fitness(desc), jnp.where(valid[:, None], desc, 0.0), valid


def evaluate(genotypes, damage: str = "none", action_s: float = ACTION_S,
             backend: str = "mjx"):
    """MAP-Elites evaluation from the origin (see :func:`evaluate_fn`), jitted, from
    host arrays ``genotypes`` [B, 2] in [-1, 1]."""
    g = np.asarray(genotypes, np.float32)
    check(g.ndim == 2 and g.shape[1] == 2, f"genotypes must be [B, 2], got {g.shape}")
    check(backend in ("mjx", "kinematic"), f"backend must be 'mjx' or 'kinematic', got {backend!r}")
    return _evaluate_jit(jnp.asarray(g), wheel_gains(damage), action_s, backend)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _evaluate_jit(genotypes, gains, action_s, backend):
    return evaluate_fn(genotypes, gains, action_s, backend)


__all__ = [
    "XML_PATH", "WHEEL_RADIUS", "AXLE", "MAX_WHEEL_SPEED", "ACTION_S", "DAMAGES",
    "Arena", "Rollout", "arena", "arc_fitness", "body_velocity",
    "descriptor_bounds", "evaluate", "evaluate_fn", "kinematic_rollout",
    "load_model", "num_steps", "relative_outcome", "rollout", "wheel_gains", "wrap_angle",
]
