"""``jaxmdrl map-elites``: fill a map of hexapod gaits with MAP-Elites.

Tasks: ``hexapod-duty`` (IT&E, Cully et al. 2015: 5-s episodes, fitness = forward
distance [m], descriptor = the 6 duty factors on a 5^6 grid whose cells are centred on
0, 0.25, ..., 1 as in the original) and ``hexapod-xy`` (RTE, Chatzilygeroudis et al.
2018: 3-s episodes, fitness = the arc-heading criterion [rad, <= 0], descriptor = final
x-y on a 60 x 60 grid over [-1.5, 1.5]^2 m). The output file is also the checkpoint:
``--resume`` continues an interrupted run bit-for-bit; with a larger ``--evals`` it extends
a finished map (the map of one run with that budget when the earlier one ended on a whole
chunk; same seed, batch and other settings).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time

NAME = "map-elites"
HELP = "fill a map of hexapod gaits with MAP-Elites (IT&E / RTE repertoires)"
# the paths the command writes, checked by the CLI before it runs
OUTPUTS = {"out": "file", "json": "file"}

TASKS = {
    "hexapod-duty": {"episode_s": 5.0, "shape": (5,) * 6, "low": -0.125, "high": 1.125,
                     "env_task": "duty", "qd_offset": 1.0},
    "hexapod-xy": {"episode_s": 3.0, "shape": (60, 60), "low": -1.5, "high": 1.5,
                   "env_task": "xy", "qd_offset": math.pi},
}


def add_arguments(p) -> None:
    p.add_argument("--task", choices=sorted(TASKS), default="hexapod-duty")
    p.add_argument("--evals", type=int, required=True, help="evaluation budget")
    p.add_argument("--backend", choices=("auto", "mjx", "native"), default="auto",
                   help="auto: native MuJoCo on a CPU, MJX on a GPU")
    p.add_argument("--out", required=True, help="the map (.npz); also the checkpoint")
    p.add_argument("--resume", action="store_true", help="continue the run saved in --out "
                   "(an interrupted one, or a finished one to a larger --evals)")
    p.add_argument("--json", default=None, help="write the summary JSON (CONTRACTS.md)")
    p.add_argument("--batch", type=int, default=None,
                   help="evaluations per iteration (default 256 on CPU, 4096 on GPU)")
    p.add_argument("--chunk", type=int, default=None,
                   help="iterations per compiled call and per checkpoint")
    p.add_argument("--physics", choices=("default", "fast"), default="default",
                   help="hexapod physics: the XML's solver settings, or the GPU preset "
                        "(3/4 Newton iterations, frictionless torso contact; ~1.4x on an H100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--algorithm", choices=("map-elites", "cma-me", "cma-mae"),
                   default="map-elites",
                   help="cma-me: Fontaine et al. 2020's CMA-ES improvement emitters (--batch "
                        "is split into --emitters x --emitter-batch) instead of variation "
                        "operators; cma-mae: CMA-MAE (Fontaine & Nikolaidis 2023), the same "
                        "emitters ranked against annealed cell thresholds")
    p.add_argument("--emitter-batch", type=int, default=32,
                   help="cma-me: candidates per emitter per iteration (CMA-ES lambda)")
    p.add_argument("--sigma0", type=float, default=0.1,
                   help="cma-me: initial and restart step size (genotypes in [0, 1])")
    p.add_argument("--learning-rate", type=float, default=None,
                   help="cma-mae: the archive learning rate in (0, 1] (default: the paper's "
                        "0.01)")
    p.add_argument("--threshold-min", type=float, default=None,
                   help="cma-mae: threshold of an empty cell (default: the task's lowest "
                        "fitness, minus its QD offset: -1 m for hexapod-duty, -pi for "
                        "hexapod-xy)")
    p.add_argument("--variation", choices=("isoline", "gaussian", "sampled"), default="isoline",
                   help="iso+line-DD, Gaussian mutation, or Cully et al. 2015's operator "
                        "(Sferes2 gen::Sampled: genes on --values levels, each redrawn with "
                        "probability --mutation-rate, no crossover)")
    p.add_argument("--iso-sigma", type=float, default=0.01)
    p.add_argument("--line-sigma", type=float, default=0.2)
    p.add_argument("--sigma", type=float, default=0.05, help="gaussian mutation sigma")
    p.add_argument("--mutation-rate", type=float, default=0.05,
                   help="sampled: per-gene mutation probability (Cully et al.: 0.05)")
    p.add_argument("--values", type=int, default=21,
                   help="sampled: levels per gene in [0, 1] (Cully et al.: 21, step 0.05)")
    p.add_argument("--epsilon", type=float, default=None,
                   help="replacement tolerance of Cully et al. 2015 (their hexapod map: 0.05 "
                        "m): within it of a cell's best, the gait nearest the cell centre "
                        "wins (default: strict improvement)")
    p.add_argument("--no-progress", action="store_true")


def hexapod_evaluator(task: str, backend: str, physics: str = "default"):
    """``(evaluate, host)``: the evaluation function of a MAP-Elites task and whether it
    must run on the host (native MuJoCo) rather than inside jit (MJX)."""
    from jaxmdrl.envs import hexapod
    from jaxmdrl.envs.backends import resolve_backend

    spec = TASKS[task]
    backend = resolve_backend(backend)
    if backend == "mjx":
        fn = hexapod.evaluate_fn(hexapod.physics_config(physics, episode_s=spec["episode_s"]))
        intact = hexapod.intact()

        def evaluate(genotypes):
            o = fn(genotypes, intact)
            if spec["env_task"] == "duty":
                return o.forward, o.duty, o.valid
            return o.arc, o.xy, o.valid

        return evaluate, False, backend

    def evaluate_host(genotypes):
        return hexapod.evaluate(genotypes, None, backend="native",
                                episode_s=spec["episode_s"], task=spec["env_task"],
                                physics=physics)

    return evaluate_host, True, backend


def run(args) -> int:
    import jax
    import numpy as np

    from jaxmdrl import qd
    from jaxmdrl.replicates import check_same_settings
    from jaxmdrl.utils import check, device_description, unbatched_cpu_linalg, write_json_atomic

    check(args.evals >= 1, f"--evals must be >= 1, got {args.evals}")
    check(not args.resume or os.path.exists(args.out),
          f"--resume: {args.out!r} does not exist (drop --resume to start a new map)")
    gpu = jax.devices()[0].platform != "cpu"
    # None: the device's default; 0 or less is refused, not read as "default"
    batch = args.batch if args.batch is not None else (4096 if gpu else 256)
    check(batch >= 1, f"--batch must be >= 1, got {batch}")
    check(args.epsilon is None or args.epsilon >= 0,
          f"--epsilon must be >= 0 (metres of fitness), got {args.epsilon}")
    check(0.0 < args.mutation_rate <= 1.0,
          f"--mutation-rate must be in (0, 1], got {args.mutation_rate}")
    check(2 <= args.values <= 65536, f"--values must be in [2, 65536], got {args.values}")
    chunk = args.chunk if args.chunk is not None else (20 if gpu else 4)
    check(chunk >= 1, f"--chunk must be >= 1, got {chunk}")
    spec = TASKS[args.task]
    evaluate, host, backend = hexapod_evaluator(args.task, args.backend, args.physics)
    tess = qd.grid_tessellation(spec["shape"], spec["low"], spec["high"])
    from jaxmdrl.envs.hexapod import GENOTYPE_DIM

    for flag, value in (("--threshold-min", args.threshold_min),
                        ("--learning-rate", args.learning_rate)):
        check(value is None or args.algorithm == "cma-mae",
              f"{flag} applies to --algorithm cma-mae only")
    if args.algorithm in ("cma-me", "cma-mae"):
        check(args.emitter_batch >= 2, f"--emitter-batch must be >= 2, got {args.emitter_batch}")
        check(args.sigma0 > 0, f"--sigma0 must be > 0, got {args.sigma0}")
        check(args.epsilon is None, "--epsilon applies to --algorithm map-elites only (CMA-ME "
                                    "keeps the strict-improvement archive)")
        check(batch >= args.emitter_batch,
              f"--batch {batch} is below --emitter-batch {args.emitter_batch}")
        emitters = dict(num_emitters=batch // args.emitter_batch,
                        emitter_batch=args.emitter_batch, sigma0=args.sigma0,
                        qd_offset=spec["qd_offset"])
        if args.algorithm == "cma-mae":
            rate = 0.01 if args.learning_rate is None else args.learning_rate
            check(0.0 < rate <= 1.0, f"--learning-rate must be in (0, 1], got {rate}")
            tmin = -spec["qd_offset"] if args.threshold_min is None else args.threshold_min
            check(math.isfinite(tmin), f"--threshold-min must be finite, got {tmin}")
            config = qd.CMAMEConfig.cma_mae(tmin, rate, **emitters)
        else:
            config = qd.CMAMEConfig(**emitters)
        batch = config.batch_size  # a whole number of emitters
        init_state = qd.cma_me_init(tess, np.full(GENOTYPE_DIM, 0.5, np.float32), config)
    else:
        config = qd.MapElitesConfig(batch_size=batch, variation=args.variation,
                                    iso_sigma=args.iso_sigma, line_sigma=args.line_sigma,
                                    sigma=args.sigma, qd_offset=spec["qd_offset"],
                                    epsilon=args.epsilon, mutation_rate=args.mutation_rate,
                                    num_values=args.values)
        init_state = qd.map_elites_init(tess, GENOTYPE_DIM)
    iterations = max(1, math.ceil(args.evals / batch))
    annealing = getattr(config, "annealing", False)

    meta = {"task": args.task, "episode_s": spec["episode_s"], "seed": args.seed,
            "backend": backend, "env_task": spec["env_task"], "physics": args.physics,
            "command": "jaxmdrl map-elites " + " ".join(sys.argv[2:]) if len(sys.argv) > 2
            else "jaxmdrl map-elites"}
    if args.resume:  # what the driver does not see: the same seed, task and physics
        _, saved, _ = qd.load_archive(args.out)
        keys = ("seed", "task", "backend", "physics")
        check_same_settings(args.out, {k: saved.get(k, meta[k]) for k in keys},
                            {k: meta[k] for k in keys})
        meta["earlier_commands"] = saved.get("earlier_commands", []) + (
            [saved["command"]] if "command" in saved else [])
    if not args.resume and os.path.exists(args.out):
        os.unlink(args.out)  # a new run: never resume by accident
    t0 = time.perf_counter()
    # MJX traced inside the driver's compiled chunks: lower it without the batched LAPACK
    # calls that can wedge XLA:CPU (envs.backends, "Known issue"); a no-op on a GPU
    guard = unbatched_cpu_linalg() if backend == "mjx" else contextlib.nullcontext()
    with guard:
        result = qd.run_map_elites(jax.random.key(args.seed), init_state, config, evaluate,
                                   iterations, chunk=chunk, checkpoint=args.out,
                                   resume=args.resume, host_evaluate=host,
                                   progress=not args.no_progress, meta=meta, desc=args.task)
    wall = time.perf_counter() - t0
    m = qd.archive_metrics(result.state.archive, spec["qd_offset"])
    evals = int(result.state.evals)
    summary = {"evals": evals, "coverage": float(m["coverage"]),
               "qd_score": float(m["qd_score"]), "max_fitness": float(m["max_fitness"]),
               "evals_per_s": evals / wall,
               "backend": backend, "filled": int(np.sum(np.asarray(result.state.archive.filled)))}
    if args.resume:
        summary["evals_per_s"] = None  # part of the work was done by an earlier invocation
    print(f"map-elites {args.task}: {evals} evaluations, coverage {summary['coverage']:.4f} "
          f"({summary['filled']} cells), max fitness {summary['max_fitness']:.4f}, "
          f"QD score {summary['qd_score']:.2f}, {wall:.1f} s -> {args.out}")
    if result.interrupted:
        print(f"interrupted: the map so far is in {args.out}; continue with --resume")
    if args.json:
        write_json_atomic(args.json, {
            "command": NAME, "device": device_description(), "seed": args.seed,
            "config": {"task": args.task, "evals": args.evals, "batch": batch, "chunk": chunk,
                       "backend": backend, "algorithm": args.algorithm,
                       "emitter_batch": args.emitter_batch, "sigma0": args.sigma0,
                       "learning_rate": config.learning_rate if annealing else None,
                       "threshold_min": config.threshold_min if annealing else None,
                       "variation": args.variation,
                       "iso_sigma": args.iso_sigma, "line_sigma": args.line_sigma,
                       "sigma": args.sigma, "mutation_rate": args.mutation_rate,
                       "values": args.values, "epsilon": args.epsilon,
                       "grid": list(spec["shape"]),
                       "episode_s": spec["episode_s"], "out": args.out},
            "summary": summary, "replicates": [],
            "interrupted": result.interrupted})
    return 3 if result.interrupted else 0
