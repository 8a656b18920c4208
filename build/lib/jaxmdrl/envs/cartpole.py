"""Cart-pole swing-up with PILCO's parameters (Deisenroth & Rasmussen 2011; Black-DROPS).

The system is ``assets/cartpole.xml`` stepped by MJX: cart M = 0.5 kg, pole m = 0.5 kg a
uniform rod of length l = 0.5 m, cart friction b = 0.1 N/(m/s), g = 9.82 m/s^2, force
limit 10 N, control period 0.1 s (10 RK4 physics steps of 0.01 s), T = 4 s (40 steps),
initial state N(0, 0.001^2), observation noise sigma = 0.01 on every coordinate.

State ``s = (x [m], theta [rad], xdot [m/s], thetadot [rad/s])``; theta = 0 hangs down,
theta = pi is upright. Model/policy input (Black-DROPS ``transform_state``):
``(x, xdot, thetadot, cos theta, sin theta)`` with policy input limits (5, 5, 10, 1, 1).

Reward (Black-DROPS docs, PILCO's saturating cost as a reward):
``r(s) = exp(-0.5 d^2 / 0.25^2)`` with ``d`` the distance of the pole tip
``(x - l sin theta, -l cos theta)`` to the upright target ``(0, l)``.

Analytic model (the same equations, Lagrangian of a cart and a uniform rod), with
parameters ``phi = (M, m, l, b)``::

    a = l/2, I = m l^2/12
    [M+m          -m a cos th] [xdd ]   [u - b xd - m a sin th thd^2]
    [-m a cos th  m a^2 + I  ] [thdd] = [-m g a sin th              ]
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl.envs._episodic import EpisodicTask
from jaxmdrl.utils import dataclass

GRAVITY = 9.82
POLE_LENGTH = 0.5
REWARD_WIDTH = 0.25


@dataclass
class CartPole(EpisodicTask):
    """Cart-pole swing-up task (static config; see the module docstring). The defaults of
    :class:`EpisodicTask` are the cart-pole's: control period 0.1 s, T = 4 s, observation
    noise 0.01, initial sigma 0.001, MJX backend."""

    ASSET = "cartpole"
    NQ = 2
    ANGLE_QPOS = (1,)
    MAX_U = 10.0
    PHI_NAMES = ("cart_mass", "pole_mass", "pole_length", "friction")
    PHI_TRUE = (0.5, 0.5, 0.5, 0.1)

    def init_qpos(self) -> np.ndarray:
        return np.zeros(2)

    def policy_input_limits(self) -> tuple:
        return (5.0, 5.0, 10.0, 1.0, 1.0)

    def tip(self, s: jax.Array) -> jax.Array:
        """Pole-tip position (x, z) [..., 2] in m (the MJCF site ``tip``)."""
        x, th = s[..., 0], s[..., 1]
        return jnp.stack([x - POLE_LENGTH * jnp.sin(th), -POLE_LENGTH * jnp.cos(th)], axis=-1)

    def reward(self, s: jax.Array) -> jax.Array:
        tip = self.tip(s)
        d2 = tip[..., 0] ** 2 + (tip[..., 1] - POLE_LENGTH) ** 2
        return jnp.exp(-0.5 * d2 / REWARD_WIDTH**2)

    def qacc(self, q, qd, u, phi):
        mc, mp, length, b = phi[0], phi[1], phi[2], phi[3]
        th, xd, thd = q[1], qd[0], qd[1]
        a = 0.5 * length
        inertia = mp * length**2 / 12.0
        c, s = jnp.cos(th), jnp.sin(th)
        m11 = mc + mp
        m12 = -mp * a * c
        m22 = mp * a**2 + inertia
        f1 = u[0] - b * xd - mp * a * s * thd**2
        f2 = -mp * GRAVITY * a * s
        det = m11 * m22 - m12 * m12
        return jnp.stack([(m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det])
