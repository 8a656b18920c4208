"""The noise floor of the held-out gap: how large the multi-step replay error of a model
would be on data of ITS OWN, measured with the stated sensor noise (parametric bootstrap;
Efron & Tibshirani 1993, ch. 6).

Why: every replay starts from a measured (noisy) state. On a robot with stiff,
intermittent contacts the multi-step prediction is so sensitive to that start state that
even the exact model leaves most of the held-out gap (hexapod: a 1e-4 m change of the
torso height changes the next 10 samples as much as a halved knee gain does). No
start-state estimate helps at realistic noise, so instead of claiming a shrink that no
model can reach, the workflow asks whether the corrected model's remaining gap is what
sensor noise alone would leave under that model, and whether the nominal one's is not.

Method, for a model ``theta`` (the corrected one), ``B`` replicates:

1. "True" trajectories under the model: from each held-out trajectory's first measured
   state (re-noised per replicate, since that state is itself a noisy sample), the MJX
   replay of :class:`._sim.Simulator` chained over the whole trajectory (H samples per
   link, the end of one link starts the next), with the measured controls.
2. Sensor noise of the stated standard deviations (:func:`._synth.add_sensor_noise`, the
   synthesiser's own sensor model) added to every sample.
3. The held-out gap of ``theta`` on that data, exactly as on the measured data (same
   segments per trajectory, horizon, channel scales): one mean squared error per
   replicate, ``mse [B]``.

``at_floor(mse_measured)``: the measured mean squared error is inside the 95 % prediction
interval of the replicates, ``mean + t_{0.975, B-1} sd sqrt(1 + 1/B)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import stats

from jaxmdrl.discrepancy import _data
from jaxmdrl.discrepancy._synth import add_sensor_noise


@dataclasses.dataclass
class NoiseFloor:
    mse: np.ndarray            # [B] held-out mean squared (scaled) error per replicate
    sensor_noise: tuple[float, float]

    @property
    def gap(self) -> float:
        """RMS held-out gap that the stated sensor noise alone leaves (same units as the gap)."""
        return float(np.sqrt(np.mean(self.mse)))

    @property
    def upper(self) -> float:
        """Upper end of the 95 % prediction interval of one replicate's mean squared error."""
        B = len(self.mse)
        sd = float(np.std(self.mse, ddof=1)) if B > 1 else 0.0
        return float(np.mean(self.mse) + stats.t.ppf(0.975, max(B - 1, 1)) * sd * np.sqrt(1 + 1 / B))

    def at_floor(self, mse_measured: float) -> bool:
        return bool(mse_measured <= self.upper)

    def above(self, mse_measured: float) -> float:
        """RMS gap above the floor, sqrt(max(mse - mean floor mse, 0))."""
        return float(np.sqrt(max(mse_measured - float(np.mean(self.mse)), 0.0)))


def _as_measured(meas: _data.Measured, qpos, qvel, rows) -> _data.Measured:
    """Trajectories ``qpos``, ``qvel`` driven by the commands (and activations) of the
    measured trajectories ``rows``."""
    act = None if meas.act is None else meas.act[rows]
    return dataclasses.replace(meas, qpos=qpos, qvel=qvel, ctrl=meas.ctrl[rows], act=act,
                               sensordata=None, qpos0=None)


def noise_floor(sim, theta: np.ndarray, meas: _data.Measured, held: np.ndarray, w: np.ndarray,
                eps: np.ndarray, max_segments: int, sensor_noise: tuple[float, float],
                replicates: int = 8, seed: int = 0) -> NoiseFloor:
    """Parametric bootstrap of the held-out gap of ``theta`` (see module doc).

    ``sim``: the workflow's :class:`._sim.Simulator` (horizon H, chunk S, history L);
    ``held [Nh]``: held-out trajectory indices; ``w [2 nv]``, ``eps [nv]``: the measured
    data's channel weights and friction scale; ``sensor_noise``: (qpos sd, qvel sd) in the
    units of qpos / qvel.
    """
    m, cfg = sim.m, sim.cfg
    H, L, S = cfg.H, cfg.L, cfg.S
    sq, sv = (float(x) for x in sensor_noise)
    rng = np.random.default_rng(seed + 7919)
    B, T = int(replicates), meas.T
    rows = np.tile(np.asarray(held), B)                        # [R] measured trajectory per row
    R = len(rows)
    q0, v0 = add_sensor_noise(rng, m, meas.qpos[rows, 0], meas.qvel[rows, 0], sq, sv)
    qpos = np.repeat(q0[:, None], T, 1)
    qvel = np.repeat(v0[:, None], T, 1)
    # 1. chained replay over each whole trajectory
    for t0 in range(0, T - 1, H):
        fake = _as_measured(meas, qpos, qvel, rows)
        items = [(r, t0) for r in range(R)]
        for ch in _data.chunks_of(fake, items, H, L, S, w, eps):
            qp, qv, _ = sim.predict(theta, _data.device_chunk(ch))
            qp, qv = np.asarray(qp, float), np.asarray(qv, float)
            n_ok = int(ch["mask"].sum())
            r_i = ch["_traj"][:n_ok]
            k = min(H, T - 1 - t0)
            qpos[r_i, t0 + 1:t0 + 1 + k] = qp[:n_ok, :k]
            qvel[r_i, t0 + 1:t0 + 1 + k] = qv[:n_ok, :k]
    # a replay that diverged (NaN in float32) is left out, as the replay masks it
    finite = np.isfinite(qpos).all(axis=(1, 2)) & np.isfinite(qvel).all(axis=(1, 2))
    qpos[~finite], qvel[~finite] = meas.qpos[rows[~finite]], meas.qvel[rows[~finite]]
    # 2. the sensor
    nq_, nv_ = add_sensor_noise(rng, m, qpos, qvel, sq, sv)
    boot = _as_measured(meas, nq_, nv_, rows)
    # 3. the held-out gap, segment for segment as on the measured data
    Nh = len(held)
    mse = np.full(B, np.nan)
    for b in range(B):
        mine = np.arange(b * Nh, (b + 1) * Nh)
        mine = mine[finite[mine]]
        if len(mine) == 0:
            continue
        es = []
        for ch in _data.segments(boot, mine, H, L, S, max_segments, w, eps):
            r = np.asarray(sim.predict(theta, _data.device_chunk(ch))[2], float)
            es.append(np.mean(r[ch["mask"] > 0] ** 2, axis=(1, 2)))
        mse[b] = float(np.mean(np.concatenate(es)))
    mse = mse[np.isfinite(mse)]
    return NoiseFloor(mse if len(mse) else np.array([np.inf]), (sq, sv))


def paired_improvement(e_before: np.ndarray, e_after: np.ndarray, traj: np.ndarray,
                       start: np.ndarray, H: int) -> dict:
    """Paired held-out comparison of two models on the SAME segments (so the sensor-noise
    realisation, which dominates each gap on its own, cancels): per-segment differences of
    the mean squared error ``d = e_before - e_after`` are averaged in blocks of H samples
    of one trajectory (segments in a block overlap; blocks barely do), and the block means
    are tested by a one-sided t-test. ``e_* [K]``, ``traj [K]``, ``start [K]`` (samples)."""
    d = np.asarray(e_before, float) - np.asarray(e_after, float)
    key = np.asarray(traj, np.int64) * (10 ** 9) + np.asarray(start, np.int64) // max(H, 1)
    _, inv = np.unique(key, return_inverse=True)
    nb = int(inv.max()) + 1 if len(inv) else 0
    blocks = np.bincount(inv, weights=d, minlength=nb) / np.maximum(np.bincount(inv, minlength=nb), 1)
    mean = float(np.mean(blocks)) if nb else 0.0
    se = float(np.std(blocks, ddof=1) / np.sqrt(nb)) if nb > 1 else float("inf")
    t = mean / se if se > 0 else (float("inf") if mean > 0 else 0.0)
    p = float(stats.t.sf(t, max(nb - 1, 1))) if np.isfinite(t) else (0.0 if t > 0 else 1.0)
    return {"mean_mse_drop": mean, "se": se, "t": float(t), "blocks": nb, "p_value": p}
