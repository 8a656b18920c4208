"""jaxmdrl.bo — Bayesian optimisation on :mod:`jaxmdrl.gp`, as pure JAX functions.

Acquisitions (maximised): :class:`UCB` (``mean + alpha std``), :class:`GPUCB`
(Srinivas et al. 2010), :class:`EI` (expected improvement). Search spaces: :class:`Box`
(``lower [D]``, ``upper [D]``: random samples refined by projected gradient ascent) and
:class:`Candidates` (``points [M, D]``, ``mask [M]``, ``prior_mean [M]``: one fused
masked argmax, e.g. over a MAP-Elites archive).

Loop: ``bo_init`` / ``bo_ask`` / ``bo_tell`` / ``bo_step`` (state in, state out; a done
state is left unchanged), and ``bo_run`` = the whole run as one ``lax.scan``::

    from jaxmdrl import bo, gp
    params = gp.init_params(gp.Matern52ARD.create(2), gp.DataMean(), noise=1e-6)
    space = bo.Box(jnp.zeros(2), jnp.ones(2))
    config = bo.BOConfig(acquisition=bo.EI(), max_trials=60, hp_period=5)
    run = jax.jit(lambda k: bo.bo_run(k, params, objective, space, config))
    state, metrics = jax.vmap(run)(jax.random.split(key, 10))   # 10 replicates

Test functions (maximisation on the unit cube): :func:`branin`, :func:`hartmann6`.

IT&E's stopping rule: ``BOConfig(stop_ratio=0.9)``; ``state.done`` says when to stop, so
``lax.while_loop(lambda s: ~s.done, ...)`` also works.
"""

from jaxmdrl.bo._functions import BRANIN_MAX, HARTMANN6_MAX, branin, hartmann6
from jaxmdrl.bo._acquisition import EI, GPUCB, UCB, expected_improvement, ucb
from jaxmdrl.bo._loop import BOConfig, BOState, bo_ask, bo_init, bo_run, bo_step, bo_tell
from jaxmdrl.bo._optimize import (Box, Candidates, argmax_box, argmax_candidates,
                                  candidate_scores)

__all__ = [
    "UCB", "GPUCB", "EI", "ucb", "expected_improvement",
    "Box", "Candidates", "argmax_box", "argmax_candidates", "candidate_scores",
    "branin", "hartmann6", "BRANIN_MAX", "HARTMANN6_MAX",
    "BOConfig", "BOState", "bo_init", "bo_ask", "bo_tell", "bo_step", "bo_run",
]
