"""jaxmdrl.cmaes: CMA-ES as pure, jittable functions.

Building block (no robotics inside). Hansen's tutorial CMA-ES (active weights, CSA,
rank-one + rank-mu update) with

- ``init`` / ``ask`` / ``tell`` over an explicit ``CMAESState`` and a static
  ``CMAESConfig``;
- ``minimize(f, x0, sigma0, key, ...)``: a whole run, IPOP/BIPOP restarts included, in
  one ``lax.while_loop`` (jit once; ``jax.vmap`` over keys for replicates);
- box bounds by a smooth transformation (``to_bounds``), elitism (best-ever
  re-injection), UH-CMA-ES uncertainty handling (Hansen et al., IEEE TEC 2009);
- the standard test functions ``sphere``, ``ellipsoid``, ``rosenbrock``, ``rastrigin``
  (batch form ``[P, D] -> [P]``).

Example::

    import jax, jax.numpy as jnp
    from jaxmdrl import cmaes

    res = jax.jit(lambda k: cmaes.minimize(cmaes.sphere, jnp.ones(10), 0.5, k,
                                           ftarget=1e-8))(jax.random.key(0))
    res.best_f, res.evals
"""

from jaxmdrl.cmaes._core import (
    STOP_NAMES,
    CMAESConfig,
    CMAESState,
    ask,
    default_popsize,
    init,
    rank_change,
    stop_names,
    tell,
    to_bounds,
)
from jaxmdrl.cmaes._functions import ellipsoid, rastrigin, rosenbrock, sphere
from jaxmdrl.cmaes._run import CMAESResult, minimize, restart, strategy_params

__all__ = [
    "CMAESConfig",
    "CMAESResult",
    "CMAESState",
    "STOP_NAMES",
    "ask",
    "default_popsize",
    "ellipsoid",
    "init",
    "minimize",
    "rank_change",
    "rastrigin",
    "restart",
    "rosenbrock",
    "sphere",
    "stop_names",
    "strategy_params",
    "tell",
    "to_bounds",
]
