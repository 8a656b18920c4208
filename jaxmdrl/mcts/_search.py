"""UCT with simple progressive widening on actions and double progressive widening on
sampled outcomes, over a preallocated tree, in pure JAX.

References
----------
- Couëtoux, Hoock, Sokolovska, Teytaud, Bonnard, "Continuous upper confidence trees",
  LION 2011; Couëtoux 2013 (PhD): SPW / DPW.
- Chatzilygeroudis, Vassiliades, Mouret, "Reset-free trial-and-error learning for robot
  damage recovery", RAS 2018, §"Planning with MCTS"; resibots/mcts (`uct.hpp`):
  UCT value ``Q/n + 2 c sqrt(ln(N + 1) / n)``, SPW adds an action child while
  ``N^a > |children|``, DPW adds an outcome child while ``n^b > |outcomes|`` and otherwise
  samples an existing outcome child in proportion to its visits.

Shape glossary: ``S`` simulations, ``N = S + 1`` state nodes, ``M = S`` action nodes,
``K`` action children per state node (``config.max_actions``), ``O`` outcome children per
action node (``config.max_outcomes``), ``L = config.max_depth`` tree depth, ``B`` roots.

The tree has one state node per sampled outcome and one action node per (state, action)
pair; each simulation adds at most one of each, so ``N = S + 1`` and ``M = S`` bound the
tree and a search of a given config never changes a shape.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxmdrl.utils import dataclass, static_field

PyTree = Any


@dataclass
class MCTSConfig:
    """Static configuration of a search (changing any field recompiles).

    Attributes:
      num_simulations: S, simulations (iterations) per search.
      max_actions: K, cap on the action children of a state node (SPW stops there).
      max_outcomes: O, cap on the outcome children of an action node (DPW stops there).
      max_depth: L, depth of the tree below the root; a node at depth L is a leaf that is
        evaluated by a rollout.
      rollout_depth: steps of the default policy from a new leaf (0: value 0 at the leaf).
      discount: gamma of the return.
      c: UCT exploration constant (RTE: 50).
      a: SPW exponent (RTE: 0.5); a state node visited n times has up to ceil(n^a) children.
      b: DPW exponent (RTE: 0.6); ``b = 0`` keeps one outcome per action (deterministic).
    """

    num_simulations: int = static_field(default=1000)
    max_actions: int = static_field(default=32)
    max_outcomes: int = static_field(default=16)
    max_depth: int = static_field(default=10)
    rollout_depth: int = static_field(default=20)
    discount: float = static_field(default=0.9)
    c: float = static_field(default=50.0)
    a: float = static_field(default=0.5)
    b: float = static_field(default=0.6)


class MCTSProblem(NamedTuple):
    """The user's model of the world, as pure jittable functions.

    - ``propose_action(key, state, k) -> action``: the k-th action proposal at a state node
      (k = number of children it already has); called when SPW widens. Actions are any
      pytree (an int index, a vector of wheel speeds, ...).
    - ``sample_outcome(key, state, action) -> state``: one sample of the next state.
    - ``reward(state) -> float``: the reward received on arriving in ``state``.
    - ``is_terminal(state) -> bool`` (optional): no action follows a terminal state.
    - ``rollout_action(key, state) -> action`` (optional): the default policy of rollouts;
      if omitted, ``propose_action(key, state, 0)``.
    - ``leaf_value(state) -> float`` (optional): an estimate of the return from the state
      where a rollout stops (after ``rollout_depth`` steps, discounted like them); omitted:
      0, a plain Monte Carlo rollout. Never used after a terminal state.

    The functions may close over traced arrays (a GP, a map, a goal) when the search is
    called inside ``jax.jit``; nothing recompiles when those arrays change value.
    """

    propose_action: Callable[[jax.Array, PyTree, jax.Array], PyTree]
    sample_outcome: Callable[[jax.Array, PyTree, PyTree], PyTree]
    reward: Callable[[PyTree], jax.Array]
    is_terminal: Callable[[PyTree], jax.Array] | None = None
    rollout_action: Callable[[jax.Array, PyTree], PyTree] | None = None
    leaf_value: Callable[[PyTree], jax.Array] | None = None


@dataclass
class MCTSTree:
    """A preallocated search tree (node 0 is the root). Index -1 means "no child".

    Attributes:
      node_state: user state pytree, leaves [N, ...].
      node_reward: [N] reward received on arriving in the node.
      node_terminal: [N] bool.
      node_visits: [N] int32.
      node_num_actions: [N] int32, action children in use.
      node_children: [N, K] int32, action-node indices.
      action: user action pytree, leaves [M, ...].
      action_visits: [M] int32.
      action_value: [M] sum of the discounted returns backed up through the action node.
      action_num_outcomes: [M] int32.
      action_children: [M, O] int32, state-node indices.
      num_nodes, num_action_nodes: int32 scalars, slots in use.
    """

    node_state: PyTree
    node_reward: jax.Array
    node_terminal: jax.Array
    node_visits: jax.Array
    node_num_actions: jax.Array
    node_children: jax.Array
    action: PyTree
    action_visits: jax.Array
    action_value: jax.Array
    action_num_outcomes: jax.Array
    action_children: jax.Array
    num_nodes: jax.Array
    num_action_nodes: jax.Array


# Descent outcomes.
_CONTINUE, _LEAF, _NEW_ACTION, _NEW_OUTCOME = 0, 1, 2, 3


def _terminal_fn(problem: MCTSProblem):
    if problem.is_terminal is None:
        return lambda s: jnp.asarray(False)
    return lambda s: jnp.asarray(problem.is_terminal(s), bool)


def _rollout_fn(problem: MCTSProblem):
    if problem.rollout_action is None:
        return lambda key, s: problem.propose_action(key, s, jnp.int32(0))
    return problem.rollout_action


def _set(tree_arr: PyTree, idx: jax.Array, value: PyTree) -> PyTree:
    """``arr[idx] = value`` for every leaf; an out-of-range ``idx`` drops the write."""
    return jax.tree.map(lambda a, v: a.at[idx].set(v, mode="drop"), tree_arr, value)


def _get(tree_arr: PyTree, idx: jax.Array) -> PyTree:
    return jax.tree.map(lambda a: a[idx], tree_arr)


def init_tree(key: jax.Array, root_state: PyTree, problem: MCTSProblem,
              config: MCTSConfig) -> MCTSTree:
    """An empty tree of fixed capacity holding only the root (``key`` samples an example
    action to learn the action pytree's shapes; it is not used otherwise)."""
    S, K, O = config.num_simulations, config.max_actions, config.max_outcomes
    N, M = S + 1, S
    action0 = problem.propose_action(key, root_state, jnp.int32(0))
    node_state = jax.tree.map(
        lambda x: jnp.zeros((N,) + jnp.shape(x), jnp.result_type(x)).at[0].set(x), root_state)
    action = jax.tree.map(lambda x: jnp.zeros((M,) + jnp.shape(x), jnp.result_type(x)), action0)
    r0 = jnp.asarray(problem.reward(root_state))
    return MCTSTree(
        node_state=node_state,
        node_reward=jnp.zeros((N,), r0.dtype),
        node_terminal=jnp.zeros((N,), bool).at[0].set(_terminal_fn(problem)(root_state)),
        node_visits=jnp.zeros((N,), jnp.int32),
        node_num_actions=jnp.zeros((N,), jnp.int32),
        node_children=jnp.full((N, K), -1, jnp.int32),
        action=action,
        action_visits=jnp.zeros((M,), jnp.int32),
        action_value=jnp.zeros((M,), r0.dtype),
        action_num_outcomes=jnp.zeros((M,), jnp.int32),
        action_children=jnp.full((M, O), -1, jnp.int32),
        num_nodes=jnp.int32(1),
        num_action_nodes=jnp.int32(0),
    )


def _uct_select(tree: MCTSTree, s: jax.Array, c: float) -> jax.Array:
    """Index (into action nodes) of the UCT-best action child of state node ``s``.

    UCT value = Q/n + 2 c sqrt(ln(N + 1) / n) (resibots/mcts ``UCTValue``).
    """
    children = tree.node_children[s]                     # [K]
    valid = children >= 0
    idx = jnp.where(valid, children, 0)
    n = jnp.maximum(tree.action_visits[idx], 1).astype(tree.action_value.dtype)
    q = tree.action_value[idx] / n
    big_n = tree.node_visits[s].astype(n.dtype)
    score = q + 2.0 * c * jnp.sqrt(jnp.log(big_n + 1.0) / n)
    score = jnp.where(valid, score, -jnp.inf)
    return children[jnp.argmax(score)]


def _simulate(key: jax.Array, tree: MCTSTree, problem: MCTSProblem,
              config: MCTSConfig) -> MCTSTree:
    """One simulation: descent, one expansion (SPW or DPW), rollout, backup."""
    L = config.max_depth
    K, O = config.max_actions, config.max_outcomes
    terminal_fn = _terminal_fn(problem)
    rollout_action = _rollout_fn(problem)
    dtype = tree.action_value.dtype
    key_descent, key_propose, key_outcome, key_rollout = jax.random.split(key, 4)

    # ---- descent (reads the tree, never writes it) ----
    def cond(carry):
        return carry[2] == _CONTINUE

    def body(carry):
        s, depth, mode, path_nodes, path_actions, k = carry
        k, k_pick = jax.random.split(k)
        leaf = tree.node_terminal[s] | (depth >= L)
        n_s = tree.node_visits[s].astype(dtype)
        na = tree.node_num_actions[s]
        # SPW: new action child while N^a > |children| (always when there is none).
        new_action = (na == 0) | ((na < K) & (n_s ** config.a > na.astype(dtype)))
        m = _uct_select(tree, s, config.c)
        m_safe = jnp.maximum(m, 0)
        n_m = tree.action_visits[m_safe].astype(dtype)
        no = tree.action_num_outcomes[m_safe]
        # DPW: new outcome child while n^b > |outcomes|.
        new_outcome = (no < O) & (n_m ** config.b > no.astype(dtype))
        # Otherwise an existing outcome child, in proportion to its visits.
        outs = tree.action_children[m_safe]
        w = jnp.where(outs >= 0, tree.node_visits[jnp.maximum(outs, 0)], 0).astype(dtype)
        logits = jnp.where(w > 0, jnp.log(jnp.maximum(w, 1e-30)), -jnp.inf)
        child = outs[jax.random.categorical(k_pick, logits)]
        mode = jnp.where(leaf, _LEAF,
                         jnp.where(new_action, _NEW_ACTION,
                                   jnp.where(new_outcome, _NEW_OUTCOME, _CONTINUE))
                         ).astype(jnp.int32)
        takes_action = (mode == _NEW_OUTCOME) | (mode == _CONTINUE)
        path_actions = path_actions.at[depth].set(
            jnp.where(takes_action, m, path_actions[depth]), mode="drop")
        go_down = mode == _CONTINUE
        path_nodes = path_nodes.at[depth + 1].set(
            jnp.where(go_down, child, path_nodes[depth + 1]), mode="drop")
        s = jnp.where(go_down, child, s).astype(jnp.int32)
        depth = jnp.where(go_down, depth + 1, depth).astype(jnp.int32)
        return s, depth, mode, path_nodes, path_actions, k

    path_nodes = jnp.full((L + 1,), -1, jnp.int32).at[0].set(0)
    path_actions = jnp.full((L,), -1, jnp.int32)
    s, depth, mode, path_nodes, path_actions, _ = jax.lax.while_loop(
        cond, body, (jnp.int32(0), jnp.int32(0), jnp.int32(_CONTINUE), path_nodes,
                     path_actions, key_descent))

    # ---- expansion: a new action (SPW) and its first outcome, or a new outcome (DPW) ----
    expand = mode != _LEAF
    is_new_action = mode == _NEW_ACTION
    parent_state = _get(tree.node_state, s)
    na = tree.node_num_actions[s]
    proposed = problem.propose_action(key_propose, parent_state, na)
    m_old = jnp.maximum(path_actions[jnp.minimum(depth, L - 1)], 0)
    m = jnp.where(is_new_action, tree.num_action_nodes, m_old)
    action = jax.tree.map(lambda p, a: jnp.where(is_new_action, p, a[m_old]), proposed,
                          tree.action)
    new_state = problem.sample_outcome(key_outcome, parent_state, action)
    n_new = tree.num_nodes
    drop_n = jnp.where(expand, n_new, tree.node_reward.shape[0])        # OOB -> no write
    drop_m = jnp.where(is_new_action, m, tree.action_visits.shape[0])
    drop_s = jnp.where(is_new_action, s, tree.node_visits.shape[0])
    no = jnp.where(is_new_action, 0, tree.action_num_outcomes[m_old])
    drop_mo = jnp.where(expand, m, tree.action_visits.shape[0])
    tree = tree.replace(
        node_state=_set(tree.node_state, drop_n, new_state),
        node_reward=tree.node_reward.at[drop_n].set(
            jnp.asarray(problem.reward(new_state), dtype), mode="drop"),
        node_terminal=tree.node_terminal.at[drop_n].set(terminal_fn(new_state), mode="drop"),
        node_num_actions=tree.node_num_actions.at[drop_s].add(1, mode="drop"),
        node_children=tree.node_children.at[drop_s, na].set(m, mode="drop"),
        action=_set(tree.action, drop_m, action),
        action_num_outcomes=tree.action_num_outcomes.at[drop_mo].set(no + 1, mode="drop"),
        action_children=tree.action_children.at[drop_mo, no].set(n_new, mode="drop"),
        num_nodes=tree.num_nodes + expand.astype(jnp.int32),
        num_action_nodes=tree.num_action_nodes + is_new_action.astype(jnp.int32),
    )
    path_actions = path_actions.at[depth].set(jnp.where(expand, m, path_actions[depth]),
                                              mode="drop")
    path_nodes = path_nodes.at[depth + 1].set(jnp.where(expand, n_new, path_nodes[depth + 1]),
                                              mode="drop")
    leaf_depth = depth + expand.astype(jnp.int32)
    leaf = path_nodes[leaf_depth]

    # ---- rollout with the default policy from the leaf ----
    def rollout_step(i, carry):
        st, done, ret, disc, k = carry
        k, k_a, k_o = jax.random.split(k, 3)
        a = rollout_action(k_a, st)
        nxt = problem.sample_outcome(k_o, st, a)
        r = jnp.asarray(problem.reward(nxt), dtype)
        ret = ret + jnp.where(done, 0.0, disc * r)
        done = done | terminal_fn(nxt)
        return nxt, done, ret, disc * config.discount, k

    leaf_state = _get(tree.node_state, leaf)
    end_state, done, value, disc = leaf_state, tree.node_terminal[leaf], jnp.zeros((), dtype), \
        jnp.ones((), dtype)
    if config.rollout_depth > 0:
        end_state, done, value, disc, _ = jax.lax.fori_loop(
            0, config.rollout_depth, rollout_step, (end_state, done, value, disc, key_rollout))
    if problem.leaf_value is not None:
        value = value + jnp.where(done, 0.0, disc * jnp.asarray(problem.leaf_value(end_state),
                                                                 dtype))

    # ---- backup: G_i = r_{i+1} + gamma G_{i+1}, from the leaf up ----
    def backup(j, carry):
        tr, g = carry
        i = L - 1 - j
        active = i < leaf_depth
        child = path_nodes[jnp.minimum(i + 1, L)]
        g = jnp.where(active, tr.node_reward[jnp.maximum(child, 0)] + config.discount * g, g)
        m_i = jnp.where(active, path_actions[i], tr.action_visits.shape[0])
        s_i = jnp.where(active, path_nodes[i], tr.node_visits.shape[0])
        tr = tr.replace(
            action_value=tr.action_value.at[m_i].add(g, mode="drop"),
            action_visits=tr.action_visits.at[m_i].add(1, mode="drop"),
            node_visits=tr.node_visits.at[s_i].add(1, mode="drop"),
        )
        return tr, g

    tree = tree.replace(node_visits=tree.node_visits.at[leaf].add(1))
    tree, _ = jax.lax.fori_loop(0, L, backup, (tree, value))
    return tree


def search(key: jax.Array, root_state: PyTree, problem: MCTSProblem,
           config: MCTSConfig) -> MCTSTree:
    """Run ``config.num_simulations`` simulations of UCT + SPW + DPW from ``root_state``.

    Pure and jittable (call it inside ``jax.jit``; ``problem`` and ``config`` are static).
    For root parallelisation or a batch of roots, ``jax.vmap`` it over keys (and root
    states): see :func:`search_batch`.

    Args:
      key: PRNG key, consumed.
      root_state: the user state pytree at the root.
      problem: the model, see :class:`MCTSProblem`.
      config: static sizes and constants, see :class:`MCTSConfig`.

    Returns:
      The filled :class:`MCTSTree` (read it with :func:`root_stats` / :func:`best_child`).
    """
    key_init, key_sims = jax.random.split(key)
    tree = init_tree(key_init, root_state, problem, config)

    def step(i, tr):
        return _simulate(jax.random.fold_in(key_sims, i), tr, problem, config)

    return jax.lax.fori_loop(0, config.num_simulations, step, tree)


def search_batch(key: jax.Array, root_states: PyTree, problem: MCTSProblem,
                 config: MCTSConfig) -> MCTSTree:
    """B independent searches, one per root (leaves of ``root_states`` are [B, ...]),
    as one vmapped call; every leaf of the returned tree gains a leading B axis.

    With B copies of the same root this is root parallelisation (resibots' ``parallel_roots``);
    merge the roots' statistics with :func:`merge_root_stats`.
    """
    B = jax.tree.leaves(root_states)[0].shape[0]
    keys = jax.random.split(key, B)
    return jax.vmap(lambda k, r: search(k, r, problem, config))(keys, root_states)


class RootStats(NamedTuple):
    """Statistics of the root's action children (K slots; ``valid`` masks unused ones).

    ``action`` leaves [K, ...], ``visits`` [K], ``value`` [K] mean return Q/n, ``valid`` [K].
    """

    action: PyTree
    visits: jax.Array
    value: jax.Array
    valid: jax.Array


@jax.jit
def root_stats(tree: MCTSTree) -> RootStats:
    """The root's children of an (unbatched) tree; vmap it for a batch of trees.

    This, :func:`merge_root_stats` and :func:`best_child` are jitted (an eager call is one
    compiled program instead of one per operation)."""
    children = tree.node_children[0]
    valid = children >= 0
    idx = jnp.maximum(children, 0)
    visits = jnp.where(valid, tree.action_visits[idx], 0)
    value = jnp.where(valid, tree.action_value[idx] / jnp.maximum(visits, 1), 0.0)
    return RootStats(_get(tree.action, idx), visits, value, valid)


@functools.partial(jax.jit, static_argnames=("num_actions",))
def merge_root_stats(stats: RootStats, num_actions: int) -> RootStats:
    """Merge the roots of B trees (root parallelisation) whose actions are integer ids in
    ``[0, num_actions)``: visits and summed returns are added per id.

    Args:
      stats: a batch of :class:`RootStats` (leaves [B, K]; ``action`` int [B, K]).
      num_actions: A, the number of distinct action ids (static).

    Returns:
      :class:`RootStats` over ids: ``action`` = arange(A), ``visits`` [A], ``value`` [A].
    """
    ids = jnp.where(stats.valid, stats.action, num_actions).reshape(-1)
    visits = jnp.zeros((num_actions,), stats.visits.dtype).at[ids].add(
        stats.visits.reshape(-1), mode="drop")
    total = jnp.zeros((num_actions,), stats.value.dtype).at[ids].add(
        (stats.value * stats.visits).reshape(-1), mode="drop")
    value = total / jnp.maximum(visits, 1)
    return RootStats(jnp.arange(num_actions), visits, value, visits > 0)


@functools.partial(jax.jit, static_argnames=("rule",))
def best_child(stats: RootStats, rule: str = "visits", bonus: jax.Array | None = None,
               k: float = 0.0) -> jax.Array:
    """Index (into ``stats``' slots) of the action to execute.

    rule:
      ``"visits"``: the most visited child (ties broken by value);
      ``"value"``: the best mean return, optionally plus an uncertainty bonus
      ``k * (max Q - min Q) * bonus`` (resibots' ``ActiveLearningValue``, where ``bonus`` is
      the model's predictive std of each child divided by its prior std).
    """
    if rule == "visits":
        v = stats.value
        lo, hi = jnp.min(jnp.where(stats.valid, v, jnp.inf)), jnp.max(jnp.where(stats.valid, v, -jnp.inf))
        tie = (v - lo) / jnp.maximum(hi - lo, 1e-12) * 0.5            # in [0, 0.5): ties only
        score = stats.visits.astype(v.dtype) + tie
    elif rule == "value":
        score = stats.value
        if bonus is not None:
            q = jnp.where(stats.valid, stats.value, jnp.nan)
            spread = jnp.nanmax(q) - jnp.nanmin(q)
            score = score + k * spread * bonus
    else:
        raise ValueError(f"rule must be 'visits' or 'value', got {rule!r}")
    return jnp.argmax(jnp.where(stats.valid, score, -jnp.inf))
