"""The discrepancy workflow: the full effect x model acceptance matrix, and its timing.

Each case hides effects in a model, generates 20 trajectories x 200 samples with NATIVE
MuJoCo from the edited model (sensor noise: 1e-3 on qpos, 1e-2 on qvel), runs the
whole workflow (``jaxmdrl.discrepancy.analyse``) on the unedited model, and checks the
acceptance: verdict "explained", every hidden effect named with the right target, each
value within 20%, held-out multi-step gap shrunk by >= 80%; clean data ->
"no_discrepancy"; an effect outside the library -> "unexplained" with nothing claimed.

Each case also replays the held-out data with the HIDDEN values (the oracle, exact up to
MJX float32 vs MuJoCo C): ``gap_oracle`` is the floor that sensor noise and the
replay's sensitivity to its start state leave, and ``reducible_closed`` = (gap_before -
gap_after) / (gap_before - gap_oracle). On the hexapod (stiff, intermittent foot
contacts) a 1 mm error of the measured torso height already changes the next samples
a lot, so even the oracle closes only a small part of the gap and the 80 % shrink is out
of reach for any model; there the row ``pass_reducible`` (named right, within 20 %,
reducible_closed >= 80 %) says whether the workflow found what the data can show.

The workflow is told the sensor noise (``DiscrepancyConfig.sensor_noise``, as a user
states the encoder / motion-capture precision), so it also estimates the NOISE FLOOR of the
held-out gap under the corrected model (parametric bootstrap, ``jaxmdrl/discrepancy/
_floor.py``) and can say "explained" when the corrected model is at that floor and beats
the nominal one on the same held-out segments (paired test). ``pass_floor`` (named right,
within 20 %, verdict explained, remaining gap at the floor) is that criterion; ``pass``
stays the issue's literal one (>= 80 % raw shrink), which no model meets on the noisy
hexapod. ``--noise 0 0`` runs the cases on noise-free samples; ``--floors`` prints the
oracle gap split into its sources (noise on the compared samples, on the start states,
MJX vs native, horizon) for each case instead of running the workflow.

Rows: per case ``pass`` (1/0, higher is better) with the details as extra keys, and
``wall_s``/``cpu_s`` of the workflow; the first case of each model carries the compile
time (``compile_s`` = first run - a repeat of the same case). There is no peer that
names effects (MuJoCo's ``mujoco.sysid`` only fits declared parameters), so
``peer`` is null.

    python bench/discrepancy.py [--quick] [--json out.json] [--models cartpole,pendubot[,hexapod][,foreign]]
                                [--noise QPOS QVEL] [--floors [--horizons 5,10,20]]
"""

from __future__ import annotations

import os
import time

from _common import Recorder, parser

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from jaxmdrl import discrepancy as dc  # noqa: E402

ASSETS = os.path.join(os.path.dirname(__file__), "..", "jaxmdrl", "envs", "assets")

CASES = {
    "cartpole": {"dt": 0.02, "cases": [
        [],
        [("viscous_damping", "joint:slider", 0.6)],
        [("viscous_damping", "joint:hinge", 0.02)],
        [("coulomb_friction", "joint:slider", 1.0)],
        [("coulomb_friction", "joint:hinge", 0.12)],
        [("armature", "joint:slider", 0.3)],
        [("armature", "joint:hinge", 0.01)],
        [("body_mass", "body:pole", 0.7)],
        [("body_mass", "body:cart", 0.8)],       # exactly confounded with armature:slider
        [("actuator_gain", "actuator:force", 0.7)],
        [("actuator_bias", "actuator:force", 1.0)],
        [("control_delay", "actuator:force", 0.04)],
        [("actuator_deadzone", "actuator:force", 2.0)],
        [("actuator_saturation", "actuator:force", 5.0)],
        [("gravity_offset", "joint:hinge", 0.15)],
        [("coulomb_friction", "joint:slider", 0.8), ("actuator_gain", "actuator:force", 0.75)],
        [("body_mass", "body:pole", 0.7), ("control_delay", "actuator:force", 0.03)],
        "unexplained:slider-spring",
    ]},
    "pendubot": {"dt": 0.01, "cases": [
        [],
        [("viscous_damping", "joint:shoulder", 0.3)],
        [("viscous_damping", "joint:elbow", 0.3)],
        [("coulomb_friction", "joint:shoulder", 0.3)],
        [("coulomb_friction", "joint:elbow", 0.1)],
        [("armature", "joint:shoulder", 0.02)],
        [("armature", "joint:elbow", 0.01)],
        [("body_mass", "body:link1", 0.7)],
        [("body_mass", "body:link2", 0.65)],
        [("actuator_gain", "actuator:torque", 0.7)],
        [("actuator_bias", "actuator:torque", 0.3)],
        [("control_delay", "actuator:torque", 0.02)],
        [("actuator_deadzone", "actuator:torque", 0.7)],
        [("actuator_saturation", "actuator:torque", 2.0)],
        [("gravity_offset", "joint:shoulder", 0.25)],
        [("gravity_offset", "joint:elbow", 0.1)],
        [("armature", "joint:elbow", 0.01), ("actuator_gain", "actuator:torque", 0.75)],
    ]},
    # contact-rich and 24 dofs: smaller data and search, one effect per case
    "hexapod": {"dt": 0.03, "N": 10, "config": dict(max_train_segments=128, max_held_segments=64,
                                                    max_candidates=24, top_m=2, max_effects=1),
                "cases": [
        [],
        [("body_mass", "body:torso", 1.6)],
        [("actuator_gain", "actuator:knee0", 0.5)],
        [("viscous_damping", "joint:knee0", 0.3)],
    ]},
}
QUICK = {"cartpole": [0, 3, 7, 12, 15], "pendubot": [6], "hexapod": [1]}


def _brax_asset(name: str) -> str:
    import brax

    return os.path.join(os.path.dirname(brax.__file__), "envs", "assets", name)


# --models foreign: models not written for jaxmdrl (brax's MJCF assets, whose reacher has
# unnamed motors; the test suite's four-bar linkage, a closed chain), sampled at 2 model
# timesteps, with the default sensor noise; targets by the models' own names (or ids)
FOREIGN = {
    "brax-inverted_double_pendulum": {
        "path": lambda: _brax_asset("inverted_double_pendulum.xml"), "N": 12, "T": 100,
        "cases": [[], [("viscous_damping", "joint:hinge2", 0.3)]]},
    "brax-reacher": {
        "path": lambda: _brax_asset("reacher.xml"), "N": 12, "T": 100,
        "cases": [[("actuator_gain", "actuator:actuator0", 0.7)],
                  [("coulomb_friction", "joint:joint1", 20.0)]]},
    "brax-hopper": {
        "path": lambda: _brax_asset("hopper.xml"), "N": 12, "T": 100,
        "cases": [[("actuator_gain", "actuator:actuator1", 0.7)]]},
    "four-bar": {
        "path": lambda: os.path.join(os.path.dirname(__file__), "..", "tests", "models",
                                     "four_bar.xml"), "N": 12, "T": 100,
        "cases": [[], [("viscous_damping", "joint:j_rocker", 0.02)]]},
    "brax-humanoid": {
        "path": lambda: _brax_asset("humanoid.xml"), "N": 10, "T": 60,
        "cases": [[("actuator_gain", "actuator:left_knee", 0.7)]]},
}
QUICK.update({"four-bar": [1], "brax-inverted_double_pendulum": [1]})


def oracle_gap(res, effects) -> float | None:
    """Held-out gap of the replay with the hidden values (None: clean / outside the library)."""
    if not effects or isinstance(effects, str):
        return None
    from jaxmdrl.discrepancy._workflow import _heldout_errors

    th = res.extras["theta0"].copy()
    for name, target, value in effects:
        th[res.lib.find(name, target).index] = value
    e, _ = _heldout_errors(res.extras["sim"], th, res.extras["he_chunks"])
    return float(np.sqrt(np.mean(e)))


def exact_confounds(rep) -> dict:
    """{(name, target): fitted value} of the effects the report names as the exact confound of
    one it chose (same residual signature, Jacobian cosine >= 0.99, held-out gap within 5 %:
    e.g. a slider's armature and the mass of the body it alone carries, which enter the
    dynamics identically). The judges count such an effect as named, at the partner's value:
    no data can tell the two apart, and the report says so."""
    return {tuple(c["effects"][1].split(":", 1)): c["values"][1] for c in rep["confounded"]
            if c.get("jacobian_cosine", 0.0) >= 0.99 and "values" in c}


def _named(found: dict, rep) -> dict:
    return {**exact_confounds(rep), **found}


def judge_reducible(rep, effects, gap_or) -> tuple[bool, float, str]:
    """Named right and within 20 % (also as a partial effect), and >= 80 % of the
    reducible gap (gap_before - gap_oracle) closed by the named effects."""
    found = {(e["name"], e["target"]): e["value"] for e in rep["effects"] + rep["partial_effects"]}
    ok = len(found) == len(effects)
    found = _named(found, rep)
    notes = []
    for name, target, value in effects:
        v = found.get((name, target))
        ok &= v is not None and abs(v - value) <= 0.2 * abs(value)
        if v is not None:
            notes.append(f"named {name}:{target}={v:.4g} ({abs(v - value) / abs(value):.1%})")
    after = rep["gap_after"] if rep["verdict"] == "explained" else (rep.get("gap_partial") or rep["gap_after"])
    frac = (rep["gap_before"] - after) / max(rep["gap_before"] - gap_or, 1e-12)
    return bool(ok and frac >= 0.8), float(frac), ", ".join(notes)


def judge_floor(rep, effects) -> bool:
    """Named right, within 20 %, verdict "explained" and the corrected model's held-out
    gap at the noise floor (the workflow's floor criterion, see module doc)."""
    fl = rep.get("noise_floor")
    found = {(e["name"], e["target"]): e["value"] for e in rep["effects"]}
    ok = rep["verdict"] == "explained" and fl is not None and fl["after_at_floor"] \
        and len(found) == len(effects)
    found = _named(found, rep)
    for name, target, value in effects:
        v = found.get((name, target))
        ok &= v is not None and abs(v - value) <= 0.2 * abs(value)
    return bool(ok)


def floors(name, effects, spec, xml, N, T, seed, noise, horizons, S=None):
    """The oracle gap of one case split into its sources: (start states, compared
    samples) each noisy or exact, per horizon. Returns rows (source, H, gap_before,
    gap_oracle)."""
    from jaxmdrl.discrepancy import _data, _effects, _sim
    from jaxmdrl.discrepancy._workflow import _heldout_errors

    m = mujoco.MjModel.from_xml_string(xml)
    data = synth(name, effects, spec["dt"], N, T, seed, xml, noise)
    noisy = dc.validate(data, m)
    clean = dc.validate(dict(data, qpos=data["clean_qpos"], qvel=data["clean_qvel"]), m)
    lib = _effects.build_library(m, ctrl_abs_max=np.abs(noisy.ctrl).max(axis=(0, 1)))
    _, held = _data.split(N, 0.3, 0)
    cfg = dc.DiscrepancyConfig(**spec.get("config", {}))
    S = cfg.S or (128 if m.nv <= 8 else 32)
    th0 = lib.theta0.copy()
    tho = th0.copy()
    for e in effects:
        tho[lib.find(*e[:2]).index] = e[2]
    out = []
    for H in horizons:
        sim = _sim.get_simulator(m, lib, _sim.SimConfig(n_sub=noisy.n_sub, H=H, L=cfg.L, S=S), noisy.dt)
        w, eps = _data.channel_scales(noisy, H)
        for label, init, tgt in (("noisy starts, noisy samples", noisy, noisy),
                                 ("exact starts, exact samples (MJX vs native)", clean, clean),
                                 ("exact starts, noisy samples", clean, noisy),
                                 ("noisy starts, exact samples", noisy, clean)):
            a = _data.segments(init, held, H, cfg.L, S, cfg.max_held_segments, w, eps)
            b = _data.segments(tgt, held, H, cfg.L, S, cfg.max_held_segments, w, eps)
            chunks = []
            for ca, cb in zip(a, b):
                c = dict(cb, qpos0=ca["qpos0"], qvel0=ca["qvel0"])
                chunks.append((c, _data.device_chunk(c)))
            gb, go = (float(np.sqrt(np.mean(_heldout_errors(sim, th, chunks)[0]))) for th in (th0, tho))
            out.append((label, H, gb, go))
    return out


def judge(rep, effects) -> tuple[bool, str]:
    if effects == []:
        return rep["verdict"] == "no_discrepancy", rep["verdict"]
    if isinstance(effects, str):
        ok = rep["verdict"] == "unexplained" and rep["effects"] == []
        return ok, f"{rep['verdict']}, gp closes {rep.get('gp', {}).get('fraction_closed', 0):.0%}"
    found = {(e["name"], e["target"]): e["value"] for e in rep["effects"]}
    ok = rep["verdict"] == "explained" and len(found) == len(effects)
    named = _named(found, rep)
    notes = []
    for name, target, value in effects:
        v = named.get((name, target))
        if (name, target) not in found and v is not None:
            notes.append(f"{name}:{target} named as the exact confound of the chosen effect")
        if v is None:
            ok = False
            notes.append(f"{name}:{target} missed")
        else:
            err = abs(v - value) / abs(value)
            ok &= err <= 0.2
            notes.append(f"{name}:{target}={v:.4g} ({err:.1%})")
    shrink = 1 - rep["gap_after"] / rep["gap_before"]
    ok &= shrink >= 0.8
    notes.append(f"shrink {shrink:.0%}")
    if rep["confounded"]:
        notes.append("confounded " + "; ".join("~".join(c["effects"]) for c in rep["confounded"]))
    if not ok:
        notes.append("found " + ", ".join(f"{k[0]}:{k[1]}={v:.4g}" for k, v in found.items()))
    return bool(ok), ", ".join(notes)


def synth(name, effects, dt, N, T, seed, xml, noise=(1e-3, 1e-2)):
    """Native-MuJoCo data from ``xml`` (the model text read once per model, so that an
    edit of the file during the run cannot make data and model disagree)."""
    kw = dict(qpos_noise=noise[0], qvel_noise=noise[1])
    if name == "hexapod":
        kw.update(settle_s=0.5, amplitude=0.5)
        m0 = mujoco.MjModel.from_xml_string(xml)
        kw["qpos_init"] = np.repeat(m0.qpos0[None], N, 0)
        kw["qvel_init"] = np.zeros((N, m0.nv))
    if isinstance(effects, str):
        xml = xml.replace('damping="0.1" range', 'damping="0.1" stiffness="3" range')
        return dc.synthesize(xml, [], N=N, T=T, dt=dt, seed=seed, **kw)
    return dc.synthesize(xml, effects, N=N, T=T, dt=dt, seed=seed, **kw)


def main():
    p = parser(__doc__.split("\n")[0])
    # hexapod: opt in (about 4 min per case on a 2-core CPU: 24 dofs, contacts, grid probes)
    p.add_argument("--models", default="cartpole,pendubot",
                   help="comma list of cartpole, pendubot, hexapod, foreign (models not "
                        "written for jaxmdrl: brax's assets and a four-bar linkage)")
    p.add_argument("--cases", default=None,
                   help="comma list of case indices to run (in this order), e.g. 2,3,1,0")
    p.add_argument("--trajectories", type=int, default=20)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--noise", type=float, nargs=2, default=(1e-3, 1e-2), metavar=("QPOS", "QVEL"),
                   help="sensor noise sd of the synthetic data, also stated to the workflow "
                        "(0 0: noise-free samples, no floor estimate)")
    p.add_argument("--floors", action="store_true",
                   help="print the oracle gap split into its sources instead of running the workflow")
    p.add_argument("--horizons", default="10", help="--floors: comma list of horizons H")
    args = p.parse_args()
    noise = tuple(args.noise)
    stated = None if max(noise) == 0 else noise
    tag = "" if stated else " [noise-free]"
    rec = Recorder("discrepancy", args.quick, peers=("mujoco", "mujoco-mjx"))
    matrix = []
    names = []
    for name in args.models.split(","):
        names += list(FOREIGN) if name == "foreign" else [name]
    for name in names:
        if name not in CASES and name not in FOREIGN:
            p.error(f"--models: unknown model {name!r}; choose from {list(CASES) + ['foreign']}")
        spec = CASES.get(name) or FOREIGN[name]
        path = spec["path"]() if "path" in spec else os.path.join(ASSETS, f"{name}.xml")
        if not os.path.exists(path):
            print(f"[discrepancy] {path} missing; skipping {name}")
            continue
        with open(path) as f:
            xml = f.read()
        m = mujoco.MjModel.from_xml_string(xml)
        idx = QUICK.get(name, []) if args.quick else range(len(spec["cases"]))
        if args.cases:
            idx = [int(i) for i in args.cases.split(",")]
        first = True
        for i in idx:
            effects = spec["cases"][i]
            if args.floors:
                if not effects or isinstance(effects, str):
                    continue
                label = "+".join(f"{e[0]}:{e[1]}={e[2]:g}" for e in effects)
                for src, H, gb, go in floors(name, effects, spec, xml, spec.get("N", args.trajectories),
                                             args.steps, 1 + i, noise,
                                             [int(h) for h in args.horizons.split(",")]):
                    rec.row(f"{name}/{label}/floor H={H}: {src}", "oracle_shrink", "higher",
                            1 - go / gb, gap_before=gb, gap_oracle=go)
                    print(f"    {name}/{label} H={H} {src:<45} gap_before {gb:.4f} oracle {go:.4f} "
                          f"(shrink {1 - go / gb:.0%})", flush=True)
                continue
            data = synth(name, effects, spec.get("dt"), spec.get("N", args.trajectories),
                         spec.get("T", args.steps), seed=1 + i, xml=xml, noise=noise)
            meas = dc.validate(data, m)
            cfg = dc.DiscrepancyConfig(**spec.get("config", {}), sensor_noise=stated)
            t0, c0 = time.perf_counter(), time.process_time()
            res = dc.analyse(m, meas, cfg)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            compile_s = None
            if first:  # repeat the first case: the difference is the compile time
                t1 = time.perf_counter()
                res = dc.analyse(m, meas, cfg)
                rerun = time.perf_counter() - t1
                compile_s, wall = max(wall - rerun, 0.0), rerun
                first = False
            ok, note = judge(res.report, effects)
            gap_or = oracle_gap(res, effects)
            extra = {}
            fl = res.report.get("noise_floor")
            if fl is not None:
                pi = fl.get("paired_improvement") or {}
                extra.update(gap_floor=fl["gap_floor"], after_at_floor=float(fl["after_at_floor"]),
                             paired_p=pi.get("p_value"))
                if effects and not isinstance(effects, str):
                    extra["pass_floor"] = float(judge_floor(res.report, effects))
                    note += (f", floor {fl['gap_floor']:.4f} (after at floor: {fl['after_at_floor']}, "
                             f"paired p {pi.get('p_value', float('nan')):.2g}) "
                             f"[floor: {'PASS' if extra['pass_floor'] else 'FAIL'}]")
            if gap_or is not None:
                ok_red, frac, named = judge_reducible(res.report, effects, gap_or)
                extra.update(gap_oracle=gap_or, reducible_closed=frac, pass_reducible=float(ok_red))
                note += (f", oracle shrink {1 - gap_or / res.report['gap_before']:.0%}, "
                         f"{named}, closes {frac:.0%} of the reducible gap"
                         f" [reducible: {'PASS' if ok_red else 'FAIL'}]")
            label = "clean" if effects == [] else effects if isinstance(effects, str) else \
                "+".join(f"{e[0]}:{e[1]}={e[2]:g}" for e in effects)
            case = f"{name}/{label}{tag}"
            rec.row(case, "pass", "higher", float(ok), compile_s=compile_s, note=note,
                    verdict=res.report["verdict"], gap_before=res.report["gap_before"],
                    gap_after=res.report["gap_after"], wall_s=wall, cpu_s=cpu, **extra)
            matrix.append((case, ok, note, wall))
            print(f"    {'PASS' if ok else 'FAIL'} {case}: {note} ({wall:.1f} s)", flush=True)
        if name == "cartpole" and not args.floors:
            # the timing acceptance: 20 trajectories x 200 steps, whole workflow
            data = synth(name, [("coulomb_friction", "joint:slider", 0.8)], spec["dt"], 20, 200,
                         seed=99, xml=xml, noise=noise)
            meas = dc.validate(data, m)
            t0, c0 = time.perf_counter(), time.process_time()
            dc.analyse(m, meas)
            rec.row("cartpole/workflow-20x200 (compiled)", "wall_s", "lower",
                    time.perf_counter() - t0, cpu_s=time.process_time() - c0)
            if stated:
                t0, c0 = time.perf_counter(), time.process_time()
                dc.analyse(m, meas, dc.DiscrepancyConfig(sensor_noise=stated))
                rec.row("cartpole/workflow-20x200 + noise floor (compiled)", "wall_s", "lower",
                        time.perf_counter() - t0, cpu_s=time.process_time() - c0)
    n_ok = sum(ok for _, ok, _, _ in matrix)
    print(f"\npass matrix: {n_ok}/{len(matrix)}")
    for case, ok, note, wall in matrix:
        print(f"  {'PASS' if ok else 'FAIL'}  {case:<70} {note}")
    rec.finish(args.json)


if __name__ == "__main__":
    main()
