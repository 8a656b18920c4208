"""The discrepancy workflow against data generated with NATIVE MuJoCo (not MJX) from an
edited copy of the model, with sensor noise.

Budget: every MJX case of one model shares one compiled replay program (effect
parameters are traced inputs; same horizon, chunk and control history in every test),
so the cost is one compile per model plus a few seconds per case. The full
effect x model matrix runs in bench/discrepancy.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re

import mujoco
import numpy as np
import pytest

from jaxmdrl import discrepancy as dc
from jaxmdrl.cli import main as cli_main
from jaxmdrl.utils import UsageError

pytestmark = pytest.mark.xla_optimized  # MJX replays and fits run long (O0: 87 -> 319 s)

ASSETS = os.path.join(os.path.dirname(__file__), "..", "jaxmdrl", "envs", "assets")
CARTPOLE = os.path.join(ASSETS, "cartpole.xml")
PENDUBOT = os.path.join(ASSETS, "pendubot.xml")
# one config for all tests (one compile per model); fewer segments than the default.
# notebooks/discrepancy.ipynb uses it and _analyse's N, T, dt at CI size, to reuse the
# compiled replays: change both together
CFG = dc.DiscrepancyConfig(max_train_segments=256, max_held_segments=128)
_CACHE: dict = {}


@pytest.fixture(scope="module")
def cartpole():
    return mujoco.MjModel.from_xml_path(CARTPOLE)


def _analyse(m, path, effects, N=14, T=160, dt=0.02, seed=0, xml=None, cfg=CFG):
    key = (path, tuple(effects), N, T, dt, seed, xml, cfg)
    if key not in _CACHE:
        data = dc.synthesize(xml or path, effects, N=N, T=T, dt=dt, seed=seed)
        meas = dc.validate(data, m)
        _CACHE[key] = (dc.analyse(m, meas, cfg), meas, data)
    return _CACHE[key]


def _check_explained(rep, effects, shrink=0.8, tol=0.2):
    assert rep["verdict"] == "explained", rep["rounds"]
    found = {(e["name"], e["target"]): e for e in rep["effects"]}
    for name, target, value in effects:
        assert (name, target) in found, (effects, rep["effects"], rep["rounds"])
        e = found[(name, target)]
        assert abs(e["value"] - value) <= tol * abs(value), (e, value)
        assert e["interval"][0] <= e["value"] <= e["interval"][1]
    assert len(rep["effects"]) == len(effects), rep["effects"]
    assert rep["gap_after"] <= (1 - shrink) * rep["gap_before"], (rep["gap_before"], rep["gap_after"])


# ---------------------------------------------------------------- input checks (no MJX)

@pytest.mark.x64
def test_validate_refuses_mismatching_data(cartpole):
    good = {"qpos": np.zeros((3, 5, 2)), "qvel": np.zeros((3, 5, 2)), "ctrl": np.zeros((3, 5, 1)),
            "dt": 0.02}
    meas = dc.validate(good, cartpole)
    assert meas.n_sub == 2 and meas.N == 3 and meas.T == 5
    bad = dict(good, qpos=np.zeros((3, 5, 3)))
    with pytest.raises(UsageError, match=r"qpos has 3 columns .*nq=2"):
        dc.validate(bad, cartpole)
    q = np.zeros((3, 5, 2))
    q[2, 4, 1] = np.nan
    with pytest.raises(UsageError, match=r"qvel is nan in trajectory 2 at time index 4, column 1"):
        dc.validate(dict(good, qvel=q), cartpole)
    c = np.zeros((3, 5, 1))
    c[1, 3, 0] = np.inf
    with pytest.raises(UsageError, match=r"ctrl is inf in trajectory 1 at time index 3"):
        dc.validate(dict(good, ctrl=c), cartpole)
    with pytest.raises(UsageError, match=r"dt = 0.015 s is not a positive multiple of the model timestep 0.01"):
        dc.validate(dict(good, dt=0.015), cartpole)
    with pytest.raises(UsageError, match=r"dt = -0.02 must be a positive"):
        dc.validate(dict(good, dt=-0.02), cartpole)
    with pytest.raises(UsageError, match=r"ctrl has N, T = \(3, 4\) but qpos has \(3, 5\)"):
        dc.validate(dict(good, ctrl=np.zeros((3, 4, 1))), cartpole)
    with pytest.raises(UsageError, match=r"'qvel' is missing"):
        dc.validate({k: v for k, v in good.items() if k != "qvel"}, cartpole)


def test_cli_refuses_bad_file_with_one_line(tmp_path, capsys):
    p = tmp_path / "bad.npz"
    q = np.zeros((2, 6, 2))
    q[1, 2, 0] = np.nan
    np.savez(p, qpos=q, qvel=np.zeros((2, 6, 2)), ctrl=np.zeros((2, 6, 1)), dt=0.02)
    code = cli_main(["discrepancy", "--model", CARTPOLE, "--data", str(p), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "qpos is nan in trajectory 1 at time index 2, column 0" in err[0]
    code = cli_main(["discrepancy", "--model", CARTPOLE, "--synthesize", "armature:joint:nope=1",
                     "--out", str(tmp_path / "o")])
    assert code == 2
    assert "armature:joint:nope" in capsys.readouterr().err
    code = cli_main(["discrepancy", "--model", CARTPOLE, "--synthesize", "armature:joint:slider=0.1",
                     "--effects", "armature,stiction", "--trajectories", "2", "--steps", "5",
                     "--out", str(tmp_path / "o"), "--no-progress"])
    assert code == 2
    assert "--effects: unknown effect 'stiction'" in capsys.readouterr().err
    # settings that make no sense: one line each, before anything is synthesised
    for bad, says in ((["--noise", "-1", "0"], "--noise must be >= 0"),
                      (["--max-effects", "0"], "--max-effects must be >= 1"),
                      (["--dt", "-0.02"], "not a positive multiple of the model's timestep")):
        code = cli_main(["discrepancy", "--model", CARTPOLE, "--synthesize",
                         "armature:joint:slider=0.1", "--out", str(tmp_path / "o"),
                         "--no-progress", *bad])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and says in err[0], (bad, err)
    # --synthesize none: clean data, on its own only (taken as a request to synthesise: the
    # synthesis settings are checked)
    for synth, says in ((["none", "armature:joint:slider=0.1"], "cannot be combined"),
                        (["none"], "--synthesize needs --trajectories >= 2 (got 1)")):
        code = cli_main(["discrepancy", "--model", CARTPOLE, "--out", str(tmp_path / "o"),
                         "--trajectories", "1", "--no-progress",
                         *[a for s in synth for a in ("--synthesize", s)]])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and says in err[0], (synth, err)


def test_a_model_mjx_cannot_replay_is_refused_in_one_line(tmp_path, capsys):
    """MuJoCo's own test model has a height field under an ellipsoid, a collision MJX does
    not implement: one line and exit 2 instead of MJX's traceback, after the synthesised
    data are saved."""
    xml = tmp_path / "hfield.xml"
    xml.write_text("""
<mujoco>
  <asset><hfield name="h" nrow="3" ncol="3" size=".2 .2 .03 .03" elevation="1 0 1 0 1 0 1 0 1"/></asset>
  <worldbody>
    <geom type="hfield" hfield="h"/>
    <body pos="0 0 0.3"><joint name="slide" type="slide" axis="0 0 1"/>
      <geom type="ellipsoid" size="0.05 0.04 0.03" mass="0.1"/></body>
  </worldbody>
  <actuator><motor name="push" joint="slide" ctrlrange="-1 1"/></actuator>
</mujoco>""")
    out = tmp_path / "o"
    code = cli_main(["discrepancy", "--model", str(xml), "--synthesize",
                     "viscous_damping:joint:slide=0.5", "--trajectories", "2", "--steps", "6",
                     "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "MJX cannot replay this model" in err[0] and "HFIELD" in err[0], err
    assert (out / "synthetic.npz").exists()


def test_cache_setting_of_the_command_line_holds_for_the_discrepancy_command(tmp_path,
                                                                            monkeypatch):
    """``JAXMDRL_CACHE_DIR`` decides the compilation cache of every command: ``off`` leaves
    none (the discrepancy command used to turn one on in another folder), a folder is used.
    The refused data file stops the command before anything compiles."""
    import jax

    p = tmp_path / "bad.npz"
    np.savez(p, qpos=np.full((2, 6, 2), np.nan), qvel=np.zeros((2, 6, 2)),
             ctrl=np.zeros((2, 6, 1)), dt=0.02)
    argv = ["discrepancy", "--model", CARTPOLE, "--data", str(p), "--out", str(tmp_path / "o")]
    prev = jax.config.jax_compilation_cache_dir
    try:
        for setting, want in (("off", None), (str(tmp_path / "cache"), str(tmp_path / "cache"))):
            monkeypatch.setenv("JAXMDRL_CACHE_DIR", setting)
            jax.config.update("jax_compilation_cache_dir", None)
            assert cli_main(argv) == 2
            assert jax.config.jax_compilation_cache_dir == want, setting
    finally:
        jax.config.update("jax_compilation_cache_dir", prev)


def test_parse_effect_and_corrected_mjcf(cartpole):
    assert dc.parse_effect("coulomb_friction:joint:slider=0.8") == ("coulomb_friction", "joint:slider", 0.8)
    with pytest.raises(UsageError):
        dc.parse_effect("friction:joint:slider=0.8")
    effects = [{"name": "coulomb_friction", "target": "joint:slider", "value": 0.8, "unit": "N"},
               {"name": "body_mass", "target": "body:pole", "value": 0.7, "unit": "kg"},
               {"name": "actuator_gain", "target": "actuator:force", "value": 0.5, "unit": "factor"},
               {"name": "actuator_bias", "target": "actuator:force", "value": 1.5, "unit": "ctrl units"},
               {"name": "control_delay", "target": "actuator:force", "value": 0.03, "unit": "s"},
               {"name": "gravity_offset", "target": "joint:hinge", "value": 0.1, "unit": "rad"},
               {"name": "actuator_deadzone", "target": "actuator:force", "value": 2.0, "unit": "ctrl units"}]
    m2 = mujoco.MjModel.from_xml_string(dc.corrected_mjcf(CARTPOLE, cartpole, effects))
    assert m2.dof_frictionloss[0] == pytest.approx(0.8)
    pole = mujoco.mj_name2id(m2, mujoco.mjtObj.mjOBJ_BODY, "pole")
    assert m2.body_mass[pole] == pytest.approx(0.7)
    # inertia scaled with the mass (CoM kept): 0.0104166667 * 0.7 / 0.5 (MjSpec.to_xml
    # writes 6 significant digits)
    assert m2.body_inertia[pole, 0] == pytest.approx(0.0104166667 * 1.4, rel=1e-5)
    assert m2.body_ipos[pole, 2] == pytest.approx(-0.25)
    # force = 0.5 * (ctrl + 1.5): gain 0.5, affine bias 0.75
    assert m2.actuator_gainprm[0, 0] == pytest.approx(0.5)
    assert m2.actuator_biasprm[0, 0] == pytest.approx(0.75)
    assert m2.actuator_delay[0] == pytest.approx(0.03)
    assert m2.qpos0[1] == pytest.approx(0.1)
    num = mujoco.mj_name2id(m2, mujoco.mjtObj.mjOBJ_NUMERIC, "jaxmdrl:actuator_deadzone:force")
    assert m2.numeric_data[m2.numeric_adr[num]] == pytest.approx(2.0)


# A model that is not ours, written as users write them: unnamed bodies and actuators, a
# ball joint (nq != nv), a hinge motor and a slide position servo.
FOREIGN_ARM = """
<mujoco>
  <option timestep="0.005"/>
  <worldbody>
    <body pos="0 0 1">
      <joint type="ball" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0.2 0 -0.2" size="0.03" mass="0.6"/>
      <body pos="0.2 0 -0.2">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.02"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025" mass="0.3"/>
        <body pos="0.25 0 0">
          <joint name="wrist" type="slide" axis="1 0 0" damping="0.5" range="-0.1 0.1"/>
          <geom type="sphere" size="0.04" mass="0.2"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="elbow" gear="2" ctrlrange="-1 1"/>
    <position joint="wrist" kp="40" kv="2" ctrlrange="-0.1 0.1"/>
  </actuator>
</mujoco>
"""


def test_unnamed_targets_are_named_by_id_and_edit_the_right_element(tmp_path):
    """Unnamed bodies, joints and actuators get the targets ``body<id>``, ``joint<id>``,
    ``actuator<id>`` (``_unnamed`` appended where the model already uses that name), and an
    edit by such a target, on a spec that was never compiled, lands on that element alone."""
    path = tmp_path / "arm.xml"
    path.write_text(FOREIGN_ARM)
    m = mujoco.MjModel.from_xml_path(str(path))
    targets = {c.target for c in dc.build_library(m).candidates}
    assert targets == {"joint:elbow", "joint:wrist", "body:body1", "body:body2", "body:body3",
                       "actuator:actuator0", "actuator:actuator1"}
    spec = mujoco.MjSpec.from_file(str(path))
    dc.apply_to_spec(spec, m, [("body_mass", "body:body2", 0.45),
                               ("actuator_gain", "actuator:actuator1", 0.5)])
    m2 = spec.compile()
    np.testing.assert_allclose(m2.body_mass, [0.0, 0.6, 0.45, 0.2])
    np.testing.assert_allclose(m2.actuator_gainprm[:, 0], [1.0, 20.0])
    np.testing.assert_allclose(m2.actuator_biasprm[:, :3], [[0, 0, 0], [0, -20, -1]])
    with pytest.raises(UsageError, match=r"actuator_gain:actuator:2: unknown target .*"
                                         r"actuator:actuator0, actuator:actuator1"):
        dc.apply_to_spec(mujoco.MjSpec.from_file(str(path)), m,
                         [("actuator_gain", "actuator:2", 0.5)])
    # an unnamed joint whose id-name another joint already holds
    clash = """
<mujoco><worldbody>
  <body><joint type="hinge" axis="0 1 0"/><geom size="0.1" mass="1"/>
    <body pos="0 0 -0.3"><joint name="joint0" type="hinge" axis="0 1 0"/><geom size="0.1" mass="1"/>
    </body></body>
</worldbody></mujoco>"""
    mc = mujoco.MjModel.from_xml_string(clash)
    assert {c.target for c in dc.build_library(mc).candidates if c.name == "viscous_damping"} \
        == {"joint:joint0_unnamed", "joint:joint0"}
    for target, damping in (("joint:joint0_unnamed", [0.7, 0.0]), ("joint:joint0", [0.0, 0.7])):
        spec = mujoco.MjSpec.from_string(clash)
        dc.apply_to_spec(spec, mc, [("viscous_damping", target, 0.7)])
        np.testing.assert_allclose(spec.compile().dof_damping, damping)


# the cart-pole with a first-order filter (0.1 s) between the command and the force
with open(CARTPOLE) as _f:
    _CARTPOLE_XML = _f.read()
FILTERED_CARTPOLE = _CARTPOLE_XML.replace(
    '<motor name="force" joint="slider" gear="1" ctrlrange="-10 10" ctrllimited="true"/>',
    '<general name="force" joint="slider" gear="1" ctrlrange="-10 10" ctrllimited="true" '
    'dyntype="filter" dynprm="0.1"/>')


def test_activations_are_reconstructed_exactly_from_the_commands():
    """A replay starts from the actuator activations too, and data rarely hold them:
    validate() integrates them from the commands with MuJoCo, from zero at each trajectory's
    start, and they equal those of a full native simulation at every sample; a given
    ``act`` is checked; user-defined dynamics are refused in one line."""
    assert "dyntype" in FILTERED_CARTPOLE
    m = mujoco.MjModel.from_xml_string(FILTERED_CARTPOLE)
    rng = np.random.default_rng(0)
    N, T, n_sub = 3, 40, 2
    ctrl = rng.uniform(-10, 10, (N, T, 1))
    d = mujoco.MjData(m)
    act, qpos, qvel = np.zeros((N, T, 1)), np.zeros((N, T, 2)), np.zeros((N, T, 2))
    for n in range(N):
        mujoco.mj_resetData(m, d)
        d.qpos[1] = rng.uniform(-np.pi, np.pi)
        for t in range(T):
            act[n, t], qpos[n, t], qvel[n, t] = d.act, d.qpos, d.qvel
            for _ in range(n_sub):
                d.ctrl[:] = ctrl[n, t]
                mujoco.mj_step(m, d)
    data = {"qpos": qpos, "qvel": qvel, "ctrl": ctrl, "dt": n_sub * m.opt.timestep}
    meas = dc.validate(data, m)
    assert np.abs(act).max() > 1.0
    np.testing.assert_allclose(meas.act, act, rtol=0, atol=1e-12)
    # a first-order filter under the model's RK4: act - u shrinks by the RK4 stability
    # polynomial R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 at z = -h / tau each timestep
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    z = -m.opt.timestep / 0.1
    a, u = 0.0, ctrl[0, 0, 0]
    for _ in range(n_sub):
        a = u + (a - u) * (1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24)
    assert meas.act[0, 1, 0] == pytest.approx(a, rel=1e-12)
    with pytest.raises(UsageError, match=r"act has shape \(3, 40, 2\); expected \[3, 40, 1\]"):
        dc.validate(dict(data, act=np.zeros((N, T, 2))), m)
    user = mujoco.MjModel.from_xml_string(FILTERED_CARTPOLE.replace('dyntype="filter"',
                                                                    'dyntype="user"'))
    with pytest.raises(UsageError, match=r"user-defined activation dynamics.*act \[N, T, 1\]"):
        dc.validate(data, user)
    np.testing.assert_array_equal(dc.validate(dict(data, act=act + 1), user).act, act + 1)


@pytest.mark.x64
def test_gauss_newton_fit_matches_least_squares():
    """The optax Gauss-Newton fit on a linear residual r = X theta - y (a stand-in
    simulator) lands on NumPy's lstsq solution, and its Laplace sd is sigma sqrt((X^T X)^-1)."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(64, 2))
    y = X @ np.array([0.7, -1.3]) + 0.05 * rng.normal(size=64)

    class Lin:
        def predict(self, theta, seg):
            r = (X @ np.asarray(theta) - y).reshape(64, 1, 1)
            return None, None, r

        def jvp(self, theta, tangent, seg):
            return self.predict(theta, seg)[2], (X @ np.asarray(tangent)).reshape(64, 1, 1)

    cands = [dc.Candidate("viscous_damping", f"joint:j{i}", i, 0.0, -np.inf, np.inf, 1.0, 0.0, "-")
             for i in range(2)]
    chunk = {"mask": np.ones(64), "_traj": np.zeros(64, int)}
    res = dc.fit(Lin(), np.zeros(2), cands, [(chunk, None)])
    ref, rss, *_ = np.linalg.lstsq(X, y, rcond=None)
    np.testing.assert_allclose(res.values, ref, rtol=1e-6)
    sigma2 = rss[0] / (64 - 2)
    sd = np.sqrt(sigma2 * np.diag(np.linalg.inv(X.T @ X)))
    # one cluster: Laplace sd inflated x sqrt(10) (too few clusters for a sandwich)
    np.testing.assert_allclose(res.sd, sd * np.sqrt(10.0), rtol=1e-6)


@pytest.mark.x64
def test_grid_probe_and_line_search_fit_a_loss_with_jumps():
    """A stand-in simulator whose residual is a staircase in the parameter (zero derivative
    everywhere, as a multi-step loss through intermittent contacts is locally): the
    linearised screen sees nothing, the grid probe does, and the golden-section fit lands
    within one stair of the minimum with an interval that covers it."""
    true, stair = 1.4, 0.01
    c_s = np.linspace(0.5, 1.5, 16)

    class Stairs:
        def predict(self, theta, seg):
            q = np.round((np.asarray(theta)[0] - true) / stair) * stair
            return None, None, (c_s * q + 0.01 * np.sin(7 * c_s)).reshape(16, 1, 1)

        def jvp(self, theta, tangent, seg):
            return self.predict(theta, seg)[2], np.zeros((16, 1, 1))

    sim = Stairs()
    sim.cfg = dc.SimConfig(n_sub=1, H=1, L=1, S=16)

    class _M:
        nv = 1

    sim.m = _M()
    cand = dc.Candidate("body_mass", "body:b", 0, 1.031, 1e-3, np.inf, 1.031, 1.031, "kg")
    chunk = ({"mask": np.ones(16), "_traj": np.arange(16) % 4}, None)
    theta0 = np.array([cand.nominal])
    assert dc.screen(sim, theta0, [cand], chunk)[0].ratio == pytest.approx(1.0)
    g = dc.grid_screen(sim, theta0, [cand], chunk)[0]
    assert g.ratio < 0.2 and g.theta_init[0] == pytest.approx(1.031 * 1.25)
    res = dc.fit_line(sim, g.theta_init, [cand], [chunk], n_eval=12)
    assert abs(res.values[0] - true) <= stair
    assert res.interval[0, 0] <= true <= res.interval[0, 1]
    assert res.loss < 0.02 * res.loss_start


# ---------------------------------------------------------------- MJX replay vs native MuJoCo

@pytest.mark.parametrize("effect", [
    ("viscous_damping", "joint:slider", 0.5), ("armature", "joint:hinge", 0.01),
    ("body_mass", "body:pole", 0.7), ("actuator_gain", "actuator:force", 0.7),
    ("actuator_bias", "actuator:force", 1.0), ("control_delay", "actuator:force", 0.04),
    ("actuator_deadzone", "actuator:force", 2.0), ("actuator_saturation", "actuator:force", 5.0),
    ("gravity_offset", "joint:hinge", 0.2)])
def test_mjx_effect_edit_matches_native_edited_model(cartpole, effect):
    """Each effect as an MJX edit with a traced parameter reproduces native MuJoCo run on
    the MjSpec-edited model (noise-free) to float32 accuracy, while the nominal model is
    far off."""
    data = dc.synthesize(CARTPOLE, [effect], N=2, T=40, dt=0.02, qpos_noise=0, qvel_noise=0, seed=3)
    meas = dc.validate(data, cartpole)
    lib = dc.build_library(cartpole, ctrl_abs_max=np.abs(meas.ctrl).max((0, 1)))
    sim = dc.get_simulator(cartpole, lib, dc.SimConfig(n_sub=2, H=CFG.H, L=CFG.L, S=128), 0.02)
    from jaxmdrl.discrepancy import _data

    w = np.ones(4)
    ch = _data.segments(meas, np.arange(2), CFG.H, CFG.L, 128, 64, w, np.ones(2))[0]
    theta = lib.theta0.copy()
    theta[lib.find(effect[0], effect[1]).index] = effect[2]
    msk = ch["mask"] > 0
    err = np.abs(np.asarray(sim.predict(theta, _data.device_chunk(ch))[2]))[msk].max()
    err0 = np.abs(np.asarray(sim.predict(lib.theta0, _data.device_chunk(ch))[2]))[msk].max()
    assert err < 2e-4 and err0 > 100 * err, (err, err0)


def test_replay_lowers_without_lapack_custom_calls(cartpole):
    """The replay's Cholesky factorisations and triangular solves (MJX's mass matrix, Newton
    Hessian, implicit step) are not lowered to jaxlib's batched LAPACK custom calls that can
    wedge the 2-thread XLA:CPU pool (see jaxmdrl.discrepancy._sim): the solves are HLO ops
    and every LAPACK call is a Cholesky of one matrix; the same program lowered outside the
    guard has batched ``potrf`` and ``trsm`` calls, and the guard restores the table."""
    from jaxmdrl.discrepancy import _data, _sim

    data = dc.synthesize(CARTPOLE, [], N=2, T=12, seed=0)
    meas = dc.validate(data, cartpole)
    lib = dc.build_library(cartpole)
    cfg = dc.SimConfig(n_sub=2, H=3, L=2, S=4)
    seg = _data.device_chunk(_data.segments(meas, np.arange(2), 3, 2, 4, 4, np.ones(4), np.ones(2))[0])
    th = np.asarray(lib.theta0, np.float32)
    guarded = dc.Simulator(cartpole, lib, cfg, 0.02)
    # lowered for the CPU (the guard's platform) wherever the test runs
    with _sim.unbatched_cpu_linalg():
        text = guarded._jvp.trace(th, th, seg).lower(lowering_platforms=("cpu",)).as_text()
    assert "triangular_solve" in text
    # no custom call but one-matrix Choleskys and buffer allocation (jaxlib 0.11's empty arrays)
    assert set(re.findall(r"custom_call @(\w+)", text)) <= {"AllocateBuffer",
                                                             "lapack_spotrf_ffi"}, text
    batch_dims = re.findall(r'lapack_spotrf_ffi.*?num_batch_dims = "(\d+)"', text)
    assert batch_dims and set(batch_dims) == {"0"}
    assert len(batch_dims) == text.count("lapack_")  # every LAPACK call was parsed
    plain = dc.Simulator(cartpole, lib, cfg, 0.02)._jvp.trace(th, th, seg).lower(
        lowering_platforms=("cpu",)).as_text()
    assert "lapack_spotrf" in plain and "lapack_strsm" in plain
    assert set(re.findall(r'lapack_s\w+.*?num_batch_dims = "(\d+)"', plain)) - {"0"}


# ---------------------------------------------------------------- the workflow

def test_clean_data_gives_no_discrepancy(cartpole):
    res, _, _ = _analyse(cartpole, CARTPOLE, [], seed=5)
    rep = res.report
    assert rep["verdict"] == "no_discrepancy", rep["rounds"]
    assert rep["effects"] == []


@pytest.mark.parametrize("effect", [
    ("coulomb_friction", "joint:slider", 1.0),
    ("actuator_deadzone", "actuator:force", 2.0),
    ("control_delay", "actuator:force", 0.04),
])
def test_cartpole_hidden_effect_is_named(cartpole, effect):
    res, _, _ = _analyse(cartpole, CARTPOLE, [effect], seed=1)
    _check_explained(res.report, [effect])


def test_exactly_confounded_pair_is_reported_with_both_values(cartpole):
    """Armature on the slider and the cart's mass enter the dynamics identically (both add to
    the slider's diagonal of M only; gravity is normal to the slider): the report picks one,
    names the other as its confound (Jacobian cosine ~1, held-out gaps within 5 %) and gives
    both fitted values, which agree with the hidden armature through m_cart + armature."""
    hidden = 0.3
    res, _, _ = _analyse(cartpole, CARTPOLE, [("armature", "joint:slider", hidden)], seed=1)
    rep = res.report
    pair = {"armature:joint:slider", "body_mass:body:cart"}
    assert rep["verdict"] == "explained" and len(rep["effects"]) == 1, rep["rounds"]
    chosen = rep["effects"][0]
    assert f"{chosen['name']}:{chosen['target']}" in pair
    conf = [c for c in rep["confounded"] if set(c["effects"]) == pair]
    assert len(conf) == 1 and conf[0]["jacobian_cosine"] >= 0.99, rep["confounded"]
    values = dict(zip(conf[0]["effects"], conf[0]["values"]))
    m_cart = float(cartpole.body("cart").mass[0])
    assert abs(values["armature:joint:slider"] - hidden) <= 0.2 * hidden, values
    assert abs(values["body_mass:body:cart"] - (m_cart + hidden)) <= 0.2 * hidden, values
    assert rep["gap_after"] <= 0.2 * rep["gap_before"]


def test_localisation_points_at_the_signature(cartpole):
    """Coulomb friction on the slider: the slider's top regressor is sign(qvel), with a
    significant velocity-sign regime (Welch t), and the mean residual opposes the motion."""
    res, _, _ = _analyse(cartpole, CARTPOLE, [("coulomb_friction", "joint:slider", 1.0)], seed=1)
    slider = res.localisation["dofs"]["slider"]
    corr = slider["correlations"]
    top = max(corr, key=lambda k: abs(corr[k]["r"]))
    assert top == "sign(qvel)" and corr[top]["r"] < -0.5 and corr[top]["p"] < 1e-10
    reg = slider["regimes"]["velocity_sign"]
    assert reg["p"] < 1e-10 and reg["mean_pos"] < 0 < reg["mean_neg"]
    # the residual mean at positive velocity is about -F / (cart + pole mass) = -1 N / 1 kg
    assert -1.5 < reg["mean_pos"] < -0.6


def test_two_hidden_effects_are_both_named(cartpole):
    effects = [("coulomb_friction", "joint:slider", 0.8), ("actuator_gain", "actuator:force", 0.75)]
    res, _, _ = _analyse(cartpole, CARTPOLE, effects, seed=2)
    _check_explained(res.report, effects)


def test_effect_outside_the_library_is_unexplained(cartpole):
    """A spring on the slider (stiffness is not in the vocabulary): no effect is claimed,
    the verdict is 'unexplained', and a GP on the residual closes part of the gap."""
    xml = open(CARTPOLE).read().replace('damping="0.1" range', 'damping="0.1" stiffness="3" range')
    res, _, _ = _analyse(cartpole, CARTPOLE, [], seed=2, xml=xml)
    rep = res.report
    assert rep["verdict"] == "unexplained", rep["rounds"]
    assert rep["effects"] == []
    assert rep["gap_after"] == rep["gap_before"]
    assert rep["gp"]["fraction_closed"] > 0.3, rep["gp"]


def test_effect_outside_the_library_stays_unexplained_with_stated_noise(cartpole):
    """With the sensor noise stated, a partial fit of the spring is not 'at the noise
    floor' (the floor estimate cannot turn a wrong model into an explanation)."""
    xml = open(CARTPOLE).read().replace('damping="0.1" range', 'damping="0.1" stiffness="3" range')
    _, meas, _ = _analyse(cartpole, CARTPOLE, [], seed=2, xml=xml)
    import dataclasses

    rep = dc.analyse(cartpole, meas, dataclasses.replace(CFG, sensor_noise=(1e-3, 1e-2), gp=False)).report
    assert rep["verdict"] == "unexplained", rep["rounds"]
    assert rep["effects"] == []
    fl = rep["noise_floor"]
    assert not fl["after_at_floor"] and not fl["before_at_floor"], fl


def test_noise_floor_predicts_the_oracle_gap_on_native_data(cartpole):
    """The parametric bootstrap (MJX data of a model + the stated sensor noise) predicts the
    held-out gap that the exact model leaves on the native-MuJoCo data; with no noise it is
    zero (the chained replay and the segment replays agree, controls aligned)."""
    from jaxmdrl.discrepancy._workflow import _heldout_errors

    effect = ("coulomb_friction", "joint:slider", 1.0)
    res, meas, _ = _analyse(cartpole, CARTPOLE, [effect], seed=1)
    x = res.extras
    th = x["theta0"].copy()
    th[res.lib.find(*effect[:2]).index] = effect[2]
    e_oracle = float(np.mean(_heldout_errors(x["sim"], th, x["he_chunks"])[0]))
    e_nominal = float(np.mean(_heldout_errors(x["sim"], x["theta0"], x["he_chunks"])[0]))
    fl = dc.noise_floor(x["sim"], th, meas, x["held"], x["w"], x["eps"], CFG.max_held_segments,
                        (1e-3, 1e-2), replicates=6)
    assert 2 * np.mean(fl.mse) - fl.upper <= e_oracle <= fl.upper, (e_oracle, fl.mse)
    assert fl.at_floor(e_oracle) and not fl.at_floor(e_nominal)
    # (at the nominal model: the smooth-friction term reads the last step's acceleration,
    # which a replay started mid-trajectory does not have)
    fl0 = dc.noise_floor(x["sim"], x["theta0"], meas, x["held"], x["w"], x["eps"],
                         CFG.max_held_segments, (0.0, 0.0), replicates=2)
    assert fl0.gap <= 1e-3 * np.sqrt(e_nominal), (fl0.gap, e_nominal)


@pytest.mark.x64
def test_paired_improvement_matches_a_t_test_on_block_means():
    from scipy import stats

    rng = np.random.default_rng(0)
    traj = np.repeat(np.arange(3), 40)
    start = np.tile(np.arange(40) * 4, 3)                      # 4-sample stride, H = 10
    e0 = rng.gamma(2.0, 0.5, 120)
    ea = e0 - 0.05 + rng.normal(0, 0.2, 120)
    out = dc.paired_improvement(e0, ea, traj, start, H=10)
    d = e0 - ea
    blocks = [d[(traj == n) & (start // 10 == b)].mean() for n in range(3) for b in range(16)
              if ((traj == n) & (start // 10 == b)).any()]
    ref = stats.ttest_1samp(blocks, 0.0, alternative="greater")
    assert out["blocks"] == len(blocks)
    np.testing.assert_allclose([out["mean_mse_drop"], out["t"], out["p_value"]],
                               [np.mean(blocks), ref.statistic, ref.pvalue], rtol=1e-10)


def test_a_model_that_is_not_ours_two_hidden_effects_on_unnamed_targets(tmp_path):
    """The issue's 'any MuJoCo model': FOREIGN_ARM (unnamed bodies and actuators, a ball
    joint, nq 6 != nv 5) with a heavier middle link and a weaker elbow motor, both unnamed.
    Both are named with their id-targets, within 20 %, the held-out gap shrinks by 80 %, and
    the corrected MJCF carries both edits on those elements (measured 2026-12-25, 2-core CPU,
    full vocabulary, half the usual segments: 0.598 / 0.594 for 0.6 / 0.6, gap 0.373 ->
    0.036, 79 s with the compile)."""
    path = tmp_path / "arm.xml"
    path.write_text(FOREIGN_ARM)
    m = mujoco.MjModel.from_xml_path(str(path))
    effects = [("body_mass", "body:body2", 0.6), ("actuator_gain", "actuator:actuator0", 0.6)]
    res, _, _ = _analyse(m, str(path), effects, N=10, T=120, seed=1,
                         cfg=dataclasses.replace(CFG, max_train_segments=128,
                                                 max_held_segments=64))
    _check_explained(res.report, effects)
    m2 = mujoco.MjModel.from_xml_string(dc.corrected_mjcf(str(path), m, res.report["effects"]))
    np.testing.assert_allclose(m2.body_mass, [0.0, 0.6, 0.6, 0.2], rtol=0.2)
    np.testing.assert_allclose(m2.body_mass[[1, 3]], [0.6, 0.2])
    np.testing.assert_allclose(m2.actuator_gainprm[:, 0], [0.6, 40.0], rtol=0.2)
    assert m2.actuator_gainprm[1, 0] == 40.0


# a crank-rocker four-bar linkage (a closed chain: one connect constraint), driven at the
# crank, links that do not collide with each other; and a free box welded to a two-link arm
# beside a polynomially coupled joint pair and a fixed-tendon equality (every equality kind)
with open(os.path.join(os.path.dirname(__file__), "models", "four_bar.xml")) as _f:
    FOUR_BAR = _f.read()  # also run by bench/discrepancy.py --models foreign
WELDED = """
<mujoco><option timestep="0.002"/><default><geom contype="0" conaffinity="0"/></default>
<worldbody>
 <body name="a" pos="0 0 1"><joint name="a1" axis="0 1 0"/><joint name="a2" axis="1 0 0"/>
  <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" mass="0.5"/>
  <body name="b" pos="0.3 0 0"><joint name="b1" axis="0 0 1"/>
   <geom type="box" size="0.05 0.03 0.02" mass="0.3"/></body></body>
 <body name="c" pos="0.3 0.2 1"><freejoint/><geom type="box" size="0.05 0.03 0.02" mass="0.3"/></body>
 <body name="e" pos="0 1 1"><joint name="e1" axis="0 1 0"/>
  <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.02" mass="0.2"/>
  <body name="f" pos="0.2 0 0"><joint name="f1" axis="0 1 0"/>
   <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.02" mass="0.2"/></body></body>
</worldbody>
<tendon><fixed name="t"><joint joint="e1" coef="1"/><joint joint="f1" coef="0.5"/></fixed></tendon>
<equality><weld body1="b" body2="c" relpose="0 0 0 1 0 0 0" torquescale="0.5"/>
 <joint joint1="f1" joint2="e1" polycoef="0 0.5 0.3 0.1 0"/><tendon tendon1="t" polycoef="0.1 0 0 0 0"/>
</equality>
<actuator><motor joint="a1" ctrlrange="-1 1"/><motor joint="e1" ctrlrange="-0.5 0.5"/></actuator>
</mujoco>
"""


@pytest.mark.parametrize("xml", [FOUR_BAR, WELDED], ids=["four-bar", "weld"])
def test_the_replay_steps_equality_constraints_as_mujoco_c_does(xml):
    """MuJoCo C 4.0 adds -dJ/dt qvel to the reference acceleration of connect and weld
    constraints; mjx.step does not (one 4 ms sample of the four-bar at up to 40 rad/s:
    2.4 rad/s apart, median 0.08; of the weld model at up to 10 rad/s: 0.09, median 0.005).
    The replay's step adds it: one sample from each native
    state agrees with mj_step to 1e-4 rad/s (measured 1.7e-5 four-bar, 1.5e-6 weld).
    The synthesised starts are on the constraints (random hinge angles moved onto them)."""
    import jax
    from mujoco import mjx

    from jaxmdrl.discrepancy._engine import c_adds_velocity_product, step_fn

    m = mujoco.MjModel.from_xml_string(xml)
    data = dc.synthesize(xml, [], N=3, T=60, qpos_noise=0.0, qvel_noise=0.0, seed=1)
    q, v, u = data["qpos"], data["qvel"], data["ctrl"]
    d = mujoco.MjData(m)
    for n in range(3):
        d.qpos[:], d.qvel[:] = q[n, 0], v[n, 0]
        mujoco.mj_forward(m, d)
        eq = d.efc_type[:d.nefc] == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
        assert np.abs(d.efc_pos[:d.nefc][eq]).max() < 1e-8
        assert np.abs(d.efc_vel[:d.nefc][eq]).max() < 1e-8
    mx = mjx.put_model(m)
    n_sub = int(round(float(data["dt"]) / m.opt.timestep))

    def one_sample(step):
        @jax.jit
        def f(q0, v0, uk):
            dd = mjx.make_data(mx).replace(qpos=q0, qvel=v0, ctrl=uk)
            return jax.lax.fori_loop(0, n_sub, lambda _, x: step(mx, x), dd).qvel
        return np.array([np.abs(np.asarray(f(q[n, k], v[n, k], u[n, k])) - v[n, k + 1]).max()
                         for n in range(3) for k in range(0, 59, 4)])

    assert c_adds_velocity_product()  # MuJoCo 4.0 (pyproject); the test is about that engine
    assert step_fn(m) is not mjx.step
    err = one_sample(step_fn(m))     # (plain mjx.step: up to 2.4 / 0.09 rad/s, see above)
    assert err.max() < 1e-4, err


def test_a_closed_chain_under_rk4_is_refused_in_one_line():
    """The replay adds the velocity-product term only with the Euler and implicitfast
    integrators (its own forward pass; MJX's RK4 calls MJX's forward): RK4 is refused with
    the integrators that work, before anything is compiled."""
    from jaxmdrl.discrepancy._engine import step_fn

    m = mujoco.MjModel.from_xml_string(FOUR_BAR.replace('timestep="0.002"',
                                                        'timestep="0.002" integrator="RK4"'))
    with pytest.raises(UsageError, match="RK4 integrator.*Euler or implicitfast"):
        step_fn(m)


def test_random_starts_respect_joint_limits():
    """synthesize drew every hinge in [-pi, pi): brax's hopper started up to 2.9 rad past its
    joint limits and snapped back at 30-60 rad/s. Limited hinges are now drawn in their
    range (unlimited ones as before) and a limited slide is clipped
    into its range."""
    xml = """<mujoco><compiler angle="radian"/><worldbody>
      <body><joint name="rail" type="slide" axis="1 0 0" range="0.2 0.4" limited="true"/>
       <geom type="box" size="0.05 0.05 0.05" mass="1"/>
       <body><joint name="free" axis="0 1 0"/><geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.02" mass="0.1"/>
        <body pos="0 0 -0.3"><joint name="knee" axis="0 1 0" range="-0.5 1.0" limited="true"/>
         <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.02" mass="0.1"/></body></body></body>
      </worldbody><actuator><motor joint="knee" ctrlrange="-1 1"/></actuator></mujoco>"""
    q0 = dc.synthesize(xml, [], N=200, T=2, qpos_noise=0.0, qvel_noise=0.0, seed=0)["qpos"][:, 0]
    np.testing.assert_array_equal(q0[:, 0], 0.2)
    assert -0.5 <= q0[:, 2].min() < -0.45 and 0.95 < q0[:, 2].max() <= 1.0
    assert q0[:, 1].min() < -3.0 and q0[:, 1].max() > 3.0


def test_a_closed_chain_with_hidden_damping_is_explained():
    """A four-bar linkage with damping hidden at the rocker: named at its joint within 20 %,
    the corrected model at the noise floor (measured 2026-12-25, 12 x 100 samples, 2-core
    CPU, 49 s with the compile: 0.02008 for 0.02, gap 0.027 -> 0.0100, floor 0.0102; with
    10 trajectories and half the segments the fit was as good, 0.02016, but its gap stayed
    6 % above the floor). Through plain mjx.step the same data gave gap 0.116 and
    'unexplained', and clean data gap 0.122, 13x its noise floor."""
    m = mujoco.MjModel.from_xml_string(FOUR_BAR)
    effect = ("viscous_damping", "joint:j_rocker", 0.02)
    cfg = dataclasses.replace(CFG, sensor_noise=(1e-3, 1e-2))
    res, _, _ = _analyse(m, "four-bar", [effect], N=12, T=100, dt=0.004, seed=0, xml=FOUR_BAR,
                         cfg=cfg)
    rep = res.report
    assert rep["verdict"] == "explained", rep["rounds"]
    assert [(e["name"], e["target"]) for e in rep["effects"]] == [effect[:2]], rep["effects"]
    assert abs(rep["effects"][0]["value"] - effect[2]) <= 0.2 * effect[2], rep["effects"]
    assert rep["noise_floor"]["after_at_floor"] and not rep["noise_floor"]["before_at_floor"]


def test_a_gap_above_the_stated_noise_floor_is_not_called_no_discrepancy(cartpole):
    """Clean data analysed with the sensor noise understated tenfold: nothing in the library
    explains the gap, but it is far above the floor that noise would leave, so the verdict
    is 'unexplained' (before the fix: 'no_discrepancy', because the residual is not
    predictable from the state -- it is noise the user did not declare)."""
    _, meas, _ = _analyse(cartpole, CARTPOLE, [], seed=5)
    rep = dc.analyse(cartpole, meas, dataclasses.replace(CFG, sensor_noise=(1e-4, 1e-3),
                                                         gp=False)).report
    assert not rep["noise_floor"]["before_at_floor"], rep["noise_floor"]
    assert rep["verdict"] == "unexplained" and rep["effects"] == [], rep["rounds"]


@pytest.mark.parametrize("effects", [[], [("control_delay", "actuator:force", 0.04)]])
def test_a_filtered_actuator_starts_each_replay_from_its_activation(effects):
    """With a 0.1 s filter in the actuator, replays that started from zero activation
    found a 1.66x gain and a 0.048 s delay in clean data (12 x 100 samples, 2026-12-25).
    Started from the reconstructed activation, run up to each start through the
    candidate's command path over 3 time constants: clean data give no_discrepancy and a
    hidden 0.04 s delay is named alone (measured: 0.0400 s, gap 0.046 -> 0.0069)."""
    m = mujoco.MjModel.from_xml_string(FILTERED_CARTPOLE)
    res, _, _ = _analyse(m, "filtered-cartpole", effects, N=12, T=100, seed=3,
                         xml=FILTERED_CARTPOLE)
    if effects:
        _check_explained(res.report, effects)
    else:
        assert res.report["verdict"] == "no_discrepancy", res.report["rounds"]


def test_pendubot_hidden_effect_is_named():
    m = mujoco.MjModel.from_xml_path(PENDUBOT)
    effect = ("gravity_offset", "joint:elbow", 0.1)
    res, _, _ = _analyse(m, PENDUBOT, [effect], dt=0.01, seed=1)
    _check_explained(res.report, [effect])


def test_cli_end_to_end(tmp_path, svg_backend):
    out = tmp_path / "out"
    code = cli_main(["discrepancy", "--model", CARTPOLE, "--synthesize",
                     "actuator_saturation:actuator:force=5", "--trajectories", "14", "--steps", "160",
                     "--out", str(out), "--no-progress", "--json", str(tmp_path / "s.json")])
    assert code == 0
    rep = json.loads((out / "report.json").read_text())
    assert set(rep) >= {"verdict", "effects", "gap_before", "gap_after", "per_dof", "confounded"}
    _check_explained(rep, [("actuator_saturation", "actuator:force", 5.0)])
    assert set(rep["per_dof"]) == {"slider", "hinge"}
    for v in rep["per_dof"].values():
        assert v["after"] < v["before"]
    m2 = mujoco.MjModel.from_xml_path(str(out / "corrected.xml"))
    assert m2.actuator_ctrlrange[0].tolist() == pytest.approx([-rep["effects"][0]["value"],
                                                               rep["effects"][0]["value"]])
    assert (out / "trajectories.png").stat().st_size > 1000
    assert (out / "residual_vs_regressor.png").stat().st_size > 1000
    import matplotlib
    import matplotlib.pyplot as plt

    # the plots were drawn without switching the caller's backend (a notebook's inline one)
    assert matplotlib.get_backend() == "svg" and plt.get_fignums() == []
    # 12 x 2.2 in per dof (slider, hinge) at 90 dpi
    assert plt.imread(str(out / "trajectories.png")).shape[:2] == (396, 1080)
    # the data the command generated reloads and matches the model
    meas = dc.load_measured(str(out / "synthetic.npz"), m2)
    raw = np.load(out / "synthetic.npz")
    assert meas.qpos.shape == (14, 160, m2.nq) and meas.ctrl.shape == (14, 160, m2.nu)
    for k in ("qpos", "qvel", "ctrl"):
        np.testing.assert_array_equal(getattr(meas, k), raw[k])
    assert meas.n_sub * m2.opt.timestep == pytest.approx(meas.dt)
    assert np.abs(raw["ctrl"]).max() > 5.0   # the commands reach past the hidden limit
    summ = json.loads((tmp_path / "s.json").read_text())
    assert summ["command"] == "discrepancy" and summ["summary"]["verdict"] == "explained"
