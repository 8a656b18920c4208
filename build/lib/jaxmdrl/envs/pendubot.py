"""Pendubot swing-up with the parameters of Black-DROPS / GP-MI (pendubot.cpp).

The system is ``assets/pendubot.xml`` stepped by MJX: two uniform links m1 = m2 = 0.5 kg,
l1 = l2 = 0.5 m (I = m l^2/12 about the centre), joint friction b1 = b2 = 0.1 N m/(rad/s),
g = 9.82 m/s^2, shoulder torque limit 3.5 N m, elbow passive; control period 0.05 s
(10 RK4 physics steps of 0.005 s), T = 2.5 s (50 steps); start hanging, q = (pi, 0) with
sigma = 0.001, observation noise 0.01.

State ``s = (q1, q2, q1dot, q2dot)``: q1 the absolute shoulder angle from upright, q2 the
elbow angle relative to link 1; q = (0, 0) is upright. Model/policy input:
``(q1dot, q2dot, cos q1, cos q2, sin q1, sin q2)``; policy input limits (10, 10, 1, 1, 1, 1).

Reward (GP-MI): ``r(s) = exp(-0.5 d^2 / 0.5^2)``, ``d`` the distance of the tip
``(l1 sin q1 + l2 sin(q1+q2), l1 cos q1 + l2 cos(q1+q2))`` to ``(0, l1 + l2)``.

Analytic model, parameters ``phi_M = (m1, m2, l1, l2)`` (GP-MI's prior), frictions
fixed at 0.1; with a_i = l_i/2, I_i = m_i l_i^2/12, c2 = cos q2, h = m2 l1 a2::

    M11 = m1 a1^2 + I1 + m2 (l1^2 + a2^2 + 2 l1 a2 c2) + I2
    M12 = m2 (a2^2 + l1 a2 c2) + I2,     M22 = m2 a2^2 + I2
    C   = (-h sin q2 (2 q1d q2d + q2d^2),  h sin q2 q1d^2)
    G   = (-(m1 a1 + m2 l1) g sin q1 - m2 a2 g sin(q1+q2),  -m2 a2 g sin(q1+q2))
    M qdd = (u, 0) - b qd - C - G
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl.envs._episodic import EpisodicTask
from jaxmdrl.utils import dataclass, static_field

GRAVITY = 9.82
FRICTION = 0.1
LINK_LENGTHS = (0.5, 0.5)
REWARD_WIDTH = 0.5


@dataclass
class Pendubot(EpisodicTask):
    """Pendubot swing-up task (static config; see the module docstring)."""

    control_dt: float = static_field(default=0.05)
    horizon_s: float = static_field(default=2.5)

    ASSET = "pendubot"
    NQ = 2
    ANGLE_QPOS = (0, 1)
    MAX_U = 3.5
    PHI_NAMES = ("m1", "m2", "l1", "l2")
    PHI_TRUE = (0.5, 0.5, 0.5, 0.5)

    def init_qpos(self) -> np.ndarray:
        return np.array([np.pi, 0.0])

    def policy_input_limits(self) -> tuple:
        return (10.0, 10.0, 1.0, 1.0, 1.0, 1.0)

    def tip(self, s: jax.Array) -> jax.Array:
        """Tip of link 2 (x, z) [..., 2] in m (the MJCF site ``tip``)."""
        l1, l2 = LINK_LENGTHS
        q1, q12 = s[..., 0], s[..., 0] + s[..., 1]
        return jnp.stack([l1 * jnp.sin(q1) + l2 * jnp.sin(q12),
                          l1 * jnp.cos(q1) + l2 * jnp.cos(q12)], axis=-1)

    def reward(self, s: jax.Array) -> jax.Array:
        tip = self.tip(s)
        d2 = tip[..., 0] ** 2 + (tip[..., 1] - sum(LINK_LENGTHS)) ** 2
        return jnp.exp(-0.5 * d2 / REWARD_WIDTH**2)

    def qacc(self, q, qd, u, phi):
        m1, m2, l1, l2 = phi[0], phi[1], phi[2], phi[3]
        a1, a2 = 0.5 * l1, 0.5 * l2
        i1, i2 = m1 * l1**2 / 12.0, m2 * l2**2 / 12.0
        c2, s2 = jnp.cos(q[1]), jnp.sin(q[1])
        s1, s12 = jnp.sin(q[0]), jnp.sin(q[0] + q[1])
        h = m2 * l1 * a2
        m11 = m1 * a1**2 + i1 + m2 * (l1**2 + a2**2 + 2.0 * l1 * a2 * c2) + i2
        m12 = m2 * (a2**2 + l1 * a2 * c2) + i2
        m22 = m2 * a2**2 + i2
        cor1 = -h * s2 * (2.0 * qd[0] * qd[1] + qd[1] ** 2)
        cor2 = h * s2 * qd[0] ** 2
        g1 = -(m1 * a1 + m2 * l1) * GRAVITY * s1 - m2 * a2 * GRAVITY * s12
        g2 = -m2 * a2 * GRAVITY * s12
        f1 = u[0] - FRICTION * qd[0] - cor1 - g1
        f2 = -FRICTION * qd[1] - cor2 - g2
        det = m11 * m22 - m12 * m12
        return jnp.stack([(m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det])
