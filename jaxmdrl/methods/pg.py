"""Episodic policy gradients: finite differences, REINFORCE, natural actor-critic.

Three base learners of seed 001 §3 (and PG-ELLA's), each a pure update

    theta_new, info = <method>_step(key, theta, episode_fn, cfg)

where ``theta`` is a flat parameter vector (D,) and ``episode_fn(key, theta) -> (ret, score)``
runs one rollout and returns its return ``ret`` () (the seed's average per-step reward)
and its score ``score`` (D,) = sum_h grad_theta log pi(a_h | x_h) (unused by finite
differences, which may return zeros). Every step vmaps across robots and replicates:
``jax.vmap(fd_step, in_axes=(0, 0, None, None))`` over keys and thetas (``episode_fn``
closes over the robot's task, or takes it through ``functools.partial`` inside the vmap).

- Finite differences (seed §3.2; Peters & Schaal 2008): n perturbations dtheta_p, returns
  dJ_p = J(theta + dtheta_p) - J_ref with J_ref the return of the unperturbed policy,
  gradient by linear regression g = (dTheta^T dTheta)^-1 dTheta^T dJ.
- Episodic REINFORCE (Williams 1992) with the optimal per-component baseline
  b_j = <psi_j^2 R> / <psi_j^2>, g_j = <psi_j (R - b_j)> (reference A.5).
- Episodic natural actor-critic (Peters & Schaal 2008): regress R_i on [psi_i^T, 1];
  the weights w are the natural gradient, the intercept the baseline J.

``learn(key, theta0, step_fn, n_iter)`` runs any of them in one ``lax.scan``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxmdrl.utils import dataclass, full_precision, static_field

EpisodeFn = Callable[[jax.Array, jax.Array], tuple]


@dataclass
class FDConfig:
    """Finite-difference settings. ``n_rollouts`` = 1 reference + (n_rollouts - 1)
    perturbed rollouts per iteration (seed: 15); ``perturbation`` is the std of each
    Gaussian perturbation entry; ``step_size`` the learning rate delta.
    ``antithetic``: perturbations come in +/- pairs (n_rollouts - 1 must be even).
    ``common_noise``: every rollout of an iteration uses the same noise key (common random
    numbers, PEGASUS style)."""

    n_rollouts: int = static_field(default=15)
    perturbation: float = 0.05
    step_size: float = 1.0
    antithetic: bool = static_field(default=False)
    common_noise: bool = static_field(default=False)


@dataclass
class LRConfig:
    """Likelihood-ratio (REINFORCE / eNAC) settings: rollouts per iteration and step size."""

    n_rollouts: int = static_field(default=15)
    step_size: float = 1e-6
    ridge: float = 1e-9


@dataclass
class PGInfo:
    """What one PG iteration measured: ``ret`` () the return of the policy before the
    update (the reference rollout for FD, the mean rollout return otherwise) and
    ``grad`` (D,) the gradient estimate that was applied."""

    ret: jax.Array
    grad: jax.Array


@full_precision  # the estimators' products and solves: no TensorFloat-32 on GPUs
def linear_gaussian_score(features: jax.Array, noise: jax.Array, sigma) -> jax.Array:
    """Score sum_h grad_theta log N(a_h; theta^T phi_h, sigma^2) of a linear-Gaussian policy.

    ``features`` (T, F), ``noise`` (T, A) = a_h - theta^T phi_h; returns (F*A,) for theta
    (F, A) flattened row-major: sum_h phi_h eps_h^T / sigma^2 (reference A.5).
    """
    return jnp.reshape(features.T @ noise, (-1,)) / jnp.square(sigma)


@full_precision
def fd_gradient(d_theta: jax.Array, d_return: jax.Array, ridge: float = 1e-10) -> jax.Array:
    """Regression estimate (dTheta^T dTheta)^-1 dTheta^T dJ of the gradient (seed §3.2).

    ``d_theta`` (P, D) stacked perturbations (P >= D), ``d_return`` (P,) their return changes.
    The normal equations carry a ridge of ``ridge`` times their mean diagonal so that a
    degenerate draw cannot blow up.
    """
    gram = d_theta.T @ d_theta
    gram = gram + ridge * jnp.mean(jnp.diagonal(gram)) * jnp.eye(gram.shape[0], dtype=gram.dtype)
    return jnp.linalg.solve(gram, d_theta.T @ d_return)


def fd_perturbations(key: jax.Array, n: int, dim: int, scale, antithetic: bool) -> jax.Array:
    """(n, dim) Gaussian perturbations with std ``scale``; +/- pairs when ``antithetic``."""
    if antithetic:
        half = scale * jax.random.normal(key, (n // 2, dim))
        return jnp.reshape(jnp.stack([half, -half], axis=1), (n, dim))
    return scale * jax.random.normal(key, (n, dim))


def fd_step(key: jax.Array, theta: jax.Array, episode_fn: EpisodeFn,
            cfg: FDConfig) -> tuple[jax.Array, PGInfo]:
    """One finite-difference iteration: theta + step_size * g_FD (seed §3.2).

    Rollout 0 runs the unperturbed policy and gives J_ref; rollouts 1..P run
    theta + dtheta_p (P = n_rollouts - 1 must be >= D). ``theta`` (D,)."""
    key_pert, key_roll = jax.random.split(key)
    n_pert = cfg.n_rollouts - 1
    d_theta = fd_perturbations(key_pert, n_pert, theta.shape[-1], cfg.perturbation, cfg.antithetic)
    thetas = jnp.concatenate([theta[None], theta[None] + d_theta], axis=0)
    if cfg.common_noise:
        rets, _ = jax.vmap(episode_fn, in_axes=(None, 0))(key_roll, thetas)
    else:
        rets, _ = jax.vmap(episode_fn)(jax.random.split(key_roll, cfg.n_rollouts), thetas)
    grad = fd_gradient(d_theta, rets[1:] - rets[0])
    return theta + cfg.step_size * grad, PGInfo(ret=rets[0], grad=grad)


def reinforce_gradient(score: jax.Array, ret: jax.Array) -> jax.Array:
    """Episodic REINFORCE with the optimal per-component baseline.

    ``score`` (N, D) psi_i = sum_h grad log pi, ``ret`` (N,) returns R_i;
    b_j = <psi_ij^2 R_i> / <psi_ij^2>, g_j = <psi_ij (R_i - b_j)>."""
    psi2 = jnp.square(score)
    baseline = jnp.mean(psi2 * ret[:, None], axis=0) / jnp.maximum(jnp.mean(psi2, axis=0), 1e-30)
    return jnp.mean(score * (ret[:, None] - baseline[None]), axis=0)


@full_precision
def enac_gradient(score: jax.Array, ret: jax.Array, ridge: float = 1e-9) -> jax.Array:
    """Episodic natural actor-critic: least squares of R_i on [psi_i^T, 1].

    Columns are scaled to unit std before solving (as Peters' code does), with a tiny
    ridge; returns the natural-gradient weights w (D,)."""
    n = score.shape[0]
    design = jnp.concatenate([score, jnp.ones((n, 1), score.dtype)], axis=1)
    scale = jnp.std(design, axis=0)
    scale = jnp.where(scale > 0, scale, 1.0).at[-1].set(1.0)
    z = design / scale
    gram = z.T @ z + ridge * jnp.eye(z.shape[1], dtype=z.dtype)
    sol = jnp.linalg.solve(gram, z.T @ ret) / scale
    return sol[:-1]


def _lr_step(grad_fn, key, theta, episode_fn, cfg: LRConfig):
    rets, scores = jax.vmap(episode_fn, in_axes=(0, None))(
        jax.random.split(key, cfg.n_rollouts), theta)
    grad = grad_fn(scores, rets)
    return theta + cfg.step_size * grad, PGInfo(ret=jnp.mean(rets), grad=grad)


def reinforce_step(key: jax.Array, theta: jax.Array, episode_fn: EpisodeFn,
                   cfg: LRConfig) -> tuple[jax.Array, PGInfo]:
    """One episodic-REINFORCE iteration with the optimal baseline; ``theta`` (D,)."""
    return _lr_step(reinforce_gradient, key, theta, episode_fn, cfg)


def enac_step(key: jax.Array, theta: jax.Array, episode_fn: EpisodeFn,
              cfg: LRConfig) -> tuple[jax.Array, PGInfo]:
    """One episodic-natural-actor-critic iteration; ``theta`` (D,)."""
    return _lr_step(lambda s, r: enac_gradient(s, r, cfg.ridge), key, theta, episode_fn, cfg)


def learn(key: jax.Array, theta0: jax.Array, step_fn: Callable, n_iter: int
          ) -> tuple[jax.Array, PGInfo]:
    """``n_iter`` iterations of ``step_fn(key, theta) -> (theta, PGInfo)`` in one scan.

    Returns the final theta (D,) and the stacked infos (``ret`` (n_iter,), ``grad``
    (n_iter, D)); ``ret[m]`` is the return of the policy at iteration m (before its update).
    """
    # the key is carried and split in the body (not scanned over as xs): vmap-safe under
    # the key-reuse checker
    def body(carry, _):
        theta, k = carry
        k, k_step = jax.random.split(k)
        theta, info = step_fn(k_step, theta)
        return (theta, k), info

    (theta, _), infos = jax.lax.scan(body, (theta0, key), None, length=n_iter)
    return theta, infos
