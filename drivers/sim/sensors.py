"""Sensor models of the simulated robot: what the control loop gets to see of the truth.

- Angle sensors (two per joint: alpha_i, beta_i): the true angle ``angle_delay`` ago (the
  plant keeps a per-step history) as a sensor with a calibration error reads it, ``(1 +
  scale) q + offset`` with a fixed seeded scale and offset per channel, plus white noise of
  ``angle_noise``, quantised to ``angle_resolution`` (the paper's tables look quantised at
  0.011 deg = 2 pi / 2^15). Nulling the sensed error therefore leaves the true angle off by the
  sensor's calibration error, as on a real robot.
- Force transducers (in the base box, motor side of each cable): the true motor-side tension
  ``force_delay`` ago times a fixed seeded gain ``1 + gain``, plus a fixed seeded offset per
  transducer and white noise. A slack cable therefore reads its offset and noise, about zero.
- Absolute encoders of the motors and the table: the present position quantised to the
  encoder resolution, no delay.

Noise is drawn per ``read`` from a seeded generator, so a batch run with the same seed and the
same call sequence is repeatable. Delays are rounded to whole physics steps; the frame reports
the age of every channel. A channel can be marked invalid (fault injection): it then reads NaN.
The validity and age arrays of a frame are read-only and shared between frames.
"""

from __future__ import annotations

import numpy as np

from drivers.base import SensorFrame
from drivers.sim.asbuilt import rng_for
from drivers.sim.config import SensorConfig
from drivers.sim.plant import HISTORY, Plant

GROUPS = ("joint_angles", "cable_forces", "motor_positions", "table_position")
_SHAPES = {"joint_angles": (6, 2), "cable_forces": (18,), "motor_positions": (18,), "table_position": ()}


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _quantise(x, step: float):
    return np.round(x / step) * step if step > 0.0 else x


class SensorModel:
    """The sensors of one plant (seeded offsets and noise)."""

    def __init__(self, config: SensorConfig, dt: float, seed: int):
        self.config = config
        self.dt = dt
        self._rng = rng_for(seed, "sensor_noise")
        self.force_offsets = rng_for(seed, "force_offset").normal(0.0, 1.0, 18) * config.force_offset_sigma
        #: the calibration errors (hidden from the controller): angle offsets (6, 2) rad and scale
        #: errors (6, 2), transducer gain errors (18,), all relative to the exact reading
        self.angle_offsets = rng_for(seed, "angle_offset").normal(0.0, 1.0, (6, 2)) * config.angle_offset_sigma
        self.angle_scales = rng_for(seed, "angle_scale").normal(0.0, 1.0, (6, 2)) * config.angle_scale_sigma
        self.force_gains = rng_for(seed, "force_gain").normal(0.0, 1.0, 18) * config.force_gain_sigma
        self.angle_delay_steps = int(round(config.angle_delay / dt))
        self.force_delay_steps = int(round(config.force_delay / dt))
        for name, steps in (("angle_delay", self.angle_delay_steps), ("force_delay", self.force_delay_steps)):
            if steps >= HISTORY:
                raise ValueError(f"sensors.{name} = {steps * dt} s exceeds the {HISTORY}-step history")
        self.valid = {g: np.ones(_SHAPES[g], dtype=bool) for g in GROUPS}
        self._all_valid = True
        # Ages and validity flags are shared, read-only, between frames (they rarely change).
        self._ages = {"joint_angles": _frozen(np.full((6, 2), self.angle_delay_steps * dt)),
                      "cable_forces": _frozen(np.full(18, self.force_delay_steps * dt)),
                      "motor_positions": _frozen(np.zeros(18))}
        self._valid_view = {g: _frozen(v.copy()) for g, v in self.valid.items()}

    def set_valid(self, group: str, index, valid: bool) -> None:
        """Mark channel(s) of ``group`` valid or not (``index``: an index, a tuple, or ``...``)."""
        if group not in GROUPS:
            raise ValueError(f"unknown sensor group {group!r}; one of {', '.join(GROUPS)}")
        self.valid[group][index] = bool(valid)
        self._valid_view = {g: _frozen(v.copy()) for g, v in self.valid.items()}
        self._all_valid = all(bool(v.all()) for v in self.valid.values())

    @property
    def all_valid(self) -> bool:
        """No channel is marked invalid."""
        return self._all_valid

    def sample(self, plant: Plant) -> SensorFrame:
        cfg = self.config
        q_delayed, _ = plant.history(self.angle_delay_steps)
        _, t_delayed = plant.history(self.force_delay_steps)
        angles = q_delayed.reshape(6, 2) * (1.0 + self.angle_scales) + self.angle_offsets
        if cfg.angle_noise > 0.0:
            angles = angles + self._rng.normal(0.0, cfg.angle_noise, (6, 2))
        angles = _quantise(angles, cfg.angle_resolution)
        forces = t_delayed * (1.0 + self.force_gains) + self.force_offsets
        if cfg.force_noise > 0.0:
            forces = forces + self._rng.normal(0.0, cfg.force_noise, 18)
        motors = _quantise(plant.motor_positions, cfg.encoder_resolution)
        table = float(_quantise(plant.data.qpos[0], cfg.table_resolution))
        v = self._valid_view
        table_ok = bool(v["table_position"])
        if not self._all_valid:
            angles = np.where(v["joint_angles"], angles, np.nan)
            forces = np.where(v["cable_forces"], forces, np.nan)
            motors = np.where(v["motor_positions"], motors, np.nan)
        age = self._ages
        return SensorFrame(
            time=plant.time,
            joint_angles=angles, joint_angles_valid=v["joint_angles"], joint_angles_age=age["joint_angles"],
            cable_forces=forces, cable_forces_valid=v["cable_forces"], cable_forces_age=age["cable_forces"],
            motor_positions=motors, motor_positions_valid=v["motor_positions"],
            motor_positions_age=age["motor_positions"],
            table_position=table if table_ok else float("nan"), table_position_valid=table_ok,
            table_position_age=0.0)
