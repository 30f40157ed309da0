"""A load at the tip: the simulator carries it unknown to the controller; declared
(``RobotParams.payload``), the controller's inverse dynamics expects the tensions the robot
really needs to hold it."""

import numpy as np

from backend.experiments import runner
from drivers.sim.config import load_config
from model.params import RobotParams


def force_error(params: RobotParams, pose: np.ndarray, preset: str = "prototype-load") -> float:
    """RMS over cables of the inverse dynamics' tension less the transducers' (N), held at
    ``pose`` in dual loop on the simulated prototype (by default carrying its 0.1 kg tool)."""
    settings = runner.ExperimentSettings(preset=preset, seed=0)
    driver, loop = runner.make_loop("dual", settings, params)
    errors = []
    try:
        runner.home(loop, settings)
        runner.move_and_wait(loop, pose)
        runner.check_running(loop.run_for(1.5))
        runner.check_running(loop.run_for(0.5, on_tick=lambda s: errors.append(
            np.asarray(s.desired_tensions) - np.asarray(s.measured_tensions))))
    finally:
        loop.stop()
        driver.close()
    return float(np.sqrt(np.mean(np.mean(errors, axis=0) ** 2)))


def test_the_declared_payload_is_what_the_cables_then_carry():
    payload = load_config("prototype-load").load.payload
    assert payload is not None and payload.mass == 0.1
    pose = np.radians(np.tile([15.0, 0.0], (6, 1)))             # every joint pitched: the tool hangs off
    unknown = force_error(RobotParams(), pose)
    declared = force_error(RobotParams(payload=payload), pose)
    unloaded = force_error(RobotParams(), pose, preset="prototype")      # the model's other errors alone
    # the undeclared tool adds its weight's share to the error; declared, only the rest is left
    assert unknown > unloaded + 0.4 and abs(declared - unloaded) < 0.2, (unknown, declared, unloaded)
