"""Measured-like data with hidden effects, generated with native MuJoCo (not MJX).

The model is edited through ``MjSpec`` (the same edits that write a corrected MJCF, see
:func:`._effects.apply_to_spec`), compiled, and stepped with ``mj_step`` from random
initial states under designed excitation; control-side effects (dead zone, delay) are
applied to the command at every physics step. Gaussian sensor noise is added to the
recorded ``qpos`` and ``qvel``.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from jaxmdrl.discrepancy._effects import apply_to_spec
from jaxmdrl.utils import check


def ctrl_limits(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(centre [nu], half-range [nu]) of each actuator's command (1 where unlimited)."""
    lo = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 0], -1.0)
    hi = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 1], 1.0)
    return (lo + hi) / 2, (hi - lo) / 2


def excitation(rng: np.random.Generator, m: mujoco.MjModel, N: int, T: int, dt: float,
               amplitude: float = 1.0) -> np.ndarray:
    """Designed excitation ``ctrl [N, T, nu]`` within ctrlrange.

    Per trajectory and actuator a mix of: random steps (holds of 0.1 to 0.6 s; levels
    spread over small, medium and full commands, with zero holds, so that dead zones,
    saturation and friction at rest are all visited) and a chirp (0.2 to 3 Hz, for delay
    and inertia). ``amplitude`` scales the half-range.
    """
    centre, half = ctrl_limits(m)
    nu = m.nu
    u = np.zeros((N, T, nu))
    t = np.arange(T) * dt
    for n in range(N):
        for a in range(nu):
            steps = np.zeros(T)
            k = 0
            while k < T:
                hold = max(1, int(rng.uniform(0.1, 0.6) / dt))
                kind = rng.uniform()
                if kind < 0.15:
                    level = 0.0
                elif kind < 0.4:
                    level = rng.uniform(-0.25, 0.25)
                else:
                    level = rng.uniform(-1.0, 1.0)
                steps[k:k + hold] = level
                k += hold
            f0, f1 = 0.2, 3.0
            phase = 2 * np.pi * (f0 * t + (f1 - f0) * t ** 2 / (2 * max(t[-1], dt)))
            chirp = np.sin(phase + rng.uniform(0, 2 * np.pi)) * rng.uniform(0.2, 1.0)
            mix = rng.uniform()
            sig = np.where(t < t[-1] * mix, steps, chirp) if rng.uniform() < 0.5 else \
                np.where(t < t[-1] * mix, chirp, steps)
            u[n, :, a] = centre[a] + amplitude * half[a] * np.clip(sig, -1, 1)
    return u


def _edited_model(model, effects, native_delay=False):
    if isinstance(model, mujoco.MjSpec):
        spec = model.copy()
    elif isinstance(model, str) and model.lstrip().startswith("<"):
        spec = mujoco.MjSpec.from_string(model)
    else:
        spec = mujoco.MjSpec.from_file(str(model))
    m0 = spec.compile()
    edits = apply_to_spec(spec, m0, effects, native_delay=native_delay)
    return m0, spec.compile(), edits


def _equality_rows(m: mujoco.MjModel, d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """(Jacobian [r, nv], violation [r]) of the active equality constraints at ``d.qpos``."""
    mujoco.mj_forward(m, d)
    nefc = int(d.nefc)
    rows = d.efc_type[:nefc] == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
    J = np.zeros((nefc, m.nv))
    if mujoco.mj_isSparse(m):
        mujoco.mju_sparse2dense(J, d.efc_J, d.efc_J_rownnz, d.efc_J_rowadr, d.efc_J_colind)
    else:
        J[:] = np.asarray(d.efc_J[:nefc * m.nv]).reshape(nefc, m.nv)
    return J[rows], np.asarray(d.efc_pos[:nefc])[rows]


def _random_start(rng: np.random.Generator, m: mujoco.MjModel, d: mujoco.MjData,
                  tries: int = 50) -> None:
    """Hinges uniform in [-pi, pi), or in their range where limited; the rest at qpos0
    (a limited slide clipped into its range). On a model with equality constraints (closed
    chains, welds, coupled joints) the draw is moved onto them by Gauss-Newton steps
    (``mj_integratePos``), and redrawn when it cannot reach them: a start that violates a
    loop closure or a joint limit would snap back in the first steps, a motion no real
    robot makes."""
    hinge = [j for j in range(m.njnt) if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)]
    adr = m.jnt_qposadr[hinge]
    lim = m.jnt_limited[hinge].astype(bool)
    lo = np.where(lim, m.jnt_range[hinge, 0], -np.pi)
    hi = np.where(lim, m.jnt_range[hinge, 1], np.pi)
    q0 = d.qpos.copy()
    for j in range(m.njnt):
        if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE) and m.jnt_limited[j]:
            a = m.jnt_qposadr[j]
            q0[a] = np.clip(q0[a], *m.jnt_range[j])
    for _ in range(tries):
        d.qpos[:] = q0
        d.qpos[adr] = lo + (hi - lo) * rng.uniform(0.0, 1.0, len(adr))
        if not m.eq_active0.any():
            return
        for _ in range(50):
            J, viol = _equality_rows(m, d)
            if viol.size == 0 or np.abs(viol).max() < 1e-10:
                return
            mujoco.mj_integratePos(m, d.qpos, -np.linalg.lstsq(J, viol, rcond=None)[0], 1.0)
    raise ValueError(f"no random start satisfies the model's equality constraints in {tries} "
                     "draws: give qpos_init [N, nq] (states on the constraints)")


def _project_velocity(m: mujoco.MjModel, d: mujoco.MjData) -> None:
    """Removes the part of ``d.qvel`` that would break the active equality constraints."""
    if m.eq_active0.any():
        J, _ = _equality_rows(m, d)
        if J.size:
            d.qvel[:] -= np.linalg.pinv(J) @ (J @ d.qvel)


def synthesize(model, effects: Sequence[tuple[str, str, float]] = (), N: int = 20, T: int = 200,
               dt: float | None = None, qpos_noise: float = 1e-3, qvel_noise: float = 1e-2,
               seed: int = 0, ctrl: np.ndarray | None = None, qpos_init: np.ndarray | None = None,
               qvel_init: np.ndarray | None = None, settle_s: float = 0.0,
               amplitude: float = 1.0) -> dict:
    """Trajectories of the model with ``effects`` [(name, target, value)] hidden in it.

    ``model``: an MJCF path, an XML string or an ``MjSpec``. ``dt`` (s): sampling period,
    a multiple of the timestep (default: 2 timesteps). Initial states: ``qpos_init
    [N,nq]``/``qvel_init [N,nv]`` or random (hinges uniform in [-pi, pi), or in their range
    where limited; slides and free joints at the model's qpos0; velocities ~ N(0, 0.5^2);
    both moved onto the model's equality constraints when it has any, see
    :func:`_random_start`); ``settle_s`` seconds of zero command are run first (for robots
    standing on a floor; actuator activations then restart from zero, as
    :func:`._data.activations` assumes). Returns the ``.npz`` dict
    (``qpos, qvel, ctrl, dt``) plus ``clean_qpos``, ``clean_qvel`` (noise-free).
    """
    rng = np.random.default_rng(seed)
    m0, m, edits = _edited_model(model, effects)
    h = float(m.opt.timestep)
    dt = 2 * h if dt is None else float(dt)
    n_sub = int(round(dt / h))
    check(dt > 0 and n_sub >= 1 and abs(n_sub * h - dt) < 1e-9,
          f"dt = {dt} is not a positive multiple of the model's timestep {h}")
    check(qpos_noise >= 0 and qvel_noise >= 0,
          f"sensor noise must be >= 0, got qpos {qpos_noise}, qvel {qvel_noise}")
    if ctrl is None:
        ctrl = excitation(rng, m0, N, T, dt, amplitude)
    ctrl = np.asarray(ctrl, float)
    d = mujoco.MjData(m)
    qpos = np.zeros((N, T, m.nq))
    qvel = np.zeros((N, T, m.nv))
    delay_steps = np.round(edits.delay / h).astype(int)
    for n in range(N):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = m0.qpos0  # the unedited zero: an edited joint ref must not move the start
        if qpos_init is not None:
            d.qpos[:] = qpos_init[n]
        else:
            _random_start(rng, m, d)
        if qvel_init is not None:
            d.qvel[:] = qvel_init[n]
        elif settle_s == 0:
            d.qvel[:] = rng.normal(0, 0.5, m.nv)
            _project_velocity(m, d)
        if settle_s > 0:
            d.ctrl[:] = ctrl[n, 0] if m.actuator_biastype.any() else 0.0
            for _ in range(int(settle_s / h)):
                mujoco.mj_step(m, d)
            d.act[:] = 0.0  # activations start from zero at the first sample (_data doc)
        # command per physics step, delayed and dead-zoned
        u_steps = np.repeat(ctrl[n], n_sub, axis=0)  # [T n_sub, nu]
        for k in range(T):
            qpos[n, k] = d.qpos
            qvel[n, k] = d.qvel
            for j in range(n_sub):
                i = k * n_sub + j
                u = np.array([u_steps[max(i - delay_steps[a], 0), a] for a in range(m.nu)])
                u = np.sign(u) * np.maximum(np.abs(u) - edits.deadzone, 0.0)
                d.ctrl[:] = u
                mujoco.mj_step(m, d)
    noisy_qpos, noisy_qvel = add_sensor_noise(rng, m, qpos, qvel, qpos_noise, qvel_noise)
    return {
        "qpos": noisy_qpos,
        "qvel": noisy_qvel,
        "ctrl": ctrl,
        "dt": np.float64(dt),
        "clean_qpos": qpos,
        "clean_qvel": qvel,
    }


def add_sensor_noise(rng: np.random.Generator, m: mujoco.MjModel, qpos: np.ndarray,
                     qvel: np.ndarray, qpos_noise: float, qvel_noise: float):
    """The sensor model of :func:`synthesize`: Gaussian noise of sd ``qpos_noise`` on every
    ``qpos [..., nq]`` coordinate (quaternions renormalised after it) and ``qvel_noise`` on
    every ``qvel [..., nv]`` one. Returns new arrays."""
    out_q = qpos + rng.normal(0, qpos_noise, qpos.shape) * _qpos_noise_mask(m)
    out_v = qvel + rng.normal(0, qvel_noise, qvel.shape)
    # keep quaternions unit after the noise
    for j in range(m.njnt):
        if int(m.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)):
            a = m.jnt_qposadr[j] + (3 if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE) else 0)
            q = out_q[..., a:a + 4]
            out_q[..., a:a + 4] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return out_q, out_v


def _qpos_noise_mask(m):
    return np.ones(m.nq)
