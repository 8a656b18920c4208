"""Where and in which regime the simulator disagrees with the data (step 2).

Input: the one-step residual of the nominal replay, as an acceleration
``a_r = (qvel_meas[t+1] - qvel_sim[t+1]) / dt`` per dof, at the start samples of the
replay segments. For each dof: its share of the residual, and the correlation of
``a_r`` with the regressor of each effect signature (reference report B.6): ``qvel``,
``sign(qvel)``, measured ``qacc``, each actuator's ``ctrl``, the lagged command change
``ctrl[t-k] - ctrl[t]`` (time lag), ``cos q`` / ``sin q`` (configuration), and the
number of active contacts. Each correlation comes with its effective sample size
``n_eff = n (1 - rho1) / (1 + rho1)`` (``rho1``: lag-1 autocorrelation of the residual
along each trajectory) and a two-sided p-value from Fisher's z. Regimes are compared
with Welch's t: mean residual at positive vs negative velocity, RMS at high vs low
speed and command magnitude, in contact vs free.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from jaxmdrl.discrepancy._effects import actuator_names, dof_names


def _pvalue_corr(r: float, n_eff: float) -> float:
    if n_eff <= 4 or not np.isfinite(r):
        return 1.0
    z = math.atanh(float(np.clip(r, -0.999999, 0.999999))) * math.sqrt(n_eff - 3)
    return math.erfc(abs(z) / math.sqrt(2.0))


def _corr(x: np.ndarray, y: np.ndarray) -> float:
    x = x - x.mean()
    y = y - y.mean()
    den = math.sqrt(float(x @ x) * float(y @ y))
    return float(x @ y) / den if den > 0 else 0.0


def _welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    if len(a) < 3 or len(b) < 3:
        return 0.0, 1.0
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    t = (a.mean() - b.mean()) / math.sqrt(max(va + vb, 1e-300))
    return float(t), math.erfc(abs(t) / math.sqrt(2.0))


def localise(m: mujoco.MjModel, meas, starts: np.ndarray, ar: np.ndarray, L: int,
             alpha: float = 1e-3, contacts: np.ndarray | None = None) -> dict:
    """``starts [n, 2]``: (trajectory, time) of each residual sample; ``ar [n, nv]``: the
    one-step acceleration residual (measured - simulated, SI units per dof)."""
    names = dof_names(m)
    nv = m.nv
    n_i, t_i = starts[:, 0], starts[:, 1]
    T = meas.T
    qvel = meas.qvel[n_i, t_i]
    qacc = (meas.qvel[n_i, np.minimum(t_i + 1, T - 1)] - qvel) / meas.dt
    ctrl = meas.ctrl[n_i, t_i]
    # lag-1 autocorrelation of the residual along trajectories (consecutive samples)
    order = np.lexsort((t_i, n_i))
    same = n_i[order][1:] == n_i[order][:-1]
    total = float(np.sum(ar ** 2))
    out = {"dofs": {}, "statements": [], "n_samples": int(len(ar))}
    hinge = {int(m.jnt_dofadr[j]): int(m.jnt_qposadr[j]) for j in range(m.njnt)
             if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)}
    act_names = actuator_names(m)
    for d in range(nv):
        y = ar[:, d]
        share = float(np.sum(y ** 2)) / max(total, 1e-300)
        ys = y[order]
        rho = _corr(ys[1:][same], ys[:-1][same]) if same.sum() > 3 else 0.0
        n_eff = len(y) * (1 - rho) / (1 + rho) if rho < 0.999 else 1.0
        regs = {
            "qvel": qvel[:, d],
            "sign(qvel)": np.sign(qvel[:, d]),
            "qacc": qacc[:, d],
        }
        for a in range(m.nu):
            regs[f"ctrl[{act_names[a]}]"] = ctrl[:, a]
            for k in range(1, L + 1):
                prev = meas.ctrl[n_i, np.maximum(t_i - k, 0), a]
                regs[f"ctrl[{act_names[a]}](t-{k})-ctrl(t)"] = prev - ctrl[:, a]
        if d in hinge:
            q = meas.qpos[n_i, t_i, hinge[d]]
            regs["cos(q)"] = np.cos(q)
            regs["sin(q)"] = np.sin(q)
        if contacts is not None and contacts.std() > 0:
            regs["contacts"] = contacts
        stats = {}
        for k, x in regs.items():
            if np.std(x) == 0:
                continue
            r = _corr(x, y)
            stats[k] = {"r": round(r, 4), "p": _pvalue_corr(r, n_eff)}
        regimes = {}
        v = qvel[:, d]
        if (v > 0).sum() > 3 and (v < 0).sum() > 3:
            t, p = _welch(y[v > 0], y[v < 0])
            regimes["velocity_sign"] = {"mean_pos": float(y[v > 0].mean()),
                                        "mean_neg": float(y[v < 0].mean()), "t": t, "p": p}
        av = np.abs(v)
        lo, hi = np.quantile(av, [1 / 3, 2 / 3])
        t, p = _welch(np.abs(y[av >= hi]), np.abs(y[av <= lo]))
        regimes["velocity_magnitude"] = {"rms_fast": float(np.sqrt(np.mean(y[av >= hi] ** 2))),
                                         "rms_slow": float(np.sqrt(np.mean(y[av <= lo] ** 2))),
                                         "t": t, "p": p}
        if m.nu:
            au = np.abs(ctrl).max(axis=1)
            q80 = np.quantile(au, 0.8)
            big = au >= q80
            if 3 < big.sum() < len(au) - 3:
                t, p = _welch(np.abs(y[big]), np.abs(y[~big]))
                regimes["control_magnitude"] = {"rms_large": float(np.sqrt(np.mean(y[big] ** 2))),
                                                "rms_rest": float(np.sqrt(np.mean(y[~big] ** 2))),
                                                "t": t, "p": p}
        if contacts is not None and 3 < (contacts > 0).sum() < len(y) - 3:
            c = contacts > 0
            t, p = _welch(np.abs(y[c]), np.abs(y[~c]))
            regimes["contact"] = {"rms_contact": float(np.sqrt(np.mean(y[c] ** 2))),
                                  "rms_free": float(np.sqrt(np.mean(y[~c] ** 2))), "t": t, "p": p}
        lags = {k: abs(s["r"]) for k, s in stats.items() if "(t-" in k}
        best_lag = max(lags, key=lags.get) if lags else None
        out["dofs"][names[d]] = {"share": round(share, 4), "rms": float(np.sqrt(np.mean(y ** 2))),
                                 "rho1": round(rho, 3), "n_eff": round(n_eff, 1),
                                 "correlations": stats, "regimes": regimes,
                                 "time_lag": best_lag}
        if share >= 0.05:
            ranked = sorted(stats.items(), key=lambda kv: -abs(kv[1]["r"]))
            for k, s in ranked[:3]:
                if s["p"] < alpha:
                    out["statements"].append({
                        "dof": names[d], "regressor": k, "r": s["r"], "p": s["p"],
                        "n_eff": round(n_eff, 1),
                        "text": f"{share:.0%} of the one-step residual is on {names[d]}; it "
                                f"correlates with {k} (r = {s['r']:+.2f}, p = {s['p']:.1e}, "
                                f"n_eff = {n_eff:.0f})"})
            for k, s in regimes.items():
                if s["p"] < alpha:
                    out["statements"].append({
                        "dof": names[d], "regime": k, "t": round(s["t"], 2), "p": s["p"],
                        "text": f"on {names[d]} the residual differs by {k.replace('_', ' ')} "
                                f"(Welch t = {s['t']:+.1f}, p = {s['p']:.1e}): "
                                + ", ".join(f"{kk} = {vv:.3g}" for kk, vv in s.items()
                                            if kk not in ("t", "p"))})
    return out
