"""jaxmdrl.mcts: UCT + SPW + DPW on problems whose optimal first action is known.

Oracles: a bandit (best arm by construction), a deterministic grid path (shortest path by
breadth-first search in NumPy) and a stochastic chain (exact finite-horizon value
iteration in NumPy float64). Plus tree invariants, root parallelisation, and a search of
fixed size that compiles once for many problems.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl.mcts import (MCTSConfig, MCTSProblem, best_child, merge_root_stats, root_stats,
                          search, search_batch)

pytestmark = pytest.mark.xla_optimized  # no faster with optimisations off (43 -> 50 s)

# ---------------------------------------------------------------- bandit


def _bandit(means, noise):
    """One-step problem: state = (done, payoff); arm k is proposed in a fixed permutation."""
    A = means.shape[0]
    perm = jnp.asarray(np.random.default_rng(0).permutation(A))

    def propose(key, s, k):
        return perm[k % A]

    def outcome(key, s, a):
        return jnp.stack([jnp.float32(1.0), means[a] + noise * jax.random.normal(key)])

    return MCTSProblem(propose, outcome, reward=lambda s: s[1], is_terminal=lambda s: s[0] > 0)


@pytest.mark.x64
def test_bandit_picks_best_arm_and_tree_invariants():
    means = jnp.array([0.0, 1.0, 2.0, 3.0, 6.0, 4.0, 5.0, 2.5])     # arm 4 is best by 1
    cfg = MCTSConfig(num_simulations=300, max_actions=8, max_outcomes=8, max_depth=2,
                     rollout_depth=0, c=1.0)
    prob = _bandit(means, noise=0.5)
    run = jax.jit(lambda k: search(k, jnp.zeros(2), prob, cfg))
    for seed in range(4):
        tree = run(jax.random.key(seed))
        st = root_stats(tree)
        assert int(st.action[best_child(st, "visits")]) == 4
        assert int(st.action[best_child(st, "value")]) == 4
        # Invariants: every simulation passes through the root and one of its actions.
        assert int(tree.node_visits[0]) == cfg.num_simulations
        assert int(st.visits.sum()) == cfg.num_simulations
        # SPW: 300^0.5 > 8, so all 8 arms were tried; DPW: sampled outcomes were widened.
        assert int(tree.node_num_actions[0]) == 8
        assert int(tree.num_action_nodes) == 8
        assert int(tree.num_nodes) > 8 + 1
        # Backup identity: Q of an arm = visit-weighted mean payoff of its outcome children
        # (one-step problem, DPW reuses sampled outcomes in proportion to visits).
        m = int(tree.node_children[0, int(best_child(st, "visits"))])
        kids = np.asarray(tree.action_children[m])
        kids = kids[kids >= 0]
        w = np.asarray(tree.node_visits)[kids].astype(np.float64)
        r = np.asarray(tree.node_reward)[kids].astype(np.float64)
        np.testing.assert_allclose(float(st.value[best_child(st, "visits")]),
                                   (w * r).sum() / w.sum(), rtol=1e-5)
        assert w.sum() == int(tree.action_visits[m]) and len(kids) > 5
        assert abs((w * r).sum() / w.sum() - 6.0) < 0.6


def test_spw_children_grow_like_visits_power_a():
    """A state node visited n times has exactly ceil(n^a) action children (SPW), capped at K."""
    means = jnp.arange(64, dtype=jnp.float32) * 0.0
    for a, S in ((0.5, 100), (0.3, 200)):
        cfg = MCTSConfig(num_simulations=S, max_actions=64, max_outcomes=2, max_depth=1,
                         rollout_depth=0, a=a, b=0.0)
        tree = jax.jit(lambda k: search(k, jnp.zeros(2), _bandit(means, 0.0), cfg))(
            jax.random.key(0))
        # After visit n (n = 0..S-1) a child is added while n^a > children (or none yet).
        children = 0
        for n in range(S):
            if children == 0 or n ** a > children:
                children += 1
        assert int(tree.node_num_actions[0]) == children
        # b = 0: one outcome per action node (no DPW widening).
        assert int(tree.num_nodes) == 1 + children


def test_value_rule_uncertainty_bonus_changes_choice():
    st = root_stats(jax.jit(lambda k: search(
        k, jnp.zeros(2), _bandit(jnp.array([1.0, 2.0, 0.0]), 0.0),
        MCTSConfig(num_simulations=60, max_actions=3, max_outcomes=2, max_depth=1,
                   rollout_depth=0, c=0.5)))(jax.random.key(0)))
    arm = np.asarray(st.action)
    assert arm[int(best_child(st, "value"))] == 1
    # A large bonus on the arm with mean 1.0: k * (2 - 0) * bonus beats the gap of 1.
    bonus = jnp.asarray((arm == 0).astype(np.float32))
    assert arm[int(best_child(st, "value", bonus=bonus, k=1.0))] == 0


# ---------------------------------------------------------------- grid path

# 5 x 5 grid; a wall in column x = 2 leaves only y = 4 open. Start (1, 2), goal (4, 2).
_WALL = np.zeros((5, 5), bool)
_WALL[2, 0:4] = True
_MOVES = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])      # right, left, up, down
_GOAL = np.array([4, 2])


def _bfs_first_moves(start):
    """Set of first moves that start a shortest path to the goal (NumPy BFS from the goal)."""
    dist = np.full((5, 5), np.inf)
    dist[tuple(_GOAL)] = 0
    frontier = [tuple(_GOAL)]
    while frontier:
        nxt = []
        for x, y in frontier:
            for dx, dy in _MOVES:
                u, v = x + dx, y + dy
                if 0 <= u < 5 and 0 <= v < 5 and not _WALL[u, v] and dist[u, v] == np.inf:
                    dist[u, v] = dist[x, y] + 1
                    nxt.append((u, v))
        frontier = nxt
    best = set()
    for i, (dx, dy) in enumerate(_MOVES):
        u, v = start[0] + dx, start[1] + dy
        if 0 <= u < 5 and 0 <= v < 5 and not _WALL[u, v] and dist[u, v] == dist[tuple(start)] - 1:
            best.add(i)
    return best, dist[tuple(start)]


def _grid_problem():
    """State (x, y, crashed); a move into the wall or off the grid crashes (-10, terminal)."""
    wall, moves, goal = jnp.asarray(_WALL), jnp.asarray(_MOVES), jnp.asarray(_GOAL)

    def free(s, a):
        n = s[:2] + moves[a]
        inside = jnp.all((n >= 0) & (n < 5))
        return inside & ~wall[jnp.clip(n[0], 0, 4), jnp.clip(n[1], 0, 4)], n

    def step(s, a):
        ok, n = free(s, a)
        return jnp.concatenate([jnp.where(ok, n, s[:2]), (~ok).astype(s.dtype)[None]])

    def safe_random(key, s):            # default policy: a random move that does not crash
        ok = jax.vmap(lambda a: free(s, a)[0])(jnp.arange(4))
        return jax.random.categorical(key, jnp.where(ok, 0.0, -jnp.inf))

    def at_goal(s):
        return jnp.all(s[:2] == goal)
    return MCTSProblem(
        propose_action=lambda key, s, k: k % 4,
        sample_outcome=lambda key, s, a: step(s, a),
        reward=lambda s: jnp.where(at_goal(s), 100.0, jnp.where(s[2] > 0, -10.0, 0.0)),
        is_terminal=lambda s: at_goal(s) | (s[2] > 0),
        rollout_action=safe_random,
    )


def test_grid_shortest_path_first_action():
    """Moving right crashes into the wall; the tree finds the detour via y = 4."""
    start = np.array([1, 2])
    best, length = _bfs_first_moves(start)
    assert best == {2} and length == 7                     # up, then round the wall
    cfg = MCTSConfig(num_simulations=1000, max_actions=4, max_outcomes=1, max_depth=12,
                     rollout_depth=15, c=5.0, b=0.0)
    prob = _grid_problem()
    root = jnp.tile(jnp.asarray([start[0], start[1], 0]), (4, 1))
    trees = jax.jit(lambda k: search_batch(k, root, prob, cfg))(
        jax.random.key(0))
    for b in range(4):
        st = root_stats(jax.tree.map(lambda x: x[b], trees))
        assert int(st.action[best_child(st, "visits")]) in best
        # Deterministic: every return through "up" is <= the optimal 100 gamma^(length - 1),
        # and the mean return is close to it once the path is found.
        q_opt = 100 * 0.9 ** (length - 1)
        q = float(st.value[best_child(st, "visits")])
        assert 0.6 * q_opt < q <= q_opt * (1 + 1e-6)
    # Root parallelisation: the merged statistics pick the same move.
    merged = merge_root_stats(jax.vmap(root_stats)(trees), 4)
    assert int(best_child(merged, "visits")) in best


# ---------------------------------------------------------------- stochastic chain

_LEN, _TRAP_R, _GOAL_R = 6, -50.0, 100.0


def _chain_values(p, gamma, horizon=30):
    """Exact Q(0, a) by value iteration (NumPy float64). States 0..6 (6 = goal), 7 = trap.

    Action 0 steps +1; action 1 jumps +3 with probability p, else falls into the trap.
    Rewards on arrival: goal 100, trap -50; goal and trap are terminal.
    """
    V = np.zeros(_LEN + 2)

    def q(s, V):
        step = min(s + 1, _LEN)
        jump = min(s + 3, _LEN)
        def r(t):
            return _GOAL_R if t == _LEN else (_TRAP_R if t == _LEN + 1 else 0.0)
        def v(t):
            return 0.0 if t >= _LEN else V[t]
        q0 = r(step) + gamma * v(step)
        q1 = p * (r(jump) + gamma * v(jump)) + (1 - p) * (r(_LEN + 1) + gamma * v(_LEN + 1))
        return np.array([q0, q1])

    for _ in range(horizon):
        V = np.array([q(s, V).max() if s < _LEN else 0.0 for s in range(_LEN + 2)])
    return q(0, V)


def _chain_problem(p):
    def outcome(key, s, a):
        ok = jax.random.uniform(key) < p
        jump = jnp.where(ok, jnp.minimum(s + 3, _LEN), _LEN + 1)
        return jnp.where(a == 0, jnp.minimum(s + 1, _LEN), jump).astype(jnp.int32)

    return MCTSProblem(
        propose_action=lambda key, s, k: (1 - k % 2).astype(jnp.int32),   # jump proposed first
        sample_outcome=outcome,
        reward=lambda s: jnp.where(s == _LEN, _GOAL_R, jnp.where(s == _LEN + 1, _TRAP_R, 0.0)),
        is_terminal=lambda s: s >= _LEN,
        rollout_action=lambda key, s: jax.random.randint(key, (), 0, 2),
    )


@pytest.mark.parametrize("p", [0.95, 0.55])
def test_stochastic_chain_first_action_matches_value_iteration(p):
    q = _chain_values(p, 0.9)
    optimal = int(np.argmax(q))
    assert abs(q[0] - q[1]) > 5.0                          # a clear decision either way
    assert optimal == (1 if p == 0.95 else 0)
    cfg = MCTSConfig(num_simulations=1000, max_actions=2, max_outcomes=4, max_depth=8,
                     rollout_depth=8, c=30.0)
    run = jax.jit(lambda k: search_batch(k, jnp.zeros((4,), jnp.int32), _chain_problem(p), cfg))
    trees = run(jax.random.key(1))
    merged = merge_root_stats(jax.vmap(root_stats)(trees), 2)
    assert int(best_child(merged, "visits")) == optimal
    # DPW kept several sampled outcomes of the stochastic jump (proposed first: action node 0).
    assert np.all(np.asarray(trees.action[:, 0]) == 1)
    assert int(trees.action_num_outcomes[:, 0].min()) >= 2


# ---------------------------------------------------------------- compile once


def test_fixed_size_search_compiles_once():
    """One config, many problems (traced data) and roots: traced once, compiled once."""
    traces = []
    cfg = MCTSConfig(num_simulations=128, max_actions=8, max_outcomes=4, max_depth=3,
                     rollout_depth=2, c=0.5)

    @jax.jit
    def plan(key, root, means):
        traces.append(1)
        prob = _bandit(means, 0.1)
        st = root_stats(search(key, root, prob, cfg))
        return st.action[best_child(st)]

    key = jax.random.key(0)
    for i in range(5):
        key, k_plan, k_means = jax.random.split(key, 3)
        means = jax.random.permutation(k_means, 8).astype(jnp.float32)     # gaps of 1
        a = plan(k_plan, jnp.array([0.0, float(i)]), means)
        assert int(a) == int(jnp.argmax(means))
    assert len(traces) == 1
    assert plan._cache_size() == 1


def test_leaf_value_bootstraps_truncated_rollouts():
    """With no rollout and the exact optimal value V*(s) as ``leaf_value``, a one-level tree
    (max_depth 1) gives each root action Q = E[r + gamma V*(s')], the value-iteration Q."""
    p, gamma = 0.95, 0.9
    V = np.zeros(_LEN + 2)
    for _ in range(40):                             # value iteration to convergence
        V = np.array([(_chain_values_from(s, V, p, gamma)).max() if s < _LEN else 0.0
                      for s in range(_LEN + 2)])
    Vj = jnp.asarray(V, jnp.float32)
    prob = _chain_problem(p)._replace(leaf_value=lambda s: Vj[s])
    cfg = MCTSConfig(num_simulations=400, max_actions=2, max_outcomes=16, max_depth=1,
                     rollout_depth=0, c=30.0)
    st = root_stats(jax.jit(lambda k: search(k, jnp.int32(0), prob, cfg))(jax.random.key(0)))
    q = _chain_values(p, gamma)
    order = np.asarray(st.action)
    np.testing.assert_allclose(np.asarray(st.value)[np.argsort(order)], q, rtol=0.1)
    assert int(st.action[best_child(st, "value")]) == int(np.argmax(q))


def _chain_values_from(s, V, p, gamma):
    step, jump = min(s + 1, _LEN), min(s + 3, _LEN)
    def r(t):
        return _GOAL_R if t == _LEN else 0.0
    def v(t):
        return 0.0 if t >= _LEN else V[t]
    return np.array([r(step) + gamma * v(step),
                     p * (r(jump) + gamma * v(jump)) + (1 - p) * _TRAP_R])
