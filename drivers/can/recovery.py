"""The CAN driver's faults: what the receive callbacks recorded turned into latched faults, whether
a fault's cause is still there, and the removal of causes at ``reset``.

Watched (:meth:`CanFaults._poll`, on every read, every ``faults()`` and from the monitor thread):

- ``can.bus_off``: a channel's controller reported bus-off (SocketCAN error frame) or a send
  failed; it is over when the controller says it restarted (error frame), or at ``reset`` when
  the interface's own state (python-can ``bus.state``) is no longer ``BusState.ERROR``;
- ``can.heartbeat_lost``: a node silent for ``heartbeat_timeout_s`` of the console's running
  time (:mod:`drivers.can.stalls`); ``can.nmt_state``: a node reporting other than OPERATIONAL;
- ``can.emcy``: an EMCY (decoded), until an error reset EMCY or an error register of 0;
- ``can.pdo_stale`` / ``can.pdo_malformed``: a TPDO older than ``pdo_timeout`` / of the wrong
  length or implausible (:mod:`drivers.can.sensors`), or a malformed heartbeat or EMCY;
- ``can.drive_fault``: an enabled drive that left OPERATION ENABLED.

Each is latched (drives off; the loop's supervisor makes a protective stop of it at its next
tick). ``reset`` (:meth:`CanFaults._recover`) first tries to remove the causes: a node lost,
rebooted or stopped is reset (NMT reset communication), waited for, configured and started
again; a drive in FAULT gets the 402 fault reset; an EMCY whose node's error register 0x1001
now reads 0 is over; a channel in error whose interface is no longer bus-off is back. Then
fresh data, and the faults whose cause is gone are cleared.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Callable

import can
import numpy as np

from drivers.base import SENSOR, DriverError, DriverState, Fault
from drivers.can.channels import Channels
from drivers.can.cia402 import (CW_DISABLE_VOLTAGE, CW_FAULT_RESET, FAULT_STATES, STATUS_MASK,
                                STATUS_OPERATION_ENABLED, state_from_statusword)
from drivers.can.config import CanConfig
from drivers.can.nodes import RemoteDevice
from drivers.can.protocol import NMT_NAMES, NMT_OPERATIONAL, NMT_RESET_COMM, describe_emcy
from drivers.can.sensors import ANGLE, FORCE, STATUS, SensorImage
from drivers.can.stalls import StallLedger
from drivers.can.timing import Clock
from model.params import ANGLE_NAMES

logger = logging.getLogger(__name__)

# Fault codes of the CAN driver (Fault.code).
HEARTBEAT_LOST = "can.heartbeat_lost"
NMT_STATE = "can.nmt_state"
EMCY = "can.emcy"
BUS_OFF = "can.bus_off"
PDO_STALE = "can.pdo_stale"
PDO_MALFORMED = "can.pdo_malformed"
ENABLE_REFUSED = "can.enable_refused"
DRIVE_FAULT = "can.drive_fault"


def channel_source(channel: str) -> str:
    """``Fault.source`` of a channel's faults."""
    return f"channel {channel}"


class CanFaults:
    """The fault half of :class:`~drivers.can.driver.CanDriver` (a mixin before
    :class:`~drivers.base.RobotDriver`): see the module docstring. It uses what the driver sets
    up, declared below; the driver's lock is held in every method."""

    config: CanConfig
    clock: Clock
    _lock: threading.RLock
    _state: DriverState
    _latched: dict[tuple[str, str], Fault]
    _channels: Channels
    _devices: dict[int, RemoteDevice]
    _drive_by_index: dict[int, RemoteDevice]
    _sensors: SensorImage
    _stalls: StallLedger
    _boot_cond: threading.Condition
    _enabled_wall: float                      # monotonic time the drives were enabled
    _period: float                            # SYNC period, s
    raise_fault: Callable[[Fault], None]
    _cycle: Callable[[], None]                # one bus cycle: targets, SYNC, console heartbeat
    _wait_bootups: Callable[[dict[int, int], list[int], float], list[int]]
    _configure: Callable[[RemoteDevice], None]
    _start_devices: Callable[[list[RemoteDevice]], None]

    # ------------------------------------------------------------------ watching
    def faults(self) -> list[Fault]:
        with self._lock:
            if self._state in (DriverState.INACTIVE, DriverState.ACTIVE):
                self._poll()
            return super().faults()

    def _raise(self, code: str, message: str, source: str, now: float) -> None:
        if (code, source) not in self._latched:
            logger.warning("CAN fault %s (%s): %s", code, source, message)
            self.raise_fault(Fault(code, message, source, now))

    def _poll(self) -> None:
        """Turn what the callbacks recorded into latched faults."""
        now = self.clock.now()
        bus = self.config.bus
        for name, why in self._channels.errors.items():
            if why is not None:
                self._raise(BUS_OFF, f"CAN channel {name}: {why}", channel_source(name), now)
        devices = list(self._devices.values())
        image = self._sensors
        with image.lock:
            records = [(d.hb_time, d.hb_state, d.emcy_active, d.malformed) for d in devices]
            for d in devices:
                d.malformed = None
            rx = image.rx.copy()
            status = image.counts[STATUS].copy()
            rx_wall = image.rx_wall.copy()
        stalls = self._stalls.current(now)
        ages = self._stalls.silence(rx, now, stalls)
        silences = self._stalls.silence(np.array([-math.inf if r[0] is None else r[0] for r in records]), now, stalls)
        for d, (hb_time, hb_state, emcy, malformed), silence in zip(devices, records, silences.tolist()):
            if d.expect_operational:
                self._judge_device(d, now, hb_time, hb_state, emcy, malformed, silence)
        for k in np.flatnonzero(ages > bus.pdo_timeout):
            tp = image.tpdos[int(k)]
            if tp.device.expect_operational:
                age = now - rx[tp.k]
                what = "never received" if not math.isfinite(age) else f"{age * 1e3:.1f} ms old"
                if math.isfinite(age) and age - ages[tp.k] > 0.0005:
                    what += f" ({(age - ages[tp.k]) * 1e3:.0f} ms of it this console's own stall)"
                self._raise(PDO_STALE, f"{tp.device.label}: TPDO 0x{tp.layout.cob_id:03X} is {what} (limit "
                            f"{bus.pdo_timeout * 1e3:.1f} ms)", tp.device.label, now)
        if self._state is DriverState.ACTIVE:
            fresh = rx_wall[image.source[STATUS]] > self._enabled_wall
            for i in np.flatnonzero(fresh & ((status & STATUS_MASK) != STATUS_OPERATION_ENABLED)):
                d = self._drive_by_index[int(i)]
                sw = int(status[i])
                self._raise(DRIVE_FAULT, f"{d.label} left OPERATION ENABLED: {state_from_statusword(sw)} "
                            f"(statusword 0x{sw:04X})", d.label, now)

    def _judge_device(self, d: RemoteDevice, now: float, hb_time, hb_state, emcy, malformed,
                      silence: float) -> None:
        """The faults of one started node from its records (``silence``: s the console heard nothing)."""
        bus = self.config.bus
        if silence > bus.heartbeat_timeout_s:
            silent = "never" if hb_time is None else f"{(now - hb_time) * 1e3:.0f} ms"
            if hb_time is not None and now - hb_time - silence > 0.0005:
                silent += f" ({(now - hb_time - silence) * 1e3:.0f} ms of it this console's own stall)"
            self._raise(HEARTBEAT_LOST, f"{d.label}: no heartbeat for {silent} (timeout "
                        f"{bus.heartbeat_timeout_s * 1e3:.0f} ms)", d.label, now)
        elif hb_state != NMT_OPERATIONAL and now - d.started_at > 1.5 * bus.heartbeat_period_s:
            # (a heartbeat sent just before the node saw our NMT start may still say PRE-OPERATIONAL)
            self._raise(NMT_STATE, f"{d.label} reports {NMT_NAMES.get(hb_state, hb_state)}, not OPERATIONAL "
                        f"(rebooted or stopped)", d.label, now)
        if emcy is not None:
            self._raise(EMCY, f"{d.label}: EMCY {describe_emcy(*emcy)}", d.label, now)
        if malformed is not None:
            self._raise(PDO_MALFORMED, f"{d.label}: {malformed}", d.label, now)

    def _extra_faults(self) -> list[Fault]:
        out = []
        angles, forces = self._sensors.no_reading(ANGLE), self._sensors.no_reading(FORCE)
        if angles.size:
            out.append(Fault(SENSOR, f"angle sensor(s) {[ANGLE_NAMES[k] for k in angles]} report no reading",
                             "angle boards", self.clock.now(), latched=False))
        if forces.size:
            out.append(Fault(SENSOR, f"force channel(s) {[f'C{j + 1}' for j in forces]} report no reading",
                             "force boards", self.clock.now(), latched=False))
        return out

    # ------------------------------------------------------------------ causes
    def _lost(self, d: RemoteDevice, now: float) -> bool:
        """The node is silent, rebooted or stopped (receive lock held)."""
        return (not d.configured or d.hb_time is None or d.hb_state != NMT_OPERATIONAL
                or self._stalls.silence(d.hb_time, now) > self.config.bus.heartbeat_timeout_s)

    def _fault_active(self, fault: Fault) -> bool:
        now = self.clock.now()
        bus = self.config.bus
        if fault.code == BUS_OFF:
            return any(why is not None for name, why in self._channels.errors.items()
                       if fault.source == channel_source(name))
        d = next((d for d in self._devices.values() if d.label == fault.source), None)
        if d is None:
            return False
        image = self._sensors
        with image.lock:
            if fault.code == HEARTBEAT_LOST:
                return d.hb_time is None or self._stalls.silence(d.hb_time, now) > bus.heartbeat_timeout_s \
                    or not d.configured
            if fault.code == NMT_STATE:
                return d.hb_state != NMT_OPERATIONAL or not d.configured
            if fault.code == EMCY:
                return d.emcy_active is not None
            if fault.code == PDO_MALFORMED:
                return d.malformed is not None or now - d.malformed_time < bus.pdo_timeout
            if fault.code == PDO_STALE:
                return any(self._stalls.silence(image.rx[tp.k], now) > bus.pdo_timeout for tp in d.tpdos)
            if fault.code == DRIVE_FAULT:
                return state_from_statusword(int(image.counts[STATUS][d.drive_index])) in FAULT_STATES
        return False

    # ------------------------------------------------------------------ recovery
    def reset(self) -> None:
        """Try to remove the causes (see the module docstring), then clear what is gone."""
        with self._lock:
            if self._state in (DriverState.INACTIVE, DriverState.ACTIVE) and self._latched:
                self._recover()
            super().reset()

    def _recover(self) -> None:
        now = self.clock.now()
        with self._sensors.lock:
            lost = [d for d in self._devices.values() if self._lost(d, now)]
        if lost:
            self._restart_devices(lost)
        self._reset_device_errors()
        self._recover_channels()
        self.clock.wait(min(0.05, 3 * self._period), self._cycle)      # fresh data before judging staleness

    def _restart_devices(self, lost: list[RemoteDevice]) -> None:
        """Nodes lost, rebooted or stopped: reset communication, wait for the boot-up, configure, start."""
        with self._boot_cond:
            before = {d.cfg.id: d.bootups for d in lost}
        for d in lost:
            try:
                self._channels.send(d.channel, 0x000, bytes([NMT_RESET_COMM, d.cfg.id]))
            except DriverError:
                pass
        missing = set(self._wait_bootups(before, [d.cfg.id for d in lost], self.config.bus.recover_timeout_s))
        back = [d for d in lost if d.cfg.id not in missing]
        for d in back:
            try:
                self._configure(d)
            except DriverError as exc:
                logger.warning("reset: %s", exc)
        self._start_devices([d for d in back if d.configured])

    def _reset_device_errors(self) -> None:
        """Drives in FAULT: the 402 fault reset. An EMCY whose node's error register now reads 0: over."""
        emcy_latched = {f.source for f in self._latched.values() if f.code == EMCY}
        for d in self._devices.values():
            if not d.configured:
                continue
            try:
                if d.is_drive and state_from_statusword(d.sdo_read(0x6041)) in FAULT_STATES:
                    d.sdo_write(0x6040, 0, CW_DISABLE_VOLTAGE)
                    d.sdo_write(0x6040, 0, CW_FAULT_RESET)
                if (d.emcy_active is not None or d.label in emcy_latched) and d.sdo_read(0x1001) == 0:
                    with self._sensors.lock:
                        d.emcy_active = None
            except DriverError as exc:
                logger.warning("reset: %s", exc)

    def _recover_channels(self) -> None:
        """A channel in error is back when its interface no longer reports bus-off: python-can's
        ``bus.state`` is ``BusState.ACTIVE`` or ``PASSIVE``, not ``ERROR``."""
        for name, net in self._channels.networks.items():
            if self._channels.errors[name] is not None:
                state = getattr(net.bus, "state", None)
                if state is not None and state != can.BusState.ERROR:
                    self._channels.errors[name] = None
