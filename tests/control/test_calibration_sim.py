"""Calibrating the simulated robot (backend.experiments.calibration): the data the dual loop
holds at rest match the identification's model on the ideal plant to microns, and on the
prototype the as-built robot's errors show, which the identification reduces."""

import numpy as np
import pytest

from backend.experiments import calibration as cal
from backend.experiments import runner
from model.calibration import identify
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
    with pytest.raises(ValueError, match="8 to 1000"):
        cal.excitation_poses(p, 3)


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
