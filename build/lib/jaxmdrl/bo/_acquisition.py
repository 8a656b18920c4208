"""Acquisition functions (maximised): UCB, GP-UCB and expected improvement.

Each is a static dataclass called as ``acq(mean, var, best, t, dim) -> [M]`` with the
posterior ``mean [M]`` and latent variance ``var [M]`` of one output, the best
observation so far ``best []``, the number of trials so far ``t []`` and the input
dimension ``dim`` (static). Definitions follow Limbo (``acqui/ucb.hpp``, ``gp_ucb.hpp``,
``ei.hpp``) and the papers they cite.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxmdrl.utils import dataclass, static_field


def _std(var):
    return jnp.sqrt(jnp.maximum(var, 0.0) + 1e-12)


@dataclass
class UCB:
    """Upper confidence bound ``mean + alpha * std`` (Limbo default alpha = 0.5;
    Srinivas et al. 2010 with a constant kappa)."""

    alpha: float = static_field(default=0.5)

    def __call__(self, mean, var, best, t, dim: int):
        return mean + self.alpha * _std(var)


@dataclass
class GPUCB:
    """GP-UCB (Srinivas et al., ICML 2010, Theorem 1 / Brochu et al. 2010):
    ``mean + kappa_t std``, ``kappa_t = sqrt(2 log(t^(D/2 + 2) pi^2 / (3 delta)))``."""

    delta: float = static_field(default=0.1)

    def __call__(self, mean, var, best, t, dim: int):
        t = jnp.maximum(jnp.asarray(t, mean.dtype), 1.0)
        kappa = jnp.sqrt(2.0 * ((dim / 2.0 + 2.0) * jnp.log(t)
                                + math.log(math.pi ** 2 / (3.0 * self.delta))))
        return mean + kappa * _std(var)


@dataclass
class EI:
    """Expected improvement over ``best + xi`` (Jones et al. 1998; Mockus 1978):
    ``(mean - best - xi) Phi(z) + std phi(z)``, ``z = (mean - best - xi) / std``."""

    xi: float = static_field(default=0.0)

    def __call__(self, mean, var, best, t, dim: int):
        std = _std(var)
        diff = mean - best - self.xi
        z = diff / std
        return diff * jax.scipy.stats.norm.cdf(z) + std * jax.scipy.stats.norm.pdf(z)


def ucb(mean, var, alpha=0.5):
    """``mean + alpha * sqrt(var)``."""
    return UCB(alpha)(mean, var, None, None, 0)


def expected_improvement(mean, var, best, xi=0.0):
    """Expected improvement of ``mean, var`` over ``best``."""
    return EI(xi)(mean, var, best, None, 0)
