"""Measured trajectories: checking the ``.npz`` against the model, the train/held-out
split, and cutting trajectories into fixed-size chunks of replay segments.

File format (../shared/CONTRACTS.md): ``qpos [N,T,nq]``, ``qvel [N,T,nv]``,
``ctrl [N,T,nu]``, ``dt`` (s, a positive multiple of the model timestep); optional
``sensordata [N,T,nsensordata]`` and ``qpos0`` (``[nq]`` or ``[N,nq]``), and for models
with stateful actuators (``na > 0``: filters, integrators, muscles) ``act [N,T,na]``.
``qpos[n,t]``, ``qvel[n,t]`` are the state at ``t dt``; ``ctrl[n,t]`` is held until t+1.

Actuator activations are part of the state a replay starts from, and robots rarely measure
them. Without ``act`` they are reconstructed from the commands (:func:`activations`):
MuJoCo's built-in activation dynamics depend on the command and the activation alone, so
integrating them from zero (MuJoCo's reset state) at each trajectory's first sample gives
the activation at every sample exactly, for the nominal command path. A candidate delay or
dead zone acts on the command before the activation, so the replay starts from the value
:func:`activation_history` samples back and runs it up to the segment's start through the
candidate's own command path (:class:`._sim.Simulator`).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from jaxmdrl.utils import UsageError, check, load_npz


@dataclasses.dataclass(frozen=True)
class Measured:
    """Checked measured data (float64 NumPy arrays). ``n_sub`` = dt / model timestep."""

    qpos: np.ndarray      # [N, T, nq]
    qvel: np.ndarray      # [N, T, nv]
    ctrl: np.ndarray      # [N, T, nu]
    dt: float             # s
    n_sub: int
    sensordata: np.ndarray | None = None
    qpos0: np.ndarray | None = None
    act: np.ndarray | None = None   # [N, T, na]: actuator activations (given or reconstructed)

    @property
    def N(self) -> int:
        return self.qpos.shape[0]

    @property
    def T(self) -> int:
        return self.qpos.shape[1]


def _first_bad(a: np.ndarray):
    bad = ~np.isfinite(a)
    if not bad.any():
        return None
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    return idx, a[idx]


def _optional_series(arrays: dict, key: str, shape: tuple, what: str, source: str) -> np.ndarray:
    """``arrays[key]`` as float64 of ``shape`` [N, T, n], finite, or one line saying why not."""
    a = np.asarray(arrays[key], np.float64)
    check(a.shape == shape, f"{source}: {key} has shape {a.shape}; expected "
                            f"[{', '.join(map(str, shape))}] ({what})")
    bad = _first_bad(a)
    if bad is not None:
        (n, t, i), v = bad
        raise UsageError(f"{source}: {key} is {v} in trajectory {n} at time index {t}, "
                         f"column {i}")
    return a


def validate(arrays: dict, m: mujoco.MjModel, min_T: int = 3, source: str = "data") -> Measured:
    """Check ``arrays`` against model ``m``; raise :class:`UsageError` with a one-line
    message naming the array, the trajectory and the index of the first problem."""
    for k in ("qpos", "qvel", "ctrl", "dt"):
        check(k in arrays, f"{source}: array {k!r} is missing (need qpos [N,T,nq], qvel [N,T,nv], "
                           f"ctrl [N,T,nu], dt); it has {sorted(arrays)}")
    sizes = {"qpos": m.nq, "qvel": m.nv, "ctrl": m.nu}
    out = {}
    for k, n in sizes.items():
        a = np.asarray(arrays[k])
        check(a.dtype.kind in "fiu", f"{source}: {k} has dtype {a.dtype}; expected numbers")
        if a.ndim == 2 and n == 0:
            a = a[..., None][..., :0]
        check(a.ndim == 3, f"{source}: {k} has shape {a.shape}; expected [N, T, {n}]")
        check(a.shape[2] == n, f"{source}: {k} has {a.shape[2]} columns (shape {a.shape}) but the "
                               f"model has {'nq' if k == 'qpos' else 'nv' if k == 'qvel' else 'nu'}={n}")
        out[k] = a.astype(np.float64)
    N, T = out["qpos"].shape[:2]
    for k in ("qvel", "ctrl"):
        check(out[k].shape[:2] == (N, T),
              f"{source}: {k} has N, T = {out[k].shape[:2]} but qpos has {(N, T)}")
    check(N >= 1, f"{source}: no trajectories (N = 0)")
    check(T >= min_T, f"{source}: trajectories have T = {T} samples; need at least {min_T}")
    for k in ("qpos", "qvel", "ctrl"):
        bad = _first_bad(out[k])
        if bad is not None:
            (n, t, i), v = bad
            raise UsageError(f"{source}: {k} is {v} in trajectory {n} at time index {t}, "
                             f"column {i}; remove or repair that sample")
    dt = np.asarray(arrays["dt"], dtype=np.float64)
    check(dt.size == 1, f"{source}: dt must be a scalar, got shape {dt.shape}")
    dt = float(dt.reshape(()))
    h = float(m.opt.timestep)
    check(np.isfinite(dt) and dt > 0, f"{source}: dt = {dt} must be a positive number of seconds")
    ratio = dt / h
    n_sub = int(round(ratio))
    check(n_sub >= 1 and abs(ratio - n_sub) < 1e-6 * max(1.0, ratio),
          f"{source}: dt = {dt} s is not a positive multiple of the model timestep {h} s "
          f"(ratio {ratio:.6g}); resample the data or change <option timestep>")
    sens = None
    if "sensordata" in arrays:
        sens = _optional_series(arrays, "sensordata", (N, T, m.nsensordata),
                                "the model's nsensordata", source)
    q0 = None
    if "qpos0" in arrays:
        q0 = np.asarray(arrays["qpos0"], np.float64)
        check(q0.shape in ((m.nq,), (N, m.nq)),
              f"{source}: qpos0 has shape {q0.shape}; expected [{m.nq}] or [{N}, {m.nq}]")
        bad = _first_bad(q0)
        if bad is not None:
            raise UsageError(f"{source}: qpos0 is {bad[1]} at index {bad[0]}")
    if "act" in arrays:
        act = _optional_series(arrays, "act", (N, T, m.na),
                               "the model's na, its actuator activations", source)
    else:
        act = activations(m, out["ctrl"], n_sub, source)
    return Measured(out["qpos"], out["qvel"], out["ctrl"], dt, n_sub, sens, q0, act)


def activation_history(m: mujoco.MjModel, dt: float, time_constants: float = 3.0,
                       cap: int = 50) -> int:
    """Samples of command history over which a replay runs the activations up to a
    segment's start: ``time_constants`` x the slowest activation time constant (filters:
    dynprm[0]; muscles: the deactivation time dynprm[1]), at most ``cap``; 0 without any."""
    tau = 0.0
    for a in range(m.nu):
        dyn = int(m.actuator_dyntype[a])
        if dyn in (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT)):
            tau = max(tau, float(m.actuator_dynprm[a, 0]))
        elif dyn == int(mujoco.mjtDyn.mjDYN_MUSCLE):
            tau = max(tau, float(m.actuator_dynprm[a, 1]))
    return int(min(cap, np.ceil(time_constants * tau / dt)))


def activations(m: mujoco.MjModel, ctrl: np.ndarray, n_sub: int,
                source: str = "data") -> np.ndarray:
    """Actuator activations ``[N, T, na]`` at each sample of ``ctrl [N, T, nu]`` (held for
    ``n_sub`` timesteps a sample), integrated by MuJoCo itself from zero at each trajectory's
    first sample. MuJoCo's built-in activation dynamics (filter, filterexact, integrator,
    muscle) read only the command and the activation, so the physics of these steps, run
    from the model's reset state, does not enter; a user-defined one is refused."""
    N, T = ctrl.shape[:2]
    out = np.zeros((N, T, m.na))
    if m.na == 0:
        return out
    user = [a for a in range(m.nu)
            if int(m.actuator_dyntype[a]) == int(mujoco.mjtDyn.mjDYN_USER)]
    if user:
        raise UsageError(f"{source}: actuator {user[0]} has user-defined activation dynamics, "
                         f"which cannot be reconstructed from the commands; add the "
                         f"activations as act [N, T, {m.na}] to the data")
    d = mujoco.MjData(m)
    for n in range(N):
        mujoco.mj_resetData(m, d)
        for t in range(T):
            out[n, t] = d.act
            for _ in range(n_sub):
                d.qpos[:] = m.qpos0
                d.qvel[:] = 0.0
                d.ctrl[:] = ctrl[n, t]
                mujoco.mj_step(m, d)
    return out


def load(path: str, m: mujoco.MjModel) -> Measured:
    """Load and check an ``.npz`` of measured trajectories (see :func:`validate`)."""
    return validate(load_npz(path, required=()), m, source=path)


def split(N: int, held_fraction: float = 0.3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Train and held-out trajectory indices: a fixed shuffle, ~30% held out (at least one,
    and at least one left to train on when N >= 2; with N = 1 both use the single one)."""
    if N == 1:
        return np.array([0]), np.array([0])
    perm = np.random.default_rng(seed).permutation(N)
    n_held = int(np.clip(round(held_fraction * N), 1, N - 1))
    return np.sort(perm[n_held:]), np.sort(perm[:n_held])


def channel_scales(meas: Measured, H: int) -> tuple[np.ndarray, np.ndarray]:
    """Residual weights ``w [2 nv]`` (1 / scale: positions scaled by the typical
    displacement over the horizon, velocities by their RMS) and friction ``eps [nv]``."""
    rms = np.sqrt(np.mean(meas.qvel ** 2, axis=(0, 1)))
    floor = 0.1 * np.median(rms) + 1e-9
    sv = np.maximum(rms, floor)
    sq = sv * H * meas.dt / 2.0
    eps = 0.02 * np.maximum(rms, 1e-6)
    return 1.0 / np.concatenate([sq, sv]), eps


def segments(meas: Measured, traj: np.ndarray, H: int, L: int, S: int,
             max_segments: int, w: np.ndarray, eps: np.ndarray, dtype=np.float32) -> list[dict]:
    """Cut trajectories ``traj`` into replay segments of H samples starting every
    ``stride`` samples (chosen so that at most ``max_segments`` are made), padded into
    chunks of ``S`` (mask 0 on padding). Each chunk: see :class:`._sim.Simulator`."""
    T = meas.T
    starts_per = max(T - H, 1)
    total = len(traj) * starts_per
    stride = max(1, int(np.ceil(total / max_segments)))
    items = [(n, t) for n in traj for t in range(0, T - H, stride)]
    return chunks_of(meas, items, H, L, S, w, eps, dtype)


def chunks_of(meas: Measured, items: list, H: int, L: int, S: int, w: np.ndarray,
              eps: np.ndarray, dtype=np.float32) -> list[dict]:
    """Replay chunks (see :func:`segments`) of the segments ``items`` [(trajectory, start)]."""
    T = meas.T
    chunks = []
    for c0 in range(0, len(items), S):
        part = items[c0:c0 + S]
        pad = S - len(part)
        part = part + [part[-1]] * pad
        n_i = np.array([p[0] for p in part])
        t_i = np.array([p[1] for p in part])
        win = t_i[:, None] + np.arange(-L, H)[None, :]
        win = np.clip(win, 0, T - 1)
        tgt = np.clip(t_i[:, None] + np.arange(1, H + 1)[None, :], 0, T - 1)
        chunk = {
            "qpos0": meas.qpos[n_i, t_i],
            "qvel0": meas.qvel[n_i, t_i],
            **activation_start(meas, n_i, t_i, L),
            "uwin": meas.ctrl[n_i[:, None], win],
            "qpos_tgt": meas.qpos[n_i[:, None], tgt],
            "qvel_tgt": meas.qvel[n_i[:, None], tgt],
            "mask": np.r_[np.ones(S - pad), np.zeros(pad)],
            "w": np.asarray(w),
            "eps": np.asarray(eps),
        }
        chunk = {k: np.asarray(v, dtype) for k, v in chunk.items()}
        chunk["_traj"] = n_i
        chunk["_t"] = t_i
        chunks.append(chunk)
    return chunks


def activation_start(meas: Measured, n_i: np.ndarray, t_i: np.ndarray, L: int) -> dict:
    """Where replays of trajectories ``n_i`` from samples ``t_i`` start their actuator
    activations: ``act0 [S, na]``, the activation ``warm [S]`` = min(t, L) samples earlier,
    which the replay runs up to the start (:class:`._sim.Simulator`)."""
    act = meas.act if meas.act is not None else np.zeros(meas.qpos.shape[:2] + (0,))
    return {"act0": act[n_i, np.maximum(t_i - L, 0)], "warm": np.minimum(t_i, L)}


def device_chunk(chunk: dict) -> dict:
    """The traced part of a chunk (drops the bookkeeping keys starting with '_')."""
    import jax.numpy as jnp

    return {k: jnp.asarray(v) for k, v in chunk.items() if not k.startswith("_")}
