"""The real-time control loop: sense -> estimate -> reference -> control -> actuate -> publish.

One :class:`ControlLoop` owns one driver. It runs either

- in its own thread at a fixed rate paced by the monotonic clock (:meth:`start`), measuring
  its own period, jitter and overruns (the console), or
- in lockstep with a simulated driver (:meth:`run_for`): each tick is followed by
  ``driver.advance(period)``, so batch work (experiments, tests) runs faster than real time.

Other threads never touch the loop's state: their commands are validated where they are
called (a bad target raises there, and nothing moves) and then queued; the loop applies them
at the start of its next tick. The e-stop is the exception: it reaches the driver at once.
Readers take :attr:`snapshot`, an immutable object replaced once per tick.

What stands apart lives beside it (``reference.py``: the references; ``supervisor.py``: the
trips; ``timing.py``: its own timing; ``snapshot.py``: what it publishes). This file stays one
class of some 600 lines on purpose: the commands, the tension-up and the tick share the state
the loop thread owns, and that one-owner rule is easier to check in one place than across files.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import replace
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from backend.control.reference import HoldReference, SetpointMove, TrajectoryReference
from backend.control.snapshot import LoopState, LoopStats, Snapshot, frozen
from backend.control.supervisor import Supervisor, SupervisorLimits, Trip
from backend.control.timing import TickTiming
from model import dynamics, kinematics
from model.control import CableController, ControlMode
from model.gains import GAIN_PRESETS, ControlGains
from model.params import N_CABLES, Payload, RobotParams
from model.profiles import PEAK_RATE, min_jerk

# A tick advances the references by at most this many periods: a longer stall delays them.
# Ticks a few milliseconds late (a loaded machine) still advance in full.
MAX_REFERENCE_STEP = 5.0
# A trajectory may start at most this long before the tick that applies it (s, the references' clock).
MAX_START_AGE = 0.25


class LoopConfig(BaseModel):
    """Settings of the control loop (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rate_hz: float = Field(500.0, gt=0.0, le=5000.0, description="control rate")
    mode: ControlMode = ControlMode.DUAL
    gains: ControlGains | str = Field("tuned", description="the gains at start: the gains themselves, or a "
                                      "built-in preset's name (" + ", ".join(GAIN_PRESETS) + ")")

    @field_validator("gains")
    @classmethod
    def _known_preset(cls, value):
        if isinstance(value, str) and value not in GAIN_PRESETS:
            raise ValueError(f"unknown gain preset {value!r}; use one of {', '.join(GAIN_PRESETS)} or give the gains")
        return value

    @property
    def start_gains(self) -> ControlGains:
        """The gains the loop starts with."""
        return self.gains if isinstance(self.gains, ControlGains) else GAIN_PRESETS[self.gains]
    max_joint_rate: float = Field(0.35, gt=0.0, description="rad/s, operator setpoint moves")
    max_joint_accel: float = Field(1.5, gt=0.0, description="rad/s^2, operator setpoint moves")
    max_cable_speed: float = Field(0.03, gt=0.0, description="m/s of cable at the motors; moves and "
                                   "trajectories are slowed or refused so no cable needs more (the drives "
                                   "of the simulated robot top out at 0.05 m/s)")
    table_rate: float = Field(0.04, gt=0.0, description="m/s, table moves")
    table_accel: float = Field(0.2, gt=0.0, description="m/s^2, table moves")
    supervisor: SupervisorLimits = Field(default_factory=SupervisorLimits)
    stats_window: int = Field(2000, ge=10, description="ticks kept for the period statistics")
    spin_s: float = Field(0.0, ge=0.0, le=2e-3, description="s; in real time the loop sleeps until this "
                          "long before a tick is due, then waits on the clock (0: sleep only; at SCHED_FIFO a "
                          "sleep wakes within ~0.1 ms here, and waiting on the clock costs a CPU's time)")
    tension_up_time: float = Field(1.0, ge=0.0, description="s; at start-up the motors move smoothly "
                                   "from where they are to the model's command for the measured pose")
    tension_up_timeout: float = Field(1.0, gt=0.0, description="s after the ramp for every cable to "
                                      "reach T_min before the slack check trips")


class LoopCommandError(ValueError):
    """A command the loop refuses (bad target, wrong state); nothing was changed."""


class ReferenceSuperseded(LoopCommandError):
    """A continuation was refused: another command issued a reference in between."""


class ControlLoop:
    """The control loop around one driver; see the module docstring."""

    def __init__(self, driver, params: RobotParams, config: LoopConfig | None = None, *, first_tick: int = 1):
        """``first_tick``: the number of the first tick (a loop that takes over from an earlier one
        continues its numbering, so readers of the snapshots see ticks only ever increase)."""
        self.driver = driver
        self.params = params
        self.config = config or LoopConfig()
        self.period = 1.0 / self.config.rate_hz
        self.controller = CableController(params, self.config.start_gains, self.config.mode)
        self.supervisor = Supervisor(params, self.config.supervisor, period=self.period)
        self._zero_lengths = kinematics.cable_zero_lengths(params)
        self._sensor_fix = params.sensor_calibration     # the sensors' known errors, inverted on every read
        self._commands: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._reference = None
        self._state = LoopState.IDLE
        self._trips: tuple[Trip, ...] = ()
        self._hold_command: np.ndarray | None = None
        self._last_command: np.ndarray | None = None
        self._tick = first_tick - 1
        self._first_tick = first_tick
        self._overruns = 0
        self._consecutive_overruns = 0
        self._sensor_holds = 0                 # ticks held on a frame too old to act on (since start)
        self.timing = TickTiming(self.period, self.config.stats_window)
        self._stats = LoopStats(self.period)
        self._snapshot: Snapshot | None = None
        self._tick_event = threading.Condition()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._listeners: list[Callable[[Snapshot], None]] = []
        self._time = 0.0
        self._ref_clock = 0.0                  # s, the references' clock: the loop time less the stalls
        self._ref_step = 0.0                   # s it advanced by at the last tick
        self._last_good_values: dict[str, np.ndarray] = {}
        self._reference_posted = 0            # id of the last reference a command asked for
        self._reference_lock = threading.Lock()
        self._reference_id = 0                # id of the reference the loop follows now
        self._tension_up: tuple[float, np.ndarray, ControlMode] | None = None   # (start, E0, mode)
        self._slack_armed = True
        self._pending_mode: ControlMode | None = None
        self._gains_posted: ControlGains | None = None   # set by a command, taken up at the next tick
        self._ramp_end: float | None = None
        self._before_tick: Callable[[], None] | None = None
        self.last_compute = 0.0                # s the last tick took, sense to publish
        self._estop_label: str | None = None   # a reason that arrived before its e-stop was latched
        self.last_start_wall = 0.0             # wall clock when the last tick started, s
        self._published_wall: float | None = None

    # ------------------------------------------------------------------ reading
    @property
    def snapshot(self) -> Snapshot | None:
        """The latest snapshot (None before the first tick)."""
        return self._snapshot

    @property
    def state(self) -> LoopState:
        return self._state

    @property
    def gains(self) -> ControlGains:
        """The gains in use, or those a command set that the next tick takes up: a read right
        after :meth:`set_gains` returns what was set, never the gains it replaced."""
        posted = self._gains_posted
        return posted if posted is not None else self.controller.gains

    @property
    def limits(self) -> SupervisorLimits:
        """The supervisor's limits (tension window, joint limits, staleness, overruns)."""
        return self.supervisor.limits

    #: why the loop cannot take commands, beyond its state: never, in this process (a loop in a
    #: process of its own, :class:`~backend.loophost.client.LoopProcess`, says so when that died)
    lost: str | None = None

    def status(self) -> dict | None:
        """The loop process's status for ``/api/state``: None, the loop runs in this process."""
        return None

    @property
    def wall_time(self) -> float | None:
        """When the newest snapshot was published (s since the epoch)."""
        return self._published_wall

    def tick_times(self, seconds: float) -> np.ndarray:
        """The ticks of the last ``seconds``, oldest first: a structured array of ``wall_time``
        (s since the epoch, when each started) and ``compute`` (s it took, sense to command)."""
        ticks = min(self._tick - self._first_tick + 1, int(seconds / self.period) + 2)
        return self.timing.history(self._tick, ticks, time.time() - seconds)

    def truth(self):
        """The driver's true pose now (``.angles`` (6, 2) rad, ``.table_position`` m) if it has one
        (a simulator: ``driver.capabilities.truth``), else None."""
        if not self.driver.capabilities.truth:
            return None
        return self.driver.truth()

    def add_listener(self, fn: Callable[[Snapshot], None]) -> None:
        """Call ``fn(snapshot)`` from the loop thread after every tick; it must not block."""
        self._listeners.append(fn)

    def wait_for_tick(self, after: int, timeout: float = 1.0) -> Snapshot | None:
        """Block until a snapshot with ``tick > after`` exists (or timeout); return it."""
        with self._tick_event:
            self._tick_event.wait_for(lambda: self._snapshot is not None and self._snapshot.tick > after, timeout)
        return self._snapshot

    # ------------------------------------------------------------------ lifecycle
    def activate(self) -> None:
        """Enable the drives, hold the measured pose and tension the cables up.

        The reference holds the measured angles; over ``tension_up_time`` the motor command
        moves smoothly (minimum jerk) from the measured motor positions to the model's
        open-loop command for that pose, which gives every cable its model tension. Then the
        configured mode takes over bumplessly. The slack check is armed once every cable
        reads at least T_min (or trips ``tension_up_timeout`` after the ramp).
        """
        self.driver.enable()
        self._begin_tension_up(self._read())
        self._state = LoopState.RUNNING

    def _begin_tension_up(self, frame) -> None:
        """Hold the measured state and start the tension-up ramp (start-up and every reset)."""
        self._restart_from(frame)
        mode = self.controller.mode                    # the configured mode, wherever it waits
        if self._pending_mode is not None:
            mode = self._pending_mode
        elif self._tension_up is not None:
            mode = self._tension_up[2]
        self.controller.mode = ControlMode.OPEN
        self._tension_up = (float(frame.time), self.controller.correction, mode)
        self._pending_mode = None
        self._slack_armed = False

    def _tension_up_tick(self) -> None:
        """Ramp the held correction out; hand over to the configured mode at the end."""
        start, e0, mode = self._tension_up
        duration = self.config.tension_up_time
        tau = 1.0 if duration <= 0 else (self._time - start) / duration
        if tau < 1.0:
            s = min_jerk(tau)[0]
            self.controller.hold_correction(e0 * (1.0 - s))
            return
        self.controller.hold_correction(np.zeros(N_CABLES))
        self._tension_up = None
        self._ramp_end = self._time
        self._pending_mode = mode

    def _armed_deadline_start(self) -> float:
        return self._time if self._ramp_end is None else self._ramp_end

    @property
    def tensioning(self) -> bool:
        """True while the start-up tension ramp runs or the slack check is not armed yet."""
        return self._tension_up is not None or not self._slack_armed

    def start(self, *, thread_started: Callable[[], None] | None = None,
              before_tick: Callable[[], None] | None = None) -> None:
        """Run the loop in a background thread, paced to the monotonic clock.

        ``thread_started()`` runs first in the new thread (its real-time priority, say);
        ``before_tick()`` in the thread before every tick (a host's watchdogs); neither may block.
        """
        if self._thread is not None:
            raise LoopCommandError("the loop is already running")
        if self._state is LoopState.IDLE:
            self.activate()
        self._before_tick = before_tick
        self._running.set()

        def run() -> None:
            if thread_started is not None:
                thread_started()
            self._run_realtime()

        self._thread = threading.Thread(target=run, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self, disable: bool = True) -> None:
        """End the loop thread (if any) and disable the drives."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if disable:
            try:
                self.driver.disable()
            except Exception:  # noqa: BLE001 - a driver already closed or faulted stays so
                pass
        self._state = LoopState.STOPPED

    def run_for(self, duration: float, on_tick: Callable[[Snapshot], None] | None = None) -> Snapshot:
        """Lockstep with a simulated driver: tick, advance the plant one period, repeat."""
        if self._state is LoopState.IDLE:
            self.activate()
        n = int(round(duration / self.period))
        for _ in range(n):
            self.tick()
            self.driver.advance(self.period)
            if on_tick is not None:
                on_tick(self._snapshot)
        return self._snapshot

    def run_until(self, predicate: Callable[[Snapshot], bool], timeout: float,
                  on_tick: Callable[[Snapshot], None] | None = None) -> Snapshot:
        """Lockstep until ``predicate(snapshot)`` holds or ``timeout`` s of simulated time pass."""
        if self._state is LoopState.IDLE:
            self.activate()
        for _ in range(int(round(timeout / self.period))):
            self.tick()
            self.driver.advance(self.period)
            if on_tick is not None:
                on_tick(self._snapshot)
            if predicate(self._snapshot):
                break
        return self._snapshot

    def _run_realtime(self) -> None:
        clock = time.monotonic
        spin = min(self.config.spin_s, 0.5 * self.period)
        next_tick = clock()
        while self._running.is_set():
            now = clock()
            if now < next_tick - spin:
                time.sleep(next_tick - spin - now)
            while clock() < next_tick:
                pass
            late = clock() - next_tick
            if late > self.period:
                self._overruns += 1
                self._consecutive_overruns += 1
                next_tick = clock()           # do not try to catch up a backlog
            else:
                self._consecutive_overruns = 0
            next_tick += self.period
            try:
                if self._before_tick is not None:
                    self._before_tick()
                self.tick()
            except Exception as exc:  # noqa: BLE001 - the loop must stop safely, not die silently
                self._trip_now([Trip("loop.exception", f"control loop error: {exc!r}", self._time)])

    # ------------------------------------------------------------------ commands (any thread)
    def _post(self, fn: Callable[[], None]) -> None:
        self._commands.put(fn)

    def set_mode(self, mode: ControlMode | str) -> None:
        try:
            mode = ControlMode(mode)
        except ValueError:
            raise LoopCommandError(f"unknown control mode {mode!r}; use one of "
                                   f"{', '.join(m.value for m in ControlMode)}") from None
        self._post(lambda: self._apply_mode(mode))

    def set_gains(self, gains: ControlGains) -> None:
        """Use ``gains`` from the next tick (:attr:`gains` reads them at once)."""
        self._gains_posted = gains
        self._post(lambda: self._apply_gains(gains))

    def _apply_gains(self, gains: ControlGains) -> None:
        self.controller.set_gains(gains)
        if self._gains_posted is gains:     # a later command's gains stay posted until their turn
            self._gains_posted = None

    def set_payload(self, payload: Payload | None) -> RobotParams:
        """Declare what the arm carries at its tip (None: nothing): the inverse dynamics and the
        pretension rule count it from the next tick. Refused (:class:`LoopCommandError`, nothing
        changed) when the static tensions it needs at the reference pose exceed T_max. Returns
        the robot model with it."""
        params = self.params.model_copy(update={"payload": payload})
        # a writable copy: the snapshot's arrays are read-only, and numba would compile the kernel
        # anew for that mix (seconds, in the command thread)
        angles = np.array(self.snapshot.desired_angles if self.snapshot is not None else np.zeros((6, 2)))
        tensions = dynamics.static_tensions(angles, params).tensions
        if tensions.max() > params.max_tension:
            j = int(np.argmax(tensions))
            raise LoopCommandError(f"payload {payload.mass:g} kg: holding the reference pose needs "
                                   f"C{j + 1} = {tensions[j]:.0f} N, above T_max = {params.max_tension:g} N")

        def apply():
            self.params = params
            self.controller.params = params

        self._post(apply)
        return params

    @property
    def last_reference_id(self) -> int:
        """The id of the last move, trajectory or hold a command asked for (applied or not yet)."""
        return self._reference_posted

    def _post_reference(self, start: Callable[[int], None], supersedes: int | None = None) -> int:
        """Issue the next reference id and queue ``start(id)``, atomically: ids are applied in
        the order they are issued. With ``supersedes``, refuse (:class:`ReferenceSuperseded`)
        unless that id is still the last one issued: nobody else commanded in between."""
        with self._reference_lock:
            if supersedes is not None and self._reference_posted != supersedes:
                raise ReferenceSuperseded(f"reference {supersedes} was superseded by reference "
                                          f"{self._reference_posted} from another command")
            self._reference_posted += 1
            ref_id = self._reference_posted
            self._post(lambda: start(ref_id))
        return ref_id

    def set_joint_target(self, angles, table: float | None = None) -> int:
        """Move to ``angles`` (6, 2) rad (and the table to ``table`` m) by a synchronised smooth move.

        Returns the move's reference id: it is done when a snapshot has ``reference_id`` at
        least that and ``reference_done``.
        """
        try:
            target = kinematics.check_within_limits(angles, self.params, name="joint target")
        except kinematics.KinematicsError as exc:
            raise LoopCommandError(str(exc)) from None
        if target.shape != (6, 2):
            raise LoopCommandError(f"joint target must have shape (6, 2); got {target.shape}")
        if table is not None:
            self._check_table(table)
        return self._post_reference(lambda ref_id: self._start_move(target, table, ref_id))

    def run_trajectory(self, times, angles, table, *, supersedes: int | None = None,
                       start_at: float | None = None) -> int:
        """Follow a time-parameterised trajectory; returns its reference id.

        ``start_at``: the time on the references' clock (``snapshot.reference_time``) at which
        ``times[0]`` falls; by default the tick that applies it. A stream of re-planned segments
        gives each one the time it was planned from, so a segment applied a few ticks after it
        was planned continues the one before exactly, however long the command took to arrive.
        ``supersedes``: the id of the caller's own current reference, which this one continues:
        refused with :class:`ReferenceSuperseded` if any other command issued a reference since.
        """
        angles = np.asarray(angles, dtype=float)
        try:
            kinematics.check_within_limits(angles, self.params, name="trajectory")
        except kinematics.KinematicsError as exc:
            raise LoopCommandError(str(exc)) from None
        self._check_table(table, name="trajectory table")
        try:
            probe = TrajectoryReference(times, angles, table, 0.0)
        except ValueError as exc:
            raise LoopCommandError(str(exc)) from None
        speeds = np.abs(np.diff(kinematics.cable_lengths(probe.angles, self.params), axis=0)) / np.diff(probe.times)[:, None]
        if speeds.max() > self.config.max_cable_speed * 1.0001:
            k, j = np.unravel_index(int(speeds.argmax()), speeds.shape)
            raise LoopCommandError(
                f"trajectory needs cable C{j + 1} at {speeds[k, j] * 1e3:.1f} mm/s at t = {probe.times[k]:.2f} s, "
                f"above the {self.config.max_cable_speed * 1e3:.0f} mm/s cable speed limit; slow it down")
        if start_at is not None:
            if not np.isfinite(start_at):
                raise LoopCommandError(f"start_at must be a finite time in s; got {start_at!r}")
            if start_at < self._ref_clock - MAX_START_AGE:
                raise LoopCommandError(f"the trajectory was planned from the reference at {start_at:.3f} s, "
                                       f"{self._ref_clock - start_at:.3f} s ago (more than {MAX_START_AGE:g} s): "
                                       f"plan it again from the current reference")
        return self._post_reference(lambda ref_id: self._start_trajectory(probe, ref_id, start_at), supersedes)

    def hold(self, *, supersedes: int | None = None) -> int:
        """Stop the current motion where the reference is; returns the hold's reference id.

        ``supersedes``: hold only if that reference (the caller's own) is still the last one
        issued, else :class:`ReferenceSuperseded`: another command's motion is not stopped.
        """
        return self._post_reference(self._hold_here, supersedes)

    def estop(self, reason: str = "e-stop pressed") -> None:
        """Emergency stop: drives off now (from the calling thread), latched until :meth:`reset`."""
        try:
            self.driver.estop()
        finally:
            self._post(lambda: self._latch_estop(reason))

    def request_estop(self) -> None:
        """:meth:`estop` with the default reason, to be explained after (:meth:`explain_estop`)."""
        self.estop()

    def trip(self, code: str, message: str) -> None:
        """A protective stop for a reason outside the loop (its host lost the server, say): hold
        the motors where they are measured, latched until :meth:`reset`."""
        self._post(lambda: self._trip_now([Trip(code, message, self._time)]))

    def explain_estop(self, reason: str) -> None:
        """Replace the message of the latest e-stop trip by ``reason`` (a client's, read after the stop)."""
        self._post(lambda: self._relabel_estop(reason))

    def reset(self) -> None:
        """Clear a protective stop or an e-stop once its cause is gone; resume from the measured state."""
        self._post(self._apply_reset)

    def _check_table(self, table, name: str = "table target") -> None:
        try:
            kinematics.check_table_within_travel(table, self.params, name=name)
        except kinematics.KinematicsError as exc:
            raise LoopCommandError(str(exc)) from None

    # ------------------------------------------------------------------ command handlers (loop thread)
    def _apply_mode(self, mode: ControlMode) -> None:
        if self._tension_up is not None:          # takes over when the start-up ramp ends
            start, e0, _ = self._tension_up
            self._tension_up = (start, e0, mode)
            return
        snap = self._snapshot
        if snap is None:
            self.controller.mode = mode
            return
        self.controller.set_mode(mode, snap.motor_command, snap.theory_lengths, snap.desired_tensions)

    def _read(self):
        """The driver's sensor frame, its angles and forces as the robot's sensor calibration
        says they truly are (``params.sensor_calibration``; the frame unchanged without one)."""
        frame = self.driver.read()
        if self._sensor_fix is None:
            return frame
        fix = self._sensor_fix
        return replace(frame, joint_angles=fix.true_angles(frame.joint_angles),
                       cable_forces=fix.true_forces(frame.cable_forces))

    def _current_reference_point(self) -> tuple[np.ndarray, float]:
        if self._reference is None:
            frame = self._read()
            return np.array(frame.joint_angles), float(frame.table_position)
        sample = self._reference.sample(self._ref_clock)
        return sample.angles, sample.table

    def _start_move(self, target: np.ndarray, table: float | None, ref_id: int) -> None:
        self._reference_id = ref_id             # even when not acted on: a waiter must not hang
        if self._state is not LoopState.RUNNING:
            return
        start, start_table = self._current_reference_point()
        self._reference = SetpointMove(start, target, self._ref_clock, max_rate=self.config.max_joint_rate,
                                       max_accel=self.config.max_joint_accel, start_table=start_table,
                                       goal_table=table, table_rate=self.config.table_rate,
                                       table_accel=self.config.table_accel,
                                       min_duration=self._cable_limited_duration(start, target))

    def _cable_limited_duration(self, start: np.ndarray, goal: np.ndarray, samples: int = 25) -> float:
        """Shortest minimum-jerk duration (s) for which no cable exceeds ``max_cable_speed``."""
        s = np.linspace(0.0, 1.0, samples)
        path = start[None] + s[:, None, None] * (goal - start)[None]
        lengths = kinematics.cable_lengths(path, self.params)           # (samples, 18)
        slope = np.abs(np.diff(lengths, axis=0)).max() * (samples - 1)  # max |dC/ds|, m
        return PEAK_RATE * slope / self.config.max_cable_speed

    def _start_trajectory(self, probe: TrajectoryReference, ref_id: int, start_at: float | None = None) -> None:
        self._reference_id = ref_id
        if self._state is not LoopState.RUNNING:
            return
        t0 = self._ref_clock if start_at is None else min(float(start_at), self._ref_clock)
        self._reference = TrajectoryReference(probe.times, probe.angles, probe.table, t0)

    def _hold_here(self, ref_id: int) -> None:
        self._reference_id = ref_id
        angles, table = self._current_reference_point()
        self._reference = HoldReference(angles, table)

    def _latch_estop(self, reason: str) -> None:
        self._state = LoopState.ESTOP
        reason, self._estop_label = self._estop_label or reason, None
        self._trips = self._trips + (Trip("estop", reason, self._time),)

    def _relabel_estop(self, reason: str) -> None:
        for k in range(len(self._trips) - 1, -1, -1):
            if self._trips[k].code == "estop":
                trip = self._trips[k]
                self._trips = self._trips[:k] + (Trip("estop", reason, trip.time),) + self._trips[k + 1:]
                return
        self._estop_label = reason             # the stop itself is still on its way: it takes this label

    def _apply_reset(self) -> None:
        if self._state not in (LoopState.ESTOP, LoopState.PROTECTIVE_STOP):
            return
        try:
            self.driver.reset()
            if self.driver.faults():
                return                      # the cause is still there: stay stopped
            self.driver.enable()
        except Exception as exc:  # noqa: BLE001 - a refused reset leaves the robot stopped, and says why
            self._trips = self._trips + (Trip("reset.refused", f"reset refused: {exc}", self._time),)
            return
        self.supervisor.reset()
        # the drives were off (e-stop) or holding a stopped pose: the cables may have gone slack,
        # so re-tension them as at start-up before the configured mode takes over again
        self._begin_tension_up(self._read())
        self._trips = ()
        self._state = LoopState.RUNNING

    def _restart_from(self, frame) -> None:
        """Reference and integrators restart from the measured state: nothing jumps."""
        angles = self._last_good("angles", frame.joint_angles, frame.joint_angles_valid)
        table = float(frame.table_position)
        self._time = float(frame.time)          # a move posted before the next tick starts now
        self._ref_clock = self._time
        self._reference = HoldReference(angles, table)
        self._hold_command = None
        theory = kinematics.cable_path_lengths(angles, self.params) - self._zero_lengths
        tensions = dynamics.static_tensions(angles, self.params).tensions
        self.controller.reset_from(np.array(frame.motor_positions, dtype=float), theory, tensions)
        self._last_command = np.array(frame.motor_positions, dtype=float)

    def _table_hold(self) -> float:
        snap = self._snapshot
        return snap.table_measured if snap is not None else 0.0

    def _trip_now(self, trips: list[Trip]) -> None:
        """Protective stop: hold the motors where they are measured, reference at the measured pose."""
        if self._state is LoopState.RUNNING:
            self._state = LoopState.PROTECTIVE_STOP
            try:
                frame = self._read()
                motors = self._last_good("motors", frame.motor_positions, frame.motor_positions_valid)
                angles = self._last_good("angles", frame.joint_angles, frame.joint_angles_valid)
                table = frame.table_position if np.isfinite(frame.table_position) else self._table_hold()
                self._hold_command = motors
                self._reference = HoldReference(angles, float(table))
            except Exception:  # noqa: BLE001 - no reading: hold the last command
                self._hold_command = self._last_command
        known = {(t.code, t.message) for t in self._trips}
        self._trips = self._trips + tuple(t for t in trips if (t.code, t.message) not in known)

    # ------------------------------------------------------------------ one tick
    def tick(self) -> Snapshot:
        """One control period. Returns the snapshot it published."""
        start = time.perf_counter()
        self.last_start_wall = time.time()
        self.timing.started(start)
        while True:
            try:
                self._commands.get_nowait()()
            except queue.Empty:
                break
        # sense
        frame = self._read()
        # a frame too old to act on (a device or bus stalled for a moment): hold the last command,
        # the integrators, the tension ramp and the references paused, until a fresh one comes (the
        # supervisor trips if none comes within max_sensor_age)
        holding = (self._state is LoopState.RUNNING and self._last_command is not None
                   and self.supervisor.too_old_to_act_on(frame))
        self._sensor_holds += holding
        self._advance_clocks(float(frame.time), paused=holding)
        measured = self._last_good("angles", frame.joint_angles, frame.joint_angles_valid)
        forces = self._last_good("forces", frame.cable_forces, frame.cable_forces_valid)
        # estimate: D_F from the measured angles
        distances = kinematics.cable_path_lengths(measured, self.params) - self._zero_lengths
        if self._tension_up is not None and self._state is LoopState.RUNNING and not holding:
            self._tension_up_tick()
        if not self._slack_armed and self._tension_up is None:
            if np.all(forces >= self.config.supervisor.min_tension):
                self._slack_armed = True
            elif self._time - self._armed_deadline_start() > self.config.tension_up_timeout:
                self._slack_armed = True          # the supervisor will now trip on the slack cable
        # reference
        if self._reference is None:
            self._reference = HoldReference(measured, float(frame.table_position))
        ref = self._reference.sample(self._ref_clock)
        # control: T_T by the inverse dynamics at the desired state, L_T, the law
        inv = dynamics.inverse_dynamics(ref.angles, ref.rates, ref.accels, self.params)
        theory = kinematics.cable_path_lengths(ref.angles, self.params) - self._zero_lengths
        if holding:
            command = self._last_command
        elif self._state is LoopState.RUNNING:
            command = self.controller.update(theory, distances, inv.tensions, forces)
        else:                                   # stopped: the integrators stay where they were
            command = self._last_command if self._last_command is not None else np.asarray(frame.motor_positions)
        if self._pending_mode is not None:
            self.controller.set_mode(self._pending_mode, command, theory, inv.tensions)
            self._pending_mode = None
        # supervise
        faults = tuple(self.driver.faults())
        if self._state is LoopState.RUNNING:
            trips = self.supervisor.check(frame, self._time, self._consecutive_overruns, faults,
                                          check_tension=self._slack_armed)
            if trips:
                self._trip_now(trips)
        # actuate: no cable moves faster than max_cable_speed over the time the references
        # advanced, so a late tick cannot step the motors. The whole step is scaled, not each
        # cable clipped: clipping would pay out one cable less than its partners haul in, and a
        # cable of the joint would go slack
        if self._state is LoopState.RUNNING:
            if self._last_command is not None:
                command = self._last_command + self._slew_limited(command - self._last_command)
            self._write(command, ref.table)
            self._last_command = command
        elif self._state is LoopState.PROTECTIVE_STOP and self._hold_command is not None and not faults:
            self._write(self._hold_command, float(frame.table_position))
            command = self._hold_command
        else:
            command = self._last_command if self._last_command is not None else command
        self.last_compute = time.perf_counter() - start
        self.timing.computed(self.last_compute)
        self._tick += 1
        if self._tick % 50 == 0:
            self._stats = self._compute_stats()
        snap = Snapshot(
            tick=self._tick, time=self._time, state=self._state, mode=self.controller.mode.value,
            desired_angles=frozen(ref.angles), measured_angles=frozen(measured),
            desired_tensions=frozen(inv.tensions), measured_tensions=frozen(forces),
            theory_lengths=frozen(theory), measured_distances=frozen(distances),
            motor_command=frozen(command), motor_positions=frozen(frame.motor_positions),
            table_desired=float(ref.table), table_measured=float(frame.table_position),
            reference_done=bool(ref.done), reference_id=self._reference_id, trips=self._trips, faults=faults, stats=self._stats,
            tension_problems=tuple(inv.problems), reference_time=self._ref_clock,
            tensioning=self.tensioning)
        self._snapshot = snap
        self._published_wall = time.time()
        self.timing.published(self._tick, self.last_start_wall, self.last_compute)
        with self._tick_event:
            self._tick_event.notify_all()
        for fn in self._listeners:
            fn(snap)
        return snap

    def _advance_clocks(self, now: float, paused: bool = False) -> None:
        """Loop time := the driver's clock; the references' clock advances with it but by at most
        ``MAX_REFERENCE_STEP`` periods a tick, and not at all while ``paused`` (a hold on an old
        frame). After a stall (the process descheduled, a slow bus) a move or trajectory resumes
        where it was instead of jumping to where it would be: it is delayed, not stepped. The
        accumulated delay is ``stats.reference_delay``."""
        elapsed = max(now - self._time, 0.0)
        self._ref_step = 0.0 if paused else min(elapsed, MAX_REFERENCE_STEP * self.period)
        self._ref_clock += self._ref_step
        self._time = now

    def _slew_limited(self, step: np.ndarray) -> np.ndarray:
        """``step`` (18,) m scaled down as a whole so that no cable moves faster than 1.5 times
        ``max_cable_speed`` over the time the references advanced (at least a period)."""
        limit = self.config.max_cable_speed * max(self._ref_step, self.period) * 1.5
        largest = float(np.abs(step).max())
        return step if largest <= limit else step * (limit / largest)

    def _last_good(self, key: str, values, valid) -> np.ndarray:
        """The reading with invalid or non-finite channels replaced by their last good value.

        The supervisor trips on the invalid channel; this keeps the estimate finite meanwhile.
        """
        values = np.asarray(values, dtype=float)
        if np.all(valid) and np.isfinite(values.sum()):        # the common case: two reductions
            out = values.copy()
            self._last_good_values[key] = out
            return out
        good = np.asarray(valid, dtype=bool) & np.isfinite(values)
        last = self._last_good_values.get(key)
        if good.all():
            out = values.copy()
        else:
            fallback = last if last is not None else np.zeros_like(values)
            out = np.where(good, values, fallback)
        self._last_good_values[key] = out
        return out

    def _write(self, command: np.ndarray, table: float) -> None:
        from drivers.base import MotorCommand

        try:
            self.driver.write(MotorCommand(motor_displacements=command, table_target=table))
        except Exception as exc:  # noqa: BLE001 - a refused command is a reason to stop
            self._trip_now([Trip("driver.write", f"driver refused the command: {exc}", self._time)])

    def _compute_stats(self) -> LoopStats:
        """The statistics of the last ``stats_window`` ticks."""
        return self.timing.stats(overruns=self._overruns, ticks=self._tick, reference_delay=self._time - self._ref_clock,
                                 sensor_holds=self._sensor_holds)
