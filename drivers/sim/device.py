"""The simulated robot as a device of its own: a process that runs the plant on the wall clock, and
:class:`~drivers.sim.device_driver.SimDeviceDriver`, the driver a controller in another process reaches it with
(in its own module).

Real hardware outlives its controller: when the control loop's process dies, the robot stays
where it is (the drives notice the silence and brake) and a new controller connects to it and
carries on from the measured state. The simulated robot does the same by living in a process of
its own (:func:`run_device`), which the service starts before the loop process and stops after it:

- **The plant** (:class:`~drivers.sim.SimDriver` in batch mode) steps one physics step per
  wall-clock step (1 ms), applying the latest motor command first, and publishes the sensor
  frame, the faults and the true pose at ``sensor_rate_hz`` (the controller's rate). A step that comes late is caught up; a stall of
  more than 50 ms is skipped (the plant runs slower than the clock, counted in ``overruns``).
- **Shared memory** carries the fast traffic, as a field bus would: the frame (one seqlock slot,
  :class:`drivers.shm.SharedRecords`) that :meth:`SimDeviceDriver.read` copies every tick, and
  the command slot that :meth:`SimDeviceDriver.write` fills. Everything else (connect, enable,
  disable, e-stop, reset, fault injection) is a request on a Unix socket.
- **The drive watchdog**, as the heartbeat consumer of a CiA 402 drive: when the controller's
  connection closes, or its heartbeat (every ``read``) is older than ``controller_timeout``
  while the drives are on, the drives brake (a latched ``CONTROLLER_LOST`` fault; a reset
  clears it) and the device waits for the next controller.
- **Its parent dies** (the service was killed): the drives brake and the process exits.

The device process writes what it saw at the end to ``report_path`` (JSON), for the tests and
the curious: why it exited and the state of the drives.
"""

from __future__ import annotations

import gc
import json
import os
import secrets
import threading
import time
from dataclasses import asdict, dataclass
from multiprocessing.connection import Listener

import numpy as np

from drivers import base
from drivers.base import DriverState, Fault, MotorCommand
from drivers import realtime
from drivers.shm import SharedRecords

CONTROLLER_LOST = "CONTROLLER_LOST"          # the controller fell silent or its connection closed
STATES = list(DriverState)
FAULT_BYTES = 4096
FRAME = np.dtype([
    ("time", "<f8"), ("wall_time", "<f8"),
    ("joint_angles", "<f8", (6, 2)), ("joint_angles_valid", "u1", (6, 2)), ("joint_angles_age", "<f8", (6, 2)),
    ("cable_forces", "<f8", 18), ("cable_forces_valid", "u1", 18), ("cable_forces_age", "<f8", 18),
    ("motor_positions", "<f8", 18), ("motor_positions_valid", "u1", 18), ("motor_positions_age", "<f8", 18),
    ("table_position", "<f8"), ("table_position_valid", "u1"), ("table_position_age", "<f8"),
    ("state", "u1"), ("drives_on", "u1"), ("faulted", "u1"),
    ("truth_angles", "<f8", (6, 2)), ("truth_joint_rates", "<f8", (6, 2)), ("truth_tensions", "<f8", 18),
    ("truth_stretch", "<f8", 18), ("truth_motor_positions", "<f8", 18), ("truth_table_position", "<f8"),
    ("faults_len", "<u4"), ("faults", "u1", FAULT_BYTES),
])
SENSOR_FIELDS = tuple(f"{group}{suffix}" for group in ("joint_angles", "cable_forces", "motor_positions",
                                                       "table_position") for suffix in ("", "_valid", "_age"))
TRUTH_FIELDS = ("angles", "joint_rates", "tensions", "stretch", "motor_positions", "table_position")
FRAME_WORDS = ("device_pid", "overruns")
COMMAND = np.dtype([("motor_displacements", "<f8", 18), ("table_target", "<f8")])
COMMAND_WORDS = ("controller_heartbeat", "controller_pid")
CELL_SLOTS = 4                               # "latest value" cells: never torn, whoever is preempted
REQUEST_TIMEOUT = 2.0                        # s for the device to answer a request
STALLED = 0.1                                # s without a new frame: the device is stopping (or stuck)
CONNECT_TIMEOUT = 90.0                       # s for a device that is starting to listen


@dataclass(frozen=True)
class DeviceSpec:
    """How to start (and reach) a simulated robot device. Built by :func:`make_spec`."""

    preset: str
    seed: int
    address: str              # abstract Unix socket of the requests
    authkey: bytes
    frame: str                # shared memory names
    command: str
    controller_timeout: float = 0.25    # s of controller silence before the drives brake
    priority: int = 0                   # SCHED_FIFO priority of the device process (0: normal)
    cpus: tuple[int, ...] = ()          # CPUs it runs on (empty: any)
    report_path: str | None = None
    sensor_rate_hz: float = 1000.0      # frames published per second (the controller's rate is enough)
    parent_pid: int = 0                 # the service's process: the device ends when it is gone


@dataclass(frozen=True)
class DeviceTruth:
    """The plant's true state as the device publishes it (a subset of :class:`~drivers.sim.TruthFrame`)."""

    time: float
    angles: np.ndarray             # (6, 2) rad
    joint_rates: np.ndarray        # (6, 2) rad/s
    tensions: np.ndarray           # (18,) N at the motors
    stretch: np.ndarray            # (18,) m (negative: slack)
    motor_positions: np.ndarray    # (18,) m
    table_position: float          # m
    drives_on: bool


def make_spec(preset: str, seed: int, **kwargs) -> tuple[DeviceSpec, SharedRecords, SharedRecords]:
    """A spec with fresh shared memory (owned by the caller: close and unlink both at the end)."""
    frame = SharedRecords.create(FRAME, CELL_SLOTS, FRAME_WORDS)
    command = SharedRecords.create(COMMAND, CELL_SLOTS, COMMAND_WORDS)
    spec = DeviceSpec(preset=preset, seed=seed, address="\0csr-sim-" + secrets.token_hex(8),
                      authkey=secrets.token_bytes(16), frame=frame.name, command=command.name,
                      parent_pid=os.getpid(), **kwargs)
    return spec, frame, command


# =============================================================================== the device process
class _Device:
    """The device process's state: the plant, its shared memory, its one controller at a time."""

    def __init__(self, spec: DeviceSpec):
        from drivers.sim import SimDriver

        self.spec = spec
        self.sim = SimDriver.from_preset(spec.preset, seed=spec.seed)
        self.frame = SharedRecords.attach(spec.frame, FRAME, FRAME_WORDS)
        self.command = SharedRecords.attach(spec.command, COMMAND, COMMAND_WORDS)
        self.frame.set("device_pid", os.getpid())
        self._record = np.zeros((), FRAME)
        self._faults_key = None
        self._command_seen = self.command.head
        self._connection_lost = False
        self.stop_reason: str | None = None
        self.overruns = 0
        self.parent = spec.parent_pid or os.getppid()
        self.events: list[str] = []

    # ------------------------------------------------------------------ physics (main thread)
    def run(self) -> None:
        """Step the physics in real time, one sensor frame per wake-up: apply the newest command,
        advance the steps up to the next frame, publish it, sleep to its wall-clock time."""
        dt = self.sim.dt
        every = max(1, int(round(1.0 / (self.spec.sensor_rate_hz * dt))))   # physics steps per frame
        period = every * dt
        next_wake = time.monotonic()
        while self.stop_reason is None:
            if os.getppid() != self.parent:        # whatever state the plant is in
                self.stop_reason = "the service that started it is gone"
                break
            try:
                self._apply_command()
                self.sim.advance(period)
                self._watch()
                self._publish()
            except base.DriverError as exc:      # a request changed the state under this step: next one
                self.events.append(f"{time.time():.3f} step: {exc}")
                del self.events[:-50]
            next_wake += period
            delay = next_wake - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.05:                      # a stall: skip it rather than race through it
                self.overruns += 1
                self.frame.set("overruns", self.overruns)
                next_wake = time.monotonic()
        self._brake(f"device stopping: {self.stop_reason}")
        self._publish()

    def _apply_command(self) -> None:
        head = self.command.head
        if head == self._command_seen:
            return
        latest = self.command.latest()
        if latest is None:
            return
        self._command_seen = latest[0]
        if self.sim.state is not DriverState.ACTIVE:
            return
        rec = latest[1]
        try:
            self.sim.write(MotorCommand(rec["motor_displacements"].copy(), float(rec["table_target"])))
        except base.DriverError as exc:        # validated by the controller already: a race with a fault
            self.events.append(f"command refused: {exc}")

    def _watch(self) -> None:
        if self.sim.state is not DriverState.ACTIVE:
            return
        if self._connection_lost:
            self._brake("the controller's connection closed")
            return
        silent = time.monotonic() - self.command.get("controller_heartbeat")
        if silent > self.spec.controller_timeout:
            self._brake(f"no heartbeat from the controller for {silent * 1e3:.0f} ms")

    def _brake(self, why: str) -> None:
        """The drives' reaction to a lost controller: brakes on (a latched fault), as a CiA 402 drive's."""
        if self.sim.state is DriverState.ACTIVE:
            self.sim.raise_fault(Fault(CONTROLLER_LOST, f"{why}: drives off, brakes holding", "drives",
                                       self.sim.time))
            self.events.append(f"{time.time():.3f} {why}: drives off")

    def _publish(self) -> None:
        r = self._record
        state = self.sim.state
        r["state"] = STATES.index(state)
        if state in (DriverState.INACTIVE, DriverState.ACTIVE):
            f = self.sim.read()
            r["time"] = f.time
            for name in SENSOR_FIELDS:
                r[name] = getattr(f, name)
            r["drives_on"], r["faulted"] = f.drives_on, f.faulted
        t = self.sim.truth()
        for name in TRUTH_FIELDS:
            r["truth_" + name] = getattr(t, name)
        r["wall_time"] = time.time()
        faults = self.sim.faults()
        key = tuple(faults)
        if key != self._faults_key:
            data = json.dumps([asdict(x) for x in faults])[:FAULT_BYTES].encode()
            r["faults_len"] = len(data)
            r["faults"][:len(data)] = np.frombuffer(data, np.uint8)
            self._faults_key = key
        self.frame.write(r)

    # ------------------------------------------------------------------ requests (their thread)
    def serve(self, listener: Listener) -> None:
        while self.stop_reason is None:
            try:
                conn = listener.accept()
            except OSError:
                return
            self._connection_lost = False
            try:
                while True:
                    request = conn.recv()
                    conn.send(self._handle(*request))
            except (EOFError, OSError):
                pass
            finally:
                conn.close()
                self._connection_lost = True      # the watchdog brakes at once if the drives were on
                self._release()

    def _release(self) -> None:
        """The controller is gone: brake, and free the robot for the next one."""
        self._brake("the controller's connection closed")
        try:
            if self.sim.state in (DriverState.INACTIVE, DriverState.ACTIVE):
                self.sim.disconnect()
        except base.DriverError:
            pass

    def _handle(self, method: str, args: tuple, kwargs: dict):
        try:
            if method == "hello":
                return ("ok", {"motor_travel": self.sim.motor_travel, "table_travel": self.sim.table_travel,
                               "dt": self.sim.dt, "preset": self.spec.preset, "seed": self.spec.seed})
            if method == "truth":
                return ("ok", self.sim.truth())
            if method not in _REMOTE_METHODS:
                raise base.DriverError(f"the simulated device has no method {method!r}")
            value = getattr(self.sim, method)(*args, **kwargs)
            if method in ("connect", "enable"):
                self.command.set("controller_heartbeat", time.monotonic())
            # the frame that shows the change: the one after the one being published now
            return ("ok", value, self.frame.head + 2)
        except Exception as exc:  # noqa: BLE001 - every error goes back to the caller, typed
            return ("error", type(exc).__name__, str(exc))

    def report(self) -> dict:
        truth = self.sim.truth()
        return {"exit": self.stop_reason, "drives_on": bool(self.sim.plant.drives_on),
                "state": self.sim.state.value, "faults": [f.code for f in self.sim.faults()],
                "time": truth.time, "angles": truth.angles.tolist(), "table_position": truth.table_position,
                "overruns": self.overruns, "events": self.events[-20:],
                # objects a full collection walks here, and those frozen at start (not walked)
                "gc_tracked": len(gc.get_objects()), "gc_frozen": gc.get_freeze_count()}


#: The SimDriver methods a controller may call on the device (the driver interface and fault injection).
_REMOTE_METHODS = frozenset({"connect", "enable", "disable", "disconnect", "estop", "reset", "set_estop_input",
                             "set_sensor_valid", "reset_simulation"})


def run_device(spec: DeviceSpec) -> None:
    """The device process's main (``multiprocessing`` target): serve until the parent goes or a
    ``SIGTERM``, then brake, report and exit."""
    import signal

    realtime.apply_or_say("csr sim device", spec.priority, spec.cpus)
    device = _Device(spec)
    realtime.freeze_startup_objects()               # before its threads run: no 30 ms full collection later
    import traceback

    def on_term(signum, frame):
        device.stop_reason = "stopped by the service"
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)          # Ctrl-C is the service's to handle
    listener = Listener(spec.address, family="AF_UNIX", authkey=spec.authkey)
    server = threading.Thread(target=device.serve, args=(listener,), name="sim-device-requests", daemon=True)
    server.start()
    try:
        device.run()
    except BaseException:
        device.stop_reason = device.stop_reason or "an error in the physics loop"
        traceback.print_exc()
        try:
            device._brake(device.stop_reason)
        except Exception:  # noqa: BLE001
            pass
        raise
    finally:
        listener.close()
        if spec.report_path:
            try:
                with open(spec.report_path, "w") as f:
                    json.dump(device.report(), f, indent=1)
            except OSError:
                pass
        device.frame.close()
        device.command.close()


class SimDeviceProcess:
    """The service's handle on a simulated robot device: its shared memory, its process.

    ``SimDeviceProcess(preset, seed).start()`` spawns :func:`run_device` and waits for its first
    frame; :attr:`spec` is what a :class:`SimDeviceDriver` needs; :meth:`stop` brakes the drives,
    ends the process and frees the shared memory."""

    def __init__(self, preset: str, seed: int, *, priority: int = 0, cpus=(), report_path=None,
                 controller_timeout: float = 0.25, sensor_rate_hz: float = 1000.0):
        self.spec, self._frame, self._command = make_spec(
            preset, seed, priority=priority, cpus=tuple(cpus), controller_timeout=controller_timeout,
            report_path=None if report_path is None else str(report_path), sensor_rate_hz=sensor_rate_hz)
        self.process = None

    def start(self, wait: bool = True, timeout: float = 60.0) -> "SimDeviceProcess":
        """Spawn the device; with ``wait``, until its first frame (else a controller's
        ``connect`` waits for it: the two processes start side by side)."""
        import multiprocessing as mp

        self.process = mp.get_context("spawn").Process(target=run_device, args=(self.spec,), name="csr-sim-device",
                                                        daemon=True)
        self.process.start()
        if not wait:
            return self
        deadline = time.monotonic() + timeout
        while self._frame.head == 0:
            if not self.process.is_alive():
                self.stop()
                raise RuntimeError(f"the simulated robot's process exited at start (code {self.process.exitcode})")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the simulated robot did not start in {timeout:g} s")
            time.sleep(0.02)
        return self

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()

    def stop(self) -> None:
        if self.process is not None and self.process.is_alive():
            self.process.terminate()                       # SIGTERM: brakes on, report, exit
            self.process.join(10.0)
            if self.process.is_alive():
                self.process.kill()
                self.process.join(5.0)
        for shm in (self._frame, self._command):
            if shm is not None:
                shm.close()
                shm.unlink()
        self._frame = self._command = None
