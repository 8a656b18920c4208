"""Hyper-parameter fitting: maximise the log marginal likelihood (R&W eq. 5.8) or the
leave-one-out log predictive probability (R&W eq. 5.11, ``FitConfig(objective="loo")``).

L-BFGS (``_lbfgs``: two-loop recursion, Armijo backtracking) or Adam (optax) over the log-space leaves
of :class:`GPParams`, from ``restarts`` starting points vmapped in one compiled call:
the given parameters and ``restarts - 1`` log-normal perturbations of them. Outputs are
fitted as E independent problems (vmapped) unless the mean has shared parameters
(:class:`ParametricMean`), in which case the sum over outputs is maximised jointly.

Bounds: every kernel log-parameter is held in ``[log 1e-5, log 1e5]`` (scikit-learn's
default bounds) and the noise variance above ``min_noise`` by a quadratic hinge in the
objective and a final clip. Optional PILCO penalty (Deisenroth 2010, ``hypCurb.m``):
``sum(((log l - log std(x)) / log(ls_ratio))^p) + sum(((log s_f - log s_n) / log(snr))^p)``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import optax

from jaxmdrl.gp._data import GPData
from jaxmdrl.gp._lbfgs import lbfgs_minimise
from jaxmdrl.gp._gp import (GPParams, _jitter, _lml_outputs, _loo_outputs, _masked_inputs,
                            data_mean)
from jaxmdrl.utils import dataclass, full_precision, static_field

_LOG_LO = math.log(1e-5)
_LOG_HI = math.log(1e5)
_HINGE = 1e4


@dataclass
class FitConfig:
    """Static settings of :func:`fit` (changing one recompiles).

    ``objective``: ``"lml"`` (default; type-II maximum likelihood) or ``"loo"``
    (leave-one-out cross-validation, R&W section 5.4.2, Limbo's ``KernelLooOpt``: more
    robust to a misspecified kernel, since it scores predictions rather than the model's
    own probability of the data); ``optimizer``: ``"lbfgs"`` (default) or ``"adam"``;
    ``max_steps``: iterations per start; ``tol``: stop a start when the gradient norm of
    the per-point objective falls below it (L-BFGS); ``restarts``: number of starts (1 = only the given parameters);
    ``restart_scale``: std of the log-space perturbation of the other starts;
    ``fit_noise`` / ``fit_mean``: whether noise / mean parameters move; ``min_noise``:
    lower bound of the noise variance relative to the kernel's prior variance (default
    1e-10 in float64, 1e-5 in float32, where a smaller noise makes the Cholesky fail);
    ``penalty``: add the PILCO length-scale / signal-to-noise penalty;
    ``lengthscale_bounds``: optional ``(lo, hi)`` for every ARD length-scale (input units;
    e.g. to keep a BO model from the white-noise optimum with tiny length-scales);
    ``lengthscale_prior``: optional ``(a, b)``, a Gamma prior of shape a and rate b on every
    length-scale (input units; the fit is then a MAP estimate). BoTorch's (3, 6) on inputs
    scaled to the unit cube (mode 1/3, mean 1/2) keeps a BO model that has only seen one
    basin from declaring the other dimensions irrelevant (length-scales of 5-10 on
    Hartmann-6, which stop all exploration along them).
    """

    optimizer: str = static_field(default="lbfgs")
    objective: str = static_field(default="lml")
    max_steps: int = static_field(default=200)
    learning_rate: float = static_field(default=0.05)
    tol: float = static_field(default=1e-5)
    restarts: int = static_field(default=4)
    restart_scale: float = static_field(default=1.0)
    fit_noise: bool = static_field(default=True)
    fit_mean: bool = static_field(default=True)
    min_noise: float | None = static_field(default=None)
    penalty: bool = static_field(default=False)
    penalty_power: float = static_field(default=30.0)
    ls_ratio: float = static_field(default=100.0)
    snr: float = static_field(default=500.0)
    lengthscale_bounds: tuple | None = static_field(default=None)
    lengthscale_prior: tuple | None = static_field(default=None)


@dataclass
class FitInfo:
    """``lml [E]``: log marginal likelihood of the returned parameters (whatever the
    objective); ``objective [R, E]`` or ``[R]``: final objective (negative LML or LOO per
    point, plus penalties) of every start;
    ``steps``: iterations used by every start."""

    lml: jnp.ndarray
    objective: jnp.ndarray
    steps: jnp.ndarray


def _min_noise(config: FitConfig, dtype) -> float:
    if config.min_noise is not None:
        return float(config.min_noise)
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def pilco_penalty(params: GPParams, x_std, power=30.0, ls_ratio=100.0, snr=500.0):
    """PILCO's ``hypCurb`` penalty, summed over outputs and stationary kernel parts.

    ``x_std [D]``: standard deviation of the inputs. Length-scales far from ``x_std``
    (beyond a factor ``ls_ratio``) and signal-to-noise ratios ``s_f / s_n`` beyond ``snr``
    are penalised steeply (``power`` 30)."""
    total = 0.0
    log_sn = 0.5 * params.log_noise  # [E]
    for log_ls, log_var in params.kernel.stationary_parts():
        total = total + jnp.sum(((log_ls - jnp.log(x_std)) / math.log(ls_ratio)) ** power)
        total = total + jnp.sum(((0.5 * log_var - log_sn) / math.log(snr)) ** power)
    return total


def _gamma_neg_log_prior(log_x, a, b):
    """``-sum log Gamma(x; shape a, rate b)`` over ``x = exp(log_x)``, up to a constant:
    ``sum((1 - a) log x + b x)``. The prior is on ``x`` itself (no Jacobian of the log)."""
    return jnp.sum((1.0 - a) * log_x + b * jnp.exp(log_x))


def _log_signal(p: GPParams, X):
    """log of the prior variance ``k(x, x)`` per output ``[E]`` (at the first input)."""
    return jnp.log(jnp.maximum(jax.vmap(lambda k: k.diag(X[:1])[0])(p.kernel), 1e-30))


def _hinge(a, lo, hi):
    return jnp.sum(jnp.maximum(a - hi, 0.0) ** 2 + jnp.maximum(lo - a, 0.0) ** 2)


def _clip(params: GPParams, log_noise_lo) -> GPParams:
    """Clip kernel log-parameters to the bounds and ``log_noise [E]`` to ``log_noise_lo [E]``."""
    kernel = jax.tree_util.tree_map(lambda a: jnp.clip(a, _LOG_LO, _LOG_HI), params.kernel)
    return GPParams(kernel, params.mean, jnp.clip(params.log_noise, log_noise_lo, _LOG_HI))


def _perturb(key, params: GPParams, config: FitConfig) -> GPParams:
    """``[R, ...]`` starts: the given parameters, then log-normal perturbations."""
    R = config.restarts
    key_kernel, key_noise = jax.random.split(key)
    leaves, treedef = jax.tree_util.tree_flatten(params.kernel)
    keys = jax.random.split(key_kernel, max(len(leaves), 1))
    new = []
    for k, a in zip(keys, leaves):
        eps = config.restart_scale * jax.random.normal(k, (R,) + a.shape, a.dtype)
        new.append(a[None] + eps.at[0].set(0.0))
    kernel = jax.tree_util.tree_unflatten(treedef, new)
    ln = params.log_noise
    if config.fit_noise:
        eps = config.restart_scale * jax.random.normal(key_noise, (R,) + ln.shape, ln.dtype)
        log_noise = ln[None] + eps.at[0].set(0.0)
    else:
        log_noise = jnp.broadcast_to(ln, (R,) + ln.shape)
    mean = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (R,) + a.shape), params.mean)
    return GPParams(kernel, mean, log_noise)


def _minimise(objective, p0, config: FitConfig):
    """Minimise ``objective`` from ``p0``; returns (params, final value, steps)."""
    if config.optimizer == "adam":
        opt = optax.adam(config.learning_rate)
        vg = jax.value_and_grad(objective)

        def step(carry, _):
            p, s = carry
            v, g = vg(p)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), v

        (p, _), _ = jax.lax.scan(step, (p0, opt.init(p0)), None, length=config.max_steps)
        return p, objective(p), jnp.asarray(config.max_steps)
    if config.optimizer != "lbfgs":
        raise ValueError(f"unknown optimizer {config.optimizer!r}; use 'lbfgs' or 'adam'")
    return lbfgs_minimise(objective, p0, config.max_steps, config.tol)


@functools.partial(jax.jit, static_argnames=("config", "jitter"))
@full_precision
def fit(key, params: GPParams, data: GPData, config: FitConfig = FitConfig(),
        jitter: float | None = None, warm: GPParams | None = None) -> tuple[GPParams, FitInfo]:
    """Fit ``params`` to ``data`` by maximising the log marginal likelihood (or, with
    ``config.objective == "loo"``, the leave-one-out log predictive probability).

    ``key`` draws the restart perturbations. ``warm`` (e.g. the previous fit) replaces the
    last start when ``restarts >= 2``: restarts stay anchored at ``params`` while the
    previous optimum is kept in the race. Returns the best start's parameters (per
    output when outputs are independent) and a :class:`FitInfo`. Pure and jittable
    (``config`` is static); vmap it over keys for replicates.
    """
    if config.objective not in ("lml", "loo"):
        raise ValueError(f"unknown objective {config.objective!r}; use 'lml' or 'loo'")
    score = _lml_outputs if config.objective == "lml" else _loo_outputs
    dtype = data.X.dtype
    jitter = _jitter(jitter, dtype)
    X, mask = _masked_inputs(data)
    n = jnp.maximum(data.count, 1).astype(dtype)
    ymean = data_mean(data)
    Yres = jnp.where(mask[:, None], data.Y - params.mean.fixed(X, ymean), 0.0)  # [C, E]
    log_rel_lo = math.log(_min_noise(config, dtype))
    x_std = jnp.sqrt(jnp.sum(jnp.where(mask[:, None], (X - jnp.sum(X, 0) / n) ** 2, 0.0), 0) / n)
    x_std = jnp.maximum(x_std, 1e-6)
    E = params.num_outputs

    def objective_for(Ysub):
        def objective(p: GPParams):
            if not config.fit_noise:
                p = GPParams(p.kernel, p.mean, jax.lax.stop_gradient(p.log_noise))
            if not config.fit_mean:
                p = GPParams(p.kernel, jax.lax.stop_gradient(p.mean), p.log_noise)
            R = jnp.where(mask[:, None], Ysub - p.mean.trainable(X, Ysub.shape[1]), 0.0)
            val = -jnp.sum(score(p, X, R, mask, data.count, jitter))
            if config.penalty:
                val = val + pilco_penalty(p, x_std, config.penalty_power, config.ls_ratio,
                                          config.snr)
            val = val + _HINGE * sum(_hinge(a, _LOG_LO, _LOG_HI)
                                     for a in jax.tree_util.tree_leaves(p.kernel))
            val = val + _HINGE * _hinge(p.log_noise - _log_signal(p, X), log_rel_lo, _LOG_HI)
            if config.lengthscale_bounds is not None:
                lo, hi = (math.log(b) for b in config.lengthscale_bounds)
                val = val + _HINGE * sum(_hinge(ls, lo, hi)
                                         for ls, _ in p.kernel.stationary_parts())
            if config.lengthscale_prior is not None:
                val = val + sum(_gamma_neg_log_prior(ls, *config.lengthscale_prior)
                                for ls, _ in p.kernel.stationary_parts())
            val = val / n
            return jnp.where(jnp.isfinite(val), val, jnp.asarray(1e10, val.dtype))
        return objective

    starts = _perturb(key, params, config)  # leaves [R, ...]
    if warm is not None and config.restarts >= 2:
        starts = jax.tree_util.tree_map(lambda a, w: a.at[-1].set(w), starts, warm)
    if params.mean.shared:
        obj = objective_for(Yres)
        p, vals, steps = jax.vmap(lambda p0: _minimise(obj, p0, config))(starts)
        best = jnp.argmin(vals)
        out = jax.tree_util.tree_map(lambda a: a[best], p)
    else:
        def solve(p0_e, y_e):  # one output, leaves with a leading axis of size 1
            p0_e = jax.tree_util.tree_map(lambda a: a[None], p0_e)
            p, v, s = _minimise(objective_for(y_e[:, None]), p0_e, config)
            return jax.tree_util.tree_map(lambda a: a[0], p), v, s

        # vmap over restarts (axis 0 of every leaf) and outputs (axis 1; data column e).
        per_output = jax.vmap(solve, in_axes=(0, 1))
        p, vals, steps = jax.vmap(per_output, in_axes=(0, None))(starts, Yres)  # [R, E]
        best = jnp.argmin(vals, axis=0)  # [E]
        out = jax.tree_util.tree_map(lambda a: a[best, jnp.arange(E)], p)
    out = _clip(out, log_rel_lo + _log_signal(out, X))
    R = jnp.where(mask[:, None], Yres - out.mean.trainable(X, E), 0.0)
    lml = _lml_outputs(out, X, R, mask, data.count, jitter)
    return out, FitInfo(lml, vals, steps)
