"""jaxmdrl.envs.hexapod and jaxmdrl.envs.backends.

MJX on a CPU compiles slowly (~30 s), so every MJX comparison shares one compiled program
(episode 5 s, batch 8, one damage per rollout), cached on the module-level rollout spec.
"""

import math
import re

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxmdrl.commands.ite import shipped_map_path
from jaxmdrl.envs import backends
from jaxmdrl.envs import hexapod as H
from jaxmdrl.utils import UsageError

# ----------------------------------------------------------------------------------------------
# the controller against a float64 loop transcription of the IT&E description


def _signal_reference(amplitude, phase, duty):
    """Square wave -> circular Gaussian smoothing (half-width 10, sigma 3) -> phase shift."""
    n = 100
    up = int(n * duty)
    square = [amplitude if i < up else -amplitude for i in range(n)]
    half, sigma = 10, 3.0
    kernel = [math.exp(-((i - half) ** 2) / (2 * sigma * sigma)) for i in range(2 * half + 1)]
    total = sum(kernel)
    smooth = []
    for i in range(n):
        acc = 0.0
        for o in range(-half, half + 1):
            acc += square[(i + o) % n] * kernel[o + half]
        smooth.append(acc / total)
    start = int(math.floor(n * phase))
    return np.array([smooth[(k + start) % n] for k in range(n)])


@pytest.mark.x64
def test_controller_matches_loop_reference():
    rng = np.random.default_rng(0)
    g = rng.uniform(size=(3, 36))
    g[0, :3] = (1.0, 0.0, 1.0)     # always up
    g[0, 3:6] = (0.5, 0.99, 0.0)   # always down, phase at the edge
    g[1, ::3] = 0.0                # zero amplitude everywhere
    g[2, 2] = 0.25                 # duty exactly 25 samples
    dt = float(H.load_model().opt.timestep)
    T = 140
    ctrl = np.asarray(H.controls(jnp.asarray(g), T))          # [3, T, 18]
    for b in range(3):
        for leg in range(6):
            s1 = _signal_reference(*g[b, 6 * leg:6 * leg + 3])
            s2 = _signal_reference(*g[b, 6 * leg + 3:6 * leg + 6])
            for t in range(T):
                k = int(math.floor(t * dt * 100 + 1e-9)) % 100
                want = (math.pi / 8 * s1[k], math.pi / 4 * s2[k], -math.pi / 4 * s2[k])
                np.testing.assert_allclose(ctrl[b, t, 3 * leg:3 * leg + 3], want, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# the model


def test_model_matches_pexod_numbers():
    m = H.load_model()
    assert m.nu == 18 and m.njnt == 19 and m.nv == 24
    assert abs(m.body_mass.sum() - 2.495) < 1e-9                 # pexod URDF total
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "torso")
    np.testing.assert_allclose(2 * m.geom_size[torso], [0.24, 0.2, 0.04])
    hinge = m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE
    ranges = m.jnt_range[hinge]
    np.testing.assert_allclose(np.abs(ranges[0::3]), math.pi / 2, rtol=1e-6)   # hips
    np.testing.assert_allclose(np.abs(ranges[1::3]), math.pi / 4, rtol=1e-6)
    np.testing.assert_allclose(np.abs(ranges[2::3]), math.pi / 4, rtol=1e-6)
    # link lengths: coxa 0.06, femur 0.085, knee-to-sole 0.14
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    for leg in range(6):
        bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{n}{leg}")  # noqa
        coxa, femur, tibia = d.xpos[bid("coxa")], d.xpos[bid("femur")], d.xpos[bid("tibia")]
        foot = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"foot{leg}")]
        assert abs(np.linalg.norm(femur - coxa) - 0.06) < 1e-9
        assert abs(np.linalg.norm(tibia - femur) - 0.085) < 1e-9
        assert abs(tibia[2] - (foot[2] - H.FOOT_RADIUS) - 0.14) < 1e-9
    # contacts only through the explicit pairs (6 feet + torso against the floor)
    assert m.npair == 7 and not m.geom_contype.any() and not m.geom_conaffinity.any()


# ----------------------------------------------------------------------------------------------
# stability (native backend, full 5-s episodes)


def test_standing_robot_stays_upright_and_still():
    g = np.zeros((1, 36))
    g[0, 2::3] = 0.5                     # zero amplitude: every target is 0 rad
    o = H.evaluate_outcome(g, backend="native")
    assert bool(o.valid[0])
    assert float(jnp.max(jnp.abs(o.xy))) < 0.02          # settles, does not wander [m]
    assert abs(float(o.yaw[0])) < 0.01
    assert float(jnp.min(o.duty)) > 0.95                  # all six feet on the ground


def test_random_gaits_are_mostly_valid():
    g = H.random_genotypes(jax.random.key(7), 64)
    o = H.evaluate_outcome(g, backend="native")
    assert float(jnp.mean(o.valid)) >= 0.9
    # sanity of the outcomes of valid gaits
    v = np.asarray(o.valid)
    assert np.all(np.abs(np.asarray(o.xy)[v]) < 2.0)
    assert np.all((np.asarray(o.duty) >= 0) & (np.asarray(o.duty) <= 1))
    assert np.std(np.asarray(o.forward)[v]) > 0.05        # gaits differ


# ----------------------------------------------------------------------------------------------
# MJX vs native


_MJX_IR = {}  # the StableHLO modules compiled for damaged_batch's MJX call, by file name


@pytest.fixture(scope="module")
def damaged_batch(tmp_path_factory):
    names = ["none", "leg-0", "short-2", "lock-4", "weak-7", "leg-5", "none", "leg-3"]
    g = np.asarray(H.random_genotypes(jax.random.key(11), len(names)))
    dmg = H.stack_damages([H.damage_from_name(n) for n in names])
    native = H.evaluate_outcome(g, dmg, backend="native")
    dump = tmp_path_factory.mktemp("mjx_ir")
    jax.config.update("jax_dump_ir_to", str(dump))  # written before the compilation cache
    try:
        mjx = H.evaluate_outcome(g, dmg, backend="mjx")
    finally:
        jax.config.update("jax_dump_ir_to", "")
    _MJX_IR.update({p.name: p.read_text() for p in dump.glob("*.mlir")})
    return g, dmg, native, mjx


def test_mjx_rollout_lowers_without_batched_lapack_calls(damaged_batch):
    """The MJX evaluation's Cholesky factorisations and triangular solves (mass matrix,
    constraint solver) are not compiled as jaxlib's batched LAPACK calls, which wedged the
    MJX program at B = 256 on the 2-core CPU (jaxmdrl.envs.backends, "Known issue"): in the
    rollout module (the largest one the MJX call compiled) every LAPACK call is a Cholesky of
    one matrix (no batch dimension) and the triangular solves are HLO ops."""
    assert _MJX_IR, "the MJX call compiled nothing new (already in jit's cache?)"
    rollout = max(_MJX_IR.values(), key=len)
    assert "stablehlo.while" in rollout  # the episode's scan
    calls = re.findall(r"custom_call @(lapack_\w+)\(.*?num_batch_dims = \"(\d+)\"", rollout)
    assert rollout.count("lapack_") == len(calls)  # every LAPACK call was parsed
    assert {name for name, _ in calls} <= {"lapack_spotrf_ffi"}, calls
    assert {dims for _, dims in calls} <= {"0"}, calls
    if jax.default_backend() == "cpu":  # elsewhere they lower to the platform's solvers
        assert calls and "stablehlo.triangular_solve" in rollout


def test_an_unguarded_mjx_trace_that_could_wedge_warns():
    """A jit of ``evaluate_fn(backend="mjx")`` of the user's own, traced for a CPU outside
    ``unbatched_cpu_linalg()``, warns at B = 48 (where the hexapod's batched step hung 3 of 3
    times, tests/test_brax_training.py) and not at B = 8 (jaxlib keeps such a batch on one
    thread) nor inside the guard. Tracing and lowering only (2-step episodes, no compile)."""
    import contextlib
    import warnings

    from jaxmdrl.utils import unbatched_cpu_linalg

    cfg = H.HexapodConfig(episode_s=0.03)

    def runtime_warnings(batch, guard):
        run = H.evaluate_fn(cfg, backend="mjx")   # a fresh function: traced anew each time
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with unbatched_cpu_linalg() if guard else contextlib.nullcontext():
                jax.jit(run).lower(jnp.full((batch, H.GENOTYPE_DIM), 0.5), H.intact())
        return [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]

    unguarded = runtime_warnings(48, guard=False)
    if jax.default_backend() == "cpu":
        assert len(unguarded) == 1 and "unbatched_cpu_linalg()" in unguarded[0], unguarded
        assert unguarded[0].startswith("48 MJX environments")
    else:  # other platforms lower to their own solvers: nothing to warn about
        assert unguarded == []
    assert runtime_warnings(48, guard=True) == []
    assert runtime_warnings(8, guard=False) == []


def test_backends_agree(damaged_batch):
    """Tolerance: MJX runs in float32, MuJoCo C in float64, and legged contact amplifies the
    difference over 5 s; the gaits are deterministic, so we require |dx|, |dy| <= 1 cm and
    |d duty| <= 0.02 (7 of 333 steps) for at least 7 of the 8 rollouts, and <= 5 cm / 0.1 for
    every one; validity must match exactly."""
    _, _, a, b = damaged_batch
    dxy = np.max(np.abs(np.asarray(a.xy, np.float64) - np.asarray(b.xy)), axis=1)
    dduty = np.max(np.abs(np.asarray(a.duty, np.float64) - np.asarray(b.duty)), axis=1)
    assert np.array_equal(np.asarray(a.valid), np.asarray(b.valid))
    assert np.sum(dxy <= 0.01) >= 7 and np.all(dxy <= 0.05), dxy
    assert np.sum(dduty <= 0.02) >= 7 and np.all(dduty <= 0.1), dduty
    dyaw = np.abs(np.angle(np.exp(1j * (np.asarray(a.yaw, np.float64) - np.asarray(b.yaw)))))
    assert np.sum(dyaw <= 0.02) >= 7
    dclear = np.abs(np.asarray(a.clearance, np.float64) - np.asarray(b.clearance))
    assert np.sum(dclear <= 0.005) >= 7 and np.all(dclear <= 0.02), dclear


def test_damages_change_the_gait_as_named(damaged_batch):
    _, _, o, _ = damaged_batch
    duty = np.asarray(o.duty)
    assert duty[1, 0] == 0 and duty[5, 5] == 0 and duty[7, 3] == 0    # removed legs
    # a tibia halved to 7 cm reaches the floor only when the torso tilts onto that side
    assert duty[2, 2] < 0.1


def _mujoco_c_steps(spec, m, ctrl, observe):
    """Step MuJoCo C on model ``m`` from the spec's initial state with controls ``[T, nu]``;
    ``observe(data)`` after every step, its values as an array ``[T, ...]``."""
    d = mujoco.MjData(m)
    d.qpos[:] = spec.initial_state()[0]
    out = []
    for c in ctrl:
        d.ctrl[:] = c
        mujoco.mj_step(m, d)
        out.append(observe(d))
    return np.array(out)


def test_locked_joint_is_held_at_zero():
    spec = H.rollout_spec(H.HexapodConfig(episode_s=2.0))
    g = H.tripod_genotype()[None]
    ctrl = np.asarray(H.controls(jnp.asarray(g), spec.nstep))[0]
    q = {}
    for name, dmg in (("intact", H.intact()), ("locked", H.lock_joint(4))):
        m = backends.edited_model(spec, dmg)
        q[name] = np.abs(_mujoco_c_steps(spec, m, ctrl, lambda d: d.qpos[7 + 4]))  # knee, leg 1
    assert q["intact"].max() > 0.5
    assert q["locked"].max() < 0.05   # soft limit constraint (solref 0.03 s): ~2 deg of give


def test_torso_clearance_matches_the_box_corners_in_mujoco_c():
    """``clearance`` = the lowest height over the episode of the torso box's 8 corners, here
    from MuJoCo C's geom frame (geom_xpos + geom_xmat @ corner) after every step, on the robot
    without leg 0: a standing robot (clearance = settled height - 2 cm), two random gaits and
    one gait of the shipped map (cell 3570) that drops its torso onto the floor."""
    spec = H.rollout_spec(H.HexapodConfig())
    g = np.array(H.random_genotypes(jax.random.key(5), 4))
    g[0] = 0.0
    g[0, 2::3] = 0.5                     # zero amplitude: standing still
    g[1] = np.load(shipped_map_path())["genotypes"][3570]
    ctrl = np.asarray(H.controls(jnp.asarray(g), spec.nstep))
    dmg = H.remove_leg(0)
    o = H.evaluate_outcome(g, dmg, backend="native")
    m = backends.edited_model(spec, dmg)
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "torso")
    half = m.geom_size[torso]
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    def lowest_corner(d):
        return np.min(d.geom_xpos[torso][2] + corners @ d.geom_xmat[torso].reshape(3, 3)[2])

    ref = [_mujoco_c_steps(spec, m, c, lowest_corner).min() for c in ctrl]
    np.testing.assert_allclose(np.asarray(o.clearance, np.float64), ref, atol=1e-5)
    assert 0.09 < ref[0] < 0.13                       # standing: torso well above the floor
    assert ref[1] < 0.0 and bool(o.valid[1])          # torso on (into) the floor, upright


def test_damage_edits_are_exact_and_vmap():
    m = H.load_model()
    fields = {k: jnp.asarray(getattr(m, k)) for k in H.EDIT_FIELDS}
    damages = [H.intact(), H.remove_leg(2), H.shorten_leg(1, 0.5), H.weaken_joint(5, 0.25),
               H.lock_joint(9)]
    batched = jax.vmap(H.apply_damage, in_axes=(None, 0))(fields, H.stack_damages(damages))
    for i, dmg in enumerate(damages):
        one = H.apply_damage(fields, dmg)
        for k in H.EDIT_FIELDS:
            np.testing.assert_array_equal(np.asarray(batched[k][i]), np.asarray(one[k]))
    rm = jax.tree.map(lambda x: x[1], batched)
    leg_mass = 0.02 + 0.184 + 0.04
    assert abs(float(rm["body_mass"].sum()) - (2.495 - leg_mass * (1 - 1e-4))) < 1e-5
    sh = jax.tree.map(lambda x: x[2], batched)
    foot1 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "foot1")
    # new knee-to-sole length = 0.14 * 0.5 = 0.07 m -> foot centre at 0.07 - 0.025 = 0.045 m
    assert abs(-float(sh["geom_pos"][foot1, 2]) - 0.045) < 1e-6
    wk = jax.tree.map(lambda x: x[3], batched)
    kp, kv = float(m.actuator_gainprm[5, 0]), -float(m.actuator_biasprm[5, 2])
    assert (kp, kv) == (10.0, 1.0)   # the XML's servo (MX-28-like, see its header)
    assert abs(float(wk["actuator_gainprm"][5, 0]) - 0.25 * kp) < 1e-5
    assert abs(float(wk["actuator_biasprm"][5, 2]) - 0.25 * -kv) < 1e-6
    lk = jax.tree.map(lambda x: x[4], batched)
    np.testing.assert_array_equal(np.asarray(lk["actuator_ctrlrange"][9]), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(lk["jnt_range"][1 + 9]), [0.0, 0.0])  # 0 = free
    np.testing.assert_array_equal(np.asarray(lk["jnt_range"][1 + 8]),
                                  np.asarray(m.jnt_range[9], np.float32))


# ----------------------------------------------------------------------------------------------
# outcomes, validity and the public interface


def _features(x, y, yaw, up_min=1.0, nonfinite=False):
    B = len(x)
    return {"pose": jnp.stack([jnp.asarray(x), jnp.asarray(y), jnp.asarray(yaw)], -1),
            "contact": jnp.full((B, 6), 0.5), "up_min": jnp.full((B,), up_min),
            "nonfinite": jnp.full((B,), nonfinite), "clearance": jnp.full((B,), 0.1)}


@pytest.mark.x64
def test_arc_criterion_is_zero_on_the_arc(x64):
    # circle of radius R tangent to +x at the origin: after turning by phi the robot is at
    # (R sin phi, R (1 - cos phi)) heading phi; the RTE criterion is then 0.
    R, phi = 0.8, np.array([0.3, -1.0, 2.0])
    x, y = R * np.sin(phi), R * (1 - np.cos(phi))
    o = H._outcome(H.HexapodConfig(), _features(x, y, phi), H.stack_damages([H.intact()] * 3))
    np.testing.assert_allclose(np.asarray(o.arc), 0.0, atol=1e-9)
    # heading off the tangent by 0.2 rad -> -0.2
    o = H._outcome(H.HexapodConfig(), _features(x, y, phi + 0.2), H.stack_damages([H.intact()] * 3))
    np.testing.assert_allclose(np.asarray(o.arc), -0.2, atol=1e-9)


def test_flipped_or_nonfinite_is_invalid():
    f = _features([0.1, 0.1, 0.1], [0.0] * 3, [0.0] * 3)
    f["up_min"] = jnp.asarray([0.5, -0.2, 1.0])       # tilt 60 deg, flipped, upright
    f["nonfinite"] = jnp.asarray([False, False, True])
    o = H._outcome(H.HexapodConfig(), f, H.intact())
    np.testing.assert_array_equal(np.asarray(o.valid), [True, False, False])


def test_evaluate_interface(damaged_batch):
    g, dmg, o, _ = damaged_batch
    fit, desc, valid = H.evaluate(g, dmg, backend="native", task="duty")
    np.testing.assert_array_equal(np.asarray(fit), np.asarray(o.forward))
    np.testing.assert_array_equal(np.asarray(desc), np.asarray(o.duty))
    fit, desc, valid = H.evaluate(g[:2], "leg-0", backend="native", episode_s=3.0, task="xy")
    ox = H.evaluate_outcome(g[:2], "leg-0", backend="native", episode_s=3.0)
    np.testing.assert_array_equal(np.asarray(desc), np.asarray(ox.xy))
    np.testing.assert_array_equal(np.asarray(ox.xy)[:, 0], np.asarray(ox.forward))
    # the RTE arc criterion of the final pose, in float64: -|wrap(yaw - 2 atan2(y, x))|
    x, y = np.asarray(ox.xy, np.float64).T
    turn = np.asarray(ox.yaw, np.float64) - 2.0 * np.arctan2(y, x)
    np.testing.assert_allclose(np.asarray(fit), -np.abs(np.arctan2(np.sin(turn), np.cos(turn))),
                               atol=1e-5)
    with pytest.raises(UsageError):
        H.evaluate(np.zeros((3, 35)))
    with pytest.raises(UsageError):
        H.damage_from_name("leg-9")
    with pytest.raises(UsageError):
        H.evaluate(g, backend="gpu")
    assert backends.resolve_backend("auto") == ("native" if jax.default_backend() == "cpu"
                                                else "mjx")


# ----------------------------------------------------------------------------------------------
# the brax Env wrapper


def test_brax_env_steps_like_direct_mjx():
    """reset + 3 env steps (2 physics frames each) against hand-written MJX stepping of the
    same controls, in one compiled program, and against MuJoCo C (float64) for good measure."""
    from mujoco import mjx

    env = H.brax_env(n_frames=2)
    assert env.action_size == 18 and env.observation_size == 47
    mj = H.config_model(H.HexapodConfig())
    m = mjx.put_model(mj)
    lo, hi = mj.actuator_ctrlrange[:, 0], mj.actuator_ctrlrange[:, 1]
    actions = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 18)), jnp.float32)
    ctrls = (lo + hi) / 2 + (hi - lo) / 2 * np.asarray(actions, np.float64)   # [3, 18]

    @jax.jit
    def both(key, actions, ctrls):
        s0 = env.reset(key)

        def env_step(s, a):
            s = env.step(s, a)
            return s, (s.pipeline_state.qpos, s.obs, s.reward, s.done)

        _, env_out = jax.lax.scan(env_step, s0, actions)

        def direct(d, c):
            d = mjx.step(m, d.replace(ctrl=c))
            d = mjx.step(m, d.replace(ctrl=c))
            return d, d.qpos

        # the reference at full float32 precision, as the env steps (no TF32 on GPUs)
        with jax.default_matmul_precision("highest"):
            _, qpos = jax.lax.scan(direct, s0.pipeline_state, ctrls.astype(jnp.float32))
        return env_out, qpos, s0.pipeline_state.qpos

    (env_qpos, obs, reward, done), qpos, qpos0 = both(jax.random.key(0), actions, ctrls)
    np.testing.assert_allclose(np.asarray(env_qpos), np.asarray(qpos), atol=1e-6)
    np.testing.assert_allclose(np.asarray(obs[:, :23]), np.asarray(qpos[:, 2:]), atol=1e-6)
    x = np.concatenate([[float(qpos0[0])], np.asarray(qpos[:, 0], np.float64)])
    np.testing.assert_allclose(np.asarray(reward), np.diff(x) / 0.03, rtol=1e-4, atol=1e-4)
    assert not np.asarray(done).any()
    # a diverged state ends the episode (brax's auto-reset then restarts it)
    s0 = env.reset(jax.random.key(0))
    bad = s0.replace(pipeline_state=s0.pipeline_state.replace(
        qvel=s0.pipeline_state.qvel.at[7].set(jnp.nan)))
    assert float(jax.jit(env.step)(bad, actions[0]).done) == 1.0
    # MuJoCo C from the same start, same controls
    d = mujoco.MjData(mj)
    d.qpos[:] = np.asarray(qpos0, np.float64)
    for k in range(3):
        d.ctrl[:] = ctrls[k]
        mujoco.mj_step(mj, d)
        mujoco.mj_step(mj, d)
        np.testing.assert_allclose(np.asarray(qpos[k]), d.qpos, atol=1e-4)


def test_brax_env_max_torque_bounds_the_servo_stiffness_torque():
    """With ``max_torque`` every servo's stiffness term kp (ctrl - angle) stays within the
    limit at every physics step (MJX's actuator_force is kp (ctrl - q) - kv qdot at the
    state the step starts from), where the same full-swing actions without it ask for
    several times the limit."""
    env = H.brax_env(n_frames=1, max_torque=2.5)
    free = H.brax_env(n_frames=1)
    mj = env.mj_model
    adr = mj.jnt_qposadr[mj.actuator_trnid[:, 0]]
    vadr = mj.jnt_dofadr[mj.actuator_trnid[:, 0]]
    kp, kv = mj.actuator_gainprm[:, 0], -mj.actuator_biasprm[:, 2]
    # full swings that alternate every 3 steps: targets far from the joints
    sign = np.sign(np.random.default_rng(1).uniform(-1, 1, 18))
    actions = jnp.asarray(np.repeat([sign, -sign] * 4, 3, axis=0), jnp.float32)   # [24, 18]

    @jax.jit
    def run(actions):
        def go(e):
            def step(s, a):
                d0 = s.pipeline_state
                s = e.step(s, a)
                d = s.pipeline_state
                return s, (d.actuator_force, d0.qpos, d0.qvel, d.ctrl)

            return jax.lax.scan(step, e.reset(jax.random.key(0)), actions)[1]

        return go(env), go(free)

    (f, q, v, c), (f0, q0, v0, c0) = jax.tree.map(np.asarray, run(actions))
    stiffness = f + kv * v[:, vadr]                                    # kp (ctrl - q)
    np.testing.assert_allclose(stiffness, kp * (c - q[:, adr]), atol=1e-3)
    assert np.abs(stiffness).max() <= 2.5 + 1e-3
    assert np.abs(stiffness).max() >= 2.0          # the limit is reached, not avoided
    np.testing.assert_allclose(f0 + kv * v0[:, vadr], kp * (c0 - q0[:, adr]), atol=1e-3)
    assert np.abs(f0 + kv * v0[:, vadr]).max() > 3 * 2.5
    # the filter only moves a target towards its joint: the ctrl used lies between the
    # joint's angle and the commanded target
    target = np.asarray(jax.vmap(env.ctrl_from_action)(actions))
    lo, hi = np.minimum(q[:, adr], target), np.maximum(q[:, adr], target)
    assert ((c >= lo - 1e-5) & (c <= hi + 1e-5)).all()
    np.testing.assert_array_equal(c0, target)


def test_native_backend_inside_jit_and_vmap():
    """The host-callback path gives exactly the direct native results, also vmapped over
    damages (as IT&E vmaps damages x seeds)."""
    cfg = H.HexapodConfig(episode_s=1.0)
    g = H.random_genotypes(jax.random.key(5), 4)
    dmg = H.stack_damages([H.remove_leg(1), H.weaken_joint(3, 0.5)])
    run = jax.jit(jax.vmap(H.evaluate_fn(cfg, backend="native"), in_axes=(None, 0)))
    out = run(g, dmg)
    for k in range(2):
        want = H.evaluate_outcome(g, jax.tree.map(lambda x: x[k], dmg), backend="native",
                                  config=cfg)
        np.testing.assert_array_equal(np.asarray(out.xy[k]), np.asarray(want.xy))
        np.testing.assert_array_equal(np.asarray(out.duty[k]), np.asarray(want.duty))
        np.testing.assert_array_equal(np.asarray(out.valid[k]), np.asarray(want.valid))
    assert float(out.duty[0, :, 1].max()) == 0.0      # leg 1 removed in the first damage


def test_fast_physics_preset_backends_agree():
    """The GPU preset (3/4 Newton iterations, frictionless belly, scan unroll 4) is a model
    edit both backends see, and the shipped model is untouched. With an unconverged solver
    the two implementations agree less than at the XML's settings (measured on these 8
    random 5-s gaits: 5 within 1 cm, all within 2.8 cm, against 7 of 8 within 1 cm in
    test_backends_agree): we require half within 1 cm and all within 5 cm. (The scan unroll
    is left at 1 here: it only costs compile time on a CPU.)"""
    fast = H.physics_config("fast", unroll=1)
    m = H.config_model(fast)
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_PAIR, "torso")
    assert (m.opt.iterations, m.opt.ls_iterations, int(m.pair_dim[torso])) == (3, 4, 1)
    assert int(H.load_model().pair_dim[torso]) == 3 and H.load_model().opt.iterations == 4
    g = np.asarray(H.random_genotypes(jax.random.key(11), 8))
    a = H.evaluate_outcome(g, backend="mjx", config=fast)
    b = H.evaluate_outcome(g, backend="native", config=fast)
    assert np.array_equal(np.asarray(a.valid), np.asarray(b.valid)) and np.all(np.asarray(b.valid))
    dxy = np.max(np.abs(np.asarray(a.xy, np.float64) - np.asarray(b.xy)), axis=1)
    assert np.sum(dxy <= 0.01) >= 4 and np.all(dxy <= 0.05), dxy
    with pytest.raises(UsageError):
        H.physics_config("fastest")
