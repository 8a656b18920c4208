"""Bayesian optimisation as pure ``init`` / ``ask`` / ``tell`` / ``step`` functions.

The state holds a fixed-capacity GP posterior (capacity = ``max_trials``), the best
observation and a ``done`` flag. ``step`` on a done state returns it unchanged, so a
whole run is one ``lax.scan`` (:func:`bo_run`) or a ``lax.while_loop`` on ``~state.done``,
and replicates are a ``vmap`` over keys.

Stopping rules (IT&E, Cully et al. Nature 2015; Limbo ``stop/``): ``max_trials``, and,
when ``stop_ratio`` is set, stop once ``best_y >= stop_ratio * max_x mean(x)`` (the
largest posterior mean; over the candidates, or estimated from samples in a box).
The ratio rule assumes a positive objective, as IT&E's walking speed is.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from jaxmdrl.bo._acquisition import UCB
from jaxmdrl.bo._optimize import Box, Candidates, argmax_box, argmax_candidates
from jaxmdrl.gp import (FitConfig, GPParams, GPPosterior, append, condition, data_init, fit,
                        predict_mean)
from jaxmdrl.utils import check, dataclass, static_field


@dataclass
class BOConfig:
    """Static settings of a BO run.

    ``acquisition``: :class:`UCB`, :class:`GPUCB` or :class:`EI`; ``max_trials``: budget
    (also the GP capacity); ``num_init``: uniformly random first trials; ``stop_ratio``:
    IT&E's rule (None = off); ``hp_period``: refit hyper-parameters every so many trials
    once ``num_init`` trials are in (0 = never); ``fit``: the :class:`FitConfig` used;
    ``num_samples``, ``num_starts``, ``steps``, ``learning_rate``: the box optimiser;
    ``output``: which GP output is the objective; ``exclude_tried``: over
    :class:`Candidates`, never propose a candidate already tried (a deterministic or
    low-noise objective learns nothing from a repeat; with the IT&E settings and no stop
    rule the argmax otherwise settles on the best trial so far and repeats it until the
    budget is spent). Once every candidate has been tried, repeats are allowed again.
    """

    acquisition: object = static_field(default=UCB())
    max_trials: int = static_field(default=200)
    num_init: int = static_field(default=10)
    stop_ratio: float | None = static_field(default=None)
    hp_period: int = static_field(default=0)
    fit: FitConfig = static_field(default=FitConfig(restarts=3, max_steps=50,
                                                    lengthscale_bounds=(1e-2, 1e2)))
    num_samples: int = static_field(default=1000)
    num_starts: int = static_field(default=8)
    steps: int = static_field(default=30)
    learning_rate: float = static_field(default=0.02)
    output: int = static_field(default=0)
    exclude_tried: bool = static_field(default=False)

    def validate(self) -> BOConfig:
        """One-line :class:`~jaxmdrl.utils.UsageError` for settings that make no sense."""
        check(self.max_trials >= 1, f"max_trials must be >= 1, got {self.max_trials}")
        check(0 <= self.num_init <= self.max_trials,
              f"num_init must be in [0, max_trials = {self.max_trials}], got {self.num_init}")
        check(self.stop_ratio is None or self.stop_ratio > 0,
              f"stop_ratio must be > 0 or None (off), got {self.stop_ratio}")
        check(self.hp_period >= 0, f"hp_period must be >= 0 (0: never refit), got "
                                   f"{self.hp_period}")
        check(self.num_samples >= 1 and self.num_starts >= 1 and self.steps >= 0,
              f"the box optimiser needs num_samples >= 1, num_starts >= 1, steps >= 0; got "
              f"{self.num_samples}, {self.num_starts}, {self.steps}")
        check(self.learning_rate > 0, f"learning_rate must be > 0, got {self.learning_rate}")
        check(self.output >= 0, f"output must be >= 0, got {self.output}")
        return self


@dataclass
class BOState:
    """``post``: GP posterior on the trials so far; ``params0``: the initial GP parameters
    (restarts of every refit are drawn around them); ``best_x [D]``, ``best_y []``,
    ``best_index []`` (candidate index, -1 in a box); ``num_trials []`` int32;
    ``max_mean []``: largest posterior mean found (stopping rule); ``done []`` bool;
    ``tried [M]`` bool: candidates tried so far (``[0]`` in a box)."""

    post: GPPosterior
    params0: GPParams
    best_x: jnp.ndarray
    best_y: jnp.ndarray
    best_index: jnp.ndarray
    num_trials: jnp.ndarray
    max_mean: jnp.ndarray
    done: jnp.ndarray
    tried: jnp.ndarray


def bo_init(params: GPParams, space, config: BOConfig) -> BOState:
    """An empty BO state for ``space`` (:class:`Box` or :class:`Candidates`)."""
    config.validate()
    dtype = space.lower.dtype if isinstance(space, Box) else space.points.dtype
    data = data_init(config.max_trials, space.dim, params.num_outputs, dtype)
    post = condition(params, data)
    M = space.points.shape[0] if isinstance(space, Candidates) else 0
    return BOState(post, params, jnp.zeros(space.dim, dtype), jnp.asarray(-jnp.inf, dtype),
                   jnp.asarray(-1, jnp.int32), jnp.asarray(0, jnp.int32),
                   jnp.asarray(jnp.inf, dtype), jnp.asarray(config.max_trials <= 0),
                   jnp.zeros(M, bool))


def bo_ask(key, state: BOState, space, config: BOConfig):
    """Next trial: ``(x [D], index [])`` (index -1 in a box). Uniformly random during the
    first ``num_init`` trials, then the maximiser of the acquisition."""
    key_rand, key_acq = jax.random.split(key)
    t = state.num_trials
    if isinstance(space, Candidates):
        logits = jnp.where(space.mask, 0.0, -jnp.inf)
        i_rand = jax.random.categorical(key_rand, logits)
        acq_space = space
        if config.exclude_tried:
            untried = space.mask & ~state.tried
            acq_space = space.replace(mask=jnp.where(jnp.any(untried), untried, space.mask))
        i_acq, _, _ = argmax_candidates(state.post, config.acquisition, acq_space,
                                        state.best_y, t, config.output)
        idx = jnp.where(t < config.num_init, i_rand, i_acq).astype(jnp.int32)
        return space.points[idx], idx
    x_rand = space.lower + jax.random.uniform(key_rand, (space.dim,), space.lower.dtype) * (
        space.upper - space.lower)
    x_acq, _, _ = argmax_box(key_acq, state.post, config.acquisition, space, state.best_y, t,
                             config.output, config.num_samples, config.num_starts,
                             config.steps, config.learning_rate)
    return jnp.where(t < config.num_init, x_rand, x_acq), jnp.asarray(-1, jnp.int32)


def _max_mean(key, post: GPPosterior, space, config: BOConfig):
    if isinstance(space, Candidates):
        m = predict_mean(post, space.points)[:, config.output] + space.prior_mean
        return jnp.max(jnp.where(space.mask, m, -jnp.inf))
    U = jax.random.uniform(key, (config.num_samples, space.dim), space.lower.dtype)
    pts = jnp.concatenate([space.lower + U * (space.upper - space.lower), post.data.X])
    valid = jnp.concatenate([jnp.ones(config.num_samples, bool), post.data.mask])
    return jnp.max(jnp.where(valid, predict_mean(post, pts)[:, config.output], -jnp.inf))


def _append_or_refit(post: GPPosterior, x, y) -> GPPosterior:
    """Incremental O(C^2) update; a full refit instead when the new pivot of the factor
    came out below half the noise variance (cancellation in float32) or not finite."""
    n = jnp.minimum(post.data.count, post.data.capacity - 1)
    new = append(post, x, y)
    pivot2 = new.chol[:, n, n] ** 2
    ok = jnp.all(jnp.isfinite(new.chol_inv[:, n]))
    ok &= jnp.all(pivot2 >= 0.5 * jnp.exp(post.params.log_noise))
    return jax.lax.cond(ok, lambda: new, lambda: condition(post.params, new.data, post.jitter))


def _refit(key, params0: GPParams, post: GPPosterior, config: FitConfig) -> GPPosterior:
    """Refit the hyper-parameters (restarts around ``params0``, warm start at the current
    ones) and condition on the same data.

    Under ``vmap`` on a CPU the replicates are fitted one after another (``lax.map``): a
    vmapped L-BFGS runs every replicate x restart until the slowest one is done, and on a
    CPU, where the batch runs no faster than its members, the others' masked passes are pure
    cost (BO on Hartmann-6, 10 seeds, 150 trials refitted every 5, run time after
    compilation: 36.5 s vmapped, 20.3 s one after another). Other platforms keep the
    vmapped fit."""
    impl = jax.random.key_impl(key)

    def one(key_data, params0, post):
        params, _ = fit(jax.random.wrap_key_data(key_data, impl=impl), params0, post.data,
                        config, post.jitter, warm=post.params)
        return condition(params, post.data, post.jitter)

    sequential = custom_vmap(one)

    @sequential.def_vmap
    def _rule(axis_size, in_batched, key_data, params0, post):
        args = jax.tree.map(
            lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)),
            (key_data, params0, post), tuple(in_batched))
        if jax.default_backend() == "cpu":
            out = jax.lax.map(lambda a: sequential(*a), args)
        else:
            out = jax.vmap(one)(*args)
        return out, jax.tree.map(lambda _: True, out)

    return sequential(jax.random.key_data(key), params0, post)


def bo_tell(key, state: BOState, x, y, space, config: BOConfig, index=-1,
            refit=None) -> BOState:
    """Record trial ``x [D]`` -> ``y [E]`` (or scalar; the measured value, including any
    ``Candidates.prior_mean``: the GP gets ``y - prior_mean[index]``; ``index`` is the
    candidate's index, -1 in a box): incremental GP update, optional
    hyper-parameter refit, best-so-far and stopping rules. A done state is unchanged.

    ``refit`` (bool array) overrides the ``hp_period`` schedule; :func:`bo_run` passes
    one computed from the loop counter so that a vmap over replicates keeps the refit a
    real branch instead of computing it every step.
    """
    key_fit, key_mean = jax.random.split(key)
    E = state.post.params.num_outputs
    y = jnp.broadcast_to(jnp.asarray(y, state.best_y.dtype), (E,))
    x = jnp.asarray(x, state.best_x.dtype)
    y_gp, tried = y, state.tried
    if isinstance(space, Candidates):  # the GP models y - prior_mean
        i = jnp.clip(index, 0, space.points.shape[0] - 1)
        y_gp = y.at[config.output].add(-space.prior_mean[i])
        tried = tried.at[i].set(tried[i] | (index >= 0))
    post = _append_or_refit(state.post, x, y_gp)
    t = state.num_trials + 1
    if config.hp_period > 0:
        if refit is None:
            refit = (t >= config.num_init) & ((t - config.num_init) % config.hp_period == 0)

        post = jax.lax.cond(refit, lambda p: _refit(key_fit, state.params0, p, config.fit),
                            lambda p: p, post)
    yo = y[config.output]
    better = yo > state.best_y
    best_x = jnp.where(better, x, state.best_x)
    best_y = jnp.where(better, yo, state.best_y)
    best_index = jnp.where(better, jnp.asarray(index, jnp.int32), state.best_index)
    done = t >= config.max_trials
    if config.stop_ratio is not None:
        max_mean = _max_mean(key_mean, post, space, config)
        done = done | ((t >= max(config.num_init, 1)) & (best_y >= config.stop_ratio * max_mean))
    else:
        max_mean = state.max_mean
    new = BOState(post, state.params0, best_x, best_y, best_index, t.astype(jnp.int32),
                  max_mean, done, tried)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(state.done, a, b), state, new)


def bo_step(key, state: BOState, objective: Callable, space, config: BOConfig, refit=None):
    """One trial: ask, evaluate, tell. ``objective(x [D]) -> y`` in a :class:`Box`,
    ``objective(index []) -> y`` over :class:`Candidates` (jittable). Returns
    ``(state, metrics)`` with metrics ``x [D]``, ``y [E]``, ``index``, ``best_y``,
    ``valid`` (False when the state was already done: the trial did not count)."""
    key_ask, key_tell = jax.random.split(key)
    x, idx = bo_ask(key_ask, state, space, config)
    y = objective(idx) if isinstance(space, Candidates) else objective(x)
    new = bo_tell(key_tell, state, x, y, space, config, idx, refit)
    E = state.post.params.num_outputs
    metrics = {"x": x, "y": jnp.broadcast_to(jnp.asarray(y, new.best_y.dtype), (E,)),
               "index": idx, "best_y": new.best_y, "valid": ~state.done}
    return new, metrics


def bo_run(key, params: GPParams, objective: Callable, space, config: BOConfig,
           num_steps: int | None = None):
    """A whole BO run as one ``lax.scan`` of ``num_steps`` (default ``max_trials``) steps;
    steps after ``done`` do not count. Returns ``(final state, metrics stacked [T, ...])``.
    Jit it (``config`` and ``objective`` static) and vmap it over keys for replicates."""
    T = config.max_trials if num_steps is None else num_steps
    state = bo_init(params, space, config)

    def body(carry, i):
        k, s = carry
        k, k_step = jax.random.split(k)
        refit = None
        if config.hp_period > 0:
            t = i + 1
            refit = (t >= config.num_init) & ((t - config.num_init) % config.hp_period == 0)
        s, metrics = bo_step(k_step, s, objective, space, config, refit)
        return (k, s), metrics

    (_, state), metrics = jax.lax.scan(body, (key, state), jnp.arange(T))
    return state, metrics
