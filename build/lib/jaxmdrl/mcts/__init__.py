"""jaxmdrl.mcts: Monte Carlo tree search for continuous, stochastic planning problems.

UCT with simple progressive widening (SPW) on actions and double progressive widening
(DPW) on sampled outcomes (Couëtoux 2011/2013; the planner of RTE, Chatzilygeroudis et
al. 2018), over a preallocated tree, with ``jax.lax`` loops. One pure entry point,
:func:`search`; :func:`search_batch` vmaps it over roots (root parallelisation).
"""

from jaxmdrl.mcts._search import (
    MCTSConfig,
    MCTSProblem,
    MCTSTree,
    RootStats,
    best_child,
    init_tree,
    merge_root_stats,
    root_stats,
    search,
    search_batch,
)

__all__ = [
    "MCTSConfig",
    "MCTSProblem",
    "MCTSTree",
    "RootStats",
    "best_child",
    "init_tree",
    "merge_root_stats",
    "root_stats",
    "search",
    "search_batch",
]
