"""An MJX step that makes the same equality-constraint physics as the installed MuJoCo.

The data a replay is compared with come from a real robot or from MuJoCo C, not from MJX.
MuJoCo 4.0's C engine gives the reference acceleration of connect and weld constraints
the velocity-product term of the constraint's second derivative, ``-dJ/dt qvel``, so that
a closed chain (a four-bar linkage, a parallel leg) stays closed at speed; MJX 3.17's
``mjx.step`` leaves it out. On a four-bar linkage moving at 20-40 rad/s the two engines
then differ by up to 2.4 rad/s (median 0.08) after one 4 ms sample from the same state, so
a replay through plain MJX shows a "discrepancy" that neither the robot nor the model has.

:func:`step_fn` returns ``mjx.step`` for every model without connect or weld constraints
(and where the installed MuJoCo does not add the term, :func:`c_adds_velocity_product`),
and otherwise MJX's own forward pipeline with that term added to the constraint rows
before the solve. The term is the derivative of ``J(q(t)) qvel`` along ``qvel`` at fixed
``qvel``, taken by ``jax.jvp`` through MJX's kinematics and its own constraint rows, so it
follows whatever Jacobian MJX builds (sites or bodies, weld torque scale). MuJoCo C adds
no such term to joint or tendon equality constraints, and neither does this step.

It calls MJX's pipeline stages (``mujoco.mjx._src``), which are not public API; the
stages are those of the MJX version this package pins (``pyproject.toml``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxmdrl.utils import UsageError, quiet_import_mjx

_PROBE = """<mujoco><option timestep="0.002"/>
<worldbody><body><joint type="hinge" axis="0 1 0"/><geom type="capsule" size="0.02" fromto="0 0 0 0.3 0 0"/>
<site name="a" pos="0.3 0 0"/></body>
<body pos="0.3 0 0.3"><joint type="hinge" axis="0 1 0"/><geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.3"/>
<site name="b" pos="0 0 -0.3"/></body></worldbody>
<equality><connect site1="a" site2="b"/></equality></mujoco>"""


@functools.cache
def c_adds_velocity_product() -> bool:
    """Whether the installed MuJoCo C puts ``-dJ/dt qvel`` into the reference acceleration
    of connect constraints: probed on two hinged links joined by one, turning fast, by
    comparing ``efc_aref`` with the spring-damper formula ``-B J qvel - K imp pos``."""
    m = mujoco.MjModel.from_xml_string(_PROBE)
    d = mujoco.MjData(m)
    d.qvel[:] = (8.0, -5.0)
    mujoco.mj_forward(m, d)
    k, b, imp = d.efc_KBIP[:3, 0], d.efc_KBIP[:3, 1], d.efc_KBIP[:3, 2]
    spring_damper = -b * d.efc_vel[:3] - k * imp * d.efc_pos[:3]
    return bool(np.max(np.abs(d.efc_aref[:3] - spring_damper)) > 1e-6)


def _velocity_product_rows(m: mujoco.MjModel) -> int:
    """Constraint rows MJX builds for connect (3 each) and weld (6 each) constraints (the
    first rows of its ``efc``), or 0 where equality constraints are disabled."""
    off = int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT) | int(mujoco.mjtDisableBit.mjDSBL_EQUALITY)
    if m.opt.disableflags & off:
        return 0
    eq = np.asarray(m.eq_type)
    return int(3 * np.sum(eq == int(mujoco.mjtEq.mjEQ_CONNECT))
               + 6 * np.sum(eq == int(mujoco.mjtEq.mjEQ_WELD)))


def step_fn(m: mujoco.MjModel):
    """``step(mx, d) -> d`` for MJX models built from ``m`` (or from edits of it that keep its
    structure): ``mjx.step`` unless ``m`` has connect or weld constraints and the installed
    MuJoCo adds their velocity-product term; then the same step with that term."""
    mjx = quiet_import_mjx()
    rows = _velocity_product_rows(m)
    if rows == 0 or not c_adds_velocity_product():
        return mjx.step
    integrator = mujoco.mjtIntegrator(int(m.opt.integrator))
    if integrator not in (mujoco.mjtIntegrator.mjINT_EULER, mujoco.mjtIntegrator.mjINT_IMPLICITFAST):
        raise UsageError(
            f"this model has connect/weld constraints and the {integrator.name[6:]} integrator: "
            "the replay adds MuJoCo's velocity-product term to those constraints only with the "
            "Euler or implicitfast integrator; set <option integrator=\"Euler\"/> or "
            "\"implicitfast\"")
    from mujoco.mjx._src import constraint, forward, sensor, smooth, solver

    def velocity_product(mx, d):
        def jv(t):  # J(q(t)) qvel along q(t) = q + t qvel (on the joints' manifold)
            q = forward._integrate_pos(mx.jnt_type, d.qpos, d.qvel, t)
            dq = smooth.com_pos(mx, smooth.kinematics(mx, d.replace(qpos=q)))
            parts = [e.J for e in (constraint._efc_equality_connect(mx, dq),
                                   constraint._efc_equality_weld(mx, dq)) if e is not None]
            return jnp.concatenate(parts) @ d.qvel

        t0 = jnp.zeros((), d.qpos.dtype)
        return jax.jvp(jv, (t0,), (jnp.ones_like(t0),))[1]

    def forward_c(mx, d):  # mjx.forward, with the term added before the solve
        d = forward.fwd_position(mx, d)
        aref = d._impl.efc_aref
        d = d.tree_replace({"_impl.efc_aref": aref.at[:rows].add(-velocity_product(mx, d))})
        d = sensor.sensor_pos(mx, d)
        d = forward.fwd_velocity(mx, d)
        d = sensor.sensor_vel(mx, d)
        d = forward.fwd_actuation(mx, d)
        d = forward.fwd_acceleration(mx, d)
        d = solver.solve(mx, d)
        return sensor.sensor_acc(mx, d)

    advance = forward.euler if integrator == mujoco.mjtIntegrator.mjINT_EULER else forward.implicit

    def step(mx, d):
        return advance(mx, forward_c(mx, d))

    return step
