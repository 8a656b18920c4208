"""``jaxmdrl rte``: reset-free trial-and-error on a damaged robot (RTE, Chatzilygeroudis et
al. 2018), with the no-learning and greedy baselines run in the same vmapped call."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from jaxmdrl.utils import check, device_description, file_figure, write_json_atomic

NAME = "rte"
HELP = "RTE: GP-corrected repertoire + MCTS on a damaged robot, vs no-learning and greedy"
# the paths the command writes, checked by the CLI before it runs
OUTPUTS = {"json": "file", "plot": "plot"}

ROBOTS = ("diffdrive", "hexapod")


def add_arguments(p):
    p.add_argument("--robot", choices=ROBOTS, default="diffdrive")
    p.add_argument("--damage", default=None,
                   help="diffdrive: none|left_half|right_half (default left_half); "
                        "hexapod: none|leg-K|short-K|... (default leg-0)")
    p.add_argument("--goals", type=int, default=5, help="goals in sequence per replicate")
    p.add_argument("--replicates", type=int, default=50)
    p.add_argument("--simulations", type=int, default=200, help="MCTS iterations per action")
    p.add_argument("--max-actions", type=int, default=25, help="actions before a goal is failed")
    p.add_argument("--backend", choices=("mjx", "kinematic"), default="mjx",
                   help="diffdrive robot simulation (kinematic: no contacts, fast)")
    p.add_argument("--map-iterations", type=int, default=40,
                   help="MAP-Elites iterations of the diffdrive repertoire (batch 128)")
    p.add_argument("--repertoire", default=None,
                   help="hexapod: .npz archive from `jaxmdrl map-elites --task hexapod-xy` "
                        "(x-y descriptor; 16384 evaluations give about 235 gaits). The "
                        "planner keeps 0.15 m of clearance from the virtual obstacles")
    p.add_argument("--chunk", type=int, default=5, help="actions per compiled call")
    p.add_argument("--group", type=int, default=32,
                   help="replicates per compiled call (unfinished ones only)")
    p.add_argument("--devices", default="auto",
                   help="split the replicates over devices: auto (every GPU, or for the "
                        "diffdrive one CPU device per core) or 1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the results (CONTRACTS.md) here")
    p.add_argument("--plot", default=None, help="write a PNG of the trajectories here")


def _setup(args):
    import jax

    from jaxmdrl.methods import rte

    check(args.map_iterations >= 1, f"--map-iterations must be >= 1, got {args.map_iterations}")
    if args.robot == "diffdrive":
        from jaxmdrl.envs import diffdrive

        damage = args.damage or "left_half"
        check(damage in diffdrive.DAMAGES,
              f"--damage for diffdrive must be one of {', '.join(diffdrive.DAMAGES)}")
        print(f"[rte] MAP-Elites repertoire ({args.map_iterations} x 128 evaluations) ...",
              flush=True)
        t0 = time.perf_counter()
        rep = rte.diffdrive_repertoire(jax.random.key(args.seed + 1000), args.map_iterations,
                                       backend=args.backend)
        print(f"[rte] repertoire: {rep.size} actions in {time.perf_counter() - t0:.1f} s",
              flush=True)
        world = rte.diffdrive_world()
        execute = rte.diffdrive_executor(diffdrive.wheel_gains(damage), args.backend)
        config = rte.RTEConfig()
        return damage, rep, world, execute, config
    damage = args.damage or "leg-0"
    rep, world, execute, config = rte.hexapod_setup(damage, args.repertoire)
    return damage, rep, world, execute, config


def run(args) -> int:
    check(args.goals >= 1, "--goals must be >= 1")
    check(args.replicates >= 1, "--replicates must be >= 1")
    check(args.simulations >= 1, "--simulations must be >= 1")
    check(args.max_actions >= 1, "--max-actions must be >= 1")
    check(args.chunk >= 1, "--chunk must be >= 1")
    check(args.group >= 1, "--group must be >= 1")
    check(args.devices in ("auto", "1"), f"--devices must be auto or 1, not {args.devices!r}")
    from jaxmdrl import parallel

    if args.devices == "auto" and args.robot == "diffdrive":
        # before JAX starts: replicates use every core. Not for the hexapod, whose CPU robot
        # is native MuJoCo behind a host callback (already multi-threaded; callbacks from
        # several CPU devices at once deadlock)
        parallel.request_cpu_devices()
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from jaxmdrl.methods import rte

    t_start = time.perf_counter()
    damage, rep, world, execute, config = _setup(args)
    config = dataclasses.replace(
        config, num_goals=args.goals, max_actions_per_goal=args.max_actions,
        mcts=dataclasses.replace(config.mcts, num_simulations=args.simulations))
    R = args.replicates
    methods = jnp.repeat(jnp.arange(3, dtype=jnp.int32), R)           # [3R]: rte, none, greedy
    key_goals, key_run = jax.random.split(jax.random.key(args.seed))
    goal_keys = jnp.concatenate([jax.random.split(key_goals, R)] * 3)  # same goals per method
    state = jax.device_get(
        jax.jit(jax.vmap(lambda k, m: rte.init(k, world, rep, config, m)))(goal_keys, methods))

    mesh = parallel.batch_mesh("auto" if args.devices == "auto" else "one")
    run_chunks = parallel.batch_map(
        jax.vmap(lambda k, s: rte.run_chunk(k, s, world, rep, execute, config, args.chunk)),
        mesh)
    n_dev = parallel.num_shards(mesh)
    group = min(-(-args.group // n_dev) * n_dev, -(-3 * R // n_dev) * n_dev)

    # every replicate's own key (action t uses fold_in(key, t), as in rte.run), kept as raw
    # data so that each group takes its rows without re-consuming one key array
    keys = np.asarray(jax.random.key_data(jax.random.split(key_run, 3 * R)))

    def chunk(st, active):
        """``--chunk`` actions for the unfinished replicates ``active``, in groups of
        ``--group`` (one compiled shape; the last group is padded by repeating a replicate).
        Small groups keep the vmapped while-loops (MJX's solver, the planner) from waiting on
        the slowest of all replicates, and finished replicates cost nothing."""
        pad = (-len(active)) % group
        idx = np.concatenate([active, np.full(pad, active[-1])]).reshape(-1, group)
        # the state lives on the host between calls: gathering from / scattering into arrays
        # sharded over CPU devices would run cross-device collectives, which abort when a
        # loaded machine starves one device thread for 40 s
        outs = [jax.device_get(run_chunks(jax.random.wrap_key_data(keys[g]),
                                          jax.tree.map(lambda x: x[g], st)))
                for g in idx]
        flat = idx.reshape(-1)

        def put(x, *ys):
            x = np.array(x)
            x[flat] = np.concatenate(ys)
            return x

        return jax.tree.map(put, st, *outs)

    total = config.max_steps
    bar = tqdm(total=3 * R * config.num_goals, desc="goals done", unit="goal")
    i, done_goals = 0, 0
    active = np.arange(3 * R)
    while True:
        state = chunk(state, active)
        i += 1
        gi = np.asarray(state.goal_index)
        now = int(np.where(np.asarray(state.crashed), config.num_goals, gi).clip(
            0, config.num_goals).sum())
        bar.update(now - done_goals)
        done_goals = now
        active = np.flatnonzero(~np.asarray(state.done))
        if len(active) == 0 or i * args.chunk >= total:
            break
    bar.close()
    wall = time.perf_counter() - t_start

    def part(m):
        return jax.tree.map(lambda x: x[m * R:(m + 1) * R], state)

    summaries = [rte.summarize(part(m), config) for m in range(3)]
    ratio = (summaries[0]["actions_median"] / summaries[1]["actions_median"]
             if summaries[1]["actions_median"] else None)
    summary = {
        "robot": args.robot, "damage": damage,
        "success_rate": summaries[0]["success_rate"],
        "actions_median": summaries[0]["actions_median"],
        "baseline": {"success_rate": summaries[1]["success_rate"],
                     "actions_median": summaries[1]["actions_median"]},
        "greedy": {"success_rate": summaries[2]["success_rate"],
                   "actions_median": summaries[2]["actions_median"]},
        "actions_ratio_to_baseline": ratio,
        "collision_rate": summaries[0]["collision_rate"],
        "baseline_collision_rate": summaries[1]["collision_rate"],
        "greedy_collision_rate": summaries[2]["collision_rate"],
        "repertoire_size": rep.size,
        "wall_s": wall,
    }
    for name, s in zip(rte.METHODS, summaries):
        print(f"[rte] {name:<12} success {s['success_rate']:.3f}  actions median "
              f"{s['actions_median']:.1f}  collisions {s['collision_rate']:.2f}")
    print(f"[rte] actions RTE / no-learning = {ratio if ratio is None else round(ratio, 3)}; "
          f"wall {wall:.1f} s")
    if args.json:
        reps = []
        for m, name in enumerate(rte.METHODS):
            st = part(m)
            for r in range(R):
                reps.append({"method": name, "replicate": r,
                             "reached": np.asarray(st.reached[r]).tolist(),
                             "goal_actions": np.asarray(st.goal_actions[r]).tolist(),
                             "crashed": bool(st.crashed[r]),
                             "goals": np.asarray(st.goals[r]).tolist()})
        write_json_atomic(args.json, {
            "command": NAME,
            "config": {"robot": args.robot, "damage": damage, "goals": args.goals,
                       "replicates": R, "simulations": args.simulations,
                       "max_actions": args.max_actions, "backend": args.backend,
                       "rte": {k: (str(v) if dataclasses.is_dataclass(v) else v)
                               for k, v in dataclasses.asdict(config).items()}},
            "device": device_description(), "seed": args.seed, "summary": summary,
            "replicates": reps})
        print(f"[rte] wrote {args.json}")
    if args.plot:
        plot_paths(args.plot, world, [part(m) for m in range(3)], rte.METHODS)
        print(f"[rte] wrote {args.plot}")
    return 0


def plot_paths(path: str, world, states, names, replicate: int = 0):
    """One panel per method: the arena, the goals and the executed path of a replicate."""
    from matplotlib.patches import Circle, Rectangle

    fig, axes = file_figure(1, len(states), figsize=(4.2 * len(states), 4.2))
    axes = np.atleast_1d(axes)
    boxes = np.asarray(world.boxes)
    for ax, st, name in zip(axes, states, names):
        for cx, cy, hx, hy in boxes:
            ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="0.55"))
        goals = np.asarray(st.goals[replicate])
        reached = np.asarray(st.reached[replicate])
        for g, ok in zip(goals, reached):
            ax.add_patch(Circle(g, world.goal_radius, color="tab:green" if ok else "tab:red",
                                alpha=0.5))
        n = int(st.t[replicate]) + 1
        p = np.asarray(st.path[replicate])[:n]
        ax.plot(p[:, 0], p[:, 1], "-o", ms=2, lw=1)
        ax.set_title(f"{name}: {int(reached.sum())}/{len(goals)} goals, {n - 1} actions")
        lo, hi = np.asarray(world.low), np.asarray(world.high)
        ax.set_xlim(lo[0] - 0.1, hi[0] + 0.1)
        ax.set_ylim(lo[1] - 0.1, hi[1] + 0.1)
        ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
