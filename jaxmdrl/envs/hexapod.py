"""The pexod hexapod, the IT&E open-loop gait controller, damages, and batched evaluation.

Model: ``assets/hexapod.xml`` (6 legs x 3 hinges, 2.495 kg, position servos, explicit
foot-floor contact pairs; its header comment lists every number and its source).

Controller (Cully et al. 2015, IT&E; resibots ``hexapod_controller_simple``): a genotype of
36 numbers in [0, 1], per leg ``i`` the triples ``g[6i:6i+3]`` and ``g[6i+3:6i+6]`` =
(amplitude, phase, duty cycle) of two periodic signals sampled at 100 points per 1-s period:
a square wave equal to +amplitude for the first ``floor(100 duty)`` samples and -amplitude
after, smoothed by a circular Gaussian kernel (half-width 10 samples, sigma 3 samples, as in
the original's integer arithmetic), then shifted left by ``floor(100 phase)`` samples. The
joint targets at time ``t`` use sample ``floor(100 t) mod 100``: hip = (pi/8) s1,
knee = (pi/4) s2, ankle = -(pi/4) s2 (the third joint mirrors the second, so the tibia stays
vertical while the leg lifts).

Outcome of one episode (:class:`HexapodOutcome`), from the torso pose after the last step and
the foot positions after every step:

- ``duty`` [6]: duty factor, the fraction of steps in which foot ``i`` touches the ground
  (its sphere's lowest point below ``contact_height`` m; the IT&E descriptor; 0 for a removed
  leg).
- ``xy`` [2]: final torso x-y displacement [m] from the start (the RTE descriptor).
- ``forward`` : final x displacement [m] (IT&E fitness: forward distance; the robot faces +x).
- ``yaw``: final heading [rad]; ``arc``: the RTE fitness, -|wrap(yaw - 2 atan2(y, x))|, minus
  the angle between the final heading and the tangent at the end of the circular arc that
  leaves the origin along +x and passes through the final position (Chatzilygeroudis et al.
  2018, hexa_position); 0 is best.
- ``valid``: the simulation stayed finite and the torso never flipped (its z axis kept a
  positive vertical component, i.e. tilt < ``max_tilt``). Callers never insert invalid ones.
- ``clearance``: the lowest height [m] of the torso box's corners over the episode; the
  original simulator scores 0 for an episode whose torso touches the floor (clearance <= 0),
  a rule that never fires on the shipped map's intact gaits (all keep >= 4.1 cm).

Damages (:class:`Damage`) are array-valued model edits, so a batch of damages is a batch of
arrays and vmaps: leg removed (its link masses and inertias scaled by 1e-4, its servos
zeroed, its foot-floor contact disabled through a negative pair margin), tibia shortened
(foot moved up the tibia), joint locked (servo target clamped to 0 through its control range
and the joint's limits closed to [0, 0]), joint weak (servo gains kp, kv scaled).

Public entry point: :func:`evaluate` ``(genotypes [B, 36], damage, backend, episode_s, task)
-> (fitness [B], descriptors [B, D], valid [B])``; :func:`evaluate_outcome` gives every
quantity; :func:`evaluate_fn` is the traceable version for use inside ``jit`` / ``vmap`` (MJX,
or native MuJoCo through a host callback); :func:`brax_env` is the robot as a brax ``Env``.
"""

from __future__ import annotations

import copy
import functools
import math
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxmdrl.envs import backends as _backends
from jaxmdrl.utils import check, dataclass, full_precision, static_field

XML_PATH = os.path.join(os.path.dirname(__file__), "assets", "hexapod.xml")
N_LEGS = 6
GENOTYPE_DIM = 36
ARRAY_DIM = 100          # samples per control period
PERIOD_S = 1.0           # control period [s]
FOOT_RADIUS = 0.025      # [m]
TIBIA_LENGTH = 0.14      # knee to sole [m]
STAND_HEIGHT = 0.1425    # initial torso height [m]: soles 2.5 mm above the floor
LEG_NAMES = ("back-left", "middle-left", "front-left", "front-right", "middle-right",
             "back-right")
TASKS = ("duty", "xy")
# Suggested descriptor bounds: duty factors in [0, 1]^6; RTE's x-y repertoire normalises the
# final position from [-2, 2] m (Chatzilygeroudis et al. 2018); this robot covers well under
# 1.5 m in 3 s, so [-1.5, 1.5] m keeps the map's cells reachable.
DUTY_BOUNDS = (0.0, 1.0)
XY_BOUNDS = (-1.5, 1.5)


@functools.lru_cache(maxsize=1)
def load_model() -> mujoco.MjModel:
    """The intact hexapod ``MjModel`` (cached; treat it as read-only)."""
    return mujoco.MjModel.from_xml_path(XML_PATH)


@dataclass
class HexapodConfig:
    """Static evaluation settings (changing any recompiles).

    Attributes:
      episode_s: episode length [s] (IT&E: 5 s; RTE actions: 3 s).
      contact_height: a foot touches the ground when its lowest point is below this [m].
      max_tilt: an episode is invalid once the torso tilts beyond this [rad] (pi/2: flipped).
      solver_iterations, ls_iterations: override the XML's Newton solver and line-search
        iteration counts (None: the XML's 4 and 6, the stable, backend-consistent choice).
      torso_contact: keep the torso-floor contact pair (False only for speed studies).
      torso_condim: contact dimensionality of the torso-floor pair (None: the XML's 3;
        1 = frictionless belly, a speed study).
      unroll: MJX physics steps per scan iteration (for speed; see ``RolloutSpec``).
    """

    episode_s: float = static_field(default=5.0)
    contact_height: float = static_field(default=0.004)
    max_tilt: float = static_field(default=math.pi / 2)
    solver_iterations: int | None = static_field(default=None)
    ls_iterations: int | None = static_field(default=None)
    torso_contact: bool = static_field(default=True)
    torso_condim: int | None = static_field(default=None)
    unroll: int = static_field(default=1)

    @property
    def nstep(self) -> int:
        return int(round(self.episode_s / float(load_model().opt.timestep)))


# The GPU preset for maps at scale: Newton 3 iterations / 4 line-search steps, a
# frictionless torso-floor contact (condim 1), 4 steps per scan iteration. Measured with
# the full-precision physics: 10,050 five-second evaluations/s on one H100 at B = 65,536
# (9,898 at 32,768) against 7,186 for the XML's settings, 11,300 against 8,301 on one H200
# (bench/results/h100-2026-12-22/, h200-2026-12-22/). On 600
# gaits of the shipped map (native MuJoCo) all stay valid and the 5-s distance moves by a
# median 1.8 cm for the 300 best (corr 0.83; a 1 % tibia change moves them 0.7 cm) and
# 1.1 cm for 300 others (corr 0.98). MJX and MuJoCo C agree less with the unconverged
# solver (8 random gaits: 5 within 1 cm, all within 2.8 cm; 7 of 8 within 1 cm at the XML's
# settings). A map built with it is a map of that physics: adapt with the same preset.
# Fewer iterations do not hold: with 2, 5-9 % of those gaits diverge and the rest move by
# 8-13 cm; with 1 (brax's ant's setting) all 600 diverge, in MJX and MuJoCo C alike
# (bench/ite_studies.py solver, 2026-12-24). Closed loop the two simulators part further:
# a PPO policy trained on this preset went 4.5 m in 15 s in MJX and 17.9 m in MuJoCo C
# with the same settings (bench/brax_ppo.py --physics fast, one H200).
FAST_PHYSICS = {"solver_iterations": 3, "ls_iterations": 4, "torso_condim": 1, "unroll": 4}
PHYSICS = ("default", "fast")


def physics_config(physics: str = "default", **kwargs) -> HexapodConfig:
    """``HexapodConfig`` of a named physics preset (``"default"``: the XML; ``"fast"``:
    :data:`FAST_PHYSICS`), with other fields from ``kwargs``."""
    check(physics in PHYSICS, f"unknown physics {physics!r}; use one of {PHYSICS}")
    return HexapodConfig(**{**(FAST_PHYSICS if physics == "fast" else {}), **kwargs})


@functools.lru_cache(maxsize=8)
def config_model(config: HexapodConfig) -> mujoco.MjModel:
    """The intact ``MjModel`` with the config's physics options applied (cached)."""
    if config.torso_contact:
        m = copy.copy(load_model())
    else:
        spec = mujoco.MjSpec.from_file(XML_PATH)
        spec.delete([p for p in spec.pairs if p.name == "torso"][0])
        m = spec.compile()
    if config.torso_condim is not None and config.torso_contact:
        pair = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_PAIR, "torso")
        m.pair_dim[pair] = int(config.torso_condim)
    if config.solver_iterations is not None:
        m.opt.iterations = int(config.solver_iterations)
    if config.ls_iterations is not None:
        m.opt.ls_iterations = int(config.ls_iterations)
    return m


# ----------------------------------------------------------------------------------------------
# controller


def _smoothing_kernel() -> np.ndarray:
    half = ARRAY_DIM // 10                 # 10 samples
    sigma = float(half // 3)               # the original's integer division: 3
    i = np.arange(-half, half + 1)
    k = np.exp(-(i * i) / (2.0 * sigma * sigma))
    return k / k.sum()


def _circulant() -> np.ndarray:
    """[100, 100] matrix C with (C @ square)[j] = circular smoothing at sample j."""
    k = _smoothing_kernel()
    half = (k.size - 1) // 2
    C = np.zeros((ARRAY_DIM, ARRAY_DIM))
    for j in range(ARRAY_DIM):
        for o in range(-half, half + 1):
            C[j, (j + o) % ARRAY_DIM] += k[o + half]
    return C


_SMOOTH = _circulant()


@full_precision  # the smoothing product, exact to float32 on GPUs too
def signals(genotype: jax.Array) -> jax.Array:
    """The 12 smoothed periodic signals of one genotype [36] -> [6 legs, 2 signals, 100]."""
    g = jnp.reshape(genotype, (N_LEGS, 2, 3))
    amp, phase, duty = g[..., 0], g[..., 1], g[..., 2]
    j = jnp.arange(ARRAY_DIM)
    up = jnp.floor(ARRAY_DIM * duty + 1e-9)[..., None]  # int(100 duty); the guard absorbs
    square = jnp.where(j < up, 1.0, -1.0) * amp[..., None]    # float32 rounding of k/100
    smooth = square @ jnp.asarray(_SMOOTH.T, square.dtype)
    start = jnp.floor(ARRAY_DIM * phase + 1e-9).astype(jnp.int32)[..., None]
    idx = (j + start) % ARRAY_DIM
    return jnp.take_along_axis(smooth, idx, axis=-1)


def joint_table(genotype: jax.Array) -> jax.Array:
    """Joint targets over one period [100, 18] (actuator order hip0, knee0, ankle0, hip1, ...)."""
    s = signals(genotype)                              # [6, 2, 100]
    hip = (math.pi / 8) * s[:, 0]
    knee = (math.pi / 4) * s[:, 1]
    table = jnp.stack([hip, knee, -knee], axis=1)      # [6, 3, 100]
    return jnp.reshape(table, (3 * N_LEGS, ARRAY_DIM)).T


def _ctrl_at(table: jax.Array, t: jax.Array, dt: float) -> jax.Array:
    """Control of step t [18] from a table [100, 18]: sample floor(100 t dt) mod 100."""
    # integer arithmetic on the step index avoids float rounding of t * dt * 100
    num = int(round(dt * 1e6))
    sample = (t.astype(jnp.int32) * num * ARRAY_DIM // 1_000_000) % ARRAY_DIM
    return table[sample]


def controls(genotypes: jax.Array, nstep: int) -> jax.Array:
    """Open-loop controls [B, T, 18] [rad] of a batch of genotypes [B, 36]."""
    dt = float(load_model().opt.timestep)
    tables = jax.vmap(joint_table)(genotypes)
    ts = jnp.arange(nstep, dtype=jnp.int32)
    return jax.vmap(lambda tab: jax.vmap(lambda t: _ctrl_at(tab, t, dt))(ts))(tables)


# ----------------------------------------------------------------------------------------------
# damages


@dataclass
class Damage:
    """An array-valued edit of the hexapod model; a leading batch axis makes a batch of damages.

    Attributes:
      leg_removed: [6] 1.0 = leg removed.
      tibia_scale: [6] knee-to-sole length as a fraction of 0.14 m (1.0 intact; >= 0.2).
      joint_gain: [18] servo strength factor (kp and kv; 1.0 intact, 0 passive).
      joint_locked: [18] 1.0 = servo stuck at 0 rad.
    """

    leg_removed: jax.Array
    tibia_scale: jax.Array
    joint_gain: jax.Array
    joint_locked: jax.Array


def intact() -> Damage:
    return Damage(leg_removed=jnp.zeros(N_LEGS), tibia_scale=jnp.ones(N_LEGS),
                  joint_gain=jnp.ones(3 * N_LEGS), joint_locked=jnp.zeros(3 * N_LEGS))


def remove_leg(leg: int) -> Damage:
    check(0 <= leg < N_LEGS, f"leg must be in 0..5, got {leg}")
    d = intact()
    return d.replace(leg_removed=d.leg_removed.at[leg].set(1.0))


def shorten_leg(leg: int, scale: float = 0.5) -> Damage:
    check(0 <= leg < N_LEGS, f"leg must be in 0..5, got {leg}")
    check(0.2 <= scale <= 1.0, f"tibia scale must be in [0.2, 1], got {scale}")
    d = intact()
    return d.replace(tibia_scale=d.tibia_scale.at[leg].set(scale))


def lock_joint(joint: int) -> Damage:
    check(0 <= joint < 3 * N_LEGS, f"joint must be in 0..17, got {joint}")
    d = intact()
    return d.replace(joint_locked=d.joint_locked.at[joint].set(1.0))


def weaken_joint(joint: int, gain: float = 0.25) -> Damage:
    check(0 <= joint < 3 * N_LEGS, f"joint must be in 0..17, got {joint}")
    check(0.0 <= gain <= 1.0, f"gain must be in [0, 1], got {gain}")
    d = intact()
    return d.replace(joint_gain=d.joint_gain.at[joint].set(gain))


DAMAGE_NAMES = ("none", "leg-0..leg-5", "short-0..short-5", "lock-0..lock-17",
                "weak-0..weak-17")


def check_map_task(meta: dict, genotypes, task: str, path: str, what: str = "map") -> None:
    """One line unless a map's ``meta`` and ``genotypes`` are of ``map-elites --task
    hexapod-TASK`` (maps without ``env_task`` in their meta predate the xy task: duty)."""
    check(meta.get("env_task", "duty") == task and np.shape(genotypes)[-1] == GENOTYPE_DIM,
          f"{path!r} is not a hexapod-{task} {what} (make one with `jaxmdrl map-elites --task "
          f"hexapod-{task} --evals N --out map.npz`)")


def damage_from_name(name: str) -> Damage:
    """Parse ``none``, ``leg-K`` (remove leg K), ``short-K`` (tibia halved), ``lock-J``,
    ``weak-J`` (servo at 25 %); joints J = 3 leg + (0 hip, 1 knee, 2 ankle)."""
    if name in ("none", "intact"):
        return intact()
    kind, _, num = name.partition("-")
    makers = {"leg": remove_leg, "short": shorten_leg, "lock": lock_joint, "weak": weaken_joint}
    check(kind in makers and num.isdigit(),
          f"unknown damage {name!r}; use one of {', '.join(DAMAGE_NAMES)}")
    top = N_LEGS if kind in ("leg", "short") else 3 * N_LEGS
    check(int(num) < top, f"unknown damage {name!r}: {kind}-K takes K in 0..{top - 1}; use one of "
                          f"{', '.join(DAMAGE_NAMES)}")
    return makers[kind](int(num))


def stack_damages(damages: Sequence[Damage]) -> Damage:
    """A batch of damages [K, ...] from a list."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *damages)


@functools.lru_cache(maxsize=1)
def _ids() -> dict:
    m = load_model()
    name = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
    B, G, S, P = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_SITE, \
        mujoco.mjtObj.mjOBJ_PAIR
    return {
        "leg_bodies": np.array([[name(B, f"{p}{i}") for p in ("coxa", "femur", "tibia")]
                                for i in range(N_LEGS)]),
        "foot_geom": np.array([name(G, f"foot{i}") for i in range(N_LEGS)]),
        "tibia_geom": np.array([name(G, f"tibia{i}") for i in range(N_LEGS)]),
        "foot_site": np.array([name(S, f"foot{i}") for i in range(N_LEGS)]),
        "foot_pair": np.array([name(P, f"foot{i}") for i in range(N_LEGS)]),
        "torso_body": name(B, "torso"),
        "torso_geom": name(G, "torso"),
        "hinges": np.array([m.actuator_trnid[a, 0] for a in range(m.nu)]),
    }


EDIT_FIELDS = ("body_mass", "body_inertia", "geom_pos", "geom_size", "site_pos", "pair_margin",
               "actuator_gainprm", "actuator_biasprm", "actuator_ctrlrange", "jnt_range")


def apply_damage(fields: dict, damage: Damage) -> dict:
    """Edit model fields (dict name -> array, names in ``EDIT_FIELDS``) by one damage.

    Pure ``jnp``: works on traced MJX fields inside ``vmap`` and on NumPy fields.
    """
    ids = _ids()
    f = dict(fields)
    # -- removed legs: near-massless links, no foot contact, no servo
    rm = damage.leg_removed                                              # [6]
    scale_body = jnp.ones_like(f["body_mass"])
    scale_body = scale_body.at[ids["leg_bodies"].reshape(-1)].set(
        jnp.repeat(1.0 - (1.0 - 1e-4) * rm, 3).astype(scale_body.dtype))
    f["body_mass"] = f["body_mass"] * scale_body
    f["body_inertia"] = f["body_inertia"] * scale_body[:, None]
    f["pair_margin"] = f["pair_margin"].at[ids["foot_pair"]].set(
        jnp.where(rm > 0.5, -1.0, f["pair_margin"][ids["foot_pair"]]))
    # -- shortened tibiae: the foot centre moves from 0.115 m to (0.14 s - 0.025) m below the knee
    centre = TIBIA_LENGTH - FOOT_RADIUS
    k = (TIBIA_LENGTH * damage.tibia_scale - FOOT_RADIUS) / centre      # [6]
    k = k.astype(f["geom_pos"].dtype)
    f["geom_pos"] = f["geom_pos"].at[ids["foot_geom"]].multiply(k[:, None])
    f["geom_pos"] = f["geom_pos"].at[ids["tibia_geom"]].multiply(k[:, None])
    f["geom_size"] = f["geom_size"].at[ids["tibia_geom"], 1].multiply(k)
    f["site_pos"] = f["site_pos"].at[ids["foot_site"]].multiply(k[:, None])
    # -- servos: gain (0 for removed legs), locked at 0 through the control range
    gain = damage.joint_gain * jnp.repeat(1.0 - rm, 3)                  # [18]
    gain = gain.astype(f["actuator_gainprm"].dtype)
    f["actuator_gainprm"] = f["actuator_gainprm"].at[:, 0].multiply(gain)
    f["actuator_biasprm"] = f["actuator_biasprm"].at[:, 1:3].multiply(gain[:, None])
    lock = (damage.joint_locked > 0.5)[:, None]
    f["actuator_ctrlrange"] = jnp.where(lock, 0.0, f["actuator_ctrlrange"]).astype(
        f["actuator_ctrlrange"].dtype)
    # ... and its joint limits closed to [0, 0] (the limit constraint holds it rigidly)
    hinge_range = jnp.where(lock, 0.0, f["jnt_range"][ids["hinges"]])
    f["jnt_range"] = f["jnt_range"].at[ids["hinges"]].set(hinge_range.astype(f["jnt_range"].dtype))
    return f


# ----------------------------------------------------------------------------------------------
# evaluation


@dataclass
class HexapodOutcome:
    """Per-episode results, each with leading batch axis B (see module docstring)."""

    forward: jax.Array   # [B] m
    xy: jax.Array        # [B, 2] m
    yaw: jax.Array       # [B] rad
    arc: jax.Array       # [B] rad (<= 0)
    duty: jax.Array      # [B, 6] in [0, 1]
    valid: jax.Array     # [B] bool
    clearance: jax.Array  # [B] m: lowest height of the torso box over the episode


def _features(config: HexapodConfig):
    half = [float(v) for v in config_model(config).geom_size[_ids()["torso_geom"]]]  # box [m]

    def feature_fn(qpos, qvel, sensordata):
        feet_z = sensordata.reshape(N_LEGS, 3)[:, 2]
        w, x, y, z = qpos[3], qpos[4], qpos[5], qpos[6]
        up_z = 1.0 - 2.0 * (x * x + y * y)        # world-z component of the torso's z axis
        # lowest corner of the torso box: centre height minus the box's half-extent along
        # world z (row 3 of the rotation matrix against the half-sizes)
        reach = (jnp.abs(2.0 * (x * z - w * y)) * half[0] + jnp.abs(2.0 * (y * z + w * x)) * half[1]
                 + jnp.abs(up_z) * half[2])
        return {
            "clearance": qpos[2] - reach,
            "contact": (feet_z - FOOT_RADIUS < config.contact_height).astype(jnp.float32),
            "up_min": up_z,
            "pose": jnp.stack([qpos[0], qpos[1], jnp.arctan2(2 * (w * z + x * y),
                                                             1 - 2 * (y * y + z * z))]),
            "nonfinite": jnp.sum(qpos) + jnp.sum(qvel),
        }

    reductions = {"clearance": "min", "contact": "mean", "up_min": "min", "pose": "last",
                  "nonfinite": "any_nonfinite"}
    return feature_fn, reductions


def _ctrl_fn(params, t):
    return _ctrl_at(params, t, float(load_model().opt.timestep))


@functools.lru_cache(maxsize=16)
def rollout_spec(config: HexapodConfig = HexapodConfig()) -> _backends.RolloutSpec:
    """The backend-independent rollout description of the hexapod (cached per config)."""
    m = config_model(config)
    feature_fn, reductions = _features(config)
    qpos0 = m.qpos0.copy()
    qpos0[2] = STAND_HEIGHT
    return _backends.RolloutSpec(model=m, nstep=config.nstep, ctrl_fn=_ctrl_fn,
                                 feature_fn=feature_fn, reductions=reductions,
                                 edit_fn=apply_damage, edit_fields=EDIT_FIELDS, qpos0=qpos0,
                                 unroll=config.unroll)


def _outcome(config: HexapodConfig, s: dict, damage: Damage) -> HexapodOutcome:
    """Outcomes from the reduced features; a removed leg's foot has duty factor 0."""
    x, y, yaw = s["pose"][:, 0], s["pose"][:, 1], s["pose"][:, 2]
    diff = yaw - 2.0 * jnp.arctan2(y, x)
    arc = -jnp.abs(jnp.arctan2(jnp.sin(diff), jnp.cos(diff)))
    valid = (~s["nonfinite"]) & (s["up_min"] > math.cos(config.max_tilt)) & jnp.isfinite(x)
    return HexapodOutcome(forward=x, xy=jnp.stack([x, y], axis=-1), yaw=yaw,
                          arc=arc.astype(x.dtype),
                          duty=s["contact"] * (1.0 - damage.leg_removed).astype(s["contact"].dtype),
                          valid=valid, clearance=s["clearance"])


@jax.jit
def _tables(genotypes: jax.Array) -> jax.Array:
    """Joint tables [B, 100, 18] of genotypes [B, 36] (clipped to [0, 1])."""
    return jax.vmap(joint_table)(jnp.clip(genotypes, 0.0, 1.0).astype(jnp.float32))


def _check_genotypes(genotypes) -> jax.Array:
    g = jnp.asarray(genotypes)
    check(g.ndim == 2 and g.shape[1] == GENOTYPE_DIM,
          f"genotypes must have shape [B, {GENOTYPE_DIM}], got {tuple(g.shape)}")
    return g


def _damage_batched(damage: Damage | str | None) -> tuple[Damage, bool]:
    if damage is None:
        return intact(), False
    if isinstance(damage, str):
        return damage_from_name(damage), False
    return damage, bool(jnp.ndim(damage.leg_removed) == 2)


def evaluate_outcome(genotypes, damage: Damage | str | None = None, backend: str = "auto",
                     episode_s: float = 5.0, config: HexapodConfig | None = None
                     ) -> HexapodOutcome:
    """Every outcome of B episodes: genotypes [B, 36] in [0, 1], one damage or a batch [B]."""
    config = config or HexapodConfig(episode_s=episode_s)
    g = _check_genotypes(genotypes)
    dmg, batched = _damage_batched(damage)
    if batched:
        check(dmg.leg_removed.shape[0] == g.shape[0],
              f"a batch of damages must have B = {g.shape[0]} rows, got {dmg.leg_removed.shape[0]}")
    tables = _tables(g)
    s = _backends.rollout_summary(rollout_spec(config), tables, dmg, backend=backend,
                                  batch_edit=batched)
    return _outcome(config, s, dmg)


def evaluate(genotypes, damage: Damage | str | None = None, backend: str = "auto",
             episode_s: float = 5.0, task: str = "duty", physics: str = "default"):
    """Evaluate B gaits: ``(fitness [B], descriptors [B, D], valid [B])``.

    Args:
      genotypes: [B, 36] in [0, 1] (IT&E controller parameters).
      damage: None (intact), a name (``damage_from_name``), one :class:`Damage`, or a batch of B.
      backend: "auto" (native on CPU, MJX on GPU) | "mjx" | "native".
      episode_s: episode length [s] (static: each value compiles once).
      task: "duty" -> fitness = forward distance [m], descriptors = 6-D duty factor (IT&E);
            "xy"   -> fitness = RTE arc criterion [rad, <= 0], descriptors = final x-y [m].
      physics: "default" (the XML) or "fast" (:data:`FAST_PHYSICS`, the GPU preset).
    """
    check(task in TASKS, f"unknown task {task!r}; use one of {TASKS}")
    o = evaluate_outcome(genotypes, damage, backend=backend,
                         config=physics_config(physics, episode_s=episode_s))
    if task == "duty":
        return o.forward, o.duty, o.valid
    return o.arc, o.xy, o.valid


def evaluate_fn(config: HexapodConfig = HexapodConfig(), batch_damage: bool = False,
                backend: str = "mjx"):
    """Traceable evaluation ``(genotypes [B, 36], damage) -> HexapodOutcome``.

    For use inside a caller's ``jit`` / ``vmap`` (e.g. IT&E's adaptation loop with the
    simulated damaged robot as the "real" robot). ``batch_damage``: the damage has axis B.
    ``backend="mjx"`` is pure JAX (differentiable, the GPU path); ``"native"`` runs MuJoCo C
    through ``jax.pure_callback`` (the fast path on a CPU; no gradients); ``"auto"`` picks
    native on a CPU. Under ``vmap`` (e.g. over damages and seeds) both work. (MJX on a CPU
    at large batches: see the known issue in :mod:`jaxmdrl.envs.backends`; make the first call
    inside ``jaxmdrl.utils.unbatched_cpu_linalg()``, or it warns when traced at such a batch.)
    """
    spec = rollout_spec(config)
    fn = _backends.rollout_fn(spec, backend, batch_edit=batch_damage)

    def run(genotypes: jax.Array, damage: Damage) -> HexapodOutcome:
        tables = jax.vmap(joint_table)(jnp.clip(genotypes, 0.0, 1.0).astype(jnp.float32))
        return _outcome(config, fn(tables, damage), damage)

    return run


def random_genotypes(key: jax.Array, n: int) -> jax.Array:
    """n uniform genotypes [n, 36] in [0, 1]."""
    return jax.random.uniform(key, (n, GENOTYPE_DIM))


def tripod_genotype() -> np.ndarray:
    """A hand-made alternating-tripod gait [36] (a sanity check that the robot walks)."""
    g = np.zeros((N_LEGS, 2, 3))
    for leg in range(N_LEGS):
        group = leg % 2          # legs 0, 2, 4 vs 1, 3, 5
        g[leg, 0] = (1.0, 0.5 * group, 0.5)
        g[leg, 1] = (1.0, (0.5 * group + 0.25) % 1.0, 0.5)
    return g.reshape(-1)


def servo_torque_limit(model, max_torque: float):
    """A torque limit for position servos that have no ``forcerange``, as a filter
    ``limit(qpos [nq], ctrl [nu]) -> ctrl`` to apply at every physics step: each target is
    kept within ``max_torque / kp`` of the angle of the joint its servo drives, so that the
    stiffness term ``kp (target - angle)`` stays within ``max_torque`` [N m]. Works on NumPy
    arrays (a MuJoCo C loop) and on JAX arrays (inside jit), in the dtype of ``qpos``
    (``brax_env(max_torque=...)``; ``bench/ite_studies.py forces --max-torque``)."""
    check(max_torque > 0, f"max_torque must be > 0 N m, got {max_torque}")
    adr = np.asarray(model.jnt_qposadr[model.actuator_trnid[:, 0]])
    reach = np.asarray(max_torque / model.actuator_gainprm[:, 0], np.float64)

    def limit(qpos, ctrl):
        q = qpos[adr]
        r = reach.astype(q.dtype)
        return ctrl.clip(q - r, q + r)

    return limit


def brax_env(config: HexapodConfig = HexapodConfig(), n_frames: int = 2,
             max_torque: float | None = None):
    """The intact hexapod as a brax ``Env`` (``jaxmdrl.envs.brax_env.MJXEnv``).

    Action [18] in [-1, 1] onto the servo target ranges (hip +-pi/8, knee/ankle +-pi/4 rad);
    control period ``n_frames`` x 0.015 s; reward = forward torso velocity over the step
    [m/s]; done once the torso tilts beyond ``config.max_tilt`` or the state is not finite
    (a diverged simulation, as the evaluations' validity rule); observation [47] = qpos
    without the torso's x-y (height, quaternion, 18 joint angles) then qvel [24].

    ``max_torque`` [N m]: the servos' stiffness term ``kp (target - angle)`` is kept within
    +-max_torque by moving each target to within ``max_torque / kp`` of its joint's angle at
    every physics step (the MX-28's stall torque is about 2.5 N m): a DC servo whose
    voltage saturates, with the damping kv qdot (its back-EMF) on top of the limited term
    (``servo_torque_limit``). The model has no
    ``forcerange`` (MJX and MuJoCo C treat a clamped servo's damping differently; see
    hexapod.xml), and IT&E's gaits use it too: of the shipped map's 50 best gaits, the
    largest servo force of a 5-s episode is a median 6.5 N m (MuJoCo C, 2026-12-23), and
    some servo is above 2.5 N m in about 10 % of the steps (``bench/ite_studies.py
    forces``). PPO on this env without a limit (``bench/brax_ppo.py``, 5.3M steps; one
    H100 and the 2-core CPU) learnt a bounding gait of 2.1 m/s, 2.0-2.3 m/s when the same
    policy drives MuJoCo C, whose servos peak at 16 N m; with ``max_torque=2.5`` it learnt
    a gait of 0.84 m/s (MuJoCo C: 0.83), against 0.1-0.3 m/s for IT&E's gaits. The limit
    makes another robot than the one the maps are built on:
    the shipped map's 50 best gaits, replayed with a 2.5 N m limit, all stay upright and keep
    a median 77 % of their distance, but their order changes (rank correlation 0.43;
    ``bench/ite_studies.py forces --max-torque 2.5``).

    brax's trainers run on it inside ``jaxmdrl.envs.brax_env.trainer_compat()``
    (``bench/brax_ppo.py`` trains PPO on it against brax's ant), which on a CPU also lowers
    them without batched LAPACK calls: without that, 48 or more environments wedged
    XLA:CPU for good (jaxlib 0.10; it had been taken for a compilation of more than 15
    minutes). PPO with 64 environments then runs at about 3,500 env steps/s on the 2-core
    CPU, after 36 s of compiling (2026-12-24); one H200 runs 367k. Pass
    ``physics_config("fast")`` as ``config`` for the GPU preset's solver: PPO at 2,048
    environments runs 1.25x faster on the 2-core CPU and 1.33x on one H200 (488k env
    steps/s), but a policy learnt there may not transfer: one drove MuJoCo C 17.9 m where MJX
    went 4.5 m (``bench/brax_ppo.py --physics fast``, 2026-12-24); at the XML's settings the
    two agreed within 4-11 % on every learnt policy (13.1 / 13.7 m, 31.4 / 34.9 m).
    """
    from jaxmdrl.envs.brax_env import MJXEnv

    m = config_model(config)
    qpos0 = m.qpos0.copy()
    qpos0[2] = STAND_HEIGHT
    dt = float(m.opt.timestep) * n_frames
    cos_max = math.cos(config.max_tilt)

    def reward_fn(d0, d1, action):
        return (d1.qpos[0] - d0.qpos[0]) / dt

    def done_fn(d):
        x, y = d.qpos[4], d.qpos[5]
        diverged = ~(jnp.isfinite(d.qpos).all() & jnp.isfinite(d.qvel).all())
        return ((1.0 - 2.0 * (x * x + y * y)) <= cos_max) | diverged

    def obs_fn(d):
        return jnp.concatenate([d.qpos[2:], d.qvel])

    ctrl_fn = None
    if max_torque is not None:
        limit = servo_torque_limit(m, max_torque)

        def ctrl_fn(qpos, qvel, ctrl):
            return limit(qpos, ctrl)

    return MJXEnv(m, reward_fn, obs_fn=obs_fn, done_fn=done_fn, ctrl_fn=ctrl_fn,
                  n_frames=n_frames, action_mode="unit", qpos0=qpos0)
