"""The discrepancy workflow on the hexapod (24 dofs, free-floating torso, intermittent foot
contacts): data generated with NATIVE MuJoCo from an edited copy of
jaxmdrl/envs/assets/hexapod.xml (whatever its servo gains are at test time); the workflow
runs on the unedited model.

Small data (6 x 60 samples noise-free, 16 x 120 with noise; 32 training segments, a few
candidates) so that the file is one MJX compile plus two short analyses. Measured on the
2-core CI machine, cold cache, this file alone (2026-12-20): 50 s of compilation and 57 s
of run for the first case, 106-129 s of run for the second, half of it the grid screen (about
56 replays of one chunk); under the suite's two workers, 174 s and 149 s.
bench/discrepancy.py --models hexapod runs body_mass, actuator_gain and viscous_damping at
full size, and ``--floors`` measures the floors quoted below.

Two cases, same hidden effect (knee-0 servo gain x 0.5), same excitation:

1. Noise-free samples: the issue's criterion as it stands -- verdict "explained", effect
   and target right, value within 20 %, held-out multi-step gap shrunk by >= 80 %. This
   checks the workflow and the MJX-vs-native floor (the oracle, i.e. the replay with the
   hidden value, leaves 0.8 % of the gap: 0.0012 of 0.154).
2. Sensor noise 1e-3 on qpos, 1e-2 on qvel (encoder quantisation of the MX-28, 0.088 deg
   = 1.5e-3 rad, has sd 4.4e-4 rad, and its finite-difference velocity at 33 Hz
   ~0.02 rad/s; motion capture jitter 0.1-0.5 mm): there the 80 % shrink is out of reach
   for ANY model, so the test checks the reducible part. Measured on this case (H = 10,
   held-out RMS of the scaled residual, gap_before 0.182):

   - oracle with noisy data: 0.160 (12 % shrink);
   - noise on the targets only (exact start states): 0.041 -- the sensor noise of the
     compared samples alone caps the shrink at 74 %;
   - noise on the start states only: 0.155; with 0.1x the noise (0.1 mm, 1e-3 m/s):
     0.061, still 40 % of the gap;
   - the sensitivity is the robot's, not MJX's: in native MuJoCo a 1e-5 m change of the
     torso height changes the scaled 10-sample replay by 4e-4, a 1e-4 m change by 0.04-0.07
     (foot contacts switch), the same with 50 solver iterations instead of 4;
   - best single channel (the knee-0 angle itself): the oracle leaves 28 % of its gap,
     so no channel weighting reaches 80 % either; a longer horizon is worse (H = 20:
     the noise-free oracle already leaves 9 %, chaos);
   - start-state estimates from the samples around it (local polynomial fits of positions
     and velocities) make it worse: at 33 Hz the servo (pole at kv/armature ~ 200 /s)
     and the contacts are not smooth over a few samples;
   - subtracting the spread of an ensemble of replays from re-noised start states
     over-subtracts (the members start off the contact-consistent states the robot is in);
   - the robot on a stand (torso fixed 0.5 m up, no free joint, no contacts; 2026-12-21):
     the replay is smooth, but unloaded legs barely show the weak servo (kv / kp, the
     servo's time constant, does not change with the gain; only the small gravity offset
     does). Same data size and noise: gap 0.018, oracle 0.012 (34 % shrink) at H = 10 and
     half the command range; 0.010 and 0.005 (51 %) at H = 30 and the full range; the
     workflow says "no_discrepancy" both times.

   What the workflow can show instead, with the noise stated (``sensor_noise``): the effect
   is named with its target, its value is within 20 %, the verdict is "explained" because
   the corrected model's held-out gap is AT THE NOISE FLOOR (a parametric bootstrap of its
   own MJX data with that noise, whose interval must also contain the oracle's gap on the
   native data) and it beats the nominal model on the same held-out segments (paired
   block t-test, >= 40 blocks, p < 0.01 / candidates compared), and it closes >= 80 % of
   the REDUCIBLE gap, (gap_before - gap_after) / (gap_before - gap_oracle). This case uses
   16 trajectories x 120 samples (5 held out) for the power of the paired test.
"""

from __future__ import annotations

import dataclasses
import os

import mujoco
import numpy as np
import pytest

from jaxmdrl import discrepancy as dc
from jaxmdrl.discrepancy._workflow import _heldout_errors

pytestmark = pytest.mark.xla_optimized  # MJX replays of the hexapod run long (O0: 233 -> 593 s)

HEXAPOD = os.path.join(os.path.dirname(__file__), "..", "jaxmdrl", "envs", "assets", "hexapod.xml")
EFFECT = ("actuator_gain", "actuator:knee0", 0.5)
# the effects a weak servo is confounded with (B.6), to keep the search small
CFG = dc.DiscrepancyConfig(max_train_segments=32, max_held_segments=32, max_candidates=12,
                           top_m=1, max_effects=1, fit_iters=4, line_evals=8, gp=False,
                           effects=("actuator_gain", "armature", "body_mass",
                                    "coulomb_friction", "viscous_damping"))


@pytest.fixture(scope="module")
def hexapod():
    return mujoco.MjModel.from_xml_path(HEXAPOD)


def _run(m, noise: bool):
    # noisy case: more held-out data (5 held-out trajectories, ~55 blocks of H samples)
    # for the paired test; the fits still use 32 training segments
    N, T = (16, 120) if noise else (6, 60)
    kw = {} if noise else dict(qpos_noise=0.0, qvel_noise=0.0)
    data = dc.synthesize(HEXAPOD, [EFFECT], N=N, T=T, dt=0.03, seed=3, settle_s=0.5,
                         amplitude=0.5, qpos_init=np.repeat(m.qpos0[None], N, 0),
                         qvel_init=np.zeros((N, m.nv)), **kw)
    cfg = dataclasses.replace(CFG, max_held_segments=64, sensor_noise=(1e-3, 1e-2),
                              floor_replicates=4, max_candidates=8) if noise else \
        dataclasses.replace(CFG, max_candidates=6)
    res = dc.analyse(m, dc.validate(data, m), cfg)
    # the oracle: the held-out replay with the hidden value
    th = res.extras["theta0"].copy()
    th[res.lib.find(*EFFECT[:2]).index] = EFFECT[2]
    e, _ = _heldout_errors(res.extras["sim"], th, res.extras["he_chunks"])
    return res.report, float(np.sqrt(np.mean(e)))


def _check_named(rep):
    named = {(e["name"], e["target"]): e for e in rep["effects"] + rep["partial_effects"]}
    assert list(named) == [EFFECT[:2]], rep["rounds"]
    e = named[EFFECT[:2]]
    assert abs(e["value"] - EFFECT[2]) <= 0.2 * EFFECT[2], e
    assert e["interval"][0] <= e["value"] <= e["interval"][1]


def test_hexapod_hidden_actuator_gain_noise_free_meets_the_issue_criterion(hexapod):
    rep, gap_oracle = _run(hexapod, noise=False)
    assert rep["verdict"] == "explained", rep["rounds"]
    assert rep["partial_effects"] == []
    _check_named(rep)
    assert rep["gap_after"] <= 0.2 * rep["gap_before"], (rep["gap_before"], rep["gap_after"])
    # MJX (float32) vs native MuJoCo (float64) on the same edited model: a small floor
    assert gap_oracle <= 0.05 * rep["gap_before"], (gap_oracle, rep["gap_before"])


def test_hexapod_hidden_actuator_gain_with_sensor_noise_is_explained_at_the_noise_floor(hexapod):
    rep, gap_oracle = _run(hexapod, noise=True)
    fl = rep["noise_floor"]
    assert rep["verdict"] == "explained", (rep["rounds"], fl)
    _check_named(rep)
    # the corrected model's remaining gap is what the stated noise leaves under it, and it
    # beats the nominal model on the same held-out segments (Bonferroni over the fits)
    assert fl["after_at_floor"], fl
    pi = fl["paired_improvement"]
    assert pi["blocks"] >= 40 and pi["p_value"] < 0.01 / pi["candidates_compared"], pi
    # the bootstrap floor (MJX data of the corrected model) predicts the oracle's gap on the
    # native-MuJoCo data: inside the replicates' 95 % prediction interval, both sides
    lo2 = 2 * fl["gap_floor"] ** 2 - fl["gap_floor_upper"] ** 2
    assert lo2 <= gap_oracle ** 2 <= fl["gap_floor_upper"] ** 2, (gap_oracle, fl)
    # and the reducible part of the gap is closed (the raw 80 % is out of reach, see top)
    assert gap_oracle < rep["gap_before"]
    assert rep["gap_before"] - rep["gap_after"] >= 0.8 * (rep["gap_before"] - gap_oracle), (
        rep["gap_before"], rep["gap_after"], gap_oracle)
