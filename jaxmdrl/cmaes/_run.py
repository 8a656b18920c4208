"""Whole CMA-ES runs (restarts included) as one ``lax.while_loop``: ``minimize``."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxmdrl.cmaes._core import CMAESConfig, CMAESState, _strategy_params, ask, init, tell, to_bounds
from jaxmdrl.utils import check, dataclass, full_precision


@dataclass
class CMAESResult:
    """Outcome of ``minimize``.

    best_x [D] best phenotype seen (inside the bounds), best_f [] its value (in the
    caller's sign: the maximum when ``maximize``), evals [] objective evaluations used
    (all restarts, re-evaluations included), generations [] total generations, restarts []
    restarts done, stop [] stop bitmask of the last restart (``stop_names``), reached []
    whether ``ftarget`` was reached, mean_x [D] the final distribution mean (phenotype;
    the estimate to use on a noisy objective, where best_f is biased by lucky noise),
    state the final ``CMAESState``.
    """

    best_x: jax.Array
    mean_x: jax.Array
    best_f: jax.Array
    evals: jax.Array
    generations: jax.Array
    restarts: jax.Array
    stop: jax.Array
    reached: jax.Array
    state: CMAESState


@full_precision
def restart(key, state: CMAESState, config: CMAESConfig, mean=None) -> CMAESState:
    """Restart the distribution (IPOP / BIPOP rule), keeping best-ever and counters.

    IPOP (Auger & Hansen 2005): lam <- min(2 lam, P), sigma <- sigma0. BIPOP (Hansen
    2009): if the evaluations spent in small-population runs are fewer than in large ones,
    a small run with lam_s = floor(lam0 (lam_l / (2 lam0)) ** (U ** 2)) and sigma_s =
    sigma0 * 10 ** (-2 U), U ~ U(0, 1); else a large run with lam_l doubled. ``mean`` [D]
    (default ``state.x0``) is the new genotype mean. C = I, paths and history reset.
    """
    dtype = state.mean.dtype
    lam0 = config.lam0
    P = config.pmax
    mean = state.x0 if mean is None else jnp.asarray(mean, dtype)
    spent = state.evals - state.evals_large - state.evals_small  # evals of the run now ending
    was_small = state.popsize < state.large_popsize
    evals_small = state.evals_small + jnp.where(was_small, spent, 0)
    evals_large = state.evals_large + jnp.where(was_small, 0, spent)
    large_next = jnp.minimum(2 * state.large_popsize, P).astype(jnp.int32)
    sigma = state.sigma0
    if config.restarts == "bipop":
        u = jax.random.uniform(key, (), dtype)
        ratio = jnp.maximum(state.large_popsize.astype(dtype) / (2.0 * lam0), 1.0)
        lam_s = jnp.floor(lam0 * ratio ** (u ** 2)).astype(jnp.int32)
        lam_s = jnp.clip(lam_s, 2, P)
        go_small = (evals_small < evals_large) & (state.restarts >= 1)
        lam = jnp.where(go_small, lam_s, large_next)
        large_popsize = jnp.where(go_small, state.large_popsize, large_next)
        sigma = jnp.where(go_small, state.sigma0 * 10.0 ** (-2.0 * u), state.sigma0)
    else:
        lam = large_next
        large_popsize = large_next
    D, H = config.dim, config.hcap
    return state.replace(
        mean=mean, sigma=sigma, C=jnp.eye(D, dtype=dtype), B=jnp.eye(D, dtype=dtype),
        eigvals_sqrt=jnp.ones((D,), dtype), p_sigma=jnp.zeros((D,), dtype),
        p_c=jnp.zeros((D,), dtype), gen=jnp.zeros((), jnp.int32),
        eigen_gen=jnp.zeros((), jnp.int32), popsize=lam.astype(jnp.int32),
        noise_s=jnp.zeros((), dtype), uh_evals=jnp.ones((), dtype),
        uh_num_evals=jnp.ones((), jnp.int32), best_f_restart=jnp.asarray(jnp.inf, dtype),
        restarts=state.restarts + 1, hist_best=jnp.full((H,), jnp.inf, dtype),
        hist_median=jnp.full((H,), jnp.inf, dtype), stop=jnp.zeros((), jnp.int32),
        evals_large=evals_large, evals_small=evals_small,
        large_popsize=large_popsize.astype(jnp.int32))


def minimize(f: Callable, x0, sigma0, key, *, config: CMAESConfig | None = None,
             maximize: bool = False, noisy: bool = False, lower=None, upper=None,
             max_evals: int | None = None, ftarget: float | None = None,
             restart_low=None, restart_high=None, **config_kwargs) -> CMAESResult:
    """Run CMA-ES (with IPOP/BIPOP restarts when configured) to a stopping rule.

    The whole run is one ``lax.while_loop``, so ``jax.jit(minimize, static_argnames=...)``
    or ``jax.vmap`` over ``key`` (replicates) compile once.

    Args:
      f: objective of a population, ``f(X) -> [P]`` for X [P, D] (``noisy=False``) or
        ``f(key, X) -> [P]`` (``noisy=True``; it gets a fresh key every generation, and
        another for the re-evaluations of uncertainty handling). Rows beyond the active
        population are evaluated but ignored; NaN counts as the worst value.
      x0: [D] start point (inside the bounds). sigma0: initial step size.
      key: PRNG key, consumed.
      config: a ``CMAESConfig``; or give its fields as keyword arguments
        (``minimize(f, x0, 0.5, key, restarts="ipop", uncertainty=True)``).
      maximize: maximise f instead (best_f is then the largest value found).
      lower, upper: box bounds, [D] or scalars (see ``to_bounds``; the Black-DROPS
        default is -5, 5).
      max_evals: evaluation budget (default 900 (D + 3)^2, libcmaes' default).
      ftarget: stop as soon as best f <= ftarget (>= when maximising); None: no target.
      restart_low, restart_high: [D]; when given, every restart starts from a mean drawn
        uniformly in this box (default: from x0).
    Returns: ``CMAESResult``.
    """
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        x0 = x0.astype(jnp.result_type(float))
    if config is None:
        config_kwargs.setdefault("bounded", lower is not None or upper is not None)
        config = CMAESConfig(dim=int(x0.shape[-1]), **config_kwargs)
    else:
        check(not config_kwargs, "give either config= or config fields, not both")
    check(x0.ndim == 1 and x0.shape[0] == config.dim,
          f"x0 must have shape ({config.dim},), got {tuple(x0.shape)}")
    D = config.dim
    dtype = x0.dtype
    sign = -1.0 if maximize else 1.0
    if max_evals is None:
        max_evals = 900 * (D + 3) ** 2
    max_evals = jnp.asarray(max_evals, jnp.int32)
    ftarget_int = (jnp.asarray(-jnp.inf, dtype) if ftarget is None
                   else sign * jnp.asarray(ftarget, dtype))
    uniform_restarts = restart_low is not None
    if uniform_restarts:
        check(restart_high is not None, "give restart_high together with restart_low")
        r_lo = jnp.broadcast_to(jnp.asarray(restart_low, dtype), (D,))
        r_hi = jnp.broadcast_to(jnp.asarray(restart_high, dtype), (D,))
    use_restarts = config.restarts != "none"

    def evaluate_once(key, X):
        vals = f(key, X) if noisy else f(X)
        return sign * jnp.asarray(vals, dtype).reshape(X.shape[0])

    def evaluate(key, X, num):
        """Mean of ``num`` (traced) evaluations of X with fresh keys (UH "evals")."""
        if not (config.uncertainty and noisy and config.uh_treatment in ("evals", "both")):
            return evaluate_once(key, X)

        def body(carry):
            j, total, key = carry
            key, key_j = jax.random.split(key)
            return j + 1, total + evaluate_once(key_j, X), key

        _, total, _ = jax.lax.while_loop(lambda c: c[0] < num, body,
                                         (jnp.asarray(0, jnp.int32),
                                          jnp.zeros(X.shape[0], dtype), key))
        return total / num.astype(dtype)

    # Capacities of the stages: IPOP doubles lam at every restart, so restart r runs in
    # its own while_loop with a population array of exactly min(lam0 2^r, P) rows (no
    # masked rows to sample, sort and update); the last stage holds every later restart.
    # BIPOP (random small populations) and no-restart runs are one stage of capacity P.
    if config.restarts == "ipop":
        caps = []
        for r in range(config.max_restarts + 1):
            caps.append(min(config.lam0 * 2 ** r, config.pmax))
            if caps[-1] >= config.pmax:
                break
    else:
        caps = [config.pmax]

    def make_body(R):
        def body(carry):
            state, key, _ = carry
            key, key_ask, key_eval, key_reev, key_restart, key_mean = jax.random.split(key, 6)
            X, state = ask(key_ask, state, config)
            num = state.uh_num_evals
            fit = evaluate(key_eval, X, num)
            fit_re = evaluate(key_reev, X[:R], num) if config.uncertainty else None
            state = tell(state, fit, config, fitness_reeval=fit_re)
            reached = state.best_f <= ftarget_int
            out_of_budget = state.evals >= max_evals
            stopped = state.stop != 0
            if use_restarts:
                can_restart = state.restarts < config.max_restarts
                if uniform_restarts:
                    mean = r_lo + (r_hi - r_lo) * jax.random.uniform(key_mean, (D,), dtype)
                else:
                    mean = state.x0
                do_restart = stopped & can_restart & ~reached & ~out_of_budget
                state = jax.lax.cond(do_restart,
                                     lambda s: restart(key_restart, s, config, mean),
                                     lambda s: s, state)
                done = reached | out_of_budget | (stopped & ~can_restart)
            else:
                done = reached | out_of_budget | stopped
            return state, key, done
        return body

    state = init(x0, sigma0, config, lower, upper, capacity=caps[0])
    carry = (state, key, jnp.asarray(False))
    for stage, cap in enumerate(caps):
        last = stage == len(caps) - 1
        if stage > 0:
            state, key, done = carry
            carry = (_resize(state, cap), key, done)

        def cond(carry, stage=stage, last=last):
            state, _, done = carry
            return ~done if last else (~done & (state.restarts == stage))

        carry = jax.lax.while_loop(cond, make_body(config.rcap_for(cap)), carry)
    state = carry[0]
    return CMAESResult(best_x=state.best_x, mean_x=to_bounds(state.mean, state.lower, state.upper), best_f=sign * state.best_f, evals=state.evals,
                       generations=state.generations, restarts=state.restarts,
                       stop=state.stop, reached=state.best_f <= ftarget_int, state=state)


def _resize(state: CMAESState, capacity: int) -> CMAESState:
    """The same state with a population array of ``capacity`` rows (contents unused)."""
    D = state.mean.shape[0]
    return state.replace(population=jnp.broadcast_to(state.mean, (capacity, D)))


def strategy_params(config: CMAESConfig, popsize: int | None = None, dtype=jnp.float32) -> dict:
    """Tutorial Table 1 constants for ``popsize`` (default lam0): weights [P], mueff,
    c_sigma, d_sigma, c_c, c1, cmu, chi_n, mu (for inspection and tests)."""
    lam = jnp.asarray(config.lam0 if popsize is None else popsize, jnp.int32)
    return _strategy_params(config, lam, dtype)

