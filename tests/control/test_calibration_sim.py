"""Calibrating the simulated robot (backend.experiments.calibration): the data the dual loop
holds at rest match the identification's model on the ideal plant to microns, and on the
prototype the as-built robot's errors show, which the identification reduces."""

import numpy as np
import pytest

from backend.experiments import calibration as cal
from backend.experiments import runner
from model.calibration import identify
from model.dynamics import inverse_dynamics
from model.params import RobotParams


@pytest.mark.parametrize("preset", ["ideal", "prototype"])
def test_the_data_held_at_rest_and_their_identification(preset):
    settings = runner.ExperimentSettings(preset=preset, seed=3)
    poses = cal.excitation_poses(RobotParams(), 12, 0.3, seed=1)
    data = cal.collect(settings, poses)
    assert data.angles.shape == (12, 6, 2) and np.abs(data.angles - poses).max() < np.radians(0.2)
    assert data.forces.min() > 1.0                                  # every cable taut in dual loop
    result = identify(data)
    text = cal.report(result)
    assert "calibration from 12 poses" in text and "not identified" in text
    if preset == "ideal":
        # the model of a reading holds on a plant without errors: microns, not tenths of a mm
        assert result.residual_rms_nominal < 10e-6, result.residual_rms_nominal
    else:
        assert result.residual_rms_nominal > 50e-6
        assert result.residual_rms < 0.6 * result.residual_rms_nominal, (result.residual_rms_nominal,
                                                                         result.residual_rms)


def test_excitation_poses_stay_within_the_limits_and_bad_counts_are_refused():
    p = RobotParams()
    poses = cal.excitation_poses(p, 50, 0.7, seed=2)
    lim = p.joint_limit_array()
    assert np.all(poses >= lim[..., 0]) and np.all(poses <= lim[..., 1]) and np.all(poses[0] == 0)
    still = np.zeros((6, 2))
    assert not any(inverse_dynamics(q, still, still, p).problems for q in poses)     # tensions within limits
    with pytest.raises(ValueError, match="8 to 1000"):
        cal.excitation_poses(p, 3)


def reading(t, ref, pose, steady=True, angle=0.0):
    return cal.Reading(t, ref, steady, pose, pose + angle, np.full(18, 20.0), np.full(18, 1e-3 * ref))


def test_a_pose_is_a_steady_hold_long_enough_its_end_averaged_and_its_sensors_undone():
    """holds(): one pose per steady stretch at one reference of settle + average; shorter holds,
    unsteady samples and a new reference split them; the readings are turned back into raw ones
    by the sensor calibration the loop corrected them with."""
    from model.params import SensorCalibration

    dt = 0.01
    poses = [np.full((6, 2), 0.01 * k) for k in range(10)]
    readings = []
    t = 0.0
    for k, pose in enumerate(poses):
        for i in range(int(2.0 / dt) + 1):                # 2 s at rest: long enough
            readings.append(reading(t, k + 1, pose, angle=1e-4 if i * dt >= 1.5 else 0.0))
            t += dt
        for _ in range(20):                               # moving on: not steady
            readings.append(reading(t, k + 1, pose, steady=False))
            t += dt
    for i in range(100):                                  # a 1 s hold: too short
        readings.append(reading(t, 99, poses[0]))
        t += dt
    data = cal.holds(readings)
    assert len(data.motors) == 10
    np.testing.assert_allclose(data.angles, np.array(poses) + 1e-4, atol=1e-12)   # the last 0.5 s only
    np.testing.assert_allclose(data.motors[:, 0], 1e-3 * np.arange(1, 11))
    sensors = SensorCalibration(angle_offsets=np.full((6, 2), 2e-3).tolist(), force_gains=(0.1,) * 18)
    raw = cal.holds(readings, sensors)
    np.testing.assert_allclose(raw.angles, data.angles + 2e-3)
    np.testing.assert_allclose(raw.forces, 22.0)
    with pytest.raises(ValueError, match="0 poses held in dual loop for 5 s found; at least 8"):
        cal.holds(readings, settle_s=4.5)


def test_csr_calibrate_writes_a_model_that_serve_and_experiment_load(tmp_path, capsys):
    from backend.cli import main

    out = tmp_path / "calibrated.toml"
    assert main(["calibrate", "--poses", "10", "--preset", "ideal", "--output", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "calibration from 10 poses" in printed and f"written to {out}" in printed
    params = RobotParams.from_toml(out)
    assert params.describe() == "as built (disc geometry, cables, sensors)"
    assert main(["calibrate", "--poses", "3", "--output", str(out)]) == 2
    assert "8 to 1000" in capsys.readouterr().err
    assert main(["calibrate", "--output", str(tmp_path / "nowhere" / "x.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
