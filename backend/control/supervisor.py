"""Safety supervisor: checked every tick, before anything is written to the drives.

It watches each cable's measured tension against [T_min, T_max] (slack and overload), the
measured joint angles against the joint limits, the age of every sensor reading, the loop's
overruns and the driver's faults. A trip asks the loop for a protective stop (hold the
current pose, motors held where they are); an e-stop is latched until an explicit reset.
Brief excursions (of a tension, a joint angle, a sensor's age) are tolerated only for as many
consecutive ticks as ``debounce_ticks`` says, so one noisy sample or one late frame does not stop
the robot but a real fault does within a few periods. A reading its sensor marks invalid trips at
once. A frame older than ``hold_sensor_age`` is not acted on (the loop holds its command, see
:meth:`Supervisor.too_old_to_act_on`); one older than ``max_sensor_age`` trips.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from model.params import ANGLE_NAMES, RobotParams


class SupervisorLimits(BaseModel):
    """Thresholds of the supervisor (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_tension: float = Field(0.5, ge=0.0, description="N; below it a cable counts as slack")
    slack_trip: bool = Field(True, description="trip on a slack cable (off only for studies on the "
                             "simulated robot, where a slack cable harms nothing)")
    max_tension: float | None = Field(None, gt=0.0, description="N; defaults to the robot's T_max")
    joint_limit_margin: float = Field(0.02, ge=0.0, description="rad beyond the joint limits that trips")
    hold_sensor_age: float = Field(0.008, gt=0.0, description="s; while a valid reading is older than "
                                   "this, the loop acts on nothing it says: it holds its last motor command, "
                                   "its integrators and references paused, and goes on at the next fresh frame "
                                   "(a device or bus stalled for a moment; never less than 2 loop periods)")
    max_sensor_age: float = Field(0.05, gt=0.0, description="s; a reading older than this on "
                                  "debounce_ticks ticks in a row trips, an invalid one at once (never "
                                  "less than 3 loop periods). Until then the loop holds (hold_sensor_age)")
    max_consecutive_overruns: int = Field(10, ge=1, description="loop periods in a row that ran late")
    debounce_ticks: int = Field(3, ge=1, description="consecutive ticks a tension, "
                                "joint-limit or sensor-age excursion may last")


@dataclass(frozen=True)
class Trip:
    """One reason to stop: a code for programs, a message for operators."""

    code: str
    message: str
    time: float


@dataclass
class Supervisor:
    params: RobotParams
    limits: SupervisorLimits = field(default_factory=SupervisorLimits)
    period: float = 0.002        # s, the loop period: sensor ages are judged against it too

    def __post_init__(self):
        self._max_age = max(self.limits.max_sensor_age, 3.0 * self.period)
        self._hold_age = min(max(self.limits.hold_sensor_age, 2.0 * self.period), self._max_age)
        self._counts: dict[str, int] = {}
        lim = self.params.joint_limit_array()
        self._low = lim[..., 0] - self.limits.joint_limit_margin
        self._high = lim[..., 1] + self.limits.joint_limit_margin
        self._t_max = self.limits.max_tension or self.params.max_tension

    def reset(self) -> None:
        self._counts.clear()

    def _debounced(self, key: str, active: bool) -> bool:
        if not active:
            self._counts.pop(key, None)
            return False
        n = self._counts.get(key, 0) + 1
        self._counts[key] = n
        return n >= self.limits.debounce_ticks

    def too_old_to_act_on(self, frame) -> bool:
        """True when a reading of ``frame`` (angles, forces, encoders) is older than the hold age:
        the loop then holds rather than act on it (an invalid reading is :meth:`check`'s)."""
        return max(float(np.max(frame.joint_angles_age)), float(np.max(frame.cable_forces_age)),
                   float(np.max(frame.motor_positions_age))) > self._hold_age

    def check(self, frame, now: float, consecutive_overruns: int, driver_faults, *,
              check_tension: bool = True) -> list[Trip]:
        """Every reason to stop now, from a sensor frame and the loop's own state."""
        trips: list[Trip] = []
        for fault in driver_faults:
            trips.append(Trip(f"driver.{fault.code}", f"driver fault {fault.code}: {fault.message}", now))
        max_age = self._max_age
        groups = (("angle", frame.joint_angles_valid, frame.joint_angles_age),
                  ("force", frame.cable_forces_valid, frame.cable_forces_age),
                  ("encoder", frame.motor_positions_valid, frame.motor_positions_age))
        for name, valid, age in groups:
            valid = np.asarray(valid)
            age = np.asarray(age, dtype=float)
            old = age.max() > max_age
            # an invalid reading trips at once (the sensor says so); an old one only when it is
            # old on debounce_ticks ticks in a row: one old frame may only mean that the loop woke
            # before the device after a stall of both, and the next frame is fresh
            aged_out = self._debounced(f"age.{name}", bool(old))
            if valid.all() and not aged_out:              # the common case: one look per group
                continue
            stale = (~valid) | (age > max_age)
            k = int(np.flatnonzero(stale.ravel())[0])
            what = "invalid" if not valid.ravel()[k] else f"{age.ravel()[min(k, age.size - 1)] * 1e3:.1f} ms old"
            channel = {"angle": lambda: f"angle sensor of {ANGLE_NAMES[k]}",
                       "force": lambda: f"force transducer of cable C{k + 1}",
                       "encoder": lambda: f"encoder of motor {k + 1} (cable C{k + 1})"}[name]()
            trips.append(Trip(f"sensor.{name}.stale", f"{channel} is {what} (limit {max_age * 1e3:.0f} ms)", now))
        angles = np.asarray(frame.joint_angles)
        outside = (angles < self._low) | (angles > self._high)
        if self._debounced("limits", bool(np.any(outside))):
            i, k = np.argwhere(outside)[0]
            trips.append(Trip("joint.limit", f"{ANGLE_NAMES[2 * i + k]} measured {np.degrees(angles[i, k]):.2f} deg "
                              f"is beyond its limit", now))
        if check_tension:
            forces = np.asarray(frame.cable_forces)
            if self.limits.slack_trip and self._debounced("slack", bool(forces.min() < self.limits.min_tension)):
                j = int(np.flatnonzero(forces < self.limits.min_tension)[0])
                trips.append(Trip("cable.slack", f"cable C{j + 1} slack: {forces[j]:.2f} N below "
                                  f"T_min = {self.limits.min_tension:g} N", now))
            if self._debounced("overload", bool(forces.max() > self._t_max)):
                j = int(np.flatnonzero(forces > self._t_max)[0])
                trips.append(Trip("cable.overload", f"cable C{j + 1} overload: {forces[j]:.1f} N above "
                                  f"T_max = {self._t_max:g} N", now))
        if consecutive_overruns >= self.limits.max_consecutive_overruns:
            trips.append(Trip("loop.overrun", f"control loop late {consecutive_overruns} periods in a row", now))
        return trips
