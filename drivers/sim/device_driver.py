"""The controller's side of the simulated robot device (:mod:`drivers.sim.device`):
:class:`SimDeviceDriver`, the driver a control loop in another process reaches the device with.

``read``/``write`` go through the device's shared memory (the frame and command cells of its
layout, defined in :mod:`drivers.sim.device`); connect, enable, e-stop and the rest are requests
on its Unix socket.
"""

from __future__ import annotations

import json
import os
import threading
import time
from multiprocessing.connection import Client

import numpy as np

from drivers import base
from drivers.base import DriverState, DriverStateError, Fault, MotorCommand, SensorFrame, validate_command
from drivers.shm import SharedRecords
from drivers.sim.device import (COMMAND, COMMAND_WORDS, CONNECT_TIMEOUT, FRAME, FRAME_WORDS, REQUEST_TIMEOUT, STALLED,
                                STATES, DeviceSpec, DeviceTruth)


class SimDeviceDriver:
    """The driver interface (:class:`drivers.base.RobotDriver`'s public methods) to a simulated
    robot device in another process. ``read``/``write`` go through shared memory (microseconds);
    the rest are requests. It has the simulator's truth, not its lockstep."""

    capabilities = base.DriverCapabilities(truth=True, lockstep=False)

    def __init__(self, spec: DeviceSpec):
        self.spec = spec
        self._conn = None
        self._lock = threading.Lock()
        self.frame = SharedRecords.attach(spec.frame, FRAME, FRAME_WORDS)
        self.command = SharedRecords.attach(spec.command, COMMAND, COMMAND_WORDS)
        self._out = np.zeros((), COMMAND)
        self._faults_cache: tuple[bytes, list[Fault]] = (b"", [])
        self._meta: dict | None = None
        self._cached: tuple[int, np.ndarray | None] = (0, None)

    # ------------------------------------------------------------------ requests
    def _call(self, method: str, *args, **kwargs):
        with self._lock:
            if self._conn is None:
                if method != "connect":
                    raise DriverStateError(f"{method}() needs a connected driver; it is disconnected")
                self._conn = self._dial()
                self._conn.send(("hello", (), {}))
                self._meta = self._conn.recv()[1]
            try:
                self._conn.send((method, args, kwargs))
                if not self._conn.poll(REQUEST_TIMEOUT):
                    raise TimeoutError(f"no answer in {REQUEST_TIMEOUT:g} s")
                reply = self._conn.recv()
            except (EOFError, OSError) as exc:
                raise base.DriverError(f"the simulated robot does not answer ({exc!r})") from None
        if reply[0] == "ok":
            if len(reply) > 2:
                self._wait_for_frame(reply[2])
            return reply[1]
        _, kind, message = reply
        raise getattr(base, kind, base.DriverError)(message)

    def _dial(self, timeout: float = CONNECT_TIMEOUT):
        """The device's request socket; a device still starting is waited for."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return Client(self.spec.address, family="AF_UNIX", authkey=self.spec.authkey)
            except (ConnectionRefusedError, FileNotFoundError):
                if time.monotonic() > deadline:
                    raise base.DriverError(f"the simulated robot did not come up in {timeout:g} s") from None
                time.sleep(0.05)

    def _wait_for_frame(self, n: int, timeout: float = 1.0) -> None:
        """Until the device has published frame ``n`` (the first to show a change just made)."""
        deadline = time.monotonic() + timeout
        head, moved = self.frame.head, time.monotonic()
        while head < n:
            now = time.monotonic()
            if now > deadline or now - moved > STALLED:
                raise base.DriverError("the simulated robot stopped publishing frames")
            time.sleep(0.0002)
            if self.frame.head != head:
                head, moved = self.frame.head, time.monotonic()

    def connect(self, owner: str) -> None:
        self._call("connect", owner)
        self.command.set("controller_pid", os.getpid())

    def enable(self) -> None:
        self.command.set("controller_heartbeat", time.monotonic())
        self._call("enable")

    def disable(self) -> None:
        self._call("disable")

    def estop(self) -> None:
        self._call("estop")

    def reset(self) -> None:
        self._call("reset")

    def disconnect(self) -> None:
        if self._conn is not None:
            self._call("disconnect")

    def close(self) -> None:
        """Release the robot (the device stays, brakes on, for the next controller)."""
        with self._lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.send(("disable", (), {}))
                conn.recv()
                conn.send(("disconnect", (), {}))
                conn.recv()
            except (EOFError, OSError):
                pass
            conn.close()
        self.frame.close()
        self.command.close()

    def set_estop_input(self, pressed: bool) -> None:
        self._call("set_estop_input", pressed)

    def set_sensor_valid(self, group: str, index=..., valid: bool = True) -> None:
        self._call("set_sensor_valid", group, index, valid)

    # ------------------------------------------------------------------ properties
    @property
    def motor_travel(self) -> np.ndarray:
        return self._meta["motor_travel"]

    @property
    def table_travel(self) -> tuple[float, float]:
        return self._meta["table_travel"]

    @property
    def is_simulated(self) -> bool:
        return True

    def _latest(self) -> np.ndarray:
        """The newest frame record (read-only; copied from shared memory once per new frame)."""
        head = self.frame.head
        if head != self._cached[0]:
            latest = self.frame.latest()
            if latest is None:
                raise base.DriverError("the simulated robot has not published a frame yet")
            self._cached = latest
        return self._cached[1]

    @property
    def state(self) -> DriverState:
        if self._conn is None:
            return DriverState.DISCONNECTED
        return STATES[int(self._latest()["state"])]

    # ------------------------------------------------------------------ data (every tick)
    def read(self) -> SensorFrame:
        """The latest sensor frame (at most one physics step old); also the controller's heartbeat."""
        self.command.set("controller_heartbeat", time.monotonic())
        if self._conn is None:
            raise DriverStateError("read() needs a connected driver; it is disconnected")
        r = self._latest()
        if STATES[int(r["state"])] not in (DriverState.INACTIVE, DriverState.ACTIVE):
            raise DriverStateError(f"read() needs a connected driver; it is {STATES[int(r['state'])].value}")
        # the record is this process's own read-only copy: the arrays are views of it. Ages are
        # the sensors' own plus the frame's time in transit: a device that stalls reads as stale.
        lag = max(time.time() - float(r["wall_time"]), 0.0)
        return SensorFrame(
            time=float(r["time"]), joint_angles=r["joint_angles"],
            joint_angles_valid=r["joint_angles_valid"].view(bool), joint_angles_age=r["joint_angles_age"] + lag,
            cable_forces=r["cable_forces"], cable_forces_valid=r["cable_forces_valid"].view(bool),
            cable_forces_age=r["cable_forces_age"] + lag, motor_positions=r["motor_positions"],
            motor_positions_valid=r["motor_positions_valid"].view(bool),
            motor_positions_age=r["motor_positions_age"] + lag, table_position=float(r["table_position"]),
            table_position_valid=bool(r["table_position_valid"]),
            table_position_age=float(r["table_position_age"]) + lag,
            drives_on=bool(r["drives_on"]), faulted=bool(r["faulted"]))

    def write(self, cmd: MotorCommand) -> None:
        """Set the setpoints (checked here, applied at the device's next physics step)."""
        state = self.state
        if state is not DriverState.ACTIVE:
            raise DriverStateError(f"write() refused: the driver is {state.value}; enable() it first")
        validate_command(cmd, self.motor_travel, self.table_travel)
        self._out["motor_displacements"] = cmd.motor_displacements
        self._out["table_target"] = cmd.table_target
        self.command.write(self._out)

    def faults(self) -> list[Fault]:
        r = self._latest()
        data = bytes(r["faults"][:int(r["faults_len"])])
        if data != self._faults_cache[0]:
            self._faults_cache = (data, [Fault(**f) for f in json.loads(data.decode() or "[]")])
        return list(self._faults_cache[1])

    def truth(self) -> DeviceTruth:
        r = self._latest()
        return DeviceTruth(time=float(r["time"]), angles=r["truth_angles"], joint_rates=r["truth_joint_rates"],
                           tensions=r["truth_tensions"], stretch=r["truth_stretch"],
                           motor_positions=r["truth_motor_positions"],
                           table_position=float(r["truth_table_position"]), drives_on=bool(r["drives_on"]))

    def full_truth(self):
        """The whole :class:`~drivers.sim.TruthFrame`, by request (tests)."""
        return self._call("truth")

