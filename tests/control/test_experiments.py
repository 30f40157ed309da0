"""The paper's section 6 findings, reproduced on the default prototype simulator.

Each case runs on a fresh as-built robot (the same seed for every mode) in lockstep.
"""

import json

import numpy as np
import pytest

from backend.cli import main
from backend.experiments import runner
from backend.experiments.protocols import STEADY_PROTOCOLS, steady_cases
from drivers.sim.driver import SimDriver
from model.params import JOINT_CABLES

SETTINGS = runner.ExperimentSettings()


@pytest.mark.parametrize("protocol", STEADY_PROTOCOLS)
def test_dual_loop_nulls_the_sensed_error_and_the_true_one_down_to_the_sensors_calibration(protocol):
    """The dual loop drives the sensed error to within 0.05 deg; the plant's true angles are then
    off by what the angle sensors' calibration errors say they must be, and the open loop is
    clearly worse in true angles."""
    sensors = SimDriver.from_preset(SETTINGS.preset, seed=SETTINGS.seed).sensors
    for case in steady_cases(protocol):
        dual = runner.run_steady_case(case, "dual", SETTINGS)
        opened = runner.run_steady_case(case, "open", SETTINGS)
        sensed_err = np.abs(dual.feedback_deg - case.reference_deg)
        true_err = np.abs(dual.truth_deg - case.reference_deg)
        open_err = np.abs(opened.truth_deg - case.reference_deg)
        assert sensed_err.max() <= 0.05, (protocol, case.index, sensed_err.round(3))
        # sensed = (1 + scale) true + offset: what the sensors misread is what the loop leaves
        misread = np.degrees(sensors.angle_scales * np.radians(dual.truth_deg) + sensors.angle_offsets)
        assert np.abs((dual.feedback_deg - dual.truth_deg) - misread).max() < 0.01, (protocol, case.index)
        assert true_err.max() >= 0.02 and true_err.max() <= 0.05 + np.abs(misread).max(), (protocol, case.index)
        assert open_err.max() >= 0.15 and open_err.max() >= 2 * true_err.max(), (protocol, case.index)
        # and the force loop keeps every cable tensioned
        assert dual.min_tension.min() > 1.0


def test_a_sensor_calibration_in_the_model_brings_the_true_angles_to_the_target():
    """With the angle sensors' errors known to the controller (``RobotParams.sensor_calibration``,
    here the simulator's own), the dual loop nulls the true error instead of the sensed one."""
    from model.params import RobotParams, SensorCalibration

    sensors = SimDriver.from_preset(SETTINGS.preset, seed=SETTINGS.seed).sensors
    calibrated = RobotParams(sensor_calibration=SensorCalibration(
        angle_offsets=sensors.angle_offsets.tolist(), angle_scales=sensors.angle_scales.tolist(),
        force_offsets=sensors.force_offsets.tolist(), force_gains=sensors.force_gains.tolist()))
    case = steady_cases("composite")[1]
    nominal = runner.run_steady_case(case, "dual", SETTINGS)
    fixed = runner.run_steady_case(case, "dual", SETTINGS, calibrated)
    before = np.abs(nominal.truth_deg - case.reference_deg).max()
    after = np.abs(fixed.truth_deg - case.reference_deg).max()
    assert before >= 0.03 and after <= 0.01 and after <= before / 4, (before, after)
    # the snapshot's angles are the corrected ones: they read the truth, not the raw sensors
    assert np.abs(fixed.feedback_deg - fixed.truth_deg).max() < 0.01


def test_dual_loop_ise_is_below_open_loop_on_the_continuous_tip_following_motion():
    result = runner.run_continuous(("open", "dual"), SETTINGS)
    assert result.times[-1] > 5.0
    assert result.ise["dual"].sum() < 0.2 * result.ise["open"].sum()
    # in true angles too (the sensors' calibration errors add to the dual loop's, not the open's)
    assert result.ise_true["dual"].sum() < 0.5 * result.ise_true["open"].sum()
    assert result.true_deg["dual"].shape == result.measured_deg["dual"].shape
    # joint by joint, where the open loop has a noticeable error
    big = result.ise["open"] > 0.05
    assert big.any() and np.all(result.ise["dual"][big] < result.ise["open"][big])


def joint_common_mode_tensions(mode: str, cycles: int) -> np.ndarray:
    """Mean true tension of each joint's three cables at home, after each back-and-forth cycle (cycles, 6)."""
    pose = np.radians(np.array([[0, 0], [0, 0], [10, -10], [10, 10], [-10, 10], [-10, -10]]))
    driver, loop = runner.make_loop(mode, SETTINGS)
    rows = []
    try:
        runner.home(loop, SETTINGS)
        for _ in range(cycles):
            for target in (pose, -pose, np.zeros((6, 2))):
                runner.move_and_wait(loop, target)
                loop.run_for(0.3)
            rows.append(driver.truth().tensions[JOINT_CABLES].mean(axis=1))
    finally:
        loop.stop()
        driver.close()
    return np.array(rows)


def test_single_loop_lets_the_common_mode_tension_drift_and_the_force_loop_holds_it():
    single = joint_common_mode_tensions("single", 5)
    dual = joint_common_mode_tensions("dual", 5)
    # pose loop alone: the distal joint's cables lose their tension cycle after cycle (slack)
    assert single[-1, 5] < 0.5 * single[0, 5]
    assert single[-1, 5] < 2.0
    # with the force loop the common mode stays put (and near the model's tensions)
    assert np.abs(dual[-1] - dual[0]).max() < 0.05 * dual[0].min()
    assert dual.min() > 8.0


def test_cli_writes_the_json_and_plots(tmp_path, capsys):
    out = tmp_path / "res.json"
    assert main(["experiment", "single-joint", "--mode", "dual", "--json", str(out), "--plots", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "Table 2. Single joint test of Joint 6" in printed and "dual-loop paper" in printed
    assert "true plant angles" in printed and "true (" in printed and "sensed)" in printed
    data = json.loads(out.read_text())
    cases = data["protocols"]["single-joint"]["cases"]
    assert len(cases) == 3
    assert np.array(cases[2]["reference_deg"]).shape == (6, 2)
    assert np.array(cases[2]["feedback_deg"]["dual"]).shape == (6, 2)
    assert (tmp_path / "single-joint_errors.png").stat().st_size > 10_000


def test_cli_refuses_an_unknown_protocol(capsys):
    with pytest.raises(SystemExit):
        main(["experiment", "quadruple-joint"])
    assert "invalid choice" in capsys.readouterr().err
