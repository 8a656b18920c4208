"""``jaxmdrl pgella``: the seed-001 experiment (PG vs PG-ELLA on a fleet of disturbed robots).

    jaxmdrl pgella --robots 20 --trials 6 --model unicycle --json out.json

Runs every robot of a trial in one compiled call (``jax.vmap`` over trial keys of
:func:`jaxmdrl.methods.pgella.make_experiment`), ``--trials-per-call`` trials at a time
(all of them on a GPU; one on a CPU, where the seed's experiment takes most of an hour:
a progress bar moves per trial, ``--checkpoint`` keeps every finished trial and
``--resume`` continues, bit for bit), writes the summary of ../shared/CONTRACTS.md
and two figures next to the JSON (or in ``--fig-dir``): ``pgella_curves_<model>.png``
(learning curves of PG and PG-ELLA, mean over robots x trials, band = min-max of the
per-trial means) and
``pgella_change_<model>.png`` (PG-ELLA minus PG per iteration, mean and 95 % interval).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl.replicates import run_replicates
from jaxmdrl.utils import (UsageError, check, device_description, file_figure,
                           save_npz_atomic, write_json_atomic)

NAME = "pgella"
HELP = "Lifelong PG (PG-ELLA) vs PG on a fleet of robots with angular-velocity disturbances."
# the paths the command writes, checked by the CLI before it runs
OUTPUTS = {"json": "file", "fig_dir": "dir", "npz": "file", "checkpoint": "file"}

MODELS = ("unicycle", "diffdrive")
# FD learning rate per model (the seed's delta = 1e-6 gives flat curves, see
# jaxmdrl.methods.pgella). On the MJX robot 0.02 overshoots. Measured on an H100, 20 robots x
# 6 trials: at 0.02 (seed 0) a third of the robots' FD iterations lowered their return and
# ~200 of 9,480 lost more than 0.01 m, so the fleet means of PG and PG-ELLA crossed at 4 of
# 80 iterations; at 0.01 (seed 1) 22 % lowered it, 27 lost more than 0.01 m, and PG-ELLA
# stayed above PG at every iteration (seeds 0 and 1).
STEP_SIZE = {"unicycle": 0.02, "diffdrive": 0.01}
TEST_ITERS = (0, 20)


def make_model(name: str):
    """(sample_tasks(key, n), rollout(key, task, theta, sigma), theta0 (D,)) for a model name.

    ``diffdrive`` is the MJX wheeled robot of :mod:`jaxmdrl.envs.wheeled`. theta0 is a weak
    Aicardi law (k1 = 0.2, k2 = 0.5, no disturbance compensation) for every robot."""
    from jaxmdrl.envs import unicycle

    if name == "unicycle":
        cfg = unicycle.UnicycleConfig()
        env_rollout = unicycle.rollout
    elif name == "diffdrive":
        from jaxmdrl.envs import wheeled

        cfg = wheeled.WheeledConfig()
        env_rollout = wheeled.rollout
    else:
        raise UsageError(f"unknown --model {name!r}; choose one of {', '.join(MODELS)}")

    def sample_tasks(key, n):
        return unicycle.sample_tasks(key, n, cfg)

    def rollout(key, task, theta, sigma):
        return env_rollout(key, cfg, task, theta, sigma)

    theta0 = unicycle.aicardi_theta(0.2, 0.5).reshape(-1)
    return sample_tasks, rollout, theta0


def experiment_config(robots: int = 20, pg_iters: int = 20, more_iters: int = 80, k: int = 8,
                      mu: float = 1e-3, lam: float = 1e-8, step_size: float = 0.02,
                      perturbation: float = 0.05, action_noise: float = 1e-3,
                      rollouts: int = 15, hessian: str = "identity", revisit_pass: bool = True,
                      warm_iters: int = 5):
    """The seed's settings (k = 8, mu = 1e-3, lambda = 1e-8, sigma = 1e-3, 15 rollouts of
    50 steps, 20 + 80 iterations) as an :class:`ExperimentConfig`. The FD step size and
    perturbation are ours: see the module docstring of :mod:`jaxmdrl.methods.pgella`."""
    from jaxmdrl.methods import pg, pgella

    fd = pg.FDConfig(n_rollouts=rollouts, perturbation=perturbation, step_size=step_size)
    return pgella.ExperimentConfig(
        n_robots=robots, pg_iters=pg_iters, more_iters=more_iters, fd=fd,
        action_noise=action_noise,
        ella=pgella.PGELLAConfig(dim=8, k=k, capacity=robots, mu=mu, lam=lam),
        hessian=hessian, revisit_pass=revisit_pass, warm_iters=warm_iters,
        max_draws=max(60, 8 * robots))


def summarise(res, model: str) -> dict:
    """The CONTRACTS.md summary of stacked trial results (leading axis = trials)."""
    from jaxmdrl.methods.pgella import paired_t_test

    def flat(x):   # (trials, robots, ...) -> (trials * robots, ...)
        x = np.asarray(x, np.float64)
        return x.reshape((-1,) + x.shape[2:])

    pg_c, ella_c, matched = flat(res.pg_curve), flat(res.pgella_curve), flat(res.pg_matched_curve)
    n_iter = pg_c.shape[1]
    p_values, p_matched, t_values = {}, {}, {}
    for i in TEST_ITERS:
        if i < n_iter:
            t, p = paired_t_test(jnp.asarray(ella_c[:, i] - pg_c[:, i]))
            _, pm = paired_t_test(jnp.asarray(ella_c[:, i] - matched[:, i]))
            p_values[str(i)], t_values[str(i)], p_matched[str(i)] = float(p), float(t), float(pm)
    mean_pg, mean_ella = pg_c.mean(0), ella_c.mean(0)
    warm, scratch = flat(res.warm_curve), flat(res.scratch_curve)
    return {
        "model": model,
        "pg_curve": mean_pg.tolist(),
        "pgella_curve": mean_ella.tolist(),
        "p_values": p_values,
        "t_statistics": t_values,
        "reconstruction_error": float(flat(res.recon_error).mean()),
        "jumpstart_new_task": float((warm[:, 0] - scratch[:, 0]).mean()),
        "never_below": bool(np.all(mean_ella >= mean_pg)),
        "fraction_of_iterations_above": float(np.mean(mean_ella > mean_pg)),
        "mean_change_in_reward": float((mean_ella - mean_pg).mean()),
        "pg_matched_curve": matched.mean(0).tolist(),
        "p_values_vs_budget_matched_pg": p_matched,
        "revisits_mean": float(flat(res.revisits).mean()),
        "alpha_curve": flat(res.alpha_curve).mean(0).tolist(),
        "warm_start_curve": warm.mean(0).tolist(),
        "scratch_curve": scratch.mean(0).tolist(),
        "jumpstart_after_warm_iters": float((warm[:, -1] - scratch[:, -1]).mean()),
        "pairs": int(pg_c.shape[0]),
        "reward_units": "average per-step -distance to goal [m]",
    }


def ci_experiment(key):
    """A CI-sized run on the unicycle (20 robots x 4 trials, 20 + 21 iterations), shared by
    tests and the notebook so the compilation cache serves both: (stacked results, summary).

    Four trials (80 robot pairs), not two: with two, the paired test at iteration 20 swung
    between p = 0.0005 and 0.2 for the same key with the suite's thread settings
    (OMP/OpenBLAS at one thread vs the default: float rounding), and up to 0.2 across keys;
    with four it stayed below 0.003 on keys 0-3 under the suite's settings."""
    sample_tasks, rollout, theta0 = make_model("unicycle")
    from jaxmdrl.methods.pgella import make_experiment

    cfg = experiment_config(robots=20, more_iters=21, warm_iters=3)
    fn = jax.jit(jax.vmap(make_experiment(sample_tasks, rollout, theta0, cfg)))
    res = jax.block_until_ready(fn(jax.random.split(key, 4)))
    return res, summarise(res, "unicycle")


def add_arguments(parser) -> None:
    a = parser.add_argument
    a("--robots", type=int, default=20, help="robots (tasks) per trial (seed: 20)")
    a("--trials", type=int, default=6, help="independent trials (seed: 6)")
    a("--model", default="unicycle", help="unicycle (kinematic) or diffdrive (MJX)")
    a("--json", default=None, help="write the CONTRACTS.md summary here")
    a("--fig-dir", default=None,
      help="folder for the two figures (default: the JSON's folder, else the current one)")
    a("--no-figures", action="store_true", help="skip the figures")
    a("--seed", type=int, default=0)
    a("--pg-iters", type=int, default=20, help="FD iterations for alpha (seed: 20)")
    a("--more-iters", type=int, default=80, help="FD iterations after transfer (seed: 80)")
    a("--k", type=int, default=8, help="columns of the basis L (seed: 8)")
    a("--mu", type=float, default=1e-3, help="Lasso sparsity weight (seed: 1e-3)")
    a("--lam", type=float, default=1e-8, help="ridge on L (seed: 1e-8)")
    a("--step-size", type=float, default=None,
      help="FD learning rate (default: " + ", ".join(f"{m} {v}" for m, v in STEP_SIZE.items()) + ")")
    a("--perturbation", type=float, default=0.05, help="FD perturbation std")
    a("--action-noise", type=float, default=1e-3, help="policy noise sigma (seed: 1e-3)")
    a("--rollouts", type=int, default=15, help="rollouts per FD iteration (seed: 15)")
    a("--hessian", default="identity", help="identity (seed) or pg")
    a("--no-revisit-pass", action="store_true",
      help="a revisited task is only re-encoded (no base-learner pass)")
    a("--npz", default=None,
      help="also save the per-robot curves, policies and bases of every trial to this .npz")
    a("--trials-per-call", type=int, default=None,
      help="trials vmapped in one compiled call (default: all on a GPU/TPU, 1 on a CPU)")
    a("--checkpoint", default=None,
      help=".npz written after every call with the finished trials (resume with --resume)")
    a("--resume", action="store_true", help="continue from --checkpoint")
    a("--no-progress", action="store_true")


def _validate(args) -> None:
    check(args.model in MODELS,
          f"unknown --model {args.model!r}; choose one of {', '.join(MODELS)}")
    if args.step_size is None:
        args.step_size = STEP_SIZE[args.model]
    check(args.hessian in ("identity", "pg"),
          f"--hessian must be identity or pg, not {args.hessian!r}")
    check(args.robots >= 2, "--robots must be at least 2 (the paired test needs pairs)")
    check(args.trials >= 1, "--trials must be at least 1")
    check(args.pg_iters >= 1 and args.more_iters >= 1, "--pg-iters and --more-iters must be >= 1")
    check(1 <= args.k <= 64, "--k must be between 1 and 64")
    check(args.rollouts - 1 >= 8,
          "--rollouts must be >= 9 (one reference + at least D = 8 perturbations)")
    check(args.mu >= 0 and args.lam >= 0, "--mu and --lam must be >= 0")
    check(args.step_size > 0 and args.perturbation > 0,
          "--step-size and --perturbation must be > 0")
    check(args.action_noise > 0, "--action-noise must be > 0 (the policy is Gaussian)")
    check(args.trials_per_call is None or args.trials_per_call >= 1,
          "--trials-per-call must be at least 1")
    check(not args.resume or args.checkpoint, "--resume needs --checkpoint PATH")
    check(not args.resume or os.path.exists(args.checkpoint),
          f"--resume: no checkpoint at {args.checkpoint!r} (check the path, or drop --resume "
          "to start a new run)")


def save_figures(summary: dict, res, fig_dir: str) -> list[str]:
    """The two figures of the seed (Fig. 3: learning curves; Fig. 4: change in reward)."""
    model = summary["model"]
    os.makedirs(fig_dir, exist_ok=True)
    pg_t = np.asarray(res.pg_curve, np.float64).mean(1)        # (trials, iterations)
    el_t = np.asarray(res.pgella_curve, np.float64).mean(1)
    pg_c = np.asarray(res.pg_curve, np.float64).reshape(-1, pg_t.shape[1])
    el_c = np.asarray(res.pgella_curve, np.float64).reshape(pg_c.shape)
    it = np.arange(pg_c.shape[1])
    paths = []
    fig, ax = file_figure(figsize=(6, 4))
    for c, name, col in ((pg_t, "PG (FD)", "tab:blue"), (el_t, "PG-ELLA", "tab:red")):
        ax.plot(it, c.mean(0), color=col, label=name)
        if c.shape[0] > 1:   # spread: min-max of the per-trial means
            ax.fill_between(it, c.min(0), c.max(0), color=col, alpha=0.15)
    ax.set_xlabel("FD iteration after transfer")
    ax.set_ylabel("average reward (-m to goal)")
    ax.set_title(f"{model}: PG vs PG-ELLA (mean of {pg_c.shape[0]} robots; band: trials)")
    paths.append(_save(fig, ax, os.path.join(fig_dir, f"pgella_curves_{model}.png")))

    diff = el_c - pg_c
    m = diff.mean(0)
    half = 1.96 * diff.std(0, ddof=1) / np.sqrt(diff.shape[0])
    fig, ax = file_figure(figsize=(6, 4))
    ax.plot(it, m, color="tab:green", label="PG-ELLA - PG")
    ax.fill_between(it, m - half, m + half, color="tab:green", alpha=0.2, label="95 % interval")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("FD iteration after transfer")
    ax.set_ylabel("change in average reward (m)")
    ax.set_title(f"{model}: positive transfer")
    paths.append(_save(fig, ax, os.path.join(fig_dir, f"pgella_change_{model}.png")))
    return paths


def _save(fig, ax, path: str) -> str:
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def _config_dict(args) -> dict:
    config = {k: getattr(args, k) for k in ("robots", "trials", "model", "pg_iters", "more_iters",
                                            "k", "mu", "lam", "step_size", "perturbation",
                                            "action_noise", "rollouts", "hessian")}
    config["revisit_pass"] = not args.no_revisit_pass
    return config


def run(args) -> int:
    _validate(args)
    from jaxmdrl.methods.pgella import make_experiment

    cfg = experiment_config(robots=args.robots, pg_iters=args.pg_iters, more_iters=args.more_iters,
                            k=args.k, mu=args.mu, lam=args.lam, step_size=args.step_size,
                            perturbation=args.perturbation, action_noise=args.action_noise,
                            rollouts=args.rollouts, hessian=args.hessian,
                            revisit_pass=not args.no_revisit_pass)
    sample_tasks, rollout, theta0 = make_model(args.model)
    fn = jax.vmap(make_experiment(sample_tasks, rollout, theta0, cfg))
    keys = jax.random.split(jax.random.key(args.seed), args.trials)
    per_call = args.trials_per_call or (1 if jax.default_backend() == "cpu" else args.trials)
    say = (lambda *a: None) if args.no_progress else (lambda *a: print(*a, flush=True))
    say(f"[pgella] {args.model}: {args.trials} trials x {args.robots} robots, "
        f"{args.pg_iters} + {args.more_iters} FD iterations x {args.rollouts} rollouts, "
        f"{per_call} trial(s) per call; compiling ...")
    meta = dict(_config_dict(args), command=NAME, seed=args.seed)
    run_ = run_replicates(fn, keys, per_call, checkpoint=args.checkpoint, resume=args.resume,
                          meta=meta, progress=not args.no_progress, desc="[pgella] trials")
    compile_s, run_s, res = run_.compile_s, run_.run_s, run_.out
    if run_.interrupted:
        say(f"[pgella] interrupted after {run_.done} of {args.trials} trials; they are in "
            f"{args.checkpoint or '(no --checkpoint given)'}; continue with --resume")
        return 3
    summary = summarise(res, args.model)
    summary.update(compile_s=compile_s, run_s=run_s, wall_s=compile_s + run_s)
    say(f"[pgella] compiled in {compile_s:.1f} s, ran in {run_s:.1f} s")
    p = summary["p_values"]
    say(f"  PG   curve: start {summary['pg_curve'][0]:.4f}  end {summary['pg_curve'][-1]:.4f}")
    say(f"  ELLA curve: start {summary['pgella_curve'][0]:.4f}  end {summary['pgella_curve'][-1]:.4f}")
    say(f"  never below: {summary['never_below']} ({summary['fraction_of_iterations_above']:.0%} of "
        f"iterations above); p-values {p}; vs budget-matched PG {summary['p_values_vs_budget_matched_pg']}")
    say(f"  reconstruction error {summary['reconstruction_error']:.4f}; jumpstart on new robots "
        f"{summary['jumpstart_new_task']:.4f} m")
    figs = []
    if not args.no_figures:
        fig_dir = args.fig_dir or (os.path.dirname(os.path.abspath(args.json)) if args.json else ".")
        figs = save_figures(summary, res, fig_dir)
        say(f"  figures: {', '.join(figs)}")
    if args.npz:
        save_npz_atomic(args.npz, **{k: np.asarray(v) for k, v in vars(res).items()
                                     if k not in ("tasks", "new_tasks")},
                        goals=np.asarray(res.tasks.goal),
                        disturbances=np.asarray(res.tasks.disturbance))
        say(f"  wrote {args.npz}")
    if args.json:
        per_trial = []
        for tr in range(args.trials):
            one = jax.tree.map(lambda x: x[tr:tr + 1], res)
            s = summarise(one, args.model)
            per_trial.append({k: s[k] for k in ("pg_curve", "pgella_curve", "reconstruction_error",
                                                "jumpstart_new_task", "revisits_mean")})
        config = dict(_config_dict(args), trials_per_call=per_call)
        write_json_atomic(args.json, {"command": NAME, "config": config,
                                      "device": device_description(), "seed": args.seed,
                                      "summary": summary, "figures": figs,
                                      "replicates": per_trial})
        say(f"  wrote {args.json}")
    return 0
