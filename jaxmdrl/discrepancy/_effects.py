"""The effect library: each candidate effect is a parameterised edit of a MuJoCo model.

A :class:`Library` lists, for one model, every (effect, target) pair that applies to it
(the *candidates*), each with one scalar parameter. All parameters live in one vector
``theta [P]`` whose nominal value ``theta0`` reproduces the unedited model exactly, so
that one jitted simulate-and-loss function serves every candidate and every
combination of candidates (``theta`` is a traced input; nothing recompiles).

Effects, their parameter (as it stands in the corrected model, SI units) and how they
enter the simulation (MJX field edit or control/force transform):

=====================  =====================  ==========================================
name                   target / unit          edit
=====================  =====================  ==========================================
viscous_damping        joint: N s/m, N m s    ``dof_damping[dof] = value``
coulomb_friction       joint: N, N m          added force ``-value * tanh(qvel / eps)`` in
                                              MJX (smooth dry friction); the corrected
                                              MJCF gets ``frictionloss = value``
armature               joint: kg, kg m^2      ``dof_armature[dof] = value``
body_mass              body: kg               ``body_mass = value``; the body's inertia is
                                              scaled by the same factor (CoM kept)
actuator_gain          actuator: factor       gain and bias parameters times ``value``
                                              (the actuator force scales; 1 = nominal)
actuator_bias          actuator: ctrl units   force offset ``gain * value`` (affine bias),
                                              i.e. the actuator acts as if ``ctrl + value``
control_delay          actuator: s            the actuator sees ``ctrl(t - value)``
actuator_deadzone      actuator: ctrl units   ``ctrl -> sign(ctrl) max(|ctrl| - value, 0)``
actuator_saturation    actuator: ctrl units   ``ctrl -> clip(ctrl, -value, value)``
gravity_offset         joint (hinge): rad     the joint's zero is off by ``value`` (MJCF
                                              joint ``ref``, MJX ``qpos0``): gravity acts
                                              as at ``q - value``
=====================  =====================  ==========================================

The residual signature of each (Part B.6 of the reference report) is what the
localisation step tests; the fit itself is by gradient through MJX.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np

from jaxmdrl.utils import UsageError, check

EFFECT_NAMES = (
    "viscous_damping",
    "coulomb_friction",
    "armature",
    "body_mass",
    "actuator_gain",
    "actuator_bias",
    "control_delay",
    "actuator_deadzone",
    "actuator_saturation",
    "gravity_offset",
)

# Which kind of target each effect takes.
TARGET_KIND = {
    "viscous_damping": "joint",
    "coulomb_friction": "joint",
    "armature": "joint",
    "body_mass": "body",
    "actuator_gain": "actuator",
    "actuator_bias": "actuator",
    "control_delay": "actuator",
    "actuator_deadzone": "actuator",
    "actuator_saturation": "actuator",
    "gravity_offset": "joint",
}

# The regressor that identifies each effect (used by the localisation and the plots).
REGRESSOR = {
    "viscous_damping": "qvel",
    "coulomb_friction": "sign(qvel)",
    "armature": "qacc",
    "body_mass": "qacc",
    "actuator_gain": "ctrl",
    "actuator_bias": "const",
    "control_delay": "dctrl/dt",
    "actuator_deadzone": "ctrl",
    "actuator_saturation": "ctrl",
    "gravity_offset": "cos(q)",
}

# Confounded pairs (reference report B.6) and the excitation that separates them.
SEPARATING_EXCITATION = {
    frozenset(("coulomb_friction", "viscous_damping")):
        "velocity reversals and a wide range of speeds (slow and fast sweeps)",
    frozenset(("actuator_gain", "body_mass")):
        "phases dominated by gravity or springs (free swings with zero command), or torque sensing",
    frozenset(("actuator_gain", "armature")):
        "unactuated phases (free motion with zero command) where inertia still acts",
    frozenset(("armature", "body_mass")):
        "accelerations of the other joints and gravity-loaded holds (mass also enters gravity)",
    frozenset(("actuator_deadzone", "coulomb_friction")):
        "small commands while the joint moves fast and large commands at rest (deadzone follows ctrl, friction follows qvel)",
    frozenset(("actuator_deadzone", "actuator_gain")):
        "commands spread from near zero to large magnitudes",
    frozenset(("actuator_saturation", "actuator_gain")):
        "commands spread from small to large magnitudes (saturation only bites at large ones)",
    frozenset(("control_delay", "armature")):
        "steps and chirps of the command (a delay shifts phase linearly with frequency)",
    frozenset(("control_delay", "viscous_damping")):
        "steps and chirps of the command (a delay shifts phase linearly with frequency)",
    frozenset(("actuator_bias", "gravity_offset")):
        "holds at several configurations (a zero offset varies with cos q, a bias does not)",
    frozenset(("gravity_offset", "body_mass")):
        "holds on both sides of the hanging configuration",
}


def separating_excitation(a: str, b: str) -> str:
    return SEPARATING_EXCITATION.get(
        frozenset((a, b)),
        "excitation that moves the two regressors independently (vary speed, command and configuration independently)")


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One (effect, target) pair with its scalar parameter ``theta[index]``.

    ``nominal``: the value that leaves the model unchanged; ``lower``/``upper``: bounds;
    ``scale``: a typical magnitude (for conditioning and probes); ``probe``: the value at
    which the screening linearises (effects whose gradient vanishes at nominal, such as
    a saturation above every command, are probed inside their active range).
    """

    name: str
    target: str
    index: int
    nominal: float
    lower: float
    upper: float
    scale: float
    probe: float
    unit: str
    dof: int = -1        # the dof it acts on (joints; actuators: the driven dof or -1)
    obj: int = -1        # MuJoCo id of the joint / body / actuator

    @property
    def key(self) -> str:
        return f"{self.name}:{self.target}"


def _name(m: mujoco.MjModel, objtype, i: int, prefix: str) -> str:
    """The object's name, or for an unnamed one ``PREFIX<id>`` (``actuator0``), made unique
    if the model already has an object of that name."""
    n = mujoco.mj_id2name(m, objtype, i)
    if n:
        return n
    n = f"{prefix}{i}"
    return n if mujoco.mj_name2id(m, objtype, n) < 0 else f"{n}_unnamed"


def actuator_names(m: mujoco.MjModel) -> list[str]:
    """One name per actuator, as the library's ``actuator:<name>`` targets spell them."""
    return [_name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a, "actuator") for a in range(m.nu)]


def dof_names(m: mujoco.MjModel) -> list[str]:
    """One name per dof: the joint's name, with a suffix for multi-dof joints."""
    names = []
    for j in range(m.njnt):
        jn = _name(m, mujoco.mjtObj.mjOBJ_JOINT, j, "joint")
        t = m.jnt_type[j]
        if t == mujoco.mjtJoint.mjJNT_FREE:
            names += [f"{jn}:{s}" for s in ("x", "y", "z", "rx", "ry", "rz")]
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            names += [f"{jn}:{s}" for s in ("rx", "ry", "rz")]
        else:
            names.append(jn)
    return names


def _joint_unit(m, j, kind):
    slide = int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_SLIDE)
    return {"viscous_damping": "N s/m" if slide else "N m s/rad",
            "coulomb_friction": "N" if slide else "N m",
            "armature": "kg" if slide else "kg m^2",
            "gravity_offset": "rad"}[kind]


@dataclasses.dataclass(frozen=True)
class Library:
    """All candidate effects of one model. ``theta0 [P]`` is the nominal parameter vector."""

    candidates: tuple[Candidate, ...]
    theta0: np.ndarray

    def by_key(self, key: str) -> Candidate:
        for c in self.candidates:
            if c.key == key:
                return c
        raise UsageError(f"unknown effect {key!r}; candidates of this model: "
                         f"{[c.key for c in self.candidates][:12]}...")

    def find(self, name: str, target: str) -> Candidate:
        check(name in EFFECT_NAMES, f"unknown effect name {name!r}; choose one of {list(EFFECT_NAMES)}")
        targets = [c.target for c in self.candidates if c.name == name]
        check(bool(targets), f"effect {name!r} applies to nothing in this model")
        check(target in targets, f"{name}:{target}: unknown target {target!r}; this model's "
                                 f"targets for {name}: {', '.join(targets)}")
        return self.by_key(f"{name}:{target}")

    def __len__(self) -> int:
        return len(self.candidates)


def build_library(m: mujoco.MjModel, ctrl_abs_max: np.ndarray | None = None,
                  qvel_rms: np.ndarray | None = None) -> Library:
    """Every candidate effect that applies to ``m``.

    Joint effects go on 1-dof joints (hinge, slide); ``gravity_offset`` on hinges whose
    subtree has mass; control-side effects (``actuator_deadzone``, ``actuator_saturation``)
    on actuators without a state-dependent bias (force/torque motors).
    ``ctrl_abs_max [nu]`` (the largest measured command) sets the saturation's nominal
    value and probe; ``qvel_rms [nv]`` sets the scale of friction.
    """
    cands: list[Candidate] = []
    theta0: list[float] = []
    nu = m.nu
    if ctrl_abs_max is None:
        ctrl_abs_max = np.ones(nu)
    ctrl_abs_max = np.maximum(np.asarray(ctrl_abs_max, float), 1e-6)

    def add(name, target, nominal, lower, upper, scale, probe, unit, dof=-1, obj=-1):
        cands.append(Candidate(name, target, len(cands), float(nominal), float(lower), float(upper),
                               float(scale), float(probe), unit, dof, obj))
        theta0.append(float(nominal))

    body_dofmass = np.zeros(m.nv)
    mujoco_data = mujoco.MjData(m)
    mujoco.mj_forward(m, mujoco_data)
    dense = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, mujoco_data, dense)
    body_dofmass[:] = np.diag(dense)

    for j in range(m.njnt):
        t = int(m.jnt_type[j])
        if t not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            continue
        dof = int(m.jnt_dofadr[j])
        jn = _name(m, mujoco.mjtObj.mjOBJ_JOINT, j, "joint")
        tgt = f"joint:{jn}"
        inertia = max(float(body_dofmass[dof]), 1e-6)
        # damping scale: the value that gives a time constant of ~1 s
        add("viscous_damping", tgt, m.dof_damping[dof], 0.0, np.inf,
            max(inertia, float(m.dof_damping[dof])), m.dof_damping[dof],
            _joint_unit(m, j, "viscous_damping"), dof, j)
        add("coulomb_friction", tgt, 0.0, 0.0, np.inf, inertia * 1.0, 0.0,
            _joint_unit(m, j, "coulomb_friction"), dof, j)
        add("armature", tgt, m.dof_armature[dof], 0.0, np.inf, inertia,
            m.dof_armature[dof], _joint_unit(m, j, "armature"), dof, j)
        if t == int(mujoco.mjtJoint.mjJNT_HINGE):
            b = int(m.jnt_bodyid[j])
            if m.body_subtreemass[b] > 0 and np.linalg.norm(m.opt.gravity) > 0:
                add("gravity_offset", tgt, 0.0, -np.pi, np.pi, 0.1, 0.0, "rad", dof, j)
    for b in range(1, m.nbody):
        if m.body_mass[b] <= 0:
            continue
        bn = _name(m, mujoco.mjtObj.mjOBJ_BODY, b, "body")
        mass = float(m.body_mass[b])
        add("body_mass", f"body:{bn}", mass, 1e-3 * mass, np.inf, mass, mass, "kg", -1, b)
    for a in range(nu):
        an = _name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a, "actuator")
        tgt = f"actuator:{an}"
        dof = -1
        if int(m.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT):
            dof = int(m.jnt_dofadr[m.actuator_trnid[a, 0]])
        umax = float(ctrl_abs_max[a])
        h = float(m.opt.timestep)
        add("actuator_gain", tgt, 1.0, 0.01, 100.0, 1.0, 1.0, "factor", dof, a)
        add("actuator_bias", tgt, 0.0, -np.inf, np.inf, umax, 0.0, "ctrl units", dof, a)
        add("control_delay", tgt, 0.0, 0.0, np.inf, 5 * h, 0.5 * h, "s", dof, a)
        motor = int(m.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)
        if motor:
            add("actuator_deadzone", tgt, 0.0, 0.0, umax, umax, 0.05 * umax, "ctrl units", dof, a)
            add("actuator_saturation", tgt, 1.5 * umax, 1e-3 * umax, np.inf, umax, 0.8 * umax,
                "ctrl units", dof, a)
    return Library(tuple(cands), np.asarray(theta0, float))


# ---------------------------------------------------------------------------------
# Edits of an MjSpec (native MuJoCo): used to synthesise data with a hidden effect and to
# write the corrected MJCF. The MJX edits in _sim.py mirror these one for one.
# ---------------------------------------------------------------------------------

_SPEC_KIND = {"joint": ("joints", mujoco.mjtObj.mjOBJ_JOINT),
              "body": ("bodies", mujoco.mjtObj.mjOBJ_BODY),
              "actuator": ("actuators", mujoco.mjtObj.mjOBJ_ACTUATOR)}


def _spec_element(spec: mujoco.MjSpec, m: mujoco.MjModel, kind: str, name: str, oid: int):
    """The element of ``spec`` behind the library target ``kind:name`` (model id ``oid``): by
    its name, or, for an unnamed one (``actuator0``), by its compiled id."""
    attr, objtype = _SPEC_KIND[kind]
    elements = list(getattr(spec, attr))
    if mujoco.mj_id2name(m, objtype, oid):
        for e in elements:
            if e.name == name:
                return e
    else:
        if any(e.id < 0 for e in elements):   # ids are assigned by a compilation
            spec.compile()
        for e in elements:
            if e.id == oid and not e.name:
                return e
    raise UsageError(f"no {kind} {name!r} in the model; {kind}s: "
                     f"{[_name(m, objtype, i, kind) for i in range(len(elements))][:20]}")


@dataclasses.dataclass
class ControlEdits:
    """Control-side effects that MJCF cannot express (or that the synthesiser applies by
    hand): per actuator ``delay`` (s), ``deadzone`` (ctrl units)."""

    delay: np.ndarray
    deadzone: np.ndarray


def check_effects(m: mujoco.MjModel, effects: Sequence[tuple[str, str, float]]) -> list[Candidate]:
    """One line for an effect (name, target, value) that does not apply to ``m`` or whose
    value lies below the library's bound (a negative mass, delay, damping, ...); else the
    library candidate of each effect."""
    lib = build_library(m)
    found = []
    for name, target, value in effects:
        c = lib.find(name, target)
        check(float(value) >= c.lower,
              f"{name}:{target}={float(value):g}: the value must be >= {c.lower:g} {c.unit}")
        found.append(c)
    return found


def apply_to_spec(spec: mujoco.MjSpec, m: mujoco.MjModel,
                  effects: Sequence[tuple[str, str, float]],
                  native_delay: bool = False) -> ControlEdits:
    """Apply ``effects`` (name, target, value) to ``spec`` in place (``m`` is the compiled
    unedited model, for derived inertias). Returns the control-side edits that are not
    written into the spec (deadzone always; delay unless ``native_delay``, in which case the
    actuator gets MuJoCo's own ``delay``/``nsample``)."""
    delay = np.zeros(m.nu)
    deadzone = np.zeros(m.nu)
    # check_effects has checked each name and target against the library (so the target's
    # kind is the effect's) and gives the model id behind it
    for (name, target, value), c in zip(effects, check_effects(m, effects)):
        kind, _, obj = target.partition(":")
        value = float(value)
        oid = c.obj
        element = _spec_element(spec, m, kind, obj, oid)
        if kind == "joint":
            j = element
            if name == "viscous_damping":
                if np.ndim(j.damping):
                    dmp = np.array(j.damping, float)
                    dmp[0] = value
                    j.damping = dmp
                else:
                    j.damping = value
            elif name == "coulomb_friction":
                j.frictionloss = value
            elif name == "armature":
                j.armature = value
            elif name == "gravity_offset":
                j.ref = float(j.ref) + value
        elif kind == "body":
            b, bid = element, oid
            factor = value / float(m.body_mass[bid])
            b.explicitinertial = True
            b.mass = value
            b.ipos = np.array(m.body_ipos[bid])
            b.iquat = np.array(m.body_iquat[bid])
            b.inertia = np.array(m.body_inertia[bid]) * factor
            b.fullinertia = np.full(6, np.nan)
            for g in b.geoms:  # geoms no longer carry the body's mass
                g.mass = 0.0
                g.density = 0.0
        else:
            a, aid = element, oid
            if name == "actuator_gain":
                gp = np.array(a.gainprm)
                gp[0] *= value
                a.gainprm = gp
                bp = np.array(a.biasprm)
                bp[:3] *= value
                a.biasprm = bp
            elif name == "actuator_bias":
                bp = np.array(a.biasprm)
                if a.biastype == mujoco.mjtBias.mjBIAS_NONE:
                    a.biastype = mujoco.mjtBias.mjBIAS_AFFINE
                    bp[:] = 0.0
                bp[0] += float(np.array(a.gainprm)[0]) * value
                a.biasprm = bp
            elif name == "actuator_saturation":
                lo, hi = np.array(a.ctrlrange, float)
                if not m.actuator_ctrllimited[aid]:
                    lo, hi = -np.inf, np.inf
                a.ctrlrange = np.array([max(lo, -value), min(hi, value)])
                a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            elif name == "control_delay":
                if native_delay:
                    a.delay = value
                    a.nsample = int(np.ceil(value / m.opt.timestep)) + 2
                else:
                    delay[aid] = value
            elif name == "actuator_deadzone":
                deadzone[aid] = value
    return ControlEdits(delay=delay, deadzone=deadzone)


def parse_effect(text: str) -> tuple[str, str, float]:
    """Parse ``EFFECT:TARGET=VALUE`` (e.g. ``coulomb_friction:joint:slider=0.8``)."""
    check("=" in text and ":" in text,
          f"--synthesize takes EFFECT:TARGET=VALUE (e.g. coulomb_friction:joint:slider=0.8), got {text!r}")
    left, _, val = text.rpartition("=")
    name, _, target = left.partition(":")
    check(name in EFFECT_NAMES, f"unknown effect {name!r} in {text!r}; choose one of {list(EFFECT_NAMES)}")
    try:
        value = float(val)
    except ValueError:
        raise UsageError(f"the value in {text!r} is not a number") from None
    check(np.isfinite(value), f"the value in {text!r} must be finite")
    return name, target, value
