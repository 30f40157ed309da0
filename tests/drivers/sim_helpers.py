"""Plain helpers of the driver tests (imported by the test modules and conftest)."""

from __future__ import annotations

import numpy as np

from drivers.base import MotorCommand
from drivers.sim import SimDriver
from drivers.sim.calibrate import open_loop_command

ZERO = np.zeros((6, 2))


def make_driver(preset: str, seed: int = 0, owner: str = "tests", **updates) -> SimDriver:
    drv = SimDriver.from_preset(preset, seed=seed, **updates)
    drv.connect(owner)
    drv.enable()
    return drv


def ramp(drv: SimDriver, goal: np.ndarray, duration: float, table: float | None = None, period: float = 0.005):
    """Cosine ramp of the motor setpoints from the present ones to ``goal`` (control period 5 ms)."""
    start = drv.plant.motor_setpoints
    target = drv.plant.table_target if table is None else table
    n = max(1, int(round(duration / period)))
    for k in range(1, n + 1):
        s = 0.5 - 0.5 * np.cos(np.pi * k / n)
        drv.write(MotorCommand(start + (goal - start) * s, target))
        drv.advance(period)


def move_open_loop(drv: SimDriver, angles, *, ramp_time: float = 1.5, settle: float = 0.8, params=None):
    """Open-loop move: to the straight arm's command, then to the target's, then settle."""
    params = drv.config.robot if params is None else params
    ramp(drv, open_loop_command(ZERO, params), 0.4)
    drv.advance(0.2)
    ramp(drv, open_loop_command(angles, params), ramp_time)
    drv.advance(settle)
    return drv.truth()
