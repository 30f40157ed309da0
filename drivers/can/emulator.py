"""The robot's CAN devices emulated in-process: canopen ``LocalNode``s on python-can ``virtual`` buses,
backed by the simulated plant (:class:`drivers.sim.SimDriver`).

:class:`CanEmulator` builds one virtual channel per configured channel (unique names, so
several emulators can live in one process) and on it every configured device as a
``canopen.LocalNode`` with the device type's EDS: the object dictionary, the SDO server and
the EMCY producer are canopen's; NMT, heartbeats, PDOs and the CiA 402 drive state machine are
done here, because a ``LocalNode`` leaves them to the application:

- NMT: reset node / reset communication (boot-up message, back to PRE-OPERATIONAL, the
  communication objects back to their EDS values), start, stop, pre-operational. Entering
  OPERATIONAL reads the PDO mapping the master wrote by SDO.
- Heartbeats every 0x1017 ms of *simulated* time.
- SYNC: every device latches the RPDO values it got (the drives' targets) and, after the
  plant has stepped, samples the plant's sensors (``SimDriver.read``: noise, delays,
  quantisation, offsets) and sends its TPDOs. In lockstep the master's ``advance(dt)`` calls
  :meth:`step`; in real time a SYNC on the first channel steps the plant by one SYNC period.
- Drives: the CiA 402 device state machine as a table (:data:`DEVICE_TRANSITIONS`),
  statusword from the state, cyclic synchronous position (0x6060 = 8) with targets clamped to
  0x607D, the console-heartbeat consumer 0x1016. The plant has one power switch for all
  drives: it is on while every drive is OPERATION ENABLED (and the setpoints restart from the
  measured positions then, as the driver interface asks), off otherwise (brakes hold). A plant
  MOTOR_STALL faults the drive of that cable with EMCY 0x7121 "motor blocked".
- Boards: ``0x6401:k`` is channel k in counts (``config.Units``); a channel without a valid
  reading sends -32768.

Fault injection (tests, demos): :meth:`kill` / :meth:`revive` a node (silent, then power-cycled),
:meth:`inject_garbage` frames, :meth:`raise_emcy` / :meth:`clear_emcy`, :meth:`refuse_enable`,
:meth:`bus_off` / :meth:`bus_recover` of a channel.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import threading
import time

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError

from drivers.base import MOTOR_STALL, PLANT_DIVERGED, DriverState, MotorCommand
from drivers.can.cia402 import DEVICE_TRANSITIONS, STATE_BITS, command_from_controlword
from drivers.can.config import DRIVE_TYPES, CanConfig, NodeConfig
from drivers.can.pdo_layout import PdoLayout
from drivers.can.protocol import (CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, NMT_OPERATIONAL, NMT_STOPPED, NMT_PRE_OPERATIONAL,
                                  NO_READING, NOTIFIER_CYCLE, OD_ANALOGUE_INPUT, OD_CONTROLWORD,
                                  OD_POSITION_ACTUAL, OD_STATUSWORD, OD_TARGET_POSITION, SYNC_COB_ID, BusTap)
from drivers.sim import SimDriver
from model.params import ANGLE_NAMES, N_CABLES

logger = logging.getLogger(__name__)

_NAMESPACE = itertools.count()

# ---------------------------------------------------------------------------------- devices
class _Device:
    """One emulated node: its LocalNode, NMT state, heartbeat and PDOs."""

    def __init__(self, emu: "CanEmulator", cfg: NodeConfig, node: canopen.LocalNode, channel: str):
        self.emu = emu
        self.cfg = cfg
        self.node = node
        self.channel = channel
        self.network: canopen.Network = emu._networks[channel]
        self.alive = True
        self.nmt = NMT_PRE_OPERATIONAL
        self.hb_period = 0.0
        self.next_hb = math.inf
        self.tpdos: list[tuple[PdoLayout, list]] = []
        self.rpdos: list[tuple[PdoLayout, object]] = []
        self._subscribed: list[tuple[int, object]] = []
        self.error_register = 0
        self.errors: list[int] = []
        self.sdo_losses = 0                    # SDO requests still to be lost on the bus
        od = node.object_dictionary
        self._hb_default = int(od[0x1017].default or 0) / 1000.0
        node.nmt.start_heartbeat = lambda ms: self.set_heartbeat(ms / 1000.0)   # simulated time, not a thread
        node.nmt.stop_heartbeat = lambda: self.set_heartbeat(0.0)
        node.add_read_callback(self.on_read)
        node.add_write_callback(self.on_write)
        self.set_heartbeat(self._hb_default)

    @property
    def silent(self) -> bool:
        return not self.alive or self.channel in self.emu._silent

    @property
    def label(self) -> str:
        return f"node {self.cfg.id} ({self.cfg.label})"

    # -- heartbeat
    def set_heartbeat(self, period: float) -> None:
        self.hb_period = float(period)
        self.next_hb = self.emu.time + self.hb_period if period > 0 else math.inf

    def heartbeat_due(self, now: float) -> None:
        if self.silent or self.hb_period <= 0 or now + 1e-9 < self.next_hb:
            return
        self.emu._send(self.channel, 0x700 + self.cfg.id, bytes([self.nmt]))
        self.next_hb = max(self.next_hb + self.hb_period, now + 0.5 * self.hb_period)

    # -- NMT
    def nmt_command(self, command: int) -> None:
        if command == 0x01:
            self.enter(NMT_OPERATIONAL)
        elif command == 0x02:
            self.enter(NMT_STOPPED)
        elif command == 0x80:
            self.enter(NMT_PRE_OPERATIONAL)
        elif command == 0x81:
            self.reset_node()
        elif command == 0x82:
            self.reset_communication()

    def enter(self, state: int) -> None:
        if state == NMT_OPERATIONAL and self.nmt != NMT_OPERATIONAL:
            self._read_pdo_mapping()
        elif state != NMT_OPERATIONAL:
            self._drop_pdos()
        self.nmt = state
        self.node.nmt._state = state

    def reset_communication(self) -> None:
        """Communication objects back to the EDS values, boot-up message, PRE-OPERATIONAL."""
        self._drop_pdos()
        for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
            del self.node.data_store[index]
        self.set_heartbeat(self._hb_default)
        self.nmt = NMT_PRE_OPERATIONAL
        self.node.nmt._state = NMT_PRE_OPERATIONAL
        if not self.silent:
            self.emu._send(self.channel, 0x700 + self.cfg.id, b"\x00")

    def reset_node(self) -> None:
        self.node.data_store.clear()
        self.error_register = 0
        self.errors.clear()
        self.reset_application()
        self.reset_communication()

    def reset_application(self) -> None:
        """Device-specific power-on state."""

    # -- PDOs
    def _read_pdo_mapping(self) -> None:
        self._drop_pdos()
        node = self.node
        node.tpdo.read()
        node.rpdo.read()
        for pdo_map in list(node.tpdo.map.values()) + list(node.rpdo.map.values()):
            if pdo_map.enabled:
                self.network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)   # canopen's buffer: not used
        for pdo_map in node.tpdo.map.values():
            if pdo_map.enabled and pdo_map.map:
                layout = PdoLayout.from_pdo_map(pdo_map)
                self.tpdos.append((layout, [self.source(e) for e in layout.entries]))
        for pdo_map in node.rpdo.map.values():
            if pdo_map.enabled and pdo_map.map:
                layout = PdoLayout.from_pdo_map(pdo_map)
                handler = (lambda cid, data, ts, lay=layout: self.emu._guard(self, self.on_rpdo, lay, data))
                self.network.subscribe(layout.cob_id, handler)
                self._subscribed.append((layout.cob_id, handler))
                self.rpdos.append((layout, handler))

    def _drop_pdos(self) -> None:
        for cob_id, handler in self._subscribed:
            try:
                self.network.unsubscribe(cob_id, handler)
            except (KeyError, ValueError):
                pass
        self._subscribed.clear()
        self.tpdos.clear()
        self.rpdos.clear()

    def source(self, entry: tuple[int, int]):
        """What fills a TPDO entry: a callable of the latest sensor frame, returning counts."""
        if entry == (0x1001, 0):
            return lambda frame: self.error_register
        raise ValueError(f"{self.label}: cannot send 0x{entry[0]:04X}:{entry[1]} in a TPDO")

    def on_sync(self) -> None:
        """Latch what the RPDOs brought (synchronous RPDOs take effect at the SYNC)."""

    def on_rpdo(self, layout: PdoLayout, data) -> None:
        if len(data) != layout.size:
            self.emcy(0x8210, 0x10)                          # PDO not processed: length error
            return

    def publish(self, frame) -> None:
        if self.silent or self.nmt != NMT_OPERATIONAL:
            return
        for layout, sources in self.tpdos:
            values = [src(frame) for src in sources]
            self.emu._send(self.channel, layout.cob_id, layout.pack(values))

    # -- SDO hooks
    def on_read(self, index, subindex, od):
        if index == 0x1001:
            return self.error_register
        if index == 0x1003:
            return len(self.errors) if subindex == 0 else (self.errors[-subindex] if subindex <= len(self.errors)
                                                           else 0)
        return None

    def on_write(self, index, subindex, od, data):
        if index == 0x1003 and subindex == 0:
            self.errors.clear()

    # -- errors
    def emcy(self, code: int, register: int = 0x01, data: bytes = b"") -> None:
        self.error_register |= register
        self.errors.append(code)
        del self.errors[:-4]
        if not self.silent:
            self.node.emcy.send(code, self.error_register, data)

    def clear_errors(self) -> None:
        had = self.error_register != 0
        self.error_register = 0
        if had and not self.silent:
            self.node.emcy.reset()


class _Drive(_Device):
    """A CiA 402 position drive: a cable drive (``cable`` set) or the table drive."""

    def __init__(self, emu, cfg, node, channel):
        self.cable = cfg.cable - 1 if cfg.cable is not None else None
        self.reset_application()
        super().__init__(emu, cfg, node, channel)

    def reset_application(self) -> None:
        self.state = "SWITCH ON DISABLED"
        self.controlword = 0
        self.mode = 0
        self.target = None                 # counts, latched at SYNC
        self.pending = None                # counts, from the last RPDO
        self.limits = (-(2**31), 2**31 - 1)
        self.refuse = False
        self.error_code = 0
        self.consumer = (0, 0.0)           # (master node id, timeout s)

    # counts of the latest frame
    def actual(self, frame) -> int:
        if frame is self.emu._frame:
            return int(self.emu._counts[N_CABLES if self.cable is None else self.cable])
        u = self.emu.units
        if self.cable is None:
            x = frame.table_position
            return u.table_counts_from_metres(x) if math.isfinite(x) else 0
        x = frame.motor_positions[self.cable]
        return int(u.drive_counts_from_metres(x, self.cable)) if math.isfinite(x) else 0

    @property
    def statusword(self) -> int:
        sw = STATE_BITS[self.state] | 0x0200                          # bit 9: remote
        if self.state in ("SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE"):
            sw |= 0x0010                                              # bit 4: voltage enabled
        if self.state == "OPERATION ENABLED" and self.mode == 8:
            sw |= 0x1000                                              # bit 12: follows the command value
        return sw

    def source(self, entry):
        if entry == OD_STATUSWORD:
            return lambda frame: self.statusword
        if entry == OD_POSITION_ACTUAL:
            return self.actual
        if entry == (0x6061, 0):
            return lambda frame: self.mode
        if entry == (0x603F, 0):
            return lambda frame: self.error_code
        if entry in ((0x606C, 0), (0x6077, 0)):
            return lambda frame: 0
        return super().source(entry)

    def on_read(self, index, subindex, od):
        if index == 0x6041:
            return self.statusword
        if index == 0x6064:
            return self.actual(self.emu._frame)
        if index == 0x6061:
            return self.mode
        if index == 0x603F:
            return self.error_code
        if index == 0x607A:
            return self.target if self.target is not None else self.actual(self.emu._frame)
        return super().on_read(index, subindex, od)

    def on_write(self, index, subindex, od, data):
        value = od.decode_raw(data)
        if index == 0x6040:
            self.set_controlword(value)
        elif index == 0x6060:
            if value not in (0, 1, 8):
                raise SdoAbortedError(0x06090030)                     # value range exceeded
            self.mode = value
        elif index == 0x607A:
            self.target = self._clamp(value)
        elif index == 0x607D:
            lo, hi = self.limits
            self.limits = (value, hi) if subindex == 1 else (lo, value)
        elif index == 0x1016 and subindex == 1:
            self.consumer = ((value >> 16) & 0x7F, (value & 0xFFFF) / 1000.0)
        super().on_write(index, subindex, od, data)

    def _clamp(self, counts: int) -> int:
        lo, hi = self.limits
        return int(min(max(counts, lo), hi))

    def set_controlword(self, controlword: int) -> None:
        command = command_from_controlword(controlword, self.controlword)
        self.controlword = controlword
        if command is None:
            return
        nxt = DEVICE_TRANSITIONS.get((self.state, command))
        if nxt is None:
            return
        if nxt == "OPERATION ENABLED" and self.refuse:
            return                                                    # e.g. no power-stage voltage
        if nxt == "OPERATION ENABLED":
            self.target = self.actual(self.emu._frame)                # restart from where it is
            self.pending = None
        if command == "fault reset":
            self.error_code = 0
            self.clear_errors()
            self.emu._clear_plant_faults()
        self.state = nxt
        self.emu._update_power()

    def fault(self, code: int, register: int = 0x01) -> None:
        if self.state == "FAULT":
            return
        self.state = "FAULT"
        self.error_code = code
        self.emcy(code, register)
        self.emu._update_power()

    def on_sync(self) -> None:
        if self.pending is not None:
            self.target = self.pending
            self.pending = None

    def on_rpdo(self, layout, data) -> None:
        if len(data) != layout.size:
            super().on_rpdo(layout, data)
            return
        values = layout.unpack(data)
        for entry, value in zip(layout.entries, values):
            if entry == OD_TARGET_POSITION:
                if self.state == "OPERATION ENABLED" and self.mode == 8:
                    if 1 <= layout.trans_type <= 240:
                        self.pending = self._clamp(value)
                    else:
                        self.target = self._clamp(value)
            elif entry == OD_CONTROLWORD:
                self.set_controlword(value)

    def check_consumer(self, now: float) -> None:
        master, timeout = self.consumer
        last = self.emu._master_hb.get(self.channel)
        if timeout > 0 and last is not None and now - last > timeout and self.state != "FAULT":
            self.fault(0x8130, 0x11)                                  # heartbeat error: communication


class _Board(_Device):
    """A sensor board: channel k is 0x6401:k, counts of the measured quantity."""

    def __init__(self, emu, cfg, node, channel):
        super().__init__(emu, cfg, node, channel)
        u = emu.units
        if cfg.type == "force_board":
            idx = np.array([c - 1 for c in cfg.cables])
            self.counts = lambda frame: _with_no_reading(
                u.force_counts_from_newtons(np.nan_to_num(frame.cable_forces[idx]), idx), frame.cable_forces[idx])
        else:
            idx = np.array([ANGLE_NAMES.index(a) for a in cfg.angles])
            self.counts = lambda frame: _with_no_reading(
                u.angle_counts_from_radians(np.nan_to_num(frame.joint_angles.reshape(-1)[idx]), idx),
                frame.joint_angles.reshape(-1)[idx])
        self._cache = (None, None)

    def _counts(self, frame):
        if self._cache[0] is not frame:
            self._cache = (frame, self.counts(frame))
        return self._cache[1]

    def source(self, entry):
        index, sub = entry
        if index == OD_ANALOGUE_INPUT and 1 <= sub <= self.cfg.channel_count:
            return lambda frame, k=sub - 1: int(self._counts(frame)[k])
        return super().source(entry)

    def on_read(self, index, subindex, od):
        if index == OD_ANALOGUE_INPUT and 1 <= subindex <= self.cfg.channel_count:
            return int(self._counts(self.emu._frame)[subindex - 1])
        return super().on_read(index, subindex, od)


def _with_no_reading(counts: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(values), counts, NO_READING)


# ---------------------------------------------------------------------------------- the emulator
class CanEmulator:
    """Every device of ``config`` on in-process virtual CAN channels, backed by ``sim``.

    ``sim``: the plant (a :class:`SimDriver`; built from ``preset`` and ``seed`` if None; the
    emulator connects it and closes it at :meth:`close`). ``channel_ids`` maps the config's
    channel names to the virtual channel names the master must open. ``buses``: the
    ``can.Bus`` keyword arguments of each channel instead (another process's bus: see
    :mod:`drivers.can.device`).
    """

    def __init__(self, config: CanConfig, sim: SimDriver | None = None, *, preset: str = "prototype",
                 seed: int = 0, realtime: bool = False, buses: dict[str, dict] | None = None):
        self.config = config
        self.units = config.units_table
        self.sim = sim if sim is not None else SimDriver.from_preset(preset, seed=seed)
        if self.sim.state is DriverState.DISCONNECTED:
            self.sim.connect("can-emulator")
        self.realtime = bool(realtime)
        self._buses = buses
        self.last_sync_wall = time.monotonic()      # when the primary channel's last SYNC came (s)
        self._lock = threading.RLock()
        ns = f"csr-can-emu-{os.getpid()}-{next(_NAMESPACE)}"
        self.channel_ids = {c.name: f"{ns}:{c.name}" for c in config.channels}
        self.primary = config.channels[0].name
        self._networks: dict[str, canopen.Network] = {}
        self._taps: dict[str, BusTap] = {}
        self._silent: set[str] = set()
        self._pending: set[str] = set()
        self._master_hb: dict[str, float] = {}
        self._time = self.sim.time
        self._set_frame(self.sim.read())
        self.devices: dict[int, _Device] = {}
        self._closed = False
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        cfg = self.config
        for ch in cfg.channels:
            if self._buses is not None:
                bus = can.Bus(**self._buses[ch.name])
            else:
                bus = can.Bus(interface="virtual", channel=self.channel_ids[ch.name], receive_own_messages=False)
            net = canopen.Network(bus)
            net.NOTIFIER_CYCLE = NOTIFIER_CYCLE
            tap = BusTap(bus, ch.name)
            net.listeners.append(tap)
            net.connect()
            self._networks[ch.name] = net
            self._taps[ch.name] = tap
            net.subscribe(SYNC_COB_ID, lambda cid, data, ts, name=ch.name: self._on_sync(name))
            net.subscribe(0x000, lambda cid, data, ts, name=ch.name: self._on_nmt(name, data))
            net.subscribe(0x700 + cfg.bus.master_node_id,
                          lambda cid, data, ts, name=ch.name: self._on_master_heartbeat(name))
        for ncfg in cfg.nodes:
            net = self._networks[ncfg.channel]
            node = canopen.LocalNode(ncfg.id, str(cfg.eds_path(ncfg.type)))
            net.add_node(node)
            # canopen's handlers answer only while the device is alive and its bus is up.
            net.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
            net.unsubscribe(0x000, node.nmt.on_command)
            cls = _Drive if ncfg.type in DRIVE_TYPES else _Board
            dev = cls(self, ncfg, node, ncfg.channel)
            net.subscribe(node.sdo.rx_cobid,
                          lambda cid, data, ts, d=dev, n=node: self._sdo_request(d, n.sdo.on_request, cid, data, ts))
            self.devices[ncfg.id] = dev

    # ------------------------------------------------------------------ properties
    @property
    def time(self) -> float:
        """Simulated time of the plant, s."""
        return self._time

    def truth(self):
        with self._lock:
            return self.sim.truth()

    def set_realtime(self, realtime: bool) -> None:
        with self._lock:
            self.realtime = bool(realtime)

    def device(self, node_id: int) -> _Device:
        try:
            return self.devices[node_id]
        except KeyError:
            raise KeyError(f"no emulated node {node_id}; nodes are {sorted(self.devices)}") from None

    @property
    def drives(self) -> list[_Drive]:
        return [d for d in self.devices.values() if isinstance(d, _Drive)]

    # ------------------------------------------------------------------ bus plumbing
    def _send(self, channel: str, cob_id: int, data: bytes) -> None:
        self._networks[channel].send_message(cob_id, data)

    def _guard(self, device: _Device, fn, *args) -> None:
        with self._lock:
            if not device.silent:
                fn(*args)

    def _sdo_request(self, device: _Device, fn, *args) -> None:
        with self._lock:
            if device.sdo_losses > 0:
                device.sdo_losses -= 1          # lost on the bus: no answer
                return
            self._guard(device, fn, *args)

    def sent(self, channel: str) -> int:
        """Frames the emulated devices have sent on ``channel``."""
        return self._taps[channel].tx

    def wait_received(self, channel: str, count: int, timeout: float) -> bool:
        """Block until the devices on ``channel`` have received and handled ``count`` frames."""
        return self._taps[channel].wait_rx(count, timeout)

    # ------------------------------------------------------------------ protocol handlers
    def _on_nmt(self, channel: str, data) -> None:
        if len(data) != 2:
            return
        command, node_id = data[0], data[1]
        with self._lock:
            for dev in list(self.devices.values()):
                if dev.channel == channel and (node_id == 0 or node_id == dev.cfg.id) and not dev.silent:
                    dev.nmt_command(command)

    def _on_master_heartbeat(self, channel: str) -> None:
        with self._lock:
            self._master_hb[channel] = self._time

    def _on_sync(self, channel: str) -> None:
        with self._lock:
            if self._closed or channel in self._silent:
                return
            for dev in self.devices.values():
                if dev.channel == channel and dev.nmt == NMT_OPERATIONAL and not dev.silent:
                    dev.on_sync()
            if not self.realtime:
                self._pending.add(channel)
                return
            if channel == self.primary:
                self.last_sync_wall = time.monotonic()
                self._physics(self.config.bus.sync_period)
            self._publish(channel)
            self._heartbeats(channel)      # per channel: in order with the NMT commands on that bus

    # ------------------------------------------------------------------ time
    def step(self, dt: float) -> None:
        """Lockstep: step the plant ``dt`` s with the latched targets, then every device that got
        a SYNC sends its TPDOs (sampled now) and heartbeats fall due."""
        with self._lock:
            self._physics(dt)
            for channel in sorted(self._pending):
                self._publish(channel)
            self._pending.clear()
            for channel in self._networks:
                self._heartbeats(channel)

    def idle_step(self, now: float, after: float) -> bool:
        """Real time without a master: when no SYNC came for ``after`` s (monotonic ``now``), step
        the plant to now and send the heartbeats that fell due, as powered devices do whether or
        not anyone talks to them; their heartbeat consumers see the master's silence. True if it stepped."""
        with self._lock:
            if self._closed or now - self.last_sync_wall < after:
                return False
            dt = now - self.last_sync_wall
            self.last_sync_wall = now
            self._physics(dt)
            for channel in self._networks:
                if channel not in self._silent:
                    self._heartbeats(channel)
            return True

    def _physics(self, dt: float) -> None:
        sim = self.sim
        if sim.state is DriverState.ACTIVE:
            sim.write(self._command())
        if dt > 0:
            sim.advance(dt)
        self._time = sim.time
        self._plant_faults()
        for dev in self.drives:
            dev.check_consumer(self._time)
        self._set_frame(sim.read())

    def _heartbeats(self, channel: str) -> None:
        for dev in self.devices.values():
            if dev.channel == channel:
                dev.heartbeat_due(self._time)

    def _set_frame(self, frame) -> None:
        """The latest sensor frame, and the drives' encoder counts of it (last: the table)."""
        u = self.units
        counts = np.zeros(N_CABLES + 1, dtype=np.int64)
        ok = np.isfinite(frame.motor_positions)
        counts[:N_CABLES] = np.where(ok, u.drive_counts_from_metres(np.nan_to_num(frame.motor_positions)), 0)
        if math.isfinite(frame.table_position):
            counts[N_CABLES] = u.table_counts_from_metres(frame.table_position)
        self._counts = counts
        self._frame = frame

    def _command(self) -> MotorCommand:
        u = self.units
        cables = np.array(self.sim.plant.motor_setpoints, dtype=float)
        table = self.sim.plant.table_target
        lo, hi = self.sim.motor_travel[:, 0], self.sim.motor_travel[:, 1]
        for dev in self.drives:
            if dev.target is None:
                continue
            if dev.cable is None:
                t_lo, t_hi = self.sim.table_travel
                table = min(max(u.metres_from_table_counts(dev.target), t_lo), t_hi)
            else:
                j = dev.cable
                cables[j] = min(max(float(u.metres_from_drive_counts(dev.target, j)), lo[j]), hi[j])
        return MotorCommand(cables, table)

    def _publish(self, channel: str) -> None:
        frame = self._frame
        for dev in self.devices.values():
            if dev.channel == channel:
                dev.publish(frame)

    # ------------------------------------------------------------------ the plant's power
    def _update_power(self) -> None:
        drives = self.drives
        on = bool(drives) and all(d.state == "OPERATION ENABLED" for d in drives)
        sim = self.sim
        if on and sim.state is DriverState.INACTIVE:
            try:
                sim.enable()                        # setpoints restart from the measured positions
            except Exception as exc:  # noqa: BLE001 - a latched plant fault: the drives fault
                logger.info("emulated drives cannot power the plant: %s", exc)
                for d in drives:
                    d.fault(0x5000)
                return
            for d in drives:
                d.target = d.actual(self._frame)
        elif not on and sim.state is DriverState.ACTIVE:
            sim.disable()

    def _plant_faults(self) -> None:
        for fault in self.sim.faults():
            if fault.code == MOTOR_STALL and fault.source.startswith("motor C"):
                j = int(fault.source[len("motor C"):]) - 1
                for d in self.drives:
                    if d.cable == j:
                        d.fault(0x7121, 0x03)                         # motor blocked: current
            elif fault.code == PLANT_DIVERGED:
                for d in self.drives:
                    d.fault(0x6100)

    def _clear_plant_faults(self) -> None:
        try:
            self.sim.reset()
        except Exception:  # noqa: BLE001 - the cause is still there; the drive will fault again
            pass

    # ------------------------------------------------------------------ fault injection
    def kill(self, node_id: int) -> None:
        """The node falls silent: no heartbeat, no PDOs, no SDO answers (a drive loses power)."""
        with self._lock:
            dev = self.device(node_id)
            dev.alive = False
            if isinstance(dev, _Drive):
                dev.state = "NOT READY TO SWITCH ON"
                self._update_power()

    def revive(self, node_id: int) -> None:
        """The node powers up again: reset node, boot-up message, PRE-OPERATIONAL, EDS defaults."""
        with self._lock:
            dev = self.device(node_id)
            dev.alive = True
            dev.reset_node()
            self._update_power()

    def raise_emcy(self, node_id: int, code: int = 0x1000, register: int = 0x01, data: bytes = b"") -> None:
        """The node reports an error: EMCY ``code``; a drive goes to FAULT. Cleared by a fault
        reset (drives) or :meth:`clear_emcy`."""
        with self._lock:
            dev = self.device(node_id)
            if isinstance(dev, _Drive):
                dev.fault(code, register)
            else:
                dev.emcy(code, register, data)

    def clear_emcy(self, node_id: int) -> None:
        """The error of a node is gone: error register 0 and an EMCY 'error reset'."""
        with self._lock:
            self.device(node_id).clear_errors()

    def lose_sdo_requests(self, node_id: int, count: int) -> None:
        """The next ``count`` SDO requests to the node are lost (a noisy bus): no answer to them."""
        with self._lock:
            self.device(node_id).sdo_losses = int(count)

    def refuse_enable(self, node_id: int, refuse: bool = True) -> None:
        """A drive that will not enter OPERATION ENABLED (e.g. its power stage has no voltage)."""
        with self._lock:
            dev = self.device(node_id)
            if not isinstance(dev, _Drive):
                raise ValueError(f"{dev.label} is not a drive")
            dev.refuse = bool(refuse)

    def bus_off(self, channel: str) -> None:
        """The channel goes bus-off: an error frame (SocketCAN's CAN_ERR_BUSOFF), then silence."""
        with self._lock:
            self._networks[channel].bus.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True,
                                                         is_extended_id=False, dlc=8, data=bytes(8)))
            self._silent.add(channel)

    def bus_recover(self, channel: str) -> None:
        """The controller restarts after bus-off (CAN_ERR_RESTARTED); traffic resumes."""
        with self._lock:
            self._silent.discard(channel)
            self._networks[channel].bus.send(can.Message(arbitration_id=CAN_ERR_RESTARTED, is_error_frame=True,
                                                         is_extended_id=False, dlc=8, data=bytes(8)))

    def garbage_ids(self, channel: str) -> list[int]:
        """COB-IDs the console listens to on ``channel`` (TPDOs, EMCY, heartbeats) and a few unused ones."""
        ids = []
        for dev in self.devices.values():
            if dev.channel != channel:
                continue
            pdos = self.config.pdos_of(dev.cfg)
            ids += [p.cob_id_for(dev.cfg.id, True) for p in pdos.tpdo]
            ids += [0x80 + dev.cfg.id, 0x700 + dev.cfg.id]
        used = {0x000, SYNC_COB_ID, 0x700 + self.config.bus.master_node_id}
        used |= {0x600 + i for i in self.devices} | {0x580 + i for i in self.devices}
        used |= {p.cob_id_for(d.cfg.id, False) for d in self.devices.values() for p in self.config.pdos_of(d.cfg).rpdo}
        spare = [i for i in range(0x0F0, 0x100) if i not in used]
        return sorted(set(ids)) + spare[:4]

    def inject_garbage(self, count: int, *, channel: str | None = None, seed: int = 0) -> list[tuple[int, bytes]]:
        """Send ``count`` frames of random length and content on COB-IDs the console listens to
        (and a few unused ones): a babbling node. Returns what was sent."""
        rng = np.random.default_rng(seed)
        channels = [channel] if channel is not None else list(self._networks)
        sent = []
        with self._lock:
            for _ in range(int(count)):
                ch = channels[int(rng.integers(len(channels)))]
                ids = self.garbage_ids(ch)
                cob = int(ids[int(rng.integers(len(ids)))])
                data = bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8).tolist())
                self._send(ch, cob, data)
                sent.append((cob, data))
        return sent

    # ------------------------------------------------------------------ close
    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for name, net in self._networks.items():
            try:
                net.disconnect()
            except Exception as exc:  # noqa: BLE001
                logger.warning("closing emulated channel %s: %s", name, exc)
        for tap in self._taps.values():
            tap.stop()
        self.sim.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
