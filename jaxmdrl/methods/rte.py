"""RTE: reset-free trial-and-error with a GP-corrected repertoire and MCTS planning.

Chatzilygeroudis, Vassiliades & Mouret, "Reset-free Trial-and-Error Learning for Robot
Damage Recovery", RAS 100 (2018) (seed 000, equation 8; reference: ``resibots/
chatzilygeroudis_2018_rte`` and ``resibots/mcts``, summarised in
shared/reference/qd-hexapod-rte.md §4).

- **Repertoire** (:class:`Repertoire`): R actions found by MAP-Elites in simulation on the
  intact robot; each has a genotype [G], a descriptor (the GP input, normalised to
  [0, 1]^D) and its simulated outcome (dx, dy, dtheta) in the robot frame.
- **GP correction** (seed eq. 8): a 4-output GP over the descriptor, outputs
  (dx / scale, dy / scale, cos dtheta, sin dtheta), whose prior mean is the repertoire's
  outcome M(a); squared-exponential kernel, observation noise 0.01; one observation is
  appended (``jaxmdrl.gp.append``, O(C^2)) after every executed action.
- **Planner**: ``jaxmdrl.mcts`` (UCT + SPW + DPW, c = 50, a = 0.5, b = 0.6, gamma = 0.9)
  over planner states (x, y, theta, crashed, reached); an outcome is sampled from the GP's
  N(mu, sigma) per output (``outcome_noise`` scales sigma), composed with the pose, and
  checked against the map; rewards +100 at the goal (within ``goal_radius``), -1000 for a
  collision or leaving the map, else 0. The A* default policy of the reference is a
  wavefront (Dijkstra) distance field to the goal on an occupancy grid (:func:`distance_field`):
  SPW proposes first the repertoire action whose predicted end point has the lowest
  field value, then random actions; rollouts pick the best of ``rollout_candidates``
  random actions by the same field; the rollout is cut after ``rollout_depth`` steps and
  bootstrapped by ``100 gamma^(field / reach)`` (the number of actions the field predicts).
- **Episode loop** (:func:`rte_step`): plan from the current pose, execute on the (damaged)
  robot, observe, update the GP, until the goal is reached, the per-goal action cap is
  hit, or the robot collides (that ends the replicate); goals follow one another without
  reset (:func:`sample_goals`). A whole run is :func:`run` (one ``lax.while_loop``) or
  chunks of :func:`run_chunk` (``lax.scan``; the CLI drives them with a progress bar).
- **Methods in one vmapped call** (``method`` per replicate, traced): 0 = RTE, 1 = no
  learning (MCTS on the uncorrected repertoire, deterministic outcomes), 2 = greedy
  (GP-corrected, the default policy's best action, no planning).

Glossary: R repertoire actions, G genotype dims, D descriptor dims, C GP capacity,
O boxes, H x W grid cells, K goals, T actions of a run, B replicates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl import gp
from jaxmdrl import mcts
from jaxmdrl.envs.diffdrive import relative_outcome as relative  # pose algebra, robot-agnostic
from jaxmdrl.envs.diffdrive import wrap_angle
from jaxmdrl.utils import check, dataclass, static_field

METHODS = ("rte", "no_learning", "greedy")
RTE, NO_LEARNING, GREEDY = 0, 1, 2

# ----------------------------------------------------------------------------- data


@dataclass
class Repertoire:
    """R actions: ``genotypes`` [R, G], ``descriptors`` [R, D] in [0, 1] (GP inputs),
    ``outcomes`` [R, 3] simulated (dx [m], dy [m], dtheta [rad]) in the start frame."""

    genotypes: jax.Array
    descriptors: jax.Array
    outcomes: jax.Array

    @property
    def size(self) -> int:
        return int(self.genotypes.shape[0])


def repertoire_from_archive(archive, low, high, outcomes=None) -> Repertoire:
    """The filled cells of a ``jaxmdrl.qd`` archive as a :class:`Repertoire` (host side).

    Args:
      archive: a ``MapElitesArchive``.
      low, high: [D] descriptor bounds, to normalise descriptors to [0, 1].
      outcomes: [C, 3] (dx, dy, dtheta) per cell, or None when the descriptor is that
        outcome (the diffdrive repertoire).
    """
    filled = np.asarray(archive.filled)
    check(filled.any(), "the archive is empty")
    desc = np.asarray(archive.descriptors)[filled]
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    out = desc if outcomes is None else np.asarray(outcomes)[filled]
    check(out.shape[1] == 3, f"outcomes must be (dx, dy, dtheta) per cell, got {out.shape}")
    return Repertoire(jnp.asarray(np.asarray(archive.genotypes)[filled], jnp.float32),
                      jnp.asarray((desc - low) / (high - low), jnp.float32),
                      jnp.asarray(out, jnp.float32))


@dataclass
class World:
    """The planner's map. ``boxes`` [O, 4] (cx, cy, hx, hy) [m] axis-aligned obstacles
    (walls included), ``low``/``high`` [2] the arena [m]; static: ``robot_radius`` [m],
    ``goal_radius`` [m] (reached when the centre is closer), ``cell`` [m] of the
    occupancy grid, ``grid`` (H, W) its shape."""

    boxes: jax.Array
    low: jax.Array
    high: jax.Array
    robot_radius: float = static_field(default=0.15)
    goal_radius: float = static_field(default=0.125)
    cell: float = static_field(default=0.1)
    grid: tuple = static_field(default=(40, 40))


def make_world(boxes, low, high, robot_radius: float, goal_radius: float,
               cell: float = 0.1) -> World:
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    grid = tuple(int(np.ceil(v)) for v in (high - low) / cell)
    return World(jnp.asarray(np.asarray(boxes, np.float32).reshape(-1, 4)), jnp.asarray(low),
                 jnp.asarray(high), float(robot_radius), float(goal_radius), float(cell), grid)


@dataclass
class RTEConfig:
    """Static settings (sizes and constants; changing one recompiles).

    mcts: the planner's :class:`jaxmdrl.mcts.MCTSConfig`. Reference: 1000 iterations,
      rollouts of depth 20, c = 50, a = 0.5, b = 0.6, gamma = 0.9. Default here: 200
      iterations, rollouts of depth 3 bootstrapped by the distance field, tree depth 6,
      c = 10 (with 200 iterations c = 50 leaves the root's visits nearly uniform, so the
      most-visited child is close to random; measured on the damaged diffdrive).
    num_roots: parallel roots (vmapped trees merged per action id).
    rollout_candidates: random actions scored by the distance field per rollout step.
    lengthscale, signal_variance, noise: the GP's squared-exponential kernel (on the
      normalised descriptor; targets dx/scale, dy/scale, cos, sin) and observation-noise
      variance (reference: 0.5, 0.5, 0.01; here 0.3, 0.2, 0.01).
    outcome_scale: [m] dx, dy are divided by it in the GP (the action's reach).
    outcome_noise: factor on the GP std when MCTS samples outcomes (reference: 1). Default
      0: plan on the GP mean (eq. 8). Measured on the damaged diffdrive (kinematic, 16
      replicates x 5 goals, cap 25): noise 0 -> 100% of goals, median 9 actions; 0.25 ->
      92% (50 replicates, MJX); 1 -> about 88%: with sampled outcomes the -1000 collision
      penalty makes the plans so cautious that goals time out.
    gp_capacity: C, observations kept (later ones are dropped).
    num_goals, max_actions_per_goal: K goals in sequence; a goal is failed after this
      many actions.
    goal_distance: (min, max) [m] distance of each goal from the previous one.
    choice: final action rule at the root ("visits" or "value").
    reward_goal, reward_collision: +100, -1000 (reference).
    """

    mcts: mcts.MCTSConfig = static_field(default=mcts.MCTSConfig(
        num_simulations=200, max_actions=24, max_outcomes=6, max_depth=6, rollout_depth=3,
        discount=0.9, c=10.0, a=0.5, b=0.6))
    num_roots: int = static_field(default=1)
    rollout_candidates: int = static_field(default=8)
    lengthscale: float = static_field(default=0.3)
    signal_variance: float = static_field(default=0.2)
    noise: float = static_field(default=0.01)
    outcome_scale: float = static_field(default=0.5)
    outcome_noise: float = static_field(default=0.0)
    gp_capacity: int = static_field(default=64)
    num_goals: int = static_field(default=5)
    max_actions_per_goal: int = static_field(default=25)
    goal_distance: tuple = static_field(default=(1.0, 2.0))
    choice: str = static_field(default="visits")
    reward_goal: float = static_field(default=100.0)
    reward_collision: float = static_field(default=-1000.0)

    @property
    def max_steps(self) -> int:
        return self.num_goals * self.max_actions_per_goal


# ----------------------------------------------------------------------------- map


def box_clearance(boxes: jax.Array, xy: jax.Array) -> jax.Array:
    """Distance [m] from points ``xy`` [..., 2] to the nearest of ``boxes`` [O, 4] (0 inside)."""
    d = jnp.abs(xy[..., None, :] - boxes[:, :2]) - boxes[:, 2:]
    return jnp.min(jnp.linalg.norm(jnp.maximum(d, 0.0), axis=-1), axis=-1)


def is_free(world: World, xy: jax.Array) -> jax.Array:
    """[...] the robot's disc at ``xy`` [..., 2] is inside the arena and clear of every box."""
    r = world.robot_radius
    inside = jnp.all((xy >= world.low + r) & (xy <= world.high - r), axis=-1)
    return inside & (box_clearance(world.boxes, xy) > r)


def arc_points(pose: jax.Array, outcome: jax.Array, points: int = 4) -> jax.Array:
    """Points [..., points, 2] along the move from ``pose`` [..., 3] by ``outcome``
    [..., 3] (dx, dy, dtheta), at fractions 1/points .. 1: the circular arc that leaves the
    start tangent to its heading and passes through the end point (the arc of RTE's
    repertoire fitness; exact for a differential drive), forwards or backwards.
    In the start frame, curvature k = 2 dy / (dx^2 + dy^2), turning angle
    psi = wrap(2 atan2(dy, dx)), and p(f) = (sin(f psi) / k, (1 - cos(f psi)) / k)."""
    dx, dy = outcome[..., 0:1], outcome[..., 1:2]
    f = jnp.arange(1, points + 1, dtype=outcome.dtype) / points         # [points]
    psi = wrap_angle(2.0 * jnp.arctan2(dy, dx))
    r2 = dx * dx + dy * dy
    curved = jnp.abs(dy) > 1e-6
    radius = jnp.where(curved, r2 / (2.0 * jnp.where(curved, dy, 1.0)), 0.0)
    ang = f * psi
    xa = jnp.where(curved, radius * jnp.sin(ang), f * dx)
    ya = jnp.where(curved, radius * (1.0 - jnp.cos(ang)), f * dy)
    c, s_ = jnp.cos(pose[..., 2:3]), jnp.sin(pose[..., 2:3])
    return jnp.stack([pose[..., 0:1] + c * xa - s_ * ya, pose[..., 1:2] + s_ * xa + c * ya], -1)


def move_free(world: World, pose: jax.Array, outcome: jax.Array, points: int = 4) -> jax.Array:
    """[...] every point of :func:`arc_points` leaves the robot's disc free."""
    return jnp.all(is_free(world, arc_points(pose, outcome, points)), axis=-1)


def cell_centers(world: World) -> jax.Array:
    H, W = world.grid
    ix, iy = jnp.meshgrid(jnp.arange(H), jnp.arange(W), indexing="ij")
    return world.low + (jnp.stack([ix, iy], -1).astype(jnp.float32) + 0.5) * world.cell


_BLOCKED = 1e3  # field value [m] of occupied cells


def distance_field(world: World, goal: jax.Array) -> jax.Array:
    """Shortest 8-connected path length [m] from each grid cell to the goal through free
    cells (wavefront / Dijkstra by repeated relaxation until nothing changes; the A*
    heuristic is not needed when every cell is wanted). Occupied or unreachable cells
    hold ``_BLOCKED``. Returns [H, W]."""
    H, W = world.grid
    centers = cell_centers(world)
    free = is_free(world, centers)
    gi = jnp.clip(((goal - world.low) / world.cell).astype(jnp.int32), 0, jnp.array([H - 1, W - 1]))
    d0 = jnp.full((H, W), _BLOCKED).at[gi[0], gi[1]].set(
        jnp.linalg.norm(centers[gi[0], gi[1]] - goal))
    c, diag = world.cell, world.cell * np.sqrt(2.0)
    shifts = [(1, 0, c), (-1, 0, c), (0, 1, c), (0, -1, c),
              (1, 1, diag), (1, -1, diag), (-1, 1, diag), (-1, -1, diag)]

    def relax(d):
        p = jnp.pad(d, 1, constant_values=_BLOCKED)
        best = d
        for dx, dy, w in shifts:
            nb = p[1 + dx:1 + dx + H, 1 + dy:1 + dy + W]
            best = jnp.minimum(best, nb + w)
        return jnp.where(free, jnp.minimum(best, _BLOCKED), _BLOCKED).at[gi[0], gi[1]].set(
            d0[gi[0], gi[1]])

    def cond(c_):
        return c_[1]

    def body(c_):
        d, _ = c_
        n = relax(d)
        return n, jnp.any(n < d)

    d, _ = jax.lax.while_loop(cond, body, (d0, jnp.asarray(True)))
    return d


def field_value(world: World, field: jax.Array, goal: jax.Array, xy: jax.Array) -> jax.Array:
    """Bilinear interpolation of ``field`` [H, W] at ``xy`` [..., 2]; within one cell of the
    goal, the straight-line distance (so the last approach is exact)."""
    H, W = world.grid
    u = (xy - world.low) / world.cell - 0.5
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, jnp.array([H - 2, W - 2]))
    t = jnp.clip(u - i0, 0.0, 1.0)
    f00 = field[i0[..., 0], i0[..., 1]]
    f10 = field[i0[..., 0] + 1, i0[..., 1]]
    f01 = field[i0[..., 0], i0[..., 1] + 1]
    f11 = field[i0[..., 0] + 1, i0[..., 1] + 1]
    v = ((1 - t[..., 0]) * (1 - t[..., 1]) * f00 + t[..., 0] * (1 - t[..., 1]) * f10
         + (1 - t[..., 0]) * t[..., 1] * f01 + t[..., 0] * t[..., 1] * f11)
    e = jnp.linalg.norm(xy - goal, axis=-1)
    return jnp.where(e < 1.5 * world.cell, e, jnp.maximum(v, e))


def sample_goals(key: jax.Array, world: World, start_xy: jax.Array, num_goals: int,
                 distance: tuple = (1.0, 2.0), candidates: int = 256) -> jax.Array:
    """K goals [K, 2], each in free space (clearance >= 2 robot radii) and at a distance
    in ``distance`` [m] from the previous one (the first from ``start_xy``)."""
    cands = jax.random.uniform(key, (num_goals, candidates, 2), minval=world.low,
                               maxval=world.high)

    def one(prev, c):
        r = jnp.linalg.norm(c - prev, axis=-1)
        ok_free = is_free(world, c) & (box_clearance(world.boxes, c) > 2 * world.robot_radius) \
            & jnp.all((c >= world.low + 2 * world.robot_radius)
                      & (c <= world.high - 2 * world.robot_radius), axis=-1)
        ok = ok_free & (r >= distance[0]) & (r <= distance[1])
        idx = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(ok_free))
        return c[idx], c[idx]

    return jax.lax.scan(one, start_xy, cands)[1]


# ----------------------------------------------------------------------------- poses


def compose(pose: jax.Array, outcome: jax.Array) -> jax.Array:
    """Pose [..., 3] reached from ``pose`` by a relative (dx, dy, dtheta) ``outcome``
    (the inverse of :func:`relative`)."""
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    return jnp.stack([pose[..., 0] + c * outcome[..., 0] - s * outcome[..., 1],
                      pose[..., 1] + s * outcome[..., 0] + c * outcome[..., 1],
                      wrap_angle(pose[..., 2] + outcome[..., 2])], axis=-1)


def to_gp_targets(outcome: jax.Array, scale: float) -> jax.Array:
    """(dx, dy, dtheta) [..., 3] -> GP targets (dx/scale, dy/scale, cos dtheta, sin dtheta)."""
    return jnp.stack([outcome[..., 0] / scale, outcome[..., 1] / scale,
                      jnp.cos(outcome[..., 2]), jnp.sin(outcome[..., 2])], axis=-1)


def from_gp_targets(y: jax.Array, scale: float) -> jax.Array:
    return jnp.stack([y[..., 0] * scale, y[..., 1] * scale,
                      jnp.arctan2(y[..., 3], y[..., 2])], axis=-1)


# ----------------------------------------------------------------------------- GP


def _repertoire_mean(x: jax.Array, phi) -> jax.Array:
    """m(x) = M(a) (seed eq. 8): the GP targets of the repertoire entry whose descriptor is
    nearest to ``x`` [D] (exactly ``x`` for every entry). ``phi`` = (descriptors [R, D],
    targets [R, 4])."""
    desc, targets = phi
    return targets[jnp.argmin(jnp.sum((desc - x) ** 2, axis=-1))]


def gp_params(repertoire: Repertoire, config: RTEConfig) -> gp.GPParams:
    """The 4-output GP whose prior mean is the repertoire (seed eq. 8), squared-exponential
    kernel on the normalised descriptor. The mean is a ``ParametricMean`` whose ``phi``
    holds the repertoire (traced, never fitted here)."""
    prior = to_gp_targets(repertoire.outcomes, config.outcome_scale)       # [R, 4]
    mean = gp.ParametricMean((repertoire.descriptors, prior), _repertoire_mean)
    return gp.init_params(_kernel(repertoire, config), mean, num_outputs=4, noise=config.noise)


def _kernel(repertoire: Repertoire, config: RTEConfig):
    return gp.SquaredExpARD.create(repertoire.descriptors.shape[1],
                                   lengthscale=config.lengthscale,
                                   variance=config.signal_variance)


@dataclass
class RTEModel:
    """The GP correction kept between actions: ``post`` (4 outputs, repertoire mean) and
    ``var_post`` (one output, same kernel, noise and inputs: the four outputs share one
    predictive variance, so it is computed once)."""

    post: gp.GPPosterior
    var_post: gp.GPPosterior


def gp_init(repertoire: Repertoire, config: RTEConfig) -> RTEModel:
    """An empty correction (capacity ``config.gp_capacity``): predictions = the repertoire."""
    D = repertoire.descriptors.shape[1]
    post = gp.condition(gp_params(repertoire, config), gp.data_init(config.gp_capacity, D, 4))
    var_params = gp.init_params(_kernel(repertoire, config), gp.ZeroMean(), num_outputs=1,
                                noise=config.noise)
    var_post = gp.condition(var_params, gp.data_init(config.gp_capacity, D, 1))
    return RTEModel(post, var_post)


def gp_update(model: RTEModel, x: jax.Array, y: jax.Array) -> RTEModel:
    """Add one observation: descriptor ``x`` [D], GP targets ``y`` [4] (O(C^2))."""
    return RTEModel(gp.append(model.post, x, y), gp.append(model.var_post, x, y[:1] * 0.0))


def predict_repertoire(model: RTEModel, repertoire: Repertoire):
    """Corrected outcomes of every action (seed eq. 8): mean [R, 4], std [R, 4] (GP targets)."""
    mean = gp.predict_mean(model.post, repertoire.descriptors)
    _, var = gp.predict(model.var_post, repertoire.descriptors)
    return mean, jnp.broadcast_to(jnp.sqrt(var), mean.shape)


# ----------------------------------------------------------------------------- planning


@dataclass
class PlanModel:
    """Everything a plan needs (traced): the map, the goal and its distance field, and the
    predicted outcomes of the R actions (``mean``, ``std`` [R, 4], GP targets)."""

    world: World
    goal: jax.Array
    field: jax.Array
    mean: jax.Array
    std: jax.Array


def _end_poses(pm: PlanModel, pose: jax.Array, config: RTEConfig, idx=None):
    mean = pm.mean if idx is None else pm.mean[idx]
    return compose(pose, from_gp_targets(mean, config.outcome_scale))


def greedy_action(pm: PlanModel, pose: jax.Array, config: RTEConfig) -> jax.Array:
    """The action whose predicted end point is collision-free and has the lowest distance
    field value (the reference's A* default policy, and the greedy baseline)."""
    outcomes = from_gp_targets(pm.mean, config.outcome_scale)      # [R, 3]
    ends = compose(pose, outcomes)
    ok = move_free(pm.world, pose, outcomes)
    score = field_value(pm.world, pm.field, pm.goal, ends[:, :2])
    return jnp.argmin(jnp.where(ok, score, score + 10 * _BLOCKED)).astype(jnp.int32)


def planning_problem(pm: PlanModel, config: RTEConfig, sample: jax.Array,
                     root_pose: jax.Array) -> mcts.MCTSProblem:
    """The MCTS model of RTE. Planner state [5] = (x, y, theta, crashed, reached); actions
    are repertoire indices. ``sample`` (traced scalar) scales the GP std of sampled
    outcomes (0: the mean outcome, deterministic); ``root_pose`` [3] is the search's root
    (its greedy action is the root's first proposal)."""
    R = pm.mean.shape[0]
    root_greedy = greedy_action(pm, root_pose, config)
    reach = config.outcome_scale
    gamma = config.mcts.discount

    def step(key, s, a):
        z = pm.mean[a] + sample * pm.std[a] * jax.random.normal(key, (4,))
        out = from_gp_targets(z, config.outcome_scale)
        nxt = compose(s[:3], out)
        crashed = ~move_free(pm.world, s[:3], out)
        reached = jnp.linalg.norm(nxt[:2] - pm.goal) < pm.world.goal_radius
        return jnp.concatenate([nxt, jnp.stack([crashed, reached & ~crashed]).astype(s.dtype)])

    def rollout(key, s):
        cand = jax.random.randint(key, (config.rollout_candidates,), 0, R)
        ends = _end_poses(pm, s[:3], config, cand)
        return cand[jnp.argmin(field_value(pm.world, pm.field, pm.goal, ends[:, :2]))]

    def propose(key, s, k):
        # first child: the greedy action at the root (computed once), the default policy's
        # choice elsewhere; then uniformly random actions (SPW widening).
        key_first, key_random = jax.random.split(key)
        at_root = jnp.all(s[:3] == root_pose)
        first = jnp.where(at_root, root_greedy, rollout(key_first, s))
        return jnp.where(k == 0, first, jax.random.randint(key_random, (), 0, R)).astype(jnp.int32)

    def reward(s):
        return jnp.where(s[3] > 0, config.reward_collision,
                         jnp.where(s[4] > 0, config.reward_goal, 0.0))

    def leaf_value(s):
        steps = field_value(pm.world, pm.field, pm.goal, s[:2]) / reach
        return config.reward_goal * gamma ** jnp.maximum(steps, 0.0)

    return mcts.MCTSProblem(propose_action=propose, sample_outcome=step, reward=reward,
                            is_terminal=lambda s: (s[3] > 0) | (s[4] > 0),
                            rollout_action=rollout, leaf_value=leaf_value)


def plan(key: jax.Array, pm: PlanModel, pose: jax.Array, config: RTEConfig,
         sample: jax.Array) -> jax.Array:
    """Index of the repertoire action MCTS chooses from ``pose`` [3] (root parallelisation:
    ``config.num_roots`` vmapped trees, statistics merged per action)."""
    problem = planning_problem(pm, config, sample, pose)
    root = jnp.concatenate([pose, jnp.zeros(2, pose.dtype)])
    trees = mcts.search_batch(key, jnp.tile(root, (config.num_roots, 1)), problem, config.mcts)
    merged = mcts.merge_root_stats(jax.vmap(mcts.root_stats)(trees), pm.mean.shape[0])
    return mcts.best_child(merged, config.choice).astype(jnp.int32)


# ----------------------------------------------------------------------------- episode

Executor = Callable[[jax.Array, jax.Array, jax.Array], tuple]
"""``execute(key, pose [3], genotype [G]) -> (new_pose [3], collided bool)``: the real
(damaged) robot; pure and jittable."""


@dataclass
class RTEState:
    """One replicate's run (all traced; vmapped over replicates).

    pose [3]; goals [K, 2]; fields [K, H, W]; goal_index, actions_on_goal, t: int32;
    gp: :class:`RTEModel`; reached [K] bool; goal_actions [K] int32 actions spent per goal;
    crashed, done: bool; path [T + 1, 3] poses after each action (path[0] = start);
    chosen [T] int32 executed action indices (-1 unused); method: int32 (0 RTE,
    1 no-learning, 2 greedy).
    """

    pose: jax.Array
    goals: jax.Array
    fields: jax.Array
    goal_index: jax.Array
    actions_on_goal: jax.Array
    t: jax.Array
    gp: RTEModel
    reached: jax.Array
    goal_actions: jax.Array
    crashed: jax.Array
    done: jax.Array
    path: jax.Array
    chosen: jax.Array
    method: jax.Array


def init(key: jax.Array, world: World, repertoire: Repertoire, config: RTEConfig,
         method: jax.Array, start_pose: jax.Array | None = None,
         goals: jax.Array | None = None) -> RTEState:
    """A fresh replicate: ``goals`` [K, 2] (default: drawn from ``key`` by
    :func:`sample_goals`; pass them to give several methods the same goals), an empty GP,
    the robot at ``start_pose`` (default the origin, heading +x)."""
    pose = jnp.zeros(3) if start_pose is None else jnp.asarray(start_pose, jnp.float32)
    if goals is None:
        goals = sample_goals(key, world, pose[:2], config.num_goals, config.goal_distance)
    fields = jax.vmap(lambda g: distance_field(world, g))(goals)
    T = config.max_steps
    return RTEState(
        pose=pose, goals=goals, fields=fields, goal_index=jnp.int32(0),
        actions_on_goal=jnp.int32(0), t=jnp.int32(0), gp=gp_init(repertoire, config),
        reached=jnp.zeros(config.num_goals, bool),
        goal_actions=jnp.zeros(config.num_goals, jnp.int32),
        crashed=jnp.asarray(False), done=jnp.asarray(False),
        path=jnp.zeros((T + 1, 3)).at[0].set(pose), chosen=jnp.full((T,), -1, jnp.int32),
        method=jnp.asarray(method, jnp.int32))


def rte_step(key: jax.Array, state: RTEState, world: World, repertoire: Repertoire,
             execute: Executor, config: RTEConfig) -> RTEState:
    """One action: plan -> execute -> observe -> update the GP -> book-keeping. A done
    replicate is left unchanged (so a batch can run until its last member is done)."""
    key_plan, key_exec = jax.random.split(key)
    learn = state.method != NO_LEARNING
    gi = jnp.minimum(state.goal_index, config.num_goals - 1)
    mean, std = predict_repertoire(state.gp, repertoire)
    prior = to_gp_targets(repertoire.outcomes, config.outcome_scale)
    mean = jnp.where(learn, mean, prior)
    pm = PlanModel(world, state.goals[gi], state.fields[gi], mean, std)
    sample = jnp.where(learn, config.outcome_noise, 0.0)
    a_mcts = plan(key_plan, pm, state.pose, config, sample)
    a_greedy = greedy_action(pm, state.pose, config)
    a = jnp.where(state.method == GREEDY, a_greedy, a_mcts)

    new_pose, collided = execute(key_exec, state.pose, repertoire.genotypes[a])
    observed = relative(state.pose, new_pose)
    new_gp = gp_update(state.gp, repertoire.descriptors[a],
                       to_gp_targets(observed, config.outcome_scale))
    new_gp = jax.tree.map(lambda n, o: jnp.where(learn, n, o), new_gp, state.gp)

    reached = jnp.linalg.norm(new_pose[:2] - state.goals[gi]) < world.goal_radius
    reached = reached & ~collided
    n_goal = state.actions_on_goal + 1
    finished = reached | (n_goal >= config.max_actions_per_goal) | collided
    goal_actions = state.goal_actions.at[gi].set(
        jnp.where(finished, n_goal, state.goal_actions[gi]))
    goal_reached = state.reached.at[gi].set(reached)
    next_goal = state.goal_index + finished.astype(jnp.int32)
    crashed = state.crashed | collided
    new = RTEState(
        pose=new_pose, goals=state.goals, fields=state.fields, goal_index=next_goal,
        actions_on_goal=jnp.where(finished, 0, n_goal), t=state.t + 1, gp=new_gp,
        reached=goal_reached, goal_actions=goal_actions, crashed=crashed,
        done=crashed | (next_goal >= config.num_goals),
        path=state.path.at[state.t + 1].set(new_pose, mode="drop"),
        chosen=state.chosen.at[state.t].set(a, mode="drop"), method=state.method)
    return jax.tree.map(lambda n, o: jnp.where(state.done, o, n), new, state)


def run_chunk(key: jax.Array, state: RTEState, world: World, repertoire: Repertoire,
              execute: Executor, config: RTEConfig, num_actions: int) -> RTEState:
    """``num_actions`` actions of one replicate as a ``lax.scan`` (vmap it over replicates);
    action t uses ``fold_in(key, t)`` exactly as :func:`run` does, so chunks of a run with
    the same ``key`` give the whole run."""
    def body(s, _):
        return rte_step(jax.random.fold_in(key, s.t), s, world, repertoire, execute,
                        config), None

    return jax.lax.scan(body, state, None, length=num_actions)[0]


def run(key: jax.Array, world: World, repertoire: Repertoire, execute: Executor,
        config: RTEConfig, method: int | jax.Array = RTE,
        goals: jax.Array | None = None) -> RTEState:
    """A whole replicate (all goals) as one ``lax.while_loop``; jit and vmap over keys.
    ``goals`` [K, 2] as in :func:`init`."""
    key_init, key_run = jax.random.split(key)
    state = init(key_init, world, repertoire, config, method, goals=goals)

    def cond(s):
        return ~s.done & (s.t < config.max_steps)

    def body(s):
        return rte_step(jax.random.fold_in(key_run, s.t), s, world, repertoire, execute, config)

    return jax.lax.while_loop(cond, body, state)


def summarize(state: RTEState, config: RTEConfig) -> dict:
    """Host-side numbers of a batch of finished replicates (leaves [B, ...]).

    success_rate: fraction of (replicate, goal) pairs reached; actions_median: median
    over (replicate, goal) pairs of the actions spent on the goal, a failed goal counting
    ``max_actions_per_goal`` (goals never started after a crash count as failed too);
    collisions: fraction of replicates that crashed.
    """
    reached = np.asarray(state.reached)
    actions = np.asarray(state.goal_actions).astype(float)
    actions = np.where(reached, actions, float(config.max_actions_per_goal))
    return {
        "success_rate": float(reached.mean()),
        "actions_median": float(np.median(actions)),
        "actions_mean": float(actions.mean()),
        "actions_median_reached": float(np.median(np.asarray(state.goal_actions)[reached]))
        if reached.any() else None,
        "collision_rate": float(np.asarray(state.crashed).mean()),
    }


# ----------------------------------------------------------------------------- robots


def diffdrive_world(goal_radius: float = 0.125, cell: float = 0.1,
                    margin: float = 0.05) -> World:
    """The planner's map of ``envs/assets/diffdrive.xml``; the robot's disc is inflated by
    ``margin`` [m] (without it, grazing moves that the planner's 4-point arc check passes
    touch a box in MJX: 8% of RTE replicates collided over 50 replicates)."""
    from jaxmdrl.envs import diffdrive

    a = diffdrive.arena()
    return make_world(a.boxes, a.low, a.high, a.robot_radius + margin, goal_radius, cell)


def diffdrive_repertoire(key: jax.Array, iterations: int = 40, batch_size: int = 128,
                         grid: tuple = (16, 8, 12), backend: str = "mjx") -> Repertoire:
    """MAP-Elites over the two wheel commands in [-1, 1] on the intact diffdrive robot,
    descriptor = outcome (dx, dy, dtheta) after one action on a ``grid`` over
    :func:`jaxmdrl.envs.diffdrive.descriptor_bounds`, fitness = arc criterion."""
    import functools

    from jaxmdrl import qd
    from jaxmdrl.envs import diffdrive

    low, high = diffdrive.descriptor_bounds()
    tess = qd.grid_tessellation(grid, low, high)
    cfg = qd.MapElitesConfig(batch_size=batch_size, low=-1.0, high=1.0, variation="gaussian",
                             sigma=0.1, init_batches=2)
    evaluate = functools.partial(diffdrive.evaluate_fn, backend=backend)
    state = qd.map_elites_init(tess, 2)
    state, _ = qd.make_run_chunk(cfg, evaluate, iterations, donate=False)(key, state)
    return repertoire_from_archive(state.archive, low, high)


def diffdrive_executor(gains: jax.Array, backend: str = "mjx") -> Executor:
    """The real robot: one action in MJX (``backend="mjx"``: contacts detect collisions)
    or the kinematic model with the planner's map as the collision check (``"kinematic"``,
    cheap, for tests)."""
    from jaxmdrl.envs import diffdrive

    if backend == "mjx":
        def execute(key, pose, genotype):
            ro = diffdrive.rollout(pose, genotype, gains)
            return ro.final, ro.collided
        return execute
    check(backend == "kinematic", f"backend must be 'mjx' or 'kinematic', got {backend!r}")
    world = diffdrive_world(margin=0.0)                      # the hull itself, as in MJX

    def execute_kin(key, pose, genotype):
        poses = diffdrive.kinematic_rollout(pose, genotype, gains)
        hit = ~jnp.all(is_free(world, poses[::5, :2]))
        return poses[-1].at[2].set(wrap_angle(poses[-1, 2])), hit

    return execute_kin


# Hexapod arena: virtual obstacles (the planner's map and the collision check; the MJX
# floor is flat), 0.5-m occupancy cells and goals within cell/2 as in the reference.
HEXAPOD_BOXES = ((3.05, 0.0, 0.05, 3.1), (-3.05, 0.0, 0.05, 3.1), (0.0, 3.05, 3.1, 0.05),
                 (0.0, -3.05, 3.1, 0.05), (1.2, 1.0, 0.4, 0.5), (-1.4, -1.0, 0.6, 0.3),
                 (-1.0, 1.6, 0.3, 0.4), (1.3, -1.5, 0.4, 0.3))


def hexapod_world(goal_radius: float = 0.25, cell: float = 0.2) -> World:
    """A 6 x 6 m arena with four virtual box obstacles; robot radius 0.25 m."""
    return make_world(np.asarray(HEXAPOD_BOXES), (-3.0, -3.0), (3.0, 3.0), 0.25, goal_radius,
                      cell)


def hexapod_setup(damage: str, archive_path: str | None, backend: str = "auto",
                  episode_s: float = 3.0, margin: float = 0.15, **overrides):
    """(repertoire, world, execute, config) of RTE on the hexapod (3-s actions).

    The repertoire is an x-y archive written by ``jaxmdrl map-elites --task hexapod-xy``
    (60 x 60 grid over [-1.5, 1.5] m); each elite is re-evaluated once on the intact robot
    for its full outcome (dx, dy, yaw). The real robot is ``envs.hexapod.evaluate_fn``
    with the damage (e.g. ``leg-0``); an executed gait's outcome is composed with the
    pose, and a collision is the arc of the move crossing a virtual obstacle (robot disc
    of radius 0.25 m).

    ``margin`` [m] inflates the robot's disc in the planner's map only (the returned
    ``world``; the executor checks the hull itself). A 3-s gait's outcome is a noisy
    function of the gait: with a leg removed its end point misses the repertoire's by
    0.18 m and its heading by 0.6 rad (median over executed actions, leg-0), and the GP
    correction of an action not yet tried is still 0.11 m off, so plans that graze an
    obstacle hit it: without the margin, half of the RTE and no-learning replicates
    crashed (1.2% of actions) and learning bought nothing (leg-0, 10 replicates x 5 goals:
    success 0.64 vs 0.68).

    GP: signal variance 0.5 (the reference's default) and length-scale 0.15 on the
    normalised descriptor (0.45 m of x-y outcome; the repertoire spans about 1 m), so one
    executed gait corrects its neighbours too (the damage's effect is systematic).
    Measured with ``jaxmdrl rte --robot hexapod`` on a 16384-evaluation map (235 gaits),
    10 replicates x 5 goals, success RTE / no-learning / greedy and collisions:

    ======  ====================  ====================  ====================
    damage  margin 0, l 0.05      margin 0.15, l 0.05   margin 0.15, l 0.15
    ======  ====================  ====================  ====================
    leg-0   0.64 / 0.68 / 0.56    0.96 / 0.76 / 0.96    0.98 / 0.76 / 0.78
    leg-1   0.76 / 0.18 / 0.56    0.86 / 0.22 / 0.86    0.82 / 0.22 / 0.84
    leg-2                         0.70 / 0.62 / 0.90    0.94 / 0.62 / 0.70
    ======  ====================  ====================  ====================

    With the defaults (last column) no RTE replicate crashed (no-learning: 3, 4, 5 of 10).
    ``overrides`` replace :class:`RTEConfig` fields.
    """
    from jaxmdrl import qd
    from jaxmdrl.envs import hexapod

    check(archive_path is not None,
          "--repertoire is required for the hexapod: make one with "
          "`jaxmdrl map-elites --task hexapod-xy --evals N --out map.npz`")
    dmg = hexapod.damage_from_name(damage)   # before the repertoire is re-simulated
    state, meta, _ = qd.load_archive(archive_path)
    hexapod.check_map_task(meta, state.archive.genotypes, "xy", archive_path, "repertoire")
    tess = state.archive.tessellation
    low, high = np.asarray(tess.low, np.float32), np.asarray(tess.high, np.float32)
    low, high = np.broadcast_to(low, (2,)), np.broadcast_to(high, (2,))
    filled = np.asarray(state.archive.filled)
    o = hexapod.evaluate_outcome(np.asarray(state.archive.genotypes)[filled], None,
                                 backend=backend, episode_s=episode_s)
    ok = np.asarray(o.valid)
    outcomes = np.zeros((filled.shape[0], 3), np.float32)
    outcomes[np.flatnonzero(filled)] = np.concatenate(
        [np.asarray(o.xy), np.asarray(o.yaw)[:, None]], -1)
    keep = filled.copy()
    keep[np.flatnonzero(filled)[~ok]] = False
    archive = state.archive.replace(fitness=jnp.where(jnp.asarray(keep), state.archive.fitness,
                                                      -jnp.inf))
    rep = repertoire_from_archive(archive, low, high, outcomes)
    hull = hexapod_world()                                  # the executor's collision check
    world = make_world(hull.boxes, hull.low, hull.high, hull.robot_radius + margin,
                       hull.goal_radius, hull.cell)         # the planner's map
    fn = hexapod.evaluate_fn(hexapod.HexapodConfig(episode_s=episode_s), backend=backend)

    def execute(key, pose, genotype):
        out = fn(genotype[None], dmg)
        rel = jnp.concatenate([out.xy[0], out.yaw[:1]])
        # the env's ``valid`` is False for most gaits with a leg removed although their
        # outcomes are finite and plausible: only a non-finite outcome is discarded here.
        finite = jnp.all(jnp.isfinite(rel))
        rel = jnp.where(finite, rel, jnp.zeros(3))
        return compose(pose, rel), ~move_free(hull, pose, rel)

    reach = float(np.percentile(np.linalg.norm(np.asarray(rep.outcomes)[:, :2], axis=1), 95))
    config = dataclasses.replace(RTEConfig(outcome_scale=reach, lengthscale=0.15,
                                           signal_variance=0.5, gp_capacity=64,
                                           goal_distance=(1.0, 2.5)),
                                 **overrides)
    return rep, world, execute, config


__all__ = [
    "METHODS", "RTE", "NO_LEARNING", "GREEDY", "Repertoire", "repertoire_from_archive",
    "World", "make_world", "RTEConfig", "RTEState", "RTEModel", "PlanModel", "Executor",
    "box_clearance", "is_free", "arc_points", "move_free", "distance_field", "field_value",
    "sample_goals", "compose", "relative", "to_gp_targets", "from_gp_targets", "gp_params",
    "gp_init", "gp_update", "predict_repertoire", "greedy_action", "planning_problem", "plan", "init",
    "rte_step", "run_chunk", "run", "summarize", "diffdrive_world", "diffdrive_repertoire",
    "diffdrive_executor", "hexapod_world", "hexapod_setup", "HEXAPOD_BOXES",
]
