"""The robot driver interface: the one API the control loop uses, for the simulator and hardware.

Lifecycle (ros2_control's hardware lifecycle, reduced to what a cable robot needs)::

    DISCONNECTED --connect(owner)--> INACTIVE --enable()--> ACTIVE
         ^                            |   ^                   |
         +------- disconnect() -------+   +---- disable() ----+
    any state --close()--> CLOSED (terminal)

- INACTIVE: sensors are readable, drives are off (the motor brakes hold the cables), commands
  are refused with :class:`DriverStateError`.
- ACTIVE: drives on; :meth:`RobotDriver.write` sets the motor and table setpoints. On every
  ``enable()`` the setpoints restart from the *measured* positions, so nothing jumps.
- One owner at a time: ``connect(owner)`` by another owner while connected raises
  :class:`DriverBusyError`; ``disconnect()`` releases the robot.

Faults are a flag, not a state: :meth:`RobotDriver.faults` lists the active ones. A *latched*
fault (e-stop, a stalled drive, a broken simulation) turns the drives off, drops ACTIVE to
INACTIVE, and blocks ``enable()`` and ``write()`` until :meth:`RobotDriver.reset` clears it,
which it does only once the cause is gone (e.g. the e-stop input released). Keeping the state
machine to four states means every state answers "may I read / may I command" one way, and a
fault never hides which of them the driver is in.

Subclasses implement the hardware hooks (``_open``, ``_close``, ``_drives_on``, ``_drives_off``,
``_read``, ``_write``, ``_fault_active``) and the properties ``motor_travel``, ``table_travel``,
``is_simulated``; the state machine, command validation, ownership, e-stop latching and
locking live here once (as python-can's ``BusABC`` does for its backends).
"""

from __future__ import annotations

import enum
import threading
import time as _time
from abc import ABC, abstractmethod
from dataclasses import dataclass, replace

import numpy as np

N_MOTORS = 18
ANGLE_SHAPE = (6, 2)


class DriverState(enum.Enum):
    """Lifecycle state of a driver (faults are a separate flag: :meth:`RobotDriver.faults`)."""

    DISCONNECTED = "disconnected"
    INACTIVE = "inactive"
    ACTIVE = "active"
    CLOSED = "closed"


class DriverError(RuntimeError):
    """Base class of every driver error."""


class DriverStateError(DriverError):
    """The call is not allowed in the driver's current state (inactive, e-stopped, closed...)."""


class DriverBusyError(DriverError):
    """Another owner holds the robot."""


class CommandError(DriverError, ValueError):
    """A command with bad values (NaN, inf, wrong shape, beyond travel); nothing was changed."""


#: Fault codes used by the drivers.
ESTOP = "ESTOP"                  # software e-stop, latched (estop())
ESTOP_INPUT = "ESTOP_INPUT"      # the e-stop input (button / safety chain) is open
MOTOR_STALL = "MOTOR_STALL"      # a drive sat at its current limit too long
PLANT_DIVERGED = "PLANT_DIVERGED"  # simulator only: the integration blew up
SENSOR = "SENSOR"                # a sensor channel is not delivering valid data (not latched)


@dataclass(frozen=True)
class Fault:
    """An active fault: ``code`` (see the module constants), a human ``message``, the ``source``
    (e.g. ``"motor C7"``, ``"estop"``), the driver ``time`` (s) it was raised, and whether it is
    ``latched`` (cleared only by :meth:`RobotDriver.reset`)."""

    code: str
    message: str
    source: str
    time: float
    latched: bool = True


@dataclass(frozen=True)
class SensorFrame:
    """One reading of every sensor (SI units). Ages are per channel, in s, at ``time``.

    time                      s, driver time (simulated time for the simulator)
    joint_angles              (6, 2) rad [alpha_i, beta_i], two angle sensors per joint
    joint_angles_valid / _age (6, 2) bool / s
    cable_forces              (18,) N, force transducers (motor side of each cable)
    cable_forces_valid / _age (18,) bool / s
    motor_positions           (18,) m, absolute encoders, L_s (positive = paid out)
    motor_positions_valid / _age (18,) bool / s
    table_position            m; table_position_valid bool; table_position_age s
    drives_on                 the drives are powered (state ACTIVE)
    faulted                   a latched fault is active

    Invalid channels hold NaN.
    """

    time: float
    joint_angles: np.ndarray
    joint_angles_valid: np.ndarray
    joint_angles_age: np.ndarray
    cable_forces: np.ndarray
    cable_forces_valid: np.ndarray
    cable_forces_age: np.ndarray
    motor_positions: np.ndarray
    motor_positions_valid: np.ndarray
    motor_positions_age: np.ndarray
    table_position: float
    table_position_valid: bool
    table_position_age: float
    drives_on: bool = False
    faulted: bool = False

    @property
    def all_valid(self) -> bool:
        return bool(self.joint_angles_valid.all() and self.cable_forces_valid.all()
                    and self.motor_positions_valid.all() and self.table_position_valid)


@dataclass(frozen=True)
class MotorCommand:
    """Setpoints: ``motor_displacements`` (18,) L_s in m (positive = paid out) and the sliding
    table's ``table_target`` in m. Values are checked by :meth:`RobotDriver.write`."""

    motor_displacements: np.ndarray
    table_target: float

    def __post_init__(self):
        object.__setattr__(self, "motor_displacements", np.array(self.motor_displacements, dtype=float, copy=True))
        object.__setattr__(self, "table_target", _as_float(self.table_target))


def _as_float(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise CommandError(f"table_target must be a number of metres; got {value!r}") from None


def validate_command(cmd: MotorCommand, motor_travel: np.ndarray, table_travel: tuple[float, float]) -> None:
    """Raise :class:`CommandError` naming the channel and the limit if ``cmd`` is unusable."""
    if not isinstance(cmd, MotorCommand):
        raise CommandError(f"write() takes a MotorCommand; got {type(cmd).__name__}")
    x = cmd.motor_displacements
    if x.shape != (N_MOTORS,):
        raise CommandError(f"motor_displacements must have shape ({N_MOTORS},) in m; got shape {x.shape}")
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        j = int(bad[0])
        raise CommandError(f"motor_displacements[{j}] (cable C{j + 1}) is {float(x[j])}: not a finite number")
    lo, hi = motor_travel[:, 0], motor_travel[:, 1]
    out = np.flatnonzero((x < lo) | (x > hi))
    if out.size:
        j = int(out[0])
        raise CommandError(f"motor_displacements[{j}] (cable C{j + 1}) = {x[j]:.6g} m is beyond the motor "
                           f"travel [{lo[j]:.6g}, {hi[j]:.6g}] m")
    t = cmd.table_target
    if not np.isfinite(t):
        raise CommandError(f"table_target is {t}: not a finite number")
    if not table_travel[0] <= t <= table_travel[1]:
        raise CommandError(f"table_target = {t:.6g} m is beyond the table travel "
                           f"[{table_travel[0]:.6g}, {table_travel[1]:.6g}] m")


@dataclass(frozen=True)
class DriverCapabilities:
    """What a driver offers beyond the interface, declared rather than probed for.

    lockstep  ``advance(dt)`` steps the robot's time by ``dt`` s: batch runs (experiments,
              tests) go as fast as the machine allows, in step with the control loop
    truth     ``truth()`` returns the robot's true state (a simulator's), beside what the
              sensors say: the 3D scene's truth layer, the experiments' true errors
    """

    lockstep: bool = False
    truth: bool = False


# (method, state) -> next state. Anything absent is refused with DriverStateError.
TRANSITIONS: dict[tuple[str, DriverState], DriverState] = {
    ("connect", DriverState.DISCONNECTED): DriverState.INACTIVE,
    ("enable", DriverState.INACTIVE): DriverState.ACTIVE,
    ("enable", DriverState.ACTIVE): DriverState.ACTIVE,
    ("disable", DriverState.ACTIVE): DriverState.INACTIVE,
    ("disable", DriverState.INACTIVE): DriverState.INACTIVE,
    ("disconnect", DriverState.INACTIVE): DriverState.DISCONNECTED,
    ("disconnect", DriverState.ACTIVE): DriverState.DISCONNECTED,
    ("disconnect", DriverState.DISCONNECTED): DriverState.DISCONNECTED,
    ("close", DriverState.DISCONNECTED): DriverState.CLOSED,
    ("close", DriverState.INACTIVE): DriverState.CLOSED,
    ("close", DriverState.ACTIVE): DriverState.CLOSED,
    ("close", DriverState.CLOSED): DriverState.CLOSED,
}


class RobotDriver(ABC):
    """Abstract robot driver; see the module docstring for the lifecycle and fault rules.

    Public methods are thread-safe (one re-entrant lock per driver). ``capabilities`` says what
    the driver offers beyond the interface (lockstep time, the true state).
    """

    capabilities = DriverCapabilities()

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._state = DriverState.DISCONNECTED
        self._owner: str | None = None
        self._latched: dict[tuple[str, str], Fault] = {}

    # ------------------------------------------------------------------ hooks
    @abstractmethod
    def _open(self) -> None:
        """Acquire the hardware (called by ``connect``)."""

    @abstractmethod
    def _close(self) -> None:
        """Release the hardware (called by ``disconnect`` and ``close``; drives are off)."""

    @abstractmethod
    def _drives_on(self) -> None:
        """Power the drives; their setpoints restart from the measured positions."""

    @abstractmethod
    def _drives_off(self) -> None:
        """Power the drives off (brakes hold). Must work in any state, fast."""

    @abstractmethod
    def _read(self) -> SensorFrame:
        """A sensor frame (``drives_on``/``faulted`` are filled in by :meth:`read`)."""

    @abstractmethod
    def _write(self, cmd: MotorCommand) -> None:
        """Send a validated command."""

    def _fault_active(self, fault: Fault) -> bool:
        """Whether the cause of a latched fault is still there (``reset`` keeps it then)."""
        return False

    def _extra_faults(self) -> list[Fault]:
        """Faults that are not latched (e.g. invalid sensor channels), reported by ``faults()``."""
        return []

    def _now(self) -> float:
        """The driver's clock for fault times, s."""
        return _time.monotonic()

    # ------------------------------------------------------------------ properties
    @property
    @abstractmethod
    def motor_travel(self) -> np.ndarray:
        """(18, 2) allowed L_s range (lower, upper) of each motor, m."""

    @property
    @abstractmethod
    def table_travel(self) -> tuple[float, float]:
        """(lower, upper) allowed table position, m."""

    @property
    @abstractmethod
    def is_simulated(self) -> bool:
        """True for the simulator."""

    @property
    def state(self) -> DriverState:
        return self._state

    @property
    def owner(self) -> str | None:
        return self._owner

    @property
    def faulted(self) -> bool:
        """A latched fault is active (drives off, enable and write refused)."""
        return bool(self._latched)

    # ------------------------------------------------------------------ lifecycle
    def _transition(self, method: str) -> DriverState:
        nxt = TRANSITIONS.get((method, self._state))
        if nxt is None:
            raise DriverStateError(f"{method}() is not allowed while the driver is {self._state.value}")
        return nxt

    def connect(self, owner: str) -> None:
        """Take ownership of the robot: DISCONNECTED -> INACTIVE (sensors readable, drives off)."""
        if not isinstance(owner, str) or not owner:
            raise DriverError("connect() needs a non-empty owner name")
        with self._lock:
            if self._state in (DriverState.INACTIVE, DriverState.ACTIVE):
                if owner == self._owner:
                    return
                raise DriverBusyError(f"the robot is owned by {self._owner!r}; {owner!r} cannot connect "
                                      f"until it disconnects")
            nxt = self._transition("connect")
            self._open()
            self._owner = owner
            self._state = nxt

    def enable(self) -> None:
        """Drives on: INACTIVE -> ACTIVE. Setpoints restart from the measured positions."""
        with self._lock:
            nxt = self._transition("enable")
            if self._latched:
                raise DriverStateError("enable() refused: latched fault(s) " + _names(self._latched.values())
                                       + "; clear them with reset()")
            if self._state is not DriverState.ACTIVE:
                self._drives_on()
            self._state = nxt

    def disable(self) -> None:
        """Drives off: ACTIVE -> INACTIVE (brakes hold the cables)."""
        with self._lock:
            nxt = self._transition("disable")
            self._drives_off()
            self._state = nxt

    def disconnect(self) -> None:
        """Drives off and release the robot: -> DISCONNECTED (another owner may connect)."""
        with self._lock:
            nxt = self._transition("disconnect")
            if self._state is not DriverState.DISCONNECTED:
                self._drives_off()
                self._close()
            self._owner = None
            self._state = nxt

    def close(self) -> None:
        """Drives off, release everything: -> CLOSED (terminal; idempotent)."""
        with self._lock:
            if self._state is DriverState.CLOSED:
                return
            if self._state is not DriverState.DISCONNECTED:
                self._drives_off()
                self._close()
            self._shutdown()
            self._owner = None
            self._state = DriverState.CLOSED

    def _shutdown(self) -> None:
        """Extra cleanup at ``close`` (threads...), after the drives are off."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ data
    def read(self) -> SensorFrame:
        """The latest sensor frame (INACTIVE or ACTIVE)."""
        with self._lock:
            if self._state not in (DriverState.INACTIVE, DriverState.ACTIVE):
                raise DriverStateError(f"read() needs a connected driver; it is {self._state.value}")
            frame = self._read()
            return _with_flags(frame, self._state is DriverState.ACTIVE, bool(self._latched))

    def write(self, cmd: MotorCommand) -> None:
        """Set the motor and table setpoints (ACTIVE, no latched fault). Bad values raise
        :class:`CommandError` and change nothing."""
        with self._lock:
            if self._state is not DriverState.ACTIVE:
                why = " (latched fault: " + _names(self._latched.values()) + ")" if self._latched else ""
                raise DriverStateError(f"write() refused: the driver is {self._state.value}{why}; "
                                       f"enable() it first")
            validate_command(cmd, self.motor_travel, self.table_travel)
            self._write(cmd)

    # ------------------------------------------------------------------ faults
    def faults(self) -> list[Fault]:
        """Active faults: the latched ones, then the passing ones."""
        with self._lock:
            return list(self._latched.values()) + list(self._extra_faults())

    def estop(self) -> None:
        """Emergency stop: drives off now, latched until :meth:`reset` (any state but CLOSED)."""
        with self._lock:
            if self._state is DriverState.CLOSED:
                raise DriverStateError("estop() on a closed driver")
            self.raise_fault(Fault(ESTOP, "emergency stop requested: drives off", "estop", self._now()))

    def reset(self) -> None:
        """Clear the latched faults whose cause is gone; the driver stays INACTIVE (enable again).

        Raises :class:`DriverStateError` naming the faults that remain.
        """
        with self._lock:
            if self._state is DriverState.CLOSED:
                raise DriverStateError("reset() on a closed driver")
            for key, fault in list(self._latched.items()):
                if not self._fault_active(fault):
                    del self._latched[key]
            if self._latched:
                raise DriverStateError("reset(): the cause of " + _names(self._latched.values())
                                       + " is still present")

    def raise_fault(self, fault: Fault) -> None:
        """Record a fault; a latched one turns the drives off and drops ACTIVE to INACTIVE."""
        with self._lock:
            if not fault.latched:
                return
            self._latched[(fault.code, fault.source)] = fault
            self._drives_off()
            if self._state is DriverState.ACTIVE:
                self._state = DriverState.INACTIVE


def _names(faults) -> str:
    return ", ".join(f"{f.code} ({f.source})" for f in faults)


def _with_flags(frame: SensorFrame, drives_on: bool, faulted: bool) -> SensorFrame:
    if frame.drives_on == drives_on and frame.faulted == faulted:
        return frame
    return replace(frame, drives_on=drives_on, faulted=faulted)
