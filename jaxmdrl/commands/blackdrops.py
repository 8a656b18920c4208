"""``jaxmdrl blackdrops``: Black-DROPS / GP-MI policy search on the MJX cart-pole or pendubot.

Runs R replicates as one vmapped computation, episode by episode (random first
episode, then model -> optimise -> run), prints a progress line per episode, writes the
JSON of CONTRACTS.md and a plot of reward against interaction time (median, quartiles).
"""

from __future__ import annotations

import argparse
import json
import os

NAME = "blackdrops"
HELP = "Black-DROPS / GP-MI model-based policy search (cart-pole, pendubot)"
# the paths the command writes, checked by the CLI before it runs
OUTPUTS = {"checkpoint": "file", "json": "file", "plot": "plot"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--system", default="cartpole", choices=("cartpole", "pendubot"))
    parser.add_argument("--episodes", type=int, default=None,
                        help="learned episodes after the random one (default: cart-pole 4, "
                             "i.e. 20 s of interaction with the random 4-s episode, the "
                             "acceptance budget; pendubot 8, i.e. 22.5 s, the README's "
                             "GP-MI vs plain Black-DROPS comparison)")
    parser.add_argument("--replicates", type=int, default=1)
    parser.add_argument("--prior", default="none", choices=("none", "fixed", "gpmi", "mi"),
                        help="GP mean: none (zero), fixed (simulator with the wrong phi0), "
                             "gpmi (simulator with phi fitted jointly), mi (model "
                             "identification only, no GP)")
    parser.add_argument("--phi0", type=float, nargs="+", default=None,
                        help="initial simulator parameters of the prior (default: the "
                             "task's true values times --phi-factors)")
    parser.add_argument("--phi-factors", type=float, nargs="+", default=None,
                        help="wrong-prior factors applied to the true parameters "
                             "(default: gpmi.WRONG_FACTORS)")
    parser.add_argument("--policy", default="nn", choices=("nn", "rbf", "linear"))
    parser.add_argument("--rollouts", type=int, default=None,
                        help="model rollouts averaged per CMA-ES evaluation (default: the "
                             "config's, 2)")
    parser.add_argument("--max-evals", type=int, default=None,
                        help="evaluations of each CMA-ES run (default: the system's, "
                             "cart-pole 12,000, pendubot 36,000)")
    parser.add_argument("--popsize", type=int, default=None,
                        help="CMA-ES initial population lambda0 (default: the config's)")
    parser.add_argument("--starts", type=int, default=None,
                        help="independent CMA-ES runs per policy optimisation, run side by "
                             "side (vmapped) and the best kept by fresh model rollouts "
                             "(default: the system's, cart-pole 4, pendubot 1)")
    parser.add_argument("--uncertainty", action="store_true",
                        help="UH-CMA-ES uncertainty handling (the reference's -u; off by "
                             "default: within the default budget it keeps CMA-ES from "
                             "converging)")
    parser.add_argument("--uh-treatment", default=None, choices=("evals", "sigma", "both"),
                        help="what CMA-ES uncertainty handling raises under noise")
    parser.add_argument("--backend", default="mjx", choices=("mjx", "analytic"),
                        help="how the 'real' system is stepped (default MJX)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", default=None,
                        help=".npz written after every episode (state, key, records); "
                             "continue a stopped run with --resume")
    parser.add_argument("--resume", action="store_true", help="continue from --checkpoint")
    parser.add_argument("--json", default=None,
                        help="write the summary JSON here (rewritten after every episode, "
                             "\"complete\": false until the last)")
    parser.add_argument("--plot", default=None,
                        help="reward-vs-interaction-time plot (default: next to --json, .png)")


def build_config(args):
    from jaxmdrl.methods import blackdrops as bd
    from jaxmdrl.methods import gpmi
    from jaxmdrl.policies import make_policy
    from jaxmdrl.utils import check

    # unset flags stay None: bd.system_config fills in the system's defaults
    if args.episodes is not None:
        check(args.episodes >= 1, "--episodes must be >= 1")
    check(args.replicates >= 1, "--replicates must be >= 1")
    task = bd.make_system(args.system, args.backend)
    if args.phi0 is not None:
        phi0 = tuple(args.phi0)
    else:
        phi0 = gpmi.wrong_phi(task, args.phi_factors)
    policy = None
    if args.policy != "nn":
        policy = make_policy(args.policy, task.model_input_dim, task.action_dim,
                             max_u=task.MAX_U, input_limits=task.policy_input_limits())
    kwargs = dict(task=task, policy=policy, episodes=args.episodes, prior=args.prior,
                  phi0=phi0)
    if args.rollouts is not None:
        check(args.rollouts >= 1, "--rollouts must be >= 1")
        kwargs["rollouts"] = args.rollouts
    if args.popsize is not None:
        check(args.popsize >= 4, "--popsize must be >= 4")
        kwargs["popsize"] = args.popsize
    if args.starts is not None:
        check(args.starts >= 1, "--starts must be >= 1")
        kwargs["starts"] = args.starts
    if args.uncertainty:
        kwargs["uncertainty"] = True
    if args.uh_treatment is not None:
        kwargs["uh_treatment"] = args.uh_treatment
    if args.max_evals is not None:
        check(args.max_evals >= 10, "--max-evals must be >= 10")
        kwargs["max_evals"] = args.max_evals
    return bd.system_config(**kwargs).validate()


def run(args) -> int:
    import jax
    import numpy as np

    from jaxmdrl.methods import blackdrops as bd
    from jaxmdrl.replicates import check_same_settings
    from jaxmdrl.utils import (check, device_description, load_npz, save_npz_atomic,
                               write_json_atomic)

    config = build_config(args)
    config_doc = {"system": args.system, "episodes": config.episodes,
                  "replicates": args.replicates, "prior": args.prior,
                  "phi0": list(config.phi0), "policy": args.policy,
                  "policy_params": config.policy.num_params,
                  "rollouts": config.rollouts, "max_evals": config.max_evals,
                  "starts": config.starts, "popsize": config.cmaes_config.lam0,
                  "uncertainty": config.uncertainty,
                  "uh_treatment": config.uh_treatment, "backend": args.backend,
                  "capacity": config.capacity}
    # what a checkpoint must have been written with (checked before anything compiles)
    settings = json.loads(json.dumps(dict(config_doc, seed=args.seed)))
    check(not args.resume or args.checkpoint, "--resume needs --checkpoint PATH")
    check(not args.resume or os.path.exists(args.checkpoint),
          f"--resume: no checkpoint at {args.checkpoint!r} (check the path, or drop --resume "
          "to start a new run)")
    saved = None
    if args.resume:
        saved = load_npz(args.checkpoint, required=("meta", "episodes_done", "timings"))
        check_same_settings(args.checkpoint, json.loads(str(saved["meta"])), settings)
    driver = bd.ReplicatedRun(config, jax.random.key(args.seed), args.replicates)
    r0 = np.asarray(driver.first.reward)
    print(f"[blackdrops] {config.task.ASSET} prior={config.prior} R={args.replicates} "
          f"D={config.policy.num_params} capacity={config.capacity} | random episode: reward "
          f"median {np.median(r0):.2f} | compile {driver.compile_s:.1f} s", flush=True)
    recs, timings = [driver.first], []

    def stacked():  # records of every episode so far, leaves [R, episodes + 1, ...]
        return jax.tree_util.tree_map(lambda *a: np.stack(a, axis=1), *recs)

    def save_checkpoint():
        if args.checkpoint:
            records = stacked()
            save_npz_atomic(args.checkpoint, meta=np.asarray(json.dumps(settings)),
                            timings=np.asarray(json.dumps(timings)), **driver.snapshot(),
                            **{f"record{i}": a for i, a in enumerate(jax.tree.leaves(records))})

    def document(complete: bool) -> dict:
        out = bd.summarise(config, stacked(), timings)
        out["summary"]["compile_s"] = driver.compile_s
        return {"command": NAME, "device": device_description(), "seed": args.seed,
                # False while episodes remain: the file is rewritten after every episode,
                # so a run that is stopped keeps the episodes it finished
                "complete": complete,
                "config": config_doc, **out}

    if saved is not None:
        driver.restore(saved)
        leaves, treedef = jax.tree.flatten(driver.first)
        done = jax.tree.unflatten(treedef, [saved[f"record{i}"] for i in range(len(leaves))])
        recs = [jax.tree.map(lambda a: a[:, e], done) for e in range(driver.episodes_done + 1)]
        timings = json.loads(str(saved["timings"]))
        print(f"[blackdrops] resumed from {args.checkpoint}: {driver.episodes_done} learned "
              f"episode(s) done", flush=True)

    for i, out in enumerate(driver.episodes(), start=driver.episodes_done + 1):
        rec = out["record"]
        recs.append(rec)
        timings.append({k: out[k] for k in ("fit_s", "opt_s", "run_s")})
        rew = np.asarray(rec.reward)
        solved_any = np.any(np.stack([np.asarray(r.solved) for r in recs]), axis=0)
        line = (f"episode {i}/{config.episodes}  t={float(np.median(rec.interaction_s)):.0f} s  "
                f"reward median {np.median(rew):.2f} [{np.quantile(rew, .25):.2f}, "
                f"{np.quantile(rew, .75):.2f}]  solved {int(solved_any.sum())}/{args.replicates}  "
                f"fit {out['fit_s']:.1f} s  opt {out['opt_s']:.1f} s")
        if config.prior in ("fixed", "gpmi", "mi"):
            line += "  phi " + " ".join(f"{v:.3f}" for v in np.median(np.asarray(rec.phi), 0))
        print(line, flush=True)
        save_checkpoint()
        if args.json and i < config.episodes:
            write_json_atomic(args.json, document(complete=False))
    doc = document(complete=True)
    s = doc["summary"]
    print(f"solved {s['solved_fraction'] * 100:.0f}% | interaction to solve (median) "
          f"{s['interaction_s_to_solve_median']} s | wall per episode "
          f"{s.get('wall_s_per_episode_median', 0):.1f} s | compile {driver.compile_s:.1f} s "
          f"(all episodes' sizes)", flush=True)
    if args.json:
        write_json_atomic(args.json, doc)
        print(f"wrote {args.json}")
    plot = args.plot or (os.path.splitext(args.json)[0] + ".png" if args.json else None)
    if plot:
        bd.plot_rewards({config.prior: s}, plot,
                        title=f"{args.system}: reward vs interaction time")
        print(f"wrote {plot}")
    return 0
