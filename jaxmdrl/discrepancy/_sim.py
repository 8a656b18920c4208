"""Replay of measured data through MJX with every candidate effect as a traced parameter.

One :class:`Simulator` per (model, sampling, horizon) holds two jitted functions over a
fixed-size chunk of S segments (a segment: a measured start state, the measured
controls, and the H measured samples that follow):

- ``predict(theta, seg) -> (qpos [S,H,nq], qvel [S,H,nv], r [S,H,2 nv])``
- ``jvp(theta, tangent, seg) -> (r, dr/dtheta . tangent)`` (forward mode: the MJX
  constraint solver is a while loop, which reverse mode cannot cross, and the fits have
  few parameters, where forward mode is also the cheaper one)

``theta [P]`` holds all parameters of the :class:`~._effects.Library`; ``theta0`` is the
unedited model, so every candidate and every combination shares the compiled code.

The residual ``r`` is (predicted - measured) per step k = 1..H and channel: the position
difference in the tangent space of each joint (nv channels; quaternions as rotation
vectors) and the velocity difference (nv channels), each divided by its channel scale
(``1 / weights``), and multiplied by the segment mask (padding segments are zero).

Controls: ``ctrl[t]`` is held over the sample period ``dt`` (zero-order hold). The
actuator sees the delayed command ``ctrl(t - delay)``, averaged over each physics step
(exact for a delay that is a multiple of the timestep, and differentiable in the delay:
the integral of a piecewise-constant signal is piecewise linear), then the dead zone
and the saturation, then MuJoCo's own ``ctrlrange`` clamp.

CPU note (jaxlib 0.10.2): MJX factorises the mass matrix, the Newton Hessian and the
implicit-integration matrix with ``jax.scipy.linalg.cho_factor``/``cho_solve``. On a CPU
these lower to LAPACK custom calls (``potrf``/``trsm``) whose batched form (under
``vmap``) splits the batch over XLA's intra-op thread pool and *blocks* the calling pool
thread until the pieces are done; when the executor runs as many such calls at once as
the pool has threads (e.g. the primal and tangent solves of a JVP on a 2-core machine),
every thread waits for work only they could run and the program never finishes (seen
with the hexapod at 32 segments: both ``tf_XLAEigen`` threads in ``ParallelBatchMap``
inside ``lapack_strsm_ffi``; ``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false`` does not
prevent it). The replay is therefore lowered, for the duration of its lowering only
(:func:`unbatched_cpu_linalg`), with XLA's own HLO triangular solve and with LAPACK's
Cholesky called on one matrix at a time, in a loop over the batch, so that no LAPACK call
has a batch to spread. Until 2026-12-22 the Cholesky was XLA's HLO op
too; on the 2-core CPU the per-matrix LAPACK calls took tests/test_discrepancy_hexapod.py
from 438 s to 306 s, with the same verdicts.
"""

from __future__ import annotations

import dataclasses
import hashlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxmdrl.discrepancy import _engine
from jaxmdrl.discrepancy._effects import Library
from jaxmdrl.utils import UsageError, full_precision, quiet_import_mjx, unbatched_cpu_linalg


_FRICTION = "stick"


def prepare_model(m: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``m`` in which every actuator has an affine bias (zero where it had none),
    so that ``actuator_bias`` is a field edit. Physically identical to ``m``."""
    mc = _copy_model(m)
    none = mc.actuator_biastype == int(mujoco.mjtBias.mjBIAS_NONE)
    mc.actuator_biasprm[none] = 0.0
    mc.actuator_biastype[none] = int(mujoco.mjtBias.mjBIAS_AFFINE)
    return mc


def _copy_model(m: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.copy(m)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static configuration: ``n_sub`` physics steps per sample, horizon ``H`` samples,
    ``L`` samples of control history before each segment (bounds the delay), chunk ``S``."""

    n_sub: int
    H: int
    L: int
    S: int


def _quat_mul(u, v):
    w1, x1, y1, z1 = u[..., 0], u[..., 1], u[..., 2], u[..., 3]
    w2, x2, y2, z2 = v[..., 0], v[..., 1], v[..., 2], v[..., 3]
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                      w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def _quat_diff(qa, qb):
    """Rotation vector of qb^-1 qa (small-angle safe), shape [..., 3]."""
    conj = qb * jnp.array([1.0, -1.0, -1.0, -1.0], qb.dtype)
    q = _quat_mul(conj, qa)
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)
    v = q[..., 1:]
    s = jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + 1e-18)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    return v * angle / s


def qpos_tangent_diff(m: mujoco.MjModel):
    """A function ``(qa [..., nq], qb [..., nq]) -> [..., nv]``: qa - qb in each joint's
    tangent space (free joints: position and rotation vector; ball: rotation vector)."""
    parts = []
    for j in range(m.njnt):
        t = int(m.jnt_type[j])
        a = int(m.jnt_qposadr[j])
        parts.append((t, a))

    def diff(qa, qb):
        out = []
        for t, a in parts:
            if t == int(mujoco.mjtJoint.mjJNT_FREE):
                out.append(qa[..., a:a + 3] - qb[..., a:a + 3])
                out.append(_quat_diff(qa[..., a + 3:a + 7], qb[..., a + 3:a + 7]))
            elif t == int(mujoco.mjtJoint.mjJNT_BALL):
                out.append(_quat_diff(qa[..., a:a + 4], qb[..., a:a + 4]))
            else:
                out.append(qa[..., a:a + 1] - qb[..., a:a + 1])
        return jnp.concatenate(out, axis=-1)

    return diff


class Simulator:
    """MJX replay of segments with the effect parameters ``theta`` traced (see module doc).

    A segment chunk ``seg`` is a dict of arrays: ``qpos0 [S,nq]``, ``qvel0 [S,nv]``,
    ``act0 [S,na]`` (the actuator activations ``warm [S]`` samples before the start; the
    replay runs them up to the start through the candidate's command path),
    ``uwin [S,L+H,nu]`` (controls from L samples before the start), ``qpos_tgt [S,H,nq]``,
    ``qvel_tgt [S,H,nv]``, ``mask [S]``, and two traced settings: ``eps [nv]``, the velocity
    scale (m/s or rad/s) of the smooth dry friction ``-F tanh(qvel / eps)``, and
    ``w [2 nv]``, 1 / channel scale of the residual.
    """

    def __init__(self, m: mujoco.MjModel, lib: Library, cfg: SimConfig, dt: float):
        mjx = quiet_import_mjx()  # without MJX's warp line on stdout
        self.m = m
        self.lib = lib
        self.cfg = cfg
        self.dt = float(dt)
        mp = prepare_model(m)
        self.mp = mp
        try:
            mx = mjx.put_model(mp)
        except NotImplementedError as e:   # a feature of the user's model that MJX lacks
            raise UsageError(f"MJX cannot replay this model: {e} (the workflow replays in "
                             f"MJX; remove or replace that feature)") from None
        self.mx = mx
        # mjx.step, or with MuJoCo C's velocity-product term of connect / weld constraints
        step = _engine.step_fn(mp)
        nv, nu = m.nv, m.nu
        h = float(m.opt.timestep)
        c = lib.candidates
        P = len(c)

        def idx(name):
            sel = [(k.index, k.dof if k.name not in ("body_mass", "gravity_offset") else k.obj)
                   for k in c if k.name == name]
            if name == "gravity_offset":
                sel = [(k.index, int(m.jnt_qposadr[k.obj])) for k in c if k.name == name]
            if name in ("actuator_gain", "actuator_bias", "control_delay", "actuator_deadzone",
                        "actuator_saturation"):
                sel = [(k.index, k.obj) for k in c if k.name == name]
            if not sel:
                return np.zeros(0, int), np.zeros(0, int)
            a, b = zip(*sel)
            return np.asarray(a, int), np.asarray(b, int)

        I = {n: idx(n) for n in ("viscous_damping", "coulomb_friction", "armature", "body_mass",
                                 "actuator_gain", "actuator_bias", "control_delay",
                                 "actuator_deadzone", "actuator_saturation", "gravity_offset")}
        mass0 = np.asarray(mp.body_mass)
        gain0 = np.asarray(mp.actuator_gainprm[:, 0])
        diff = qpos_tangent_diff(m)
        d0 = mujoco.MjData(mp)
        mujoco.mj_forward(mp, d0)
        dense = np.zeros((nv, nv))
        mujoco.mj_fullM(mp, d0, dense)
        mdiag = jnp.asarray(np.maximum(np.diag(dense), 1e-9))
        n_sub, H, L = cfg.n_sub, cfg.H, cfg.L
        dtf = self.dt
        has_sat = I["actuator_saturation"][0].size > 0

        def per_target(theta, effect, default):
            """``default`` [nu or nv] with the entries of ``effect``'s targets set from theta."""
            ii, targets = I[effect]
            return default.at[targets].set(theta[ii]) if ii.size else default

        def edit(theta):
            mm = mx
            ii, dd = I["viscous_damping"]
            if ii.size:
                mm = mm.replace(dof_damping=mm.dof_damping.at[dd].set(theta[ii]))
            ii, dd = I["armature"]
            if ii.size:
                mm = mm.replace(dof_armature=mm.dof_armature.at[dd].set(theta[ii]))
            ii, bb = I["body_mass"]
            if ii.size:
                factor = theta[ii] / mass0[bb]
                mm = mm.replace(body_mass=mm.body_mass.at[bb].set(theta[ii]),
                                body_inertia=mm.body_inertia.at[bb].set(mm.body_inertia[bb] * factor[:, None]))
            ii, qq = I["gravity_offset"]
            if ii.size:
                mm = mm.replace(qpos0=mm.qpos0.at[qq].add(theta[ii]))
            kappa = per_target(theta, "actuator_gain", jnp.ones(nu))
            bias = per_target(theta, "actuator_bias", jnp.zeros(nu))
            gp = mm.actuator_gainprm.at[:, 0].set(mm.actuator_gainprm[:, 0] * kappa)
            bp = mm.actuator_biasprm.at[:, :3].set(mm.actuator_biasprm[:, :3] * kappa[:, None])
            bp = bp.at[:, 0].add(kappa * jnp.asarray(gain0) * bias)
            mm = mm.replace(actuator_gainprm=gp, actuator_biasprm=bp)
            return mm

        def ctrl_params(theta):
            return (per_target(theta, "control_delay", jnp.zeros(nu)),
                    per_target(theta, "actuator_deadzone", jnp.zeros(nu)),
                    per_target(theta, "actuator_saturation", jnp.full(nu, jnp.inf)),
                    per_target(theta, "coulomb_friction", jnp.zeros(nv)))

        tk = (jnp.arange(L + H + 1) - L) * dtf  # knots of the control integral

        has_act = m.na > 0

        @full_precision  # the whole replay: no TensorFloat-32 physics on GPUs
        def one(theta, mm, delay, dz, sat, fric, eps, qpos0, qvel0, act0, warm, uwin):
            # U(t) = integral of the zero-order-hold command from t_0 = -L dt
            U = jnp.concatenate([jnp.zeros((1, nu)), jnp.cumsum(uwin * dtf, axis=0)], axis=0)

            def interp(t):  # t [nu]
                return jax.vmap(lambda ti, Ua: jnp.interp(ti, tk, Ua), in_axes=(0, 1))(t, U)

            d = mjx.make_data(mm).replace(qpos=qpos0, qvel=qvel0, act=act0)

            def substep(d, tau, advance=step):
                lo = tau - delay
                u = (interp(lo + h) - interp(lo)) / h
                u = jnp.sign(u) * jnp.maximum(jnp.abs(u) - dz, 0.0)
                if has_sat:
                    u = jnp.clip(u, -sat, sat)
                if _FRICTION == "tanh":
                    frc = -fric * jnp.tanh(d.qvel / eps)
                else:
                    # time-stepping dry friction (stick-slip): the force that would stop
                    # the dof within the step, clipped to +-F; the friction-free
                    # acceleration is the last step's minus its friction
                    a0 = d.qacc - d.qfrc_applied / mdiag
                    vfree = d.qvel + h * a0
                    # sign * min(|.|, F): d/dF = -sign(vfree) while sliding, also at F = 0
                    stop = mdiag * vfree / h
                    frc = -jnp.sign(stop) * jnp.minimum(jnp.abs(stop), fric)
                d = d.replace(ctrl=u, qfrc_applied=frc)
                return advance(mm, d), None

            def sample(d, k):
                taus = k * dtf + jnp.arange(n_sub) * h
                d, _ = jax.lax.scan(substep, d, taus)
                return d, (d.qpos, d.qvel)

            if has_act:
                # act0 is the nominal activation ``warm`` samples before the start: run the
                # activation alone (the physics restarted from the start state each step)
                # through THIS candidate's command path up to the start, so that a delay or a
                # dead zone also shapes the activation the segment starts with. A whole
                # mjx.step per timestep, so that MJX's own integrator (Euler, RK4, filterexact,
                # actrange clamping) advances it: L n_sub more steps a segment, for models
                # with activations only. Plain mjx.step even where ``step`` adds the
                # equality constraints' velocity-product term: only the activation is kept,
                # and it does not depend on constraint forces
                def activate(act, tau):
                    d1, _ = substep(d.replace(act=act), tau, advance=mjx.step)
                    return jnp.where(tau >= -warm * dtf - 0.5 * h, d1.act, act), None

                taus = (jnp.arange(L * n_sub) - L * n_sub) * h
                act, _ = jax.lax.scan(activate, act0, taus)
                d = d.replace(act=act)

            _, (qp, qv) = jax.lax.scan(sample, d, jnp.arange(H))
            return qp, qv

        def predict(theta, seg):
            mm = edit(theta)
            delay, dz, sat, fric = ctrl_params(theta)
            qp, qv = jax.vmap(one, in_axes=(None,) * 7 + (0,) * 5)(
                theta, mm, delay, dz, sat, fric, seg["eps"], seg["qpos0"], seg["qvel0"],
                seg["act0"], seg["warm"], seg["uwin"])
            dq = diff(qp, seg["qpos_tgt"])
            r = jnp.concatenate([dq, qv - seg["qvel_tgt"]], axis=-1) * seg["w"]
            r = r * seg["mask"][:, None, None]
            r = jnp.where(jnp.isfinite(r), r, 1e3)  # a diverging replay is masked, not inserted
            return qp, qv, r

        def jvp(theta, tangent, seg):
            (qp, qv, r), (_, _, dr) = jax.jvp(lambda th: predict(th, seg), (theta,), (tangent,))
            return qp, qv, r, dr

        self.P = P
        # one compiled program serves both the replay and its derivative (compiling a
        # second, forward-only program costs more on a CPU than the JVP's extra work)
        self._jvp = jax.jit(jvp)

    def _dtype(self):
        return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32

    def _call(self, theta, tangent, seg):
        with unbatched_cpu_linalg():  # lowers at the first call (module doc)
            return self._jvp(jnp.asarray(theta, self._dtype()), jnp.asarray(tangent, self._dtype()), seg)

    def predict(self, theta, seg):
        """(qpos [S,H,nq], qvel [S,H,nv], r [S,H,2nv]) of the replay at ``theta``."""
        qp, qv, r, _ = self._call(theta, np.zeros(np.shape(theta)), seg)
        return qp, qv, r

    def jvp(self, theta, tangent, seg):
        """(r, dr) : the residual and its derivative along ``tangent [P]``."""
        qp, qv, r, dr = self._call(theta, tangent, seg)
        return r, dr


def model_key(m: mujoco.MjModel) -> str:
    """A hash of the whole compiled model (its MJB bytes), for caching simulators: two
    models that differ in any field, an actuator's dynamics included, get two."""
    buf = np.empty(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    return hashlib.sha1(buf.tobytes()).hexdigest()


_CACHE: dict = {}


def get_simulator(m, lib, cfg, dt) -> Simulator:
    """A cached :class:`Simulator` (compiled code is reused for the same model and config;
    the data-dependent settings are traced inputs)."""
    key = (model_key(m), cfg, float(dt), tuple(c.key for c in lib.candidates))
    sim = _CACHE.get(key)
    if sim is None:
        sim = Simulator(m, lib, cfg, dt)
        _CACHE[key] = sim
    return sim
