"""The robot's CAN side emulated in this process: :class:`CanEmulator`, every configured device
(:mod:`.drive`, :mod:`.board`, canopen ``LocalNode``s: :mod:`.node`) on python-can ``virtual``
buses, backed by the simulated plant (:class:`drivers.sim.SimDriver`).

One virtual channel per configured channel (unique names, so several emulators can live in
one process); the master opens its end with :meth:`CanEmulator.master_bus` (an
:class:`~drivers.can.emulator.bus.EmulatedBus`), or the devices go on another bus
(``buses``: the device process of :mod:`drivers.can.device`).

- SYNC: every device latches the RPDO values it got (the drives' targets) and, after the
  plant has stepped, samples the plant's sensors (``SimDriver.read``: noise, delays,
  quantisation, offsets) and sends its TPDOs. In lockstep :meth:`CanEmulator.step` steps the
  plant (the :class:`~drivers.can.emulator.bus.LockstepClock` calls it); in real time a SYNC
  on the first channel steps the plant by one SYNC period, and heartbeats go out on the SYNC.
- The plant has one power switch for all drives: it is on while every drive is OPERATION
  ENABLED (and the setpoints restart from the measured positions then, as the driver
  interface asks), off otherwise (brakes hold). A plant MOTOR_STALL faults the drive of that
  cable with EMCY 0x7121 "motor blocked".

Fault injection (tests, demos): :meth:`~CanEmulator.kill` / :meth:`~CanEmulator.revive` a node
(silent, then power-cycled), :meth:`~CanEmulator.inject_garbage` frames,
:meth:`~CanEmulator.raise_emcy` / :meth:`~CanEmulator.clear_emcy`,
:meth:`~CanEmulator.refuse_enable`, :meth:`~CanEmulator.lose_sdo_requests`,
:meth:`~CanEmulator.bus_off` / :meth:`~CanEmulator.bus_recover` of a channel.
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

from drivers.base import MOTOR_STALL, PLANT_DIVERGED, DriverState, MotorCommand
from drivers.can.config import DRIVE_TYPES, CanConfig, ChannelConfig
from drivers.can.emulator.board import EmulatedBoard
from drivers.can.emulator.bus import EmulatedBus
from drivers.can.emulator.drive import EmulatedDrive
from drivers.can.emulator.node import EmulatedNode
from drivers.can.protocol import (CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, EMCY_BASE, HEARTBEAT_BASE, NMT_COB_ID,
                                  NMT_OPERATIONAL, NOTIFIER_CYCLE, SDO_RX_BASE, SDO_TX_BASE, SYNC_COB_ID, BusTap)
from drivers.sim import SimDriver
from model.params import N_CABLES

logger = logging.getLogger(__name__)

_NAMESPACE = itertools.count()

# ---------------------------------------------------------------------------------- the emulator
class CanEmulator:
    """Every device of ``config`` on in-process virtual CAN channels, backed by ``sim``.

    ``sim``: the plant (a :class:`SimDriver`; built from ``preset`` and ``seed`` if None; the
    emulator connects it and closes it at :meth:`close`). ``channel_ids`` maps the config's
    channel names to the virtual channel names; :meth:`master_bus` opens the master's end of
    one. ``buses``: the ``can.Bus`` keyword arguments of each channel instead (another
    process's bus: see :mod:`drivers.can.device`).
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
        self.master_buses: dict[str, EmulatedBus] = {}    # the master's ends, by channel name
        self._silent: set[str] = set()
        self._pending: set[str] = set()
        self._master_hb: dict[str, float] = {}
        self._time = self.sim.time
        self._set_frame(self.sim.read())
        self.devices: dict[int, EmulatedNode] = {}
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
            net.subscribe(NMT_COB_ID, lambda cid, data, ts, name=ch.name: self._on_nmt(name, data))
            net.subscribe(HEARTBEAT_BASE + cfg.bus.master_node_id,
                          lambda cid, data, ts, name=ch.name: self._on_master_heartbeat(name))
        for ncfg in cfg.nodes:
            net = self._networks[ncfg.channel]
            node = canopen.LocalNode(ncfg.id, str(cfg.eds_path(ncfg.type)))
            net.add_node(node)
            # canopen's handlers answer only while the device is alive and its bus is up.
            net.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
            net.unsubscribe(NMT_COB_ID, node.nmt.on_command)
            cls = EmulatedDrive if ncfg.type in DRIVE_TYPES else EmulatedBoard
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

    def master_bus(self, channel: ChannelConfig) -> EmulatedBus:
        """The master's end of the virtual channel of ``channel`` (a bus factory of
        :class:`~drivers.can.driver.CanDriver`); :meth:`bus_off` acts on it."""
        if self._buses is not None:
            raise ValueError("the devices are on another bus (buses=...): the master opens it itself")
        bus = EmulatedBus(self.channel_ids[channel.name])
        self.master_buses[channel.name] = bus
        return bus

    def device(self, node_id: int) -> EmulatedNode:
        try:
            return self.devices[node_id]
        except KeyError:
            raise KeyError(f"no emulated node {node_id}; nodes are {sorted(self.devices)}") from None

    @property
    def drives(self) -> list[EmulatedDrive]:
        return [d for d in self.devices.values() if isinstance(d, EmulatedDrive)]

    # ------------------------------------------------------------------ bus plumbing
    def _send(self, channel: str, cob_id: int, data: bytes) -> None:
        self._networks[channel].send_message(cob_id, data)

    def _guard(self, device: EmulatedNode, fn, *args) -> None:
        with self._lock:
            if not device.silent:
                fn(*args)

    def _sdo_request(self, device: EmulatedNode, fn, *args) -> None:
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
            if isinstance(dev, EmulatedDrive):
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
            if isinstance(dev, EmulatedDrive):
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
            if not isinstance(dev, EmulatedDrive):
                raise ValueError(f"{dev.label} is not a drive")
            dev.refuse = bool(refuse)

    def bus_off(self, channel: str) -> None:
        """The channel goes bus-off: the master's controller reports it (an error frame, SocketCAN's
        CAN_ERR_BUSOFF, and its state ``BusState.ERROR``), then the devices are silent."""
        with self._lock:
            self._send_error_frame(channel, CAN_ERR_BUSOFF)
            self._set_master_state(channel, can.BusState.ERROR)
            self._silent.add(channel)

    def bus_recover(self, channel: str) -> None:
        """The controller restarts after bus-off (CAN_ERR_RESTARTED, error active); traffic resumes."""
        with self._lock:
            self._silent.discard(channel)
            self._set_master_state(channel, can.BusState.ACTIVE)
            self._send_error_frame(channel, CAN_ERR_RESTARTED)

    def _send_error_frame(self, channel: str, error_class: int) -> None:
        self._networks[channel].bus.send(can.Message(arbitration_id=error_class, is_error_frame=True,
                                                     is_extended_id=False, dlc=8, data=bytes(8)))

    def _set_master_state(self, channel: str, state: can.BusState) -> None:
        bus = self.master_buses.get(channel)
        if bus is not None:
            bus.state = state

    def garbage_ids(self, channel: str) -> list[int]:
        """COB-IDs the console listens to on ``channel`` (TPDOs, EMCY, heartbeats) and a few unused ones."""
        ids = []
        for dev in self.devices.values():
            if dev.channel != channel:
                continue
            pdos = self.config.pdos_of(dev.cfg)
            ids += [p.cob_id_for(dev.cfg.id, True) for p in pdos.tpdo]
            ids += [EMCY_BASE + dev.cfg.id, HEARTBEAT_BASE + dev.cfg.id]
        used = {NMT_COB_ID, SYNC_COB_ID, HEARTBEAT_BASE + self.config.bus.master_node_id}
        used |= {SDO_RX_BASE + i for i in self.devices} | {SDO_TX_BASE + i for i in self.devices}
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
