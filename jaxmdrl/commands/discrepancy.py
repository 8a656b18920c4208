"""``jaxmdrl discrepancy``: find where a MuJoCo model disagrees with measured data, name
the missing effect, write the corrected model and show the gap shrink.

    jaxmdrl discrepancy --model model.xml --data measured.npz --out DIR
    jaxmdrl discrepancy --model model.xml --synthesize coulomb_friction:joint:slider=0.8 --out DIR

Writes ``DIR/report.json`` (../shared/CONTRACTS.md), ``DIR/corrected.xml``,
``DIR/trajectories.png`` and ``DIR/residual_vs_regressor.png``; with ``--synthesize``
(and no ``--data``) also ``DIR/synthetic.npz``, generated with native MuJoCo from the
model with the given hidden effects and sensor noise.
"""

from __future__ import annotations

import os
import sys
import time

NAME = "discrepancy"
HELP = "name the effect a MuJoCo model misses from measured trajectories; write the corrected model"
# the paths the command writes, checked by the CLI before it runs
OUTPUTS = {"out": "dir", "json": "file"}


def add_arguments(p) -> None:
    p.add_argument("--model", required=True, help="MJCF file of the simulator")
    p.add_argument("--data", default=None,
                   help=".npz with qpos [N,T,nq], qvel [N,T,nv], ctrl [N,T,nu], dt; optional "
                        "sensordata, qpos0, and act [N,T,na] (stateful actuators' "
                        "activations; reconstructed from ctrl when absent)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--synthesize", action="append", default=[], metavar="EFFECT:TARGET=VALUE",
                   help="generate data with this hidden effect (repeatable), e.g. "
                        "coulomb_friction:joint:slider=0.8, or 'none' for clean data (nothing "
                        "hidden); used when --data is not given")
    p.add_argument("--trajectories", type=int, default=20, help="--synthesize: N")
    p.add_argument("--steps", type=int, default=200, help="--synthesize: T samples")
    p.add_argument("--dt", type=float, default=None,
                   help="--synthesize: sampling period in s (default: 2 model timesteps)")
    p.add_argument("--noise", type=float, nargs=2, default=(1e-3, 1e-2), metavar=("QPOS", "QVEL"),
                   help="--synthesize: sensor noise standard deviations")
    p.add_argument("--sensor-noise", type=float, nargs=2, default=None, metavar=("QPOS", "QVEL"),
                   help="standard deviations of the measurement noise of --data (qpos, qvel units): "
                        "estimates the noise floor of the held-out gap (parametric bootstrap) and "
                        "lets a correction at that floor count as explained; with --synthesize the "
                        "--noise values are used")
    p.add_argument("--horizon", type=int, default=10, help="multi-step replay horizon H (samples)")
    p.add_argument("--max-delay-samples", type=int, default=5,
                   help="control history per segment (bounds the delay that can be found)")
    p.add_argument("--max-effects", type=int, default=3)
    p.add_argument("--effects", default=None, metavar="NAME,NAME",
                   help="consider only these effect names (default: the whole vocabulary)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--json", default=None, help="also write the command summary JSON (CONTRACTS.md)")
    p.add_argument("--no-progress", action="store_true")


def _load_model(path: str):
    import mujoco

    from jaxmdrl.utils import UsageError, check

    check(os.path.exists(path), f"model file not found: {path!r}")
    try:
        return mujoco.MjModel.from_xml_path(path)
    except Exception as exc:  # noqa: BLE001 - MuJoCo's compile errors become one line
        msg = " ".join(str(exc).split())
        raise UsageError(f"cannot load {path!r} as MJCF: {msg}") from None


def run(args) -> int:
    from jaxmdrl.utils import check, device_description, write_json_atomic

    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if not args.no_progress:
            print(f"[discrepancy {time.perf_counter() - t0:6.1f}s] {msg}", file=sys.stderr, flush=True)

    check(args.horizon >= 1, f"--horizon must be >= 1, got {args.horizon}")
    check(args.max_delay_samples >= 1, f"--max-delay-samples must be >= 1, got {args.max_delay_samples}")
    check(args.max_effects >= 1, f"--max-effects must be >= 1, got {args.max_effects}")
    check(min(args.noise) >= 0, f"--noise must be >= 0, got {list(args.noise)}")
    m = _load_model(args.model)
    from jaxmdrl import discrepancy as dc

    clean = [s for s in args.synthesize if s.strip().lower() == "none"]
    check(not clean or len(clean) == len(args.synthesize),
          "--synthesize none (clean data) cannot be combined with hidden effects")
    effects = [] if clean else [dc.parse_effect(s) for s in args.synthesize]
    synth = args.data is None and bool(args.synthesize)
    check(args.data is not None or synth,
          "give --data measured.npz, or --synthesize EFFECT:TARGET=VALUE (or --synthesize none "
          "for clean data) to generate data")
    only = None
    if args.effects:
        only = tuple(e.strip() for e in args.effects.split(",") if e.strip())
        for e in only:
            check(e in dc.EFFECT_NAMES,
                  f"--effects: unknown effect {e!r}; choose from {list(dc.EFFECT_NAMES)}")
    if synth:
        check(args.trajectories >= 2 and args.steps >= 3,
              f"--synthesize needs --trajectories >= 2 (got {args.trajectories}) and --steps >= 3 "
              f"(got {args.steps}): some trajectories are held out, and a replay needs steps")
        dc.check_effects(m, effects)   # before anything is synthesised
    if args.data is not None:
        meas = dc.load_measured(args.data, m)
    else:
        say(f"synthesising {args.trajectories} trajectories x {args.steps} samples with native "
            f"MuJoCo, hidden: {effects}")
        data = dc.synthesize(args.model, effects, N=args.trajectories, T=args.steps, dt=args.dt,
                             qpos_noise=args.noise[0], qvel_noise=args.noise[1], seed=args.seed)
        os.makedirs(args.out, exist_ok=True)
        from jaxmdrl.utils import save_npz_atomic

        save_npz_atomic(os.path.join(args.out, "synthetic.npz"),
                        **{k: data[k] for k in ("qpos", "qvel", "ctrl", "dt")})
        meas = dc.validate(data, m, source="synthesized data")
    if args.sensor_noise is not None:
        check(min(args.sensor_noise) >= 0, f"--sensor-noise must be >= 0, got {args.sensor_noise}")
    stated = tuple(args.sensor_noise) if args.sensor_noise is not None else \
        (tuple(args.noise) if args.data is None else None)
    if stated is not None and max(stated) == 0:
        stated = None
    cfg = dc.DiscrepancyConfig(H=args.horizon, L=args.max_delay_samples,
                               max_effects=args.max_effects, seed=args.seed, effects=only,
                               sensor_noise=stated)
    res = dc.analyse(m, meas, cfg, progress=None if args.no_progress else say)
    say("writing the report, the corrected model and the plots")
    paths = dc.write_outputs(res, meas, args.model, args.out, plots=not args.no_plots)
    rep = res.report
    say(f"done in {time.perf_counter() - t0:.1f} s")
    print(f"verdict: {rep['verdict']}")
    for e in rep["effects"]:
        print(f"  {e['name']} {e['target']} = {e['value']:.4g} {e['unit']} "
              f"(95% interval {e['interval'][0]:.4g} .. {e['interval'][1]:.4g})")
    for c in rep["confounded"]:
        print(f"  confounded: {c['effects'][0]} ~ {c['effects'][1]}; separate with {c['separate_by']}")
    if "gp" in rep:
        print(f"  a GP on the residual closes {rep['gp']['fraction_closed']:.0%} of the gap")
    print(f"held-out multi-step gap: {rep['gap_before']:.4g} -> {rep['gap_after']:.4g}")
    if rep.get("noise_floor"):
        fl = rep["noise_floor"]
        print(f"  noise floor of that gap (stated sensor noise): {fl['gap_floor']:.4g}; "
              f"corrected model at the floor: {fl['after_at_floor']}")
    print(f"report: {paths['report']}")
    if args.json:
        write_json_atomic(args.json, {
            "command": NAME, "config": {"model": args.model, "data": args.data,
                                        "synthesize": args.synthesize, "horizon": args.horizon,
                                        "max_delay_samples": args.max_delay_samples},
            "device": device_description(), "seed": args.seed,
            "summary": {"verdict": rep["verdict"], "effects": rep["effects"],
                        "gap_before": rep["gap_before"], "gap_after": rep["gap_after"],
                        "confounded": rep["confounded"], "wall_s": time.perf_counter() - t0},
            "replicates": []})
    return 0

