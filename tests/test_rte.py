"""RTE and the diffdrive robot: the MJX robot against its kinematic model, the planner's
geometry (arcs, Dijkstra distance field vs scipy), the GP correction against seed eq. 8 in
NumPy float64, and a small damaged-robot run where learning must beat no learning.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmdrl.envs import diffdrive as dd
from jaxmdrl.methods import rte

# ---------------------------------------------------------------- the robot


def test_mjx_robot_follows_the_unicycle_and_detects_collisions():
    """Away from obstacles the MJX model is the Euler unicycle with v = r (wl + wr) / 2,
    omega = r (wr - wl) / axle (stiff velocity servos); the damaged left motor halves wl."""
    cmds = jnp.array([[1.0, 1.0], [0.3, 0.9], [-0.6, 0.4], [0.8, -0.8]])
    gains = dd.wheel_gains("left_half")
    run = jax.jit(jax.vmap(lambda w, g, p: dd.rollout(p, w, g), in_axes=(0, None, 0)))
    starts = jnp.zeros((4, 3))
    ro = run(cmds, gains, starts)
    kin = jax.vmap(lambda w: dd.kinematic_rollout(jnp.zeros(3), w, gains))(cmds)
    np.testing.assert_allclose(np.asarray(ro.pose), np.asarray(kin), atol=2e-3)
    assert not np.any(np.asarray(ro.collided))
    # hand arithmetic, command (1, 1) with the left motor at half: wheel speeds 5 and 10 rad/s,
    # v = 0.05 * 15 / 2 = 0.375 m/s, omega = 0.05 * 5 / 0.35 = 0.714 rad/s, for 1 s.
    np.testing.assert_allclose(float(ro.pose[0, -1, 2]), 0.05 * 5 / 0.35, rtol=1e-3)
    v, om = dd.body_velocity(jnp.array([1.0, 1.0]), gains)
    assert abs(float(v) - 0.375) < 1e-6 and abs(float(om) - 0.05 * 5 / 0.35) < 1e-6
    # Straight at full speed into obstacle_0 (x in [0.65, 1.15]) from x = 0.2: contact.
    hit = run(jnp.array([[1.0, 1.0]] * 4), jnp.ones(2),
              jnp.array([[0.2, 0.6, 0.0], [0.2, 0.6, np.pi], [-1.5, 1.5, 0.0], [0, 0, 1.0]]))
    assert np.asarray(hit.collided).tolist() == [True, False, False, False]


def test_arc_points_follow_the_kinematic_path():
    """The planner's collision points lie on the robot's path (forwards, backwards, arcs)."""
    pose = jnp.array([0.3, -0.2, 0.7])
    for w in [(0.3, 0.9), (1.0, 1.0), (-0.5, -0.8), (0.9, -0.2), (-1.0, 0.6)]:
        poses = dd.kinematic_rollout(pose, jnp.array(w), jnp.ones(2))
        out = dd.relative_outcome(pose, poses[-1])
        pts = rte.arc_points(pose, out, 5)
        np.testing.assert_allclose(np.asarray(pts), np.asarray(poses[9::10, :2]), atol=2e-3)
        np.testing.assert_allclose(np.asarray(rte.compose(pose, out)), np.asarray(poses[-1]),
                                   atol=1e-5)


def test_distance_field_matches_scipy_dijkstra():
    from scipy.sparse import lil_matrix
    from scipy.sparse.csgraph import dijkstra

    world = rte.diffdrive_world()
    goal = jnp.array([-1.5, -1.5])
    field = np.asarray(rte.distance_field(world, goal))
    H, W = world.grid
    centers = np.asarray(rte.cell_centers(world))
    free = np.asarray(rte.is_free(world, jnp.asarray(centers)))
    g = lil_matrix((H * W, H * W))
    for i in range(H):
        for j in range(W):
            if not free[i, j]:
                continue
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    u, v = i + di, j + dj
                    if (di or dj) and 0 <= u < H and 0 <= v < W and free[u, v]:
                        g[i * W + j, u * W + v] = world.cell * np.hypot(di, dj)
    gi = ((np.asarray(goal) - np.asarray(world.low)) / world.cell).astype(int)
    ref = dijkstra(g.tocsr(), indices=gi[0] * W + gi[1]).reshape(H, W)
    ref = ref + np.linalg.norm(centers[gi[0], gi[1]] - np.asarray(goal))
    reach = np.isfinite(ref)
    assert reach.sum() > 0.6 * H * W
    np.testing.assert_allclose(field[reach], ref[reach], rtol=1e-5, atol=1e-5)
    assert np.all(field[~free] >= 1e3)


# ---------------------------------------------------------------- the GP correction


@pytest.mark.x64
def test_gp_correction_is_seed_equation_8():
    """mu(a) = M(a) + k^T (K + s2 I)^-1 (D - M(a_1:t)), sigma^2 = k(a,a) - k^T (K + s2 I)^-1 k,
    per output, in NumPy float64 (squared-exponential kernel)."""
    rng = np.random.default_rng(0)
    R, D = 30, 3
    rep = rte.Repertoire(jnp.asarray(rng.uniform(-1, 1, (R, 2))),
                         jnp.asarray(rng.uniform(0, 1, (R, D))),
                         jnp.asarray(rng.uniform(-0.4, 0.4, (R, 3))))
    cfg = rte.RTEConfig(gp_capacity=8)
    idx = [3, 17, 8, 3, 25]
    Y = rng.normal(0, 0.3, (len(idx), 4))

    @jax.jit
    def fit_predict(rep, Y):
        model = rte.gp_init(rep, cfg)
        for j, i in enumerate(idx):
            model = rte.gp_update(model, rep.descriptors[i], Y[j])
        return rte.predict_repertoire(model, rep), rte.predict_repertoire(rte.gp_init(rep, cfg),
                                                                          rep)

    (mean, std), (m0, s0) = fit_predict(rep, jnp.asarray(Y))

    X = np.asarray(rep.descriptors, np.float64)
    prior = np.asarray(rte.to_gp_targets(rep.outcomes, cfg.outcome_scale), np.float64)
    def k(A, B):
        return cfg.signal_variance * np.exp(
            -0.5 * ((A[:, None] - B[None]) ** 2).sum(-1) / cfg.lengthscale ** 2)
    Xd = X[idx]
    K = k(Xd, Xd) + cfg.noise * np.eye(len(idx))
    Ks = k(X, Xd)
    mu = prior + Ks @ np.linalg.solve(K, Y - prior[idx])
    var = cfg.signal_variance - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))
    tol = 1e-8 if jax.config.jax_enable_x64 else 2e-4
    np.testing.assert_allclose(np.asarray(mean), mu, atol=tol)
    np.testing.assert_allclose(np.asarray(std[:, 0]) ** 2, var, atol=tol)
    # Without data the prediction is the repertoire itself.
    np.testing.assert_allclose(np.asarray(m0), prior, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s0) ** 2, cfg.signal_variance, rtol=1e-5)


# ---------------------------------------------------------------- a damaged-robot run


@pytest.fixture(scope="module")
def repertoire():
    """MAP-Elites on the kinematic model (exact from the origin, where nothing is in reach)."""
    return rte.diffdrive_repertoire(jax.random.key(0), iterations=12, batch_size=128,
                                    backend="kinematic")


@pytest.fixture(scope="module")
def small_run(repertoire):
    rep = repertoire
    world = rte.diffdrive_world()
    execute = rte.diffdrive_executor(dd.wheel_gains("left_half"), "kinematic")
    cfg = rte.RTEConfig(num_goals=3, max_actions_per_goal=20,
                        mcts=dataclasses.replace(rte.RTEConfig().mcts, num_simulations=96))
    B = 6
    traces = []

    @jax.jit
    def experiment(key, methods):   # notebooks/rte.ipynb's, code for code: change both
        traces.append(1)
        key_goals, key_run = jax.random.split(key)
        goals = jax.vmap(lambda k: rte.sample_goals(k, world, jnp.zeros(2), cfg.num_goals))(
            jax.random.split(key_goals, B))                      # the same goals per method
        keys = jax.random.split(key_run, (3, B))
        return jax.vmap(lambda m, ks: jax.vmap(
            lambda k, g: rte.run(k, world, rep, execute, cfg, m, goals=g))(ks, goals))(
                methods, keys)

    states = experiment(jax.random.key(3), jnp.arange(3))
    return rep, world, execute, cfg, states, experiment, traces


def test_repertoire_covers_the_reachable_outcomes(repertoire):
    """MAP-Elites filled the cells of the (dx, dy, dtheta) grid that the robot can reach:
    every outcome of a dense sweep of commands lies within one cell of an elite."""
    low, high = dd.descriptor_bounds()
    assert repertoire.size > 120
    w = np.linspace(-1, 1, 21)
    g = np.stack(np.meshgrid(w, w, indexing="ij"), -1).reshape(-1, 2)
    _, desc, _ = dd.evaluate(g, backend="kinematic")
    sweep = (np.asarray(desc) - low) / (high - low)
    cell = 1.0 / np.array([16, 8, 12])
    d = np.abs(sweep[:, None] - np.asarray(repertoire.descriptors)[None]) / cell
    assert np.all(d.max(-1).min(-1) <= 1.5)
    # Elites are the commands they came from: descriptors are the outcomes they store.
    _, again, _ = dd.evaluate(repertoire.genotypes, backend="kinematic")
    np.testing.assert_allclose(np.asarray(again), np.asarray(repertoire.outcomes), atol=1e-5)


def test_rte_learns_the_damage_and_beats_no_learning(small_run):
    rep, world, execute, cfg, states, experiment, traces = small_run
    rte_s, none_s, greedy_s = (jax.tree.map(lambda x: x[m], states) for m in range(3))
    # Same goals for every method (paired comparison).
    np.testing.assert_array_equal(np.asarray(rte_s.goals), np.asarray(none_s.goals))
    s_rte, s_none = rte.summarize(rte_s, cfg), rte.summarize(none_s, cfg)
    assert s_rte["success_rate"] >= 0.8
    assert s_rte["success_rate"] > s_none["success_rate"]
    assert s_rte["actions_mean"] < s_none["actions_mean"]
    # The corrected repertoire predicts the damaged robot's outcomes: over every action,
    # the error of the GP mean is well below the error of the uncorrected repertoire.
    _, truth, _ = dd.evaluate(rep.genotypes, "left_half", backend="kinematic")
    truth = rte.to_gp_targets(jnp.asarray(truth), cfg.outcome_scale)
    prior = rte.to_gp_targets(rep.outcomes, cfg.outcome_scale)
    err0 = float(jnp.mean(jnp.abs(prior - truth)[:, :2]))
    means = jax.jit(jax.vmap(lambda model: rte.predict_repertoire(model, rep)[0]))(rte_s.gp)
    err = np.asarray(jnp.mean(jnp.abs(means - truth[None])[..., :2], axis=(1, 2)))
    assert np.all(err < 0.5 * err0), (err, err0)
    # No learning leaves the GP empty; RTE adds one observation per executed action.
    assert np.all(np.asarray(none_s.gp.post.data.count) == 0)
    np.testing.assert_array_equal(np.asarray(rte_s.gp.post.data.count),
                                  np.minimum(np.asarray(rte_s.t), cfg.gp_capacity))
    # Book-keeping: actions per goal add up to the actions executed.
    np.testing.assert_array_equal(np.asarray(rte_s.goal_actions).sum(-1)
                                  + np.asarray(rte_s.actions_on_goal), np.asarray(rte_s.t))


def test_whole_run_compiles_once(small_run):
    """New replicate keys and method codes: the jitted 3 x B run is not traced again."""
    rep, world, execute, cfg, states, experiment, traces = small_run
    experiment(jax.random.key(9), jnp.array([2, 0, 1]))
    assert len(traces) == 1 and experiment._cache_size() == 1


def test_planner_avoids_collisions_and_reaches_an_adjacent_goal(repertoire):
    """One plan on the exact model: from a pose facing a wall 0.2 m ahead, with a goal
    behind the robot, MCTS picks a collision-free action that ends at the goal."""
    rep = repertoire
    world = rte.diffdrive_world()
    cfg = rte.RTEConfig()
    pose = jnp.array([1.65, -0.2, 0.0])                 # east wall at x = 2, robot r = 0.15
    goal = jnp.array([1.35, -0.2])                      # 0.3 m behind
    mean = rte.to_gp_targets(rep.outcomes, cfg.outcome_scale)
    pm = rte.PlanModel(world, goal, rte.distance_field(world, goal), mean, jnp.zeros_like(mean))
    a = jax.jit(lambda k: rte.plan(k, pm, pose, cfg, jnp.float32(0.0)))(jax.random.key(0))
    out = rep.outcomes[a]
    assert bool(rte.move_free(world, pose, out))
    end = rte.compose(pose, out)
    assert float(jnp.linalg.norm(end[:2] - goal)) < world.goal_radius



def test_command_groups_replicates_without_changing_results(tmp_path):
    """`jaxmdrl rte` runs only the unfinished replicates, in fixed groups padded by
    repetition: any group size gives the same per-goal outcomes as one batch of all."""
    import json

    from jaxmdrl.cli import main

    out = {}
    for group in (2, 9):          # 3 methods x 3 replicates = 9: one group vs five padded
        path = tmp_path / f"g{group}.json"
        assert main(["rte", "--backend", "kinematic", "--replicates", "3", "--goals", "2",
                     "--simulations", "30", "--map-iterations", "6", "--group", str(group),
                     "--devices", "1", "--json", str(path)]) == 0
        summary = json.loads(path.read_text())["summary"]
        summary.pop("wall_s")
        out[group] = summary
    assert out[2] == out[9]
    assert 0.0 < out[9]["success_rate"] <= 1.0 and out[9]["actions_median"] >= 1.0
    # bad input is one clear line and exit status 2
    assert main(["rte", "--backend", "kinematic", "--group", "0"]) == 2
    assert main(["rte", "--backend", "kinematic", "--map-iterations", "0"]) == 2
