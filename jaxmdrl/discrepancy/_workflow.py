"""The discrepancy workflow: replay, localise, fit candidates, select, verdict.

1. Replay every measured state with the measured controls in MJX (vmapped over
   segments), horizon H: one-step and H-step errors per dof (nominal model).
2. Localise the residual (:mod:`._localise`).
3. Screen every candidate of the effect library with one linearised Gauss-Newton step
   on a training chunk (its residual signature, through MJX's Jacobian).
4. Fit the best few by Gauss-Newton-preconditioned descent (optax) on all training
   trajectories, score each on held-out trajectories by the multi-step error with the
   Bayesian information criterion ``BIC = n log(mse) + k log(n)`` (n held-out
   segments, k effects), and add the best greedily while it lowers the BIC and cuts
   the held-out error by at least ``min_gain``. Pairs that fit the held-out data
   equally well are reported as confounded, with the excitation that separates them.
   With intermittent contacts the loss is piecewise with jumps and its derivative says
   little about a finite step: if no linearised candidate pays, every candidate is
   probed on a grid of values (:func:`._fit.grid_screen`) and the best few are fitted by
   golden-section search (:func:`._fit.fit_line`).
5. Verdict: ``explained`` if the chosen effects close at least ``explained_fraction``
   of the held-out gap, or -- when the sensor noise is stated -- if the corrected model's
   held-out gap is at the noise floor (what that noise alone leaves under the corrected
   model, by a parametric bootstrap, :mod:`._floor`) and the corrected model beats the
   nominal one on the same held-out segments (paired block t-test, p below
   ``floor_p_value`` over the number of candidates whose held-out error was compared; the
   noise realisation that dominates each gap cancels in the pair). On a robot with stiff
   contacts the replay from a noisy measured start state diverges so fast that no model
   closes most of the raw gap. Otherwise, if the H-step residual is predictable from the
   state and command on held-out data (random-feature ridge regression, R^2 above
   ``predictable_r2``), ``unexplained`` (effects that helped only in part are listed as
   ``partial_effects``, not claimed), and a GP is fitted to the residual; the same when the
   sensor noise is stated and the nominal model's held-out gap is above its noise floor
   (a gap the noise cannot explain is a discrepancy, predictable or not); if neither,
   ``no_discrepancy``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from jaxmdrl.discrepancy import _data, _effects, _fit, _localise, _sim
from jaxmdrl.utils import check


@dataclasses.dataclass(frozen=True)
class DiscrepancyConfig:
    """Static settings. ``H``: replay horizon (samples); ``L``: control history (samples,
    bounds the delay); ``S``: segments per compiled chunk (None: 128 for models with up to
    8 dofs, 32 above). ``grid_probe``: when no linearised candidate pays in a round,
    probe candidates on a grid and fit them by a derivative-free line search (None: only
    for models whose contact count varies over the data, where the loss has jumps);
    ``line_evals``: loss evaluations of that search. ``effects``: consider only these
    effect names (None: the whole vocabulary). ``sensor_noise``: (qpos sd, qvel sd) of the
    measurements, in qpos / qvel units; when given, the noise floor of the held-out gap is
    estimated by a parametric bootstrap of ``floor_replicates`` replicates (:mod:`._floor`)
    and enters the verdict (step 5) together with a paired test of the held-out improvement
    at level ``floor_p_value``."""

    H: int = 10
    L: int = 5
    S: int | None = None
    max_train_segments: int = 512
    max_held_segments: int = 256
    held_fraction: float = 0.3
    seed: int = 0
    max_effects: int = 3
    top_m: int = 3
    fit_iters: int = 10
    min_gain: float = 0.05
    explained_fraction: float = 0.5
    max_candidates: int = 40
    predictable_r2: float = 0.1
    gp: bool = True
    grid_probe: bool | None = None
    line_evals: int = 12
    effects: tuple[str, ...] | None = None
    sensor_noise: tuple[float, float] | None = None
    floor_replicates: int = 8
    floor_p_value: float = 0.01


@dataclasses.dataclass
class DiscrepancyResult:
    report: dict                      # the report.json content
    lib: _effects.Library
    theta: np.ndarray                 # [P] corrected parameters
    chosen: list                      # [(Candidate, value, interval)]
    localisation: dict
    extras: dict                      # arrays for plots and the notebook


def _heldout_errors(sim, theta, chunks):
    es, rs = [], []
    for ch, dev in chunks:
        r = np.asarray(sim.predict(theta, dev)[2], float)
        msk = ch["mask"] > 0
        es.append(np.mean(r[msk] ** 2, axis=(1, 2)))
        rs.append(r[msk])
    return np.concatenate(es), np.concatenate(rs)


def _bic(e: np.ndarray, k: int) -> float:
    n = len(e)
    return float(n * np.log(max(np.mean(e), 1e-300)) + k * np.log(n))


def _features(meas, chunks, H, eps, rng_w=None):
    rows = []
    for ch, _ in chunks:
        msk = ch["mask"] > 0
        n_i, t_i = ch["_traj"][msk], ch["_t"][msk]
        qv = meas.qvel[n_i, t_i]
        qp = meas.qpos[n_i, t_i]
        u0 = meas.ctrl[n_i, t_i]
        um = np.mean(ch["uwin"][msk][:, -H:], axis=1)
        rows.append(np.concatenate([qv, np.tanh(qv / eps), np.cos(qp), np.sin(qp), qp, u0, um], 1))
    return np.concatenate(rows)


def predictability(X_tr, Y_tr, X_te, Y_te, n_features: int = 200, seed: int = 0) -> float:
    """Held-out R^2 of a ridge regression on random Fourier features (a GP-like black box
    with an RBF kernel; Rahimi & Recht 2007) of standardised inputs."""
    mu, sd = X_tr.mean(0), X_tr.std(0) + 1e-9
    Xa, Xb = (X_tr - mu) / sd, (X_te - mu) / sd
    rng = np.random.default_rng(seed)
    W = rng.normal(0, 1.0 / np.sqrt(max(Xa.shape[1], 1)), (Xa.shape[1], n_features))
    b = rng.uniform(0, 2 * np.pi, n_features)

    def phi(X):
        return np.concatenate([np.cos(X @ W + b) * np.sqrt(2.0 / n_features), X, np.ones((len(X), 1))], 1)

    Fa, Fb = phi(Xa), phi(Xb)
    ym = Y_tr.mean(0)
    lam = 1e-2 * len(Fa)
    coef = np.linalg.solve(Fa.T @ Fa + lam * np.eye(Fa.shape[1]), Fa.T @ (Y_tr - ym))
    pred = Fb @ coef + ym
    ss_res = float(np.sum((Y_te - pred) ** 2))
    ss_tot = float(np.sum((Y_te - Y_tr.mean(0)) ** 2))
    return 1.0 - ss_res / max(ss_tot, 1e-300)


def _contacts(m, meas, starts):
    if m.ngeom == 0 or (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT):
        return None
    d = mujoco.MjData(m)
    out = np.zeros(len(starts))
    for i, (n, t) in enumerate(starts):
        d.qpos[:] = meas.qpos[n, t]
        d.qvel[:] = meas.qvel[n, t]
        mujoco.mj_forward(m, d)
        out[i] = sum(1 for c in d.contact[:d.ncon] if c.dist < 0)
    return out if out.std() > 0 else None


def _prune(m, lib, ar, max_candidates, effects=None):
    cands = [c for c in lib.candidates if effects is None or c.name in effects]
    if len(cands) <= max_candidates:
        return cands
    share = np.mean(ar ** 2, axis=0) * np.diag(_mass_diag(m))
    order = list(np.argsort(-share))
    keep_dofs: set[int] = set()
    out: list = []
    for d in order:
        keep_dofs.add(int(d))
        bodies = {int(m.dof_bodyid[k]) for k in keep_dofs}
        chain = set()
        for b in bodies:
            while b > 0:
                chain.add(b)
                b = int(m.body_parentid[b])
        out = [c for c in cands
               if (c.dof in keep_dofs) or (c.name == "body_mass" and c.obj in chain)]
        if len(out) >= max_candidates:
            break
    return out


def _mass_diag(m):
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    dense = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, dense)
    return dense


def analyse(m: mujoco.MjModel, meas: _data.Measured, config: DiscrepancyConfig = DiscrepancyConfig(),
            progress: Callable[[str], None] | None = None) -> DiscrepancyResult:
    """Run the whole workflow on checked data ``meas`` for model ``m`` (see module doc)."""
    t_start = time.perf_counter()
    say = progress or (lambda s: None)
    cfg0 = config
    H = min(cfg0.H, meas.T - 2)
    check(H >= 1, f"trajectories have T = {meas.T} samples; need at least 3")
    ctrl_max = np.abs(meas.ctrl).max(axis=(0, 1)) if m.nu else np.zeros(0)
    lib = _effects.build_library(m, ctrl_abs_max=ctrl_max)
    S = cfg0.S or (128 if m.nv <= 8 else 32)
    # the replay's control history: cfg0.L samples bound the delay; models with activation
    # dynamics get more, to run their activations up to each segment's start (_data doc)
    L = max(cfg0.L, _data.activation_history(m, meas.dt))
    simcfg = _sim.SimConfig(n_sub=meas.n_sub, H=H, L=L, S=S)
    say("compiling the MJX replay (once per model)")
    sim = _sim.get_simulator(m, lib, simcfg, meas.dt)
    # delays are bounded by the control history in the window
    lib_c = []
    for c in lib.candidates:
        if c.name == "control_delay":
            c = dataclasses.replace(c, upper=(cfg0.L - 0.5) * meas.dt)
        lib_c.append(c)
    lib = _effects.Library(tuple(lib_c), lib.theta0)
    train, held = _data.split(meas.N, cfg0.held_fraction, cfg0.seed)
    w, eps = _data.channel_scales(meas, H)
    mk = lambda tr, mx: [(c, _data.device_chunk(c)) for c in  # noqa: E731
                         _data.segments(meas, tr, H, L, S, mx, w, eps)]
    tr_chunks = mk(train, cfg0.max_train_segments)
    he_chunks = mk(held, cfg0.max_held_segments)
    theta0 = lib.theta0.copy()

    # 1. replay at nominal
    say("replaying the nominal model")
    e0, r0_held = _heldout_errors(sim, theta0, he_chunks)
    mse_before = float(np.mean(e0))
    gap_before = float(np.sqrt(mse_before))
    # one-step residuals on all segments (localisation)
    starts, ar = [], []
    for ch, dev in tr_chunks + he_chunks:
        r = np.asarray(sim.predict(theta0, dev)[2], float)
        msk = ch["mask"] > 0
        starts.append(np.stack([ch["_traj"][msk], ch["_t"][msk]], 1))
        ar.append(-r[msk, 0, m.nv:] / w[m.nv:] / meas.dt)
    starts = np.concatenate(starts)
    ar = np.concatenate(ar)
    say("localising the residual")
    contacts = _contacts(m, meas, starts)
    loc = _localise.localise(m, meas, starts, ar, cfg0.L, contacts=contacts)
    grid_probe = contacts is not None if cfg0.grid_probe is None else cfg0.grid_probe

    # 3-4. greedy selection (on a large model, only candidates acting on the dofs that
    # carry most of the one-step residual, and the bodies above them, are screened)
    if cfg0.effects is not None:
        for name in cfg0.effects:
            check(name in _effects.EFFECT_NAMES,
                  f"unknown effect {name!r}; choose from {list(_effects.EFFECT_NAMES)}")
    pool = _prune(m, lib, ar, cfg0.max_candidates, cfg0.effects)
    chosen: list[_effects.Candidate] = []
    theta = theta0.copy()
    cur_e = e0
    cur_bic = _bic(e0, 0)
    rounds = []
    confounded = []
    last_fit = None
    screen_chunk = tr_chunks[0]
    def fit_all(rnd, screened, fitter, theta, chosen, cur_e):
        out = []
        for s in screened:
            say(f"round {rnd + 1}: fitting {s.cand.key}")
            th_init = theta.copy()
            th_init[s.cand.index] = s.theta_init[s.cand.index]
            fr = fitter(th_init, chosen + [s.cand])
            e, _ = _heldout_errors(sim, fr.theta, he_chunks)
            out.append({"cand": s.cand, "fit": fr, "e": e, "bic": _bic(e, len(chosen) + 1),
                        # share of the ORIGINAL held-out mean squared gap this effect closes
                        "gain": float((np.mean(cur_e) - np.mean(e)) / np.mean(e0)),
                        "screen_ratio": s.ratio,
                        "column": s.column})
        return out

    def gn_fit(th, act):
        return _fit.fit(sim, th, act, tr_chunks, max_iter=cfg0.fit_iters)

    def line_fit(th, act):
        return _fit.fit_line(sim, th, act, tr_chunks, n_eval=cfg0.line_evals)

    for rnd in range(cfg0.max_effects):
        remaining = [c for c in pool if c not in chosen]
        if not remaining:
            break
        say(f"round {rnd + 1}: screening {len(remaining)} candidate effects")
        scr = sorted(_fit.screen(sim, theta, remaining, screen_chunk), key=lambda s: s.ratio)
        top = [s for s in scr if s.ratio < 1.0 - 0.5 * cfg0.min_gain][:cfg0.top_m]
        fits = fit_all(rnd, top, gn_fit, theta, chosen, cur_e)
        grid_scr = []
        if grid_probe and not any(f["bic"] < cur_bic and f["gain"] >= cfg0.min_gain for f in fits):
            tried = {f["cand"].key for f in fits}
            say(f"round {rnd + 1}: no linearised step pays; probing {len(remaining)} candidates on a grid")
            grid_scr = sorted(_fit.grid_screen(sim, theta, [c for c in remaining if c.key not in tried],
                                               screen_chunk), key=lambda s: s.ratio)
            gtop = [s for s in grid_scr if s.ratio < 1.0 - 0.5 * cfg0.min_gain][:cfg0.top_m]
            fits += fit_all(rnd, gtop, line_fit, theta, chosen, cur_e)
        rounds.append({
            "round": rnd + 1,
            "screen": [{"effect": s.cand.key, "predicted_ratio": round(s.ratio, 4)} for s in scr[:8]],
            "grid_screen": [{"effect": s.cand.key, "ratio": round(s.ratio, 4),
                             "value": float(s.theta_init[s.cand.index])} for s in grid_scr[:8]],
            "fits": [{"effect": f["cand"].key, "value": float(f["fit"].values[-1]),
                      "heldout_gap": float(np.sqrt(np.mean(f["e"]))), "bic": f["bic"],
                      "gain": f["gain"]} for f in fits]})
        if not fits:
            break
        best = min(fits, key=lambda f: f["bic"])
        if not (best["bic"] < cur_bic and best["gain"] >= cfg0.min_gain):
            break
        for f in fits:
            if f is best or f["gain"] < cfg0.min_gain:
                continue
            close = abs(np.mean(f["e"]) - np.mean(best["e"])) / np.mean(best["e"])
            a, b = best["column"], f["column"]
            cos = float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))
            if close < 0.05:
                confounded.append({
                    "effects": [best["cand"].key, f["cand"].key],
                    "values": [float(best["fit"].values[-1]), float(f["fit"].values[-1])],
                    "units": [best["cand"].unit, f["cand"].unit],
                    "heldout_gap": [float(np.sqrt(np.mean(best["e"]))), float(np.sqrt(np.mean(f["e"])))],
                    "jacobian_cosine": round(cos, 4),
                    "separate_by": _effects.separating_excitation(best["cand"].name, f["cand"].name)})
        chosen.append(best["cand"])
        theta = best["fit"].theta
        cur_e = best["e"]
        cur_bic = best["bic"]
        last_fit = best["fit"]

    # 5. verdict
    e_after, r_after_held = _heldout_errors(sim, theta, he_chunks)
    mse_after = float(np.mean(e_after))
    gap_after = float(np.sqrt(mse_after))
    closed = 1.0 - gap_after / max(gap_before, 1e-300)
    X_tr = _features(meas, tr_chunks, H, eps)
    X_he = _features(meas, he_chunks, H, eps)

    def last_step(th, chunks):
        out = []
        for ch, dev in chunks:
            r = np.asarray(sim.predict(th, dev)[2], float)
            out.append(r[ch["mask"] > 0, -1, :])
        return np.concatenate(out)

    r2_before = predictability(X_tr, last_step(theta0, tr_chunks), X_he, last_step(theta0, he_chunks))
    r2_after = predictability(X_tr, last_step(theta, tr_chunks), X_he, last_step(theta, he_chunks)) \
        if chosen else r2_before
    effects_out = []
    if last_fit is not None:
        for c, v, iv, sd in zip(last_fit.active, last_fit.values, last_fit.interval, last_fit.sd):
            effects_out.append({"name": c.name, "target": c.target, "value": float(v), "unit": c.unit,
                                "interval": [float(iv[0]), float(iv[1])], "sd": float(sd),
                                "nominal": c.nominal})
    floor = None
    if cfg0.sensor_noise is not None:
        say("estimating the noise floor of the held-out gap (parametric bootstrap)")
        from jaxmdrl.discrepancy._floor import noise_floor

        floor = noise_floor(sim, theta, meas, held, w, eps, cfg0.max_held_segments,
                            cfg0.sensor_noise, cfg0.floor_replicates, cfg0.seed)
    # at the floor: the corrected model leaves only what sensor noise would leave on its
    # own data, and it is better than the nominal one on the same held-out segments
    paired = None
    floor_explains = False
    if floor is not None and chosen:
        from jaxmdrl.discrepancy._floor import paired_improvement

        he_traj = np.concatenate([ch["_traj"][ch["mask"] > 0] for ch, _ in he_chunks])
        he_t = np.concatenate([ch["_t"][ch["mask"] > 0] for ch, _ in he_chunks])
        paired = paired_improvement(e0, e_after, he_traj, he_t, H)
        # the effects were chosen by their held-out error among every fitted candidate:
        # Bonferroni over those
        n_tested = max(sum(len(r["fits"]) for r in rounds), 1)
        paired["candidates_compared"] = n_tested
        floor_explains = bool(floor.at_floor(mse_after)
                              and paired["p_value"] < cfg0.floor_p_value / n_tested)
    partial = []
    if chosen and (closed >= cfg0.explained_fraction or floor_explains):
        verdict = "explained"
    elif (chosen or r2_before > cfg0.predictable_r2
          or (floor is not None and not floor.at_floor(mse_before))):
        verdict = "unexplained"
        partial, effects_out = effects_out, []
    else:
        verdict = "no_discrepancy"
    names = _effects.dof_names(m)
    sq = 1.0 / w
    per_dof = {}
    for d in range(m.nv):
        rb = r0_held[..., d] * sq[d]
        ra = r_after_held[..., d] * sq[d]
        vb = r0_held[..., m.nv + d] * sq[m.nv + d]
        va = r_after_held[..., m.nv + d] * sq[m.nv + d]
        per_dof[names[d]] = {"before": float(np.sqrt(np.mean(rb ** 2))),
                             "after": float(np.sqrt(np.mean(ra ** 2))),
                             "qvel_before": float(np.sqrt(np.mean(vb ** 2))),
                             "qvel_after": float(np.sqrt(np.mean(va ** 2))),
                             "one_step_qvel_before": float(np.sqrt(np.mean(vb[:, 0] ** 2))),
                             "one_step_qvel_after": float(np.sqrt(np.mean(va[:, 0] ** 2)))}
    report: dict[str, Any] = {
        "verdict": verdict,
        "effects": effects_out,
        "gap_before": gap_before,
        "gap_after": gap_after if verdict == "explained" else gap_before,
        "per_dof": per_dof,
        "confounded": confounded,
        "partial_effects": partial,
        # held-out gap with the partial effects applied (they are not claimed)
        "gap_partial": gap_after if partial else None,
        "gap_closed_fraction": closed if verdict == "explained" else 0.0,
        "noise_floor": None if floor is None else {
            "sensor_noise": {"qpos_sd": floor.sensor_noise[0], "qvel_sd": floor.sensor_noise[1]},
            "replicates": len(floor.mse),
            "gap_floor": floor.gap,
            "gap_floor_upper": float(np.sqrt(floor.upper)),
            "after_at_floor": floor.at_floor(mse_after),
            "before_at_floor": floor.at_floor(mse_before),
            "gap_above_floor": {"before": floor.above(mse_before),
                                "after": floor.above(mse_after)},
            "paired_improvement": paired,
            "definition": ("held-out gap of the corrected model on its own simulated data with the "
                           "stated sensor noise (parametric bootstrap, MJX); *_at_floor: the "
                           "measured mean squared gap is inside the 95 % prediction interval of "
                           "the replicates; gap_above_floor: sqrt(max(gap^2 - gap_floor^2, 0))")},
        "gap_definition": ("RMS over held-out segments, steps 1..H and all position (tangent) and "
                           "velocity channels, of (simulated - measured) / channel scale; "
                           "per_dof before/after: RMS H-step position error in the joint's unit "
                           "(m or rad), qvel_*: velocity error (m/s or rad/s), one_step_qvel_*: "
                           "velocity error after one sample"),
        "horizon_samples": H, "dt": meas.dt,
        "train_trajectories": train.tolist(), "heldout_trajectories": held.tolist(),
        "residual_predictability_r2": {"before": r2_before, "after": r2_after},
        "localisation": loc,
        "rounds": rounds,
        "candidates_screened": [c.key for c in pool],
        "wall_s": None,
    }
    extras = {"sim": sim, "w": w, "eps": eps, "train": train, "held": held, "H": H,
              "he_chunks": he_chunks, "tr_chunks": tr_chunks, "theta0": theta0,
              "theta_partial": theta, "X_tr": X_tr, "X_he": X_he, "starts": starts, "ar": ar}
    if verdict == "unexplained" and cfg0.gp:
        say("fitting a GP to the residual")
        from jaxmdrl.discrepancy._blackbox import gp_residual

        g = gp_residual(extras, meas, theta0, seed=cfg0.seed)
        g["fraction_closed"] = 1.0 - g["gap_after_gp"] / max(gap_before, 1e-300)
        report["gp"] = g
    if verdict == "unexplained":
        theta_out = theta0
    else:
        theta_out = theta
    report["wall_s"] = time.perf_counter() - t_start
    chosen_out = [(c, float(theta[c.index])) for c in chosen] if verdict == "explained" else []
    return DiscrepancyResult(report, lib, theta_out, chosen_out, loc, extras)
