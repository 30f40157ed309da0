"""The controller's robot model from a file: ``csr serve --robot-params`` and ``csr experiment
--robot-params`` load a calibrated RobotParams, the console says which model is in use, and a
bad file is refused naming the file and the field."""

from __future__ import annotations

import httpx
import numpy as np

from backend.cli import main
from model.params import RobotParams, SensorCalibration
from serverproc import ServerProcess


def calibrated_file(tmp_path):
    path = tmp_path / "calibrated.toml"
    offsets = np.full((6, 2), 2e-4).tolist()
    RobotParams(sensor_calibration=SensorCalibration(angle_offsets=offsets)).to_toml(path)
    return path


def test_a_bad_robot_params_file_is_refused_naming_the_file_and_the_field(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\npretension = -3.0\n")
    assert main(["serve", "--robot-params", str(bad), "--data-dir", str(tmp_path / "var")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "pretension" in err and "Traceback" not in err
    broken = tmp_path / "broken.toml"
    broken.write_text("[robot\n")
    assert main(["experiment", "single-joint", "--robot-params", str(broken)]) == 2
    err = capsys.readouterr().err
    assert "broken.toml" in err and "Traceback" not in err


def test_the_console_says_which_robot_model_the_controller_uses(tmp_path):
    path = calibrated_file(tmp_path)
    server = ServerProcess(tmp_path / "var", "--robot-params", str(path), "--preset", "ideal")
    try:
        config = httpx.get(server.url + "/api/console/config", timeout=10).json()
        assert config["robot_model"] == "as built (sensors)" and config["robot_params_file"] == str(path)
        assert "model:     as built (sensors)" in server.log()
    finally:
        assert server.stop() in (0, -15)
    nominal = RobotParams()
    assert nominal.describe() == "nominal"
