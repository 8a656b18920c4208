"""Writing the results: ``report.json`` (../shared/CONTRACTS.md), ``corrected.xml`` and plots.

The corrected MJCF is the input model edited through ``MjSpec`` with the named effects
(the same edits as the synthesiser). MuJoCo expresses all of them natively except the
dead zone, which is stored as ``<numeric name="jaxmdrl:actuator_deadzone:<actuator>">``
and noted in a comment; a control delay becomes the actuator's ``delay``/``nsample``
(MuJoCo >= 3.3). Coulomb friction becomes the joint's ``frictionloss`` (MuJoCo's dry
friction; the fit used its smooth form ``tanh(qvel / eps)``).
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from jaxmdrl.discrepancy import _data, _effects
from jaxmdrl.utils import file_figure, write_json_atomic


def corrected_mjcf(model_path: str, m: mujoco.MjModel, effects: list[dict]) -> str:
    """The MJCF text of ``model_path`` with ``effects`` (report entries) applied."""
    spec = mujoco.MjSpec.from_file(model_path)
    base = os.path.dirname(os.path.abspath(model_path))
    for attr in ("meshdir", "texturedir"):
        val = getattr(spec, attr, "")
        if not os.path.isabs(val or ""):
            setattr(spec, attr, os.path.join(base, val or ""))
    eff = [(e["name"], e["target"], e["value"]) for e in effects]
    edits = _effects.apply_to_spec(spec, m, eff, native_delay=True)
    notes = []
    names = _effects.actuator_names(m)
    for a in np.nonzero(edits.deadzone)[0]:
        an = names[a]
        num = spec.add_numeric()
        num.name = f"jaxmdrl:actuator_deadzone:{an}"
        num.data = [float(edits.deadzone[a])]
        notes.append(f"actuator {an} has a dead zone of {edits.deadzone[a]:.6g} (ctrl units) that "
                     f"MJCF cannot express: apply ctrl -> sign(ctrl) max(|ctrl| - value, 0) "
                     f"before setting data.ctrl")
    xml = spec.to_xml()
    lines = ["<!-- corrected by `jaxmdrl discrepancy`: " + (
        "; ".join(f"{e['name']} {e['target']} = {e['value']:.6g} {e['unit']}" for e in effects)
        or "no change") + " -->"]
    lines += [f"<!-- {n} -->" for n in notes]
    head, sep, rest = xml.partition("\n")
    return head + sep + "\n".join(lines) + "\n" + rest


def _traj_chunk(res, meas, n):
    H = res.extras["H"]
    L = res.extras["sim"].cfg.L
    S = res.extras["sim"].cfg.S
    w, eps = res.extras["w"], res.extras["eps"]
    count = max(1, min(S, (meas.T - H) // H))
    ch = _data.segments(meas, np.array([n]), H, L, S, count, w, eps)[0]
    return ch, _data.device_chunk(ch)


def plot_trajectories(res, meas, theta_corr, path: str, traj: int | None = None) -> str:
    """Measured vs simulated (nominal) vs corrected H-step replays along one held-out
    trajectory, one panel per dof (positions)."""
    m = res.extras["sim"].m
    n = int(res.extras["held"][0] if traj is None else traj)
    ch, dev = _traj_chunk(res, meas, n)
    sim = res.extras["sim"]
    qp0 = np.asarray(sim.predict(res.extras["theta0"], dev)[0])
    qp1 = np.asarray(sim.predict(theta_corr, dev)[0])
    names = _effects.dof_names(m)
    t = np.arange(meas.T) * meas.dt
    cols = [(j, int(m.jnt_qposadr[j])) for j in range(m.njnt)
            if int(m.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))]
    cols = cols[:6] if cols else [(0, 0)]
    fig, axes = file_figure(len(cols), 2, figsize=(12, 2.2 * len(cols)), sharex=True, squeeze=False)
    msk = ch["mask"] > 0
    H = qp0.shape[1]
    for row, (j, qa) in enumerate(cols):
        ax, ax_e = axes[row, 0], axes[row, 1]
        ax.plot(t, meas.qpos[n, :, qa], "k.", ms=2, label="measured")
        for s in np.nonzero(msk)[0]:
            ts = (ch["_t"][s] + np.arange(1, H + 1)) * meas.dt
            tgt = ch["qpos_tgt"][s, :, qa]
            ax.plot(ts, qp0[s, :, qa], "r-", lw=1, label="simulated" if s == 0 else None)
            ax.plot(ts, qp1[s, :, qa], "g-", lw=1, label="corrected" if s == 0 else None)
            ax_e.plot(ts, qp0[s, :, qa] - tgt, "r-", lw=1, label="simulated" if s == 0 else None)
            ax_e.plot(ts, qp1[s, :, qa] - tgt, "g-", lw=1, label="corrected" if s == 0 else None)
        ax_e.axhline(0, color="k", lw=0.5)
        dof = int(m.jnt_dofadr[j])
        ax.set_ylabel(names[dof])
        ax_e.set_ylabel(f"error {names[dof]}")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[0, 0].set_title(f"held-out trajectory {n}: {H}-step replays from measured states")
    axes[0, 1].set_title("replay error (simulated - measured)")
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path


def _regressor(name, meas, starts, dof, act, hinge_qadr):
    n_i, t_i = starts[:, 0], starts[:, 1]
    T = meas.T
    if name in ("viscous_damping", "coulomb_friction"):
        return meas.qvel[n_i, t_i, dof], "qvel"
    if name in ("armature", "body_mass"):
        return (meas.qvel[n_i, np.minimum(t_i + 1, T - 1), dof] - meas.qvel[n_i, t_i, dof]) / meas.dt, "qacc (measured)"
    if name == "gravity_offset" and hinge_qadr is not None:
        return meas.qpos[n_i, t_i, hinge_qadr], "q [rad]"
    if name == "control_delay" and act >= 0:
        return meas.ctrl[n_i, np.maximum(t_i - 1, 0), act] - meas.ctrl[n_i, t_i, act], "ctrl(t-1) - ctrl(t)"
    if act >= 0:
        return meas.ctrl[n_i, t_i, act], "ctrl"
    return meas.qvel[n_i, t_i, dof], "qvel"


def plot_residuals(res, meas, theta_corr, effects: list[dict], path: str) -> str:
    """One-step acceleration residual on each effect's dof against the regressor that
    identified it, before (nominal) and after the correction."""
    sim = res.extras["sim"]
    m = sim.m
    w = res.extras["w"]
    nv = m.nv
    ar0, ar1, st = [], [], []
    for ch, dev in res.extras["tr_chunks"] + res.extras["he_chunks"]:
        msk = ch["mask"] > 0
        r0 = np.asarray(sim.predict(res.extras["theta0"], dev)[2])[msk, 0, nv:]
        r1 = np.asarray(sim.predict(theta_corr, dev)[2])[msk, 0, nv:]
        ar0.append(-r0 / w[nv:] / meas.dt)
        ar1.append(-r1 / w[nv:] / meas.dt)
        st.append(np.stack([ch["_traj"][msk], ch["_t"][msk]], 1))
    ar0, ar1, st = np.concatenate(ar0), np.concatenate(ar1), np.concatenate(st)
    names = _effects.dof_names(m)
    items = effects or [{"name": "viscous_damping", "target": "", "value": 0.0}]
    fig, axes = file_figure(1, len(items), figsize=(4.5 * len(items), 3.5), squeeze=False)
    for ax, e in zip(axes[0], items):
        try:
            c = res.lib.find(e["name"], e["target"])
        except Exception:  # noqa: BLE001 - plot the dof with the largest residual instead
            c = None
        act = c.obj if c is not None and _effects.TARGET_KIND[c.name] == "actuator" else -1
        dof = c.dof if c is not None and c.dof >= 0 else int(np.argmax(np.mean(ar0 ** 2, 0)))
        if c is not None and c.name == "body_mass":
            dof = int(np.argmax(np.mean(ar0 ** 2, 0)))
        hq = None
        if c is not None and c.name == "gravity_offset":
            hq = int(m.jnt_qposadr[c.obj])
        x, xl = _regressor(e["name"], meas, st, dof, act, hq)
        ax.plot(x, ar0[:, dof], ".", ms=2, color="tab:red", alpha=0.5, label="nominal model")
        ax.plot(x, ar1[:, dof], ".", ms=2, color="tab:green", alpha=0.5, label="corrected")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel(xl)
        ax.set_ylabel(f"residual qacc on {names[dof]}")
        ax.set_title(f"{e['name']} {e['target']}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path


def write_outputs(res, meas, model_path: str, out_dir: str, plots: bool = True) -> dict:
    """Write ``report.json``, ``corrected.xml`` and the plots into ``out_dir``; returns
    the paths."""
    os.makedirs(out_dir, exist_ok=True)
    report = dict(res.report)
    paths = {"report": os.path.join(out_dir, "report.json"),
             "corrected": os.path.join(out_dir, "corrected.xml")}
    m = res.extras["sim"].m
    xml = corrected_mjcf(model_path, m, report["effects"])
    tmp = paths["corrected"] + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(xml)
    os.replace(tmp, paths["corrected"])
    if plots:
        theta_plot = res.theta if report["verdict"] == "explained" else res.extras["theta_partial"]
        shown = report["effects"] or report.get("partial_effects", [])
        paths["trajectories_plot"] = plot_trajectories(
            res, meas, theta_plot, os.path.join(out_dir, "trajectories.png"))
        paths["residual_plot"] = plot_residuals(
            res, meas, theta_plot, shown, os.path.join(out_dir, "residual_vs_regressor.png"))
    report["files"] = {k: os.path.basename(v) for k, v in paths.items()}
    write_json_atomic(paths["report"], report)
    return paths
