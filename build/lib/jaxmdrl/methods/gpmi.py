"""GP-MI: Gaussian processes with parameterised black-box priors (simulator as the mean).

Chatzilygeroudis & Mouret, "Using Parameterized Black-Box Priors to Scale Up Model-Based
Policy Search for Robotics", ICRA 2018 (arXiv:1709.06917), eq. 11:
``x_{t+1} = M(x_t, u_t, phi_M) + f(x_t, u_t, phi_K) + w``: the mean of every output GP is
the state change predicted by a simulator with parameters ``phi_M`` (for the pendubot
the masses and lengths of both links), the GP models what the simulator misses, and
``phi_M`` is fitted *jointly* with the kernel hyper-parameters ``phi_K`` of all outputs
by maximising the summed log marginal likelihood.

Here the simulator is the task's analytic model (the same equations as its MJCF,
differentiable), and the joint fit uses gradients through the simulator
(:func:`jaxmdrl.gp.fit` with a shared :class:`jaxmdrl.gp.ParametricMean`; phi in log
space), not the reference's nested Subplex-over-phi / Rprop-over-kernels search.

Baselines of the reference (pendubot.cpp ``-DMEAN`` / ``-DONLYMI``): the simulator with
the fixed wrong ``phi0`` as the GP mean (``prior="fixed"``), and pure model
identification without a GP (``prior="mi"``: phi by one-step squared error, zero
predictive variance). Policy search on top is Black-DROPS
(:mod:`jaxmdrl.methods.blackdrops`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxmdrl import gp
from jaxmdrl.envs._episodic import EpisodicTask
from jaxmdrl.methods.blackdrops import (BlackDropsConfig, PriorDelta, fit_model_identification,
                                        system_config)
from jaxmdrl.utils import check

# deliberately wrong guesses: +40 %, -40 %, +30 %, -35 % (the reference starts GP-MI from a
# prior off by tens of percent in every parameter)
WRONG_FACTORS = (1.4, 0.6, 1.3, 0.65)


def wrong_phi(task: EpisodicTask, factors=None) -> tuple:
    """``phi0 = factors * phi_true`` (default :data:`WRONG_FACTORS`)."""
    factors = WRONG_FACTORS if factors is None else tuple(factors)
    check(len(factors) == len(task.PHI_TRUE),
          f"need {len(task.PHI_TRUE)} factors for {task.PHI_NAMES}, got {len(factors)}")
    return tuple(float(f * v) for f, v in zip(factors, task.PHI_TRUE))


def gpmi_config(task: EpisodicTask, phi0=None, prior: str = "gpmi", **kwargs) -> BlackDropsConfig:
    """Black-DROPS config with a simulator prior started from ``phi0`` (default wrong)."""
    phi0 = wrong_phi(task) if phi0 is None else tuple(float(v) for v in phi0)
    return system_config(task, prior=prior, phi0=phi0, **kwargs).validate()


def prior_params(task: EpisodicTask, phi0, num_inputs: int | None = None,
                 noise: float = 1e-4) -> gp.GPParams:
    """E = S output GP hyper-parameters with the simulator mean ``m(z, log phi)`` started at
    ``phi0`` and SE-ARD kernels (unit length-scales, variance 0.1)."""
    Z = task.model_input_dim + task.action_dim if num_inputs is None else num_inputs
    mean = gp.ParametricMean(jnp.log(jnp.asarray(phi0, jnp.result_type(float))), PriorDelta(task))
    return gp.init_params(gp.SquaredExpARD.create(Z, lengthscale=1.0, variance=0.1), mean,
                          num_outputs=task.state_dim, noise=noise)


def fit_joint(key, task: EpisodicTask, data: gp.GPData, phi0,
              config: gp.FitConfig = gp.FitConfig(optimizer="adam", learning_rate=0.05,
                                                  max_steps=300, restarts=1, penalty=True)):
    """Fit ``phi_M`` and the kernels jointly by maximum likelihood (ICRA 2018 sec. III).

    ``data``: GP inputs ``[C, Z]`` (features, action) and state changes ``[C, S]``.
    Returns ``(params, phi [len(phi0)], lml [S])``.
    """
    params, info = gp.fit(key, prior_params(task, phi0), data, config)
    return params, jnp.exp(params.mean.phi), info.lml


def identify(task: EpisodicTask, data: gp.GPData, phi0, steps: int = 300):
    """Pure model identification (the ``-DONLYMI`` baseline): phi minimising the one-step
    squared error of the simulator. Returns ``(phi, mse)``."""
    cfg = BlackDropsConfig(task=task, prior="mi", phi0=tuple(float(v) for v in phi0),
                           mi_steps=steps, episodes=0)
    lp, mse = fit_model_identification(data, cfg, jnp.log(jnp.asarray(phi0)))
    return jnp.exp(lp), mse


def phi_relative_error(task: EpisodicTask, phi) -> jax.Array:
    """``|phi / phi_true - 1|`` per parameter ``[..., len(phi)]``."""
    return jnp.abs(jnp.asarray(phi) / task.phi_true - 1.0)
