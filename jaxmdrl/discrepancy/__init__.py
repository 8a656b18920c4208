"""jaxmdrl.discrepancy — find where a simulator disagrees with measured data, name the
missing physical effect, add it to the model, and show the gap shrink.

Typical use::

    import mujoco
    from jaxmdrl import discrepancy as dc
    m = mujoco.MjModel.from_xml_path("model.xml")
    meas = dc.load_measured("measured.npz", m)         # checked against the model
    res = dc.analyse(m, meas)                           # replay, localise, fit, select
    dc.write_outputs(res, meas, "model.xml", "out/")    # report.json, corrected.xml, plots
    res.report["verdict"], res.report["effects"]

    data = dc.synthesize("model.xml", [("coulomb_friction", "joint:slider", 0.8)])

The pieces: the effect library (:data:`EFFECT_NAMES`, :func:`build_library`,
:func:`apply_to_spec`), the MJX replay with traced effect parameters
(:class:`Simulator`), the Gauss-Newton/optax fit with intervals (:func:`fit`), the
localisation statistics (:func:`localise`), the native-MuJoCo synthesiser
(:func:`synthesize`, its sensor model :func:`add_sensor_noise`) and the noise floor of the
held-out gap (:func:`noise_floor`, a parametric bootstrap, with the paired held-out test
:func:`paired_improvement`; used when ``DiscrepancyConfig.sensor_noise`` is stated). See
``_workflow.py`` for the method, ``_data.py`` for the data format (actuator
activations of stateful actuators are reconstructed from the commands when the data lack
them: :func:`activations`).
"""

from jaxmdrl.discrepancy._data import Measured, activation_history, activations, split, validate
from jaxmdrl.discrepancy._data import load as load_measured
from jaxmdrl.discrepancy._effects import (
    EFFECT_NAMES,
    Candidate,
    Library,
    apply_to_spec,
    build_library,
    check_effects,
    dof_names,
    parse_effect,
)
from jaxmdrl.discrepancy._fit import (
    FitResult,
    fit,
    fit_line,
    grid_screen,
    probe_grid,
    scale_by_gauss_newton,
    screen,
)
from jaxmdrl.discrepancy._floor import NoiseFloor, noise_floor, paired_improvement
from jaxmdrl.discrepancy._localise import localise
from jaxmdrl.discrepancy._report import corrected_mjcf, write_outputs
from jaxmdrl.discrepancy._sim import SimConfig, Simulator, get_simulator
from jaxmdrl.discrepancy._synth import add_sensor_noise, excitation, synthesize
from jaxmdrl.discrepancy._workflow import DiscrepancyConfig, DiscrepancyResult, analyse

__all__ = [
    "Measured", "validate", "load_measured", "split", "activations", "activation_history",
    "EFFECT_NAMES", "Candidate", "Library", "build_library", "apply_to_spec", "check_effects",
    "dof_names",
    "parse_effect",
    "FitResult", "fit", "screen", "scale_by_gauss_newton", "grid_screen", "fit_line", "probe_grid",
    "localise",
    "NoiseFloor", "noise_floor", "paired_improvement",
    "corrected_mjcf", "write_outputs",
    "SimConfig", "Simulator", "get_simulator",
    "excitation", "synthesize", "add_sensor_noise",
    "DiscrepancyConfig", "DiscrepancyResult", "analyse",
]
