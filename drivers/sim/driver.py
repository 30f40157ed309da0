"""The simulated robot behind the driver interface (:class:`drivers.base.RobotDriver`).

Two ways to run time:

- batch: ``advance(dt)`` steps the physics by ``dt`` s of simulated time; the control loop
  calls ``read`` / ``write`` / ``advance`` in lockstep, as fast as the machine allows;
- real time: ``start_realtime()`` (or ``SimDriver(..., realtime=True)``) starts a thread that
  steps the physics paced to the monotonic wall clock (times ``rate``); ``read``/``write`` are
  thread-safe; ``close()`` stops the thread.

``SensorFrame.time`` is simulated time in both. ``truth()`` gives the ground truth (tests, the
3D view) separately from the sensors.
"""

from __future__ import annotations

import math
import threading
import time as _time

import numpy as np

from drivers.base import (ESTOP_INPUT, MOTOR_STALL, PLANT_DIVERGED, SENSOR, DriverCapabilities, DriverError,
                          DriverState, DriverStateError, Fault, MotorCommand, RobotDriver, SensorFrame)
from drivers.sim.config import DEFAULT_PRESET, SimConfig, load_config
from drivers.sim.plant import Plant, PlantDiverged, TruthFrame
from drivers.sim.sensors import SensorModel

#: Physics steps per lock hold in real-time mode (keeps read/write latency below ~1 ms).
_CHUNK = 10


class SimDriver(RobotDriver):
    """A simulated cable-driven snake robot; the default robot everywhere.

    ``SimDriver.from_preset("prototype", seed=0)`` builds the as-built robot of that seed and
    lets it settle (drives holding the start-up preload) before returning.
    """

    capabilities = DriverCapabilities(lockstep=True, truth=True)

    def __init__(self, config: SimConfig | None = None, *, realtime: bool = False, rate: float = 1.0):
        super().__init__()
        self.config = load_config(DEFAULT_PRESET) if config is None else config
        self.plant = Plant(self.config)
        self.sensors = SensorModel(self.config.sensors, self.plant.dt, self.config.seed)
        travel = np.asarray(self.config.motors.travel, dtype=float)
        self._motor_travel = np.repeat(travel[None, :], 18, axis=0)
        self._motor_travel.setflags(write=False)
        self._estop_input = False
        self._diverged = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._rate = 1.0
        self.overruns = 0           # real-time mode: times the physics fell behind and was resynced
        if realtime:
            self.start_realtime(rate)

    @classmethod
    def from_preset(cls, name: str = DEFAULT_PRESET, seed: int = 0, *, realtime: bool = False,
                    rate: float = 1.0, **updates) -> "SimDriver":
        """Build from a preset (``ideal``, ``prototype``) or TOML path; ``updates`` are sections
        to override, e.g. ``cables={"hole_friction": 0.0}``."""
        config = load_config(name, seed=seed)
        if updates:
            config = config.with_updates(**updates)
        return cls(config, realtime=realtime, rate=rate)

    # ------------------------------------------------------------------ properties
    @property
    def motor_travel(self) -> np.ndarray:
        return self._motor_travel

    @property
    def table_travel(self) -> tuple[float, float]:
        lo, hi = self.config.robot.table_travel
        return float(lo), float(hi)

    @property
    def is_simulated(self) -> bool:
        return True

    @property
    def time(self) -> float:
        """Simulated time, s."""
        return self.plant.time

    @property
    def dt(self) -> float:
        """Physics step, s."""
        return self.plant.dt

    @property
    def realtime(self) -> bool:
        return self._thread is not None

    def _now(self) -> float:
        return self.plant.time

    # ------------------------------------------------------------------ hooks
    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _drives_on(self) -> None:
        self.plant.set_drives(True)

    def _drives_off(self) -> None:
        self.plant.set_drives(False)

    def _read(self) -> SensorFrame:
        return self.sensors.sample(self.plant)

    def _write(self, cmd: MotorCommand) -> None:
        self.plant.set_motor_setpoints(cmd.motor_displacements)
        self.plant.set_table_target(cmd.table_target)

    def _fault_active(self, fault: Fault) -> bool:
        if fault.code == ESTOP_INPUT:
            return self._estop_input
        if fault.code == PLANT_DIVERGED:
            return True                                      # needs reset_simulation()
        if fault.code == MOTOR_STALL:
            return False                                     # drives are off: no longer stalled
        return False

    def _extra_faults(self) -> list[Fault]:
        if self.sensors.all_valid:                          # the common case, once per tick
            return []
        out = []
        for group, valid in self.sensors.valid.items():
            bad = np.flatnonzero(~np.asarray(valid).reshape(-1))
            if bad.size:
                out.append(Fault(SENSOR, f"{group}: {bad.size} channel(s) invalid (flat indices "
                                         f"{bad.tolist()})", f"sensor {group}", self.plant.time, latched=False))
        return out

    def _shutdown(self) -> None:
        self._stop_thread()

    # ------------------------------------------------------------------ time
    def advance(self, dt: float) -> None:
        """Batch mode: step the physics by ``dt`` s of simulated time (whole steps)."""
        if self._thread is not None:
            raise DriverStateError("advance() is for batch mode; the real-time thread is running")
        try:
            dt = float(dt)
        except (TypeError, ValueError):
            raise DriverError(f"advance(dt) needs a number of seconds; got {dt!r}") from None
        if not (math.isfinite(dt) and dt >= 0.0):
            raise DriverError(f"advance(dt) needs a finite non-negative number of seconds; got {dt!r}")
        with self._lock:
            if self.state is DriverState.CLOSED:
                raise DriverStateError("advance() on a closed driver")
            self._step(int(round(dt / self.plant.dt)))

    def _step(self, n: int) -> None:
        """Step n physics steps and turn drive problems into faults (lock held)."""
        if n <= 0 or self._diverged:
            return
        try:
            self.plant.step(n)
        except PlantDiverged as exc:
            self._diverged = True
            self.raise_fault(Fault(PLANT_DIVERGED, str(exc), "physics", self.plant.time))
            return
        if self.plant.drives_on and self.plant.max_stall_time >= self.config.motors.stall_time:
            stall = self.plant.stall_times
            over = np.flatnonzero(stall >= self.config.motors.stall_time)
            for j in over:
                self.raise_fault(Fault(MOTOR_STALL, f"motor of cable C{j + 1} held at its current limit "
                                       f"({self.config.motors.max_force:g} N) for {stall[j]:.2f} s",
                                       f"motor C{j + 1}", self.plant.time))

    def start_realtime(self, rate: float = 1.0) -> None:
        """Step the physics in a background thread, ``rate`` simulated seconds per wall second."""
        if not (math.isfinite(rate) and rate > 0.0):
            raise DriverError(f"rate must be a positive number; got {rate!r}")
        with self._lock:
            if self.state is DriverState.CLOSED:
                raise DriverStateError("start_realtime() on a closed driver")
            if self._thread is not None:
                return
            self._rate = float(rate)
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sim-physics", daemon=True)
            self._thread.start()

    def stop_realtime(self) -> None:
        """Stop the physics thread (back to batch mode)."""
        self._stop_thread()

    def _stop_thread(self) -> None:
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout=5.0)
        self._thread = None

    def _run(self) -> None:
        dt = self.plant.dt
        wall0, sim0 = _time.monotonic(), self.plant.time
        while not self._stop.is_set():
            behind = sim0 + (_time.monotonic() - wall0) * self._rate - self.plant.time
            n = int(behind / dt)
            if n * dt > 0.1 * self._rate + 0.05:             # fell behind badly: resync, count it
                self.overruns += 1
                wall0, sim0 = _time.monotonic(), self.plant.time
                n = 1
            while n > 0 and not self._stop.is_set():
                k = min(n, _CHUNK)
                try:
                    with self._lock:
                        self._step(k)
                except Exception as exc:                    # never die silently
                    self.raise_fault(Fault(PLANT_DIVERGED, f"physics thread stopped: {exc!r}", "physics",
                                           self.plant.time))
                    return
                n -= k
                if n > 0:
                    _time.sleep(0)          # let a waiting read()/write() take the lock between chunks
            self._stop.wait(dt / self._rate)

    # ------------------------------------------------------------------ simulator extras
    def truth(self) -> TruthFrame:
        """The ground truth now (true angles, tensions, stretch...), not what the sensors say."""
        with self._lock:
            return self.plant.truth()

    def set_estop_input(self, pressed: bool) -> None:
        """The e-stop input (button / safety chain): pressing it latches ESTOP_INPUT, drives off."""
        with self._lock:
            self._estop_input = bool(pressed)
            if pressed:
                self.raise_fault(Fault(ESTOP_INPUT, "e-stop input open: drives off", "estop input", self.plant.time))

    def set_sensor_valid(self, group: str, index=..., valid: bool = True) -> None:
        """Fault injection: mark sensor channel(s) invalid (they read NaN) or valid again."""
        with self._lock:
            self.sensors.set_valid(group, index, valid)

    def reset_simulation(self) -> None:
        """Back to the initial state (and settled), drives off; clears a PLANT_DIVERGED fault."""
        with self._lock:
            if self.state is DriverState.CLOSED:
                raise DriverStateError("reset_simulation() on a closed driver")
            self._drives_off()
            self.plant.reset_state()
            settle = self.config.physics.settle_time
            if settle > 0.0:
                self.plant.set_drives(True)
                self.plant.advance(settle)
                self.plant.set_drives(False)
            self._latched = {k: f for k, f in self._latched.items() if f.code != PLANT_DIVERGED}
            self._diverged = False
            if self.state is DriverState.ACTIVE:
                self._state = DriverState.INACTIVE
