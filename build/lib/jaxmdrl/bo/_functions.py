"""Standard BO test functions, as maximisation problems on the unit cube.

Definitions from Jones, Schonlau & Welch (1998) and Surjanovic & Bingham's Virtual
Library of Simulation Experiments (https://www.sfu.ca/~ssurjano/). Each takes
``u [D]`` in ``[0, 1]^D`` and returns the *negated* function value, so the optimum
is a maximum: ``BRANIN_MAX = -0.397887``, ``HARTMANN6_MAX = 3.32237``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

BRANIN_MAX = -0.397887357729738
HARTMANN6_MAX = 3.322368011415512

_H6_ALPHA = (1.0, 1.2, 3.0, 3.2)
_H6_A = ((10, 3, 17, 3.5, 1.7, 8), (0.05, 10, 17, 0.1, 8, 14),
         (3, 3.5, 1.7, 10, 17, 8), (17, 8, 0.05, 10, 0.1, 14))
_H6_P = ((1312, 1696, 5569, 124, 8283, 5886), (2329, 4135, 8307, 3736, 1004, 9991),
         (2348, 1451, 3522, 2883, 3047, 6650), (4047, 8828, 8732, 5743, 1091, 381))


def branin(u):
    """``-branin(x)`` with ``x1 = 15 u0 - 5``, ``x2 = 15 u1`` (u in [0, 1]^2)."""
    x1 = 15.0 * u[0] - 5.0
    x2 = 15.0 * u[1]
    b, c, t = 5.1 / (4 * math.pi ** 2), 5.0 / math.pi, 1.0 / (8 * math.pi)
    f = (x2 - b * x1 ** 2 + c * x1 - 6.0) ** 2 + 10.0 * (1 - t) * jnp.cos(x1) + 10.0
    return -f


def hartmann6(u):
    """``-hartmann6(u)`` on [0, 1]^6."""
    alpha = jnp.asarray(_H6_ALPHA, u.dtype)
    A = jnp.asarray(_H6_A, u.dtype)
    P = 1e-4 * jnp.asarray(_H6_P, u.dtype)
    inner = jnp.sum(A * (u[None, :] - P) ** 2, axis=1)
    return jnp.sum(alpha * jnp.exp(-inner))
