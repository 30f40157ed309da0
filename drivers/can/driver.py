"""The robot over CAN: :class:`CanDriver`, the :class:`drivers.base.RobotDriver` of the hardware.

It is the CANopen master of the base box (python-can for the buses, ``canopen`` for the
devices), one ``canopen.Network`` per configured channel:

- ``connect``: NMT *reset communication* on every channel, wait for every node's boot-up,
  check each node's identity against its EDS, configure it by SDO (heartbeat 0x1017, cycle
  period 0x1006, the PDO mappings of the config, for the drives cyclic synchronous position
  mode 0x6060 = 8, the interpolation period 0x60C2, software limits 0x607D and the
  console-heartbeat consumer 0x1016), NMT *start*, then one SYNC exchange so the first
  ``read`` is complete (and the force tare, if configured).
- ``enable``: each CiA 402 drive from wherever it is (a fault is reset first) through READY
  TO SWITCH ON and SWITCHED ON to OPERATION ENABLED, its target set to its actual position
  first, so nothing jumps. A drive that does not get there in time is ``can.enable_refused``.
  The walk uses canopen's 402 tables (``State402``) with the controlword written and the
  statusword read by SDO, all drives a step at a time; ``BaseNode402.state`` is not used
  because it waits for the statusword's cyclic TPDO (which needs a running SYNC, absent in
  lockstep) and walks one drive after the other.
- the cycle: each drive's latest target in its RPDO, then the SYNC, which makes every drive
  take it and every device sample and send its TPDOs, which this driver decodes into SI units
  (``config.Units``) with a receive time each. ``disable`` sends *shutdown* by the drives'
  event-driven controlword RPDO: it acts at once, without waiting for a SYNC.
- watching: heartbeats (a node silent for ``heartbeat_timeout_s``, or reporting a state other
  than OPERATIONAL), EMCYs (decoded), bus errors (error frames, failed sends, the interface's
  bus state), TPDOs that are stale, have the wrong length or implausible values, and drives
  that leave OPERATION ENABLED. Each is a latched fault (``can.*`` codes): drives off, and
  the loop's supervisor makes a protective stop of it at its next tick. ``reset`` tries to
  remove the causes (reboot and reconfigure a node that came back, fault-reset drives, read
  the error registers) and clears the faults whose cause is gone.
- the console's own stalls: a silence is judged against the time this console was able to
  hear, as a CANopen master's heartbeat consumer checks reception against its own timer. The
  monitor thread sees its own stall (it ran later than due by more than one of its periods: a
  full garbage collection holding the GIL, the process not scheduled); from its last run until
  the first SYNC after the stall (at most ``STALL_RESUME_PERIODS`` SYNC periods more) is not
  counted in any node's heartbeat silence or TPDO age, so nodes are not blamed for what the
  console's stall caused: no SYNC asked for TPDOs, the frames that came were not taken in, and
  the emulated devices, which live in this process, were stalled with it. A poller that finds
  the monitor overdue counts the time since it last ran the same way. A node that really
  falls silent is still lost after ``heartbeat_timeout_s`` of the console's running time (on
  the real robot the drives' consumer of the console's heartbeat, 0x1016, also faults them if
  the stall outlasts it). The sensor ages ``read`` reports are counted the same way (the
  latest TPDO is as fresh as any the console could have had), so the control loop, stalled
  with the process, does not find its sensors stale for it either; and the waits for devices
  (an SDO answer, :func:`stall_tolerant_sdo`; the first TPDOs; a drive's 402 step) are
  timed in the console's running time, so a stall during start-up is no device that does not
  answer.

Time runs two ways, as with the simulator:

- real time: a cycle thread sends, every SYNC period, the latest targets (``write`` only
  stores them), the SYNC of every channel and the console heartbeat; ``SensorFrame.time`` is
  the monotonic clock since ``connect``; a monitor thread checks the bus even when nobody
  reads. (``bus.sync_producer = "periodic"`` uses python-can periodic tasks instead, which
  SocketCAN runs in the kernel; targets then go out as they are written.)
- lockstep (emulated bus only): ``advance(dt)`` sends one SYNC per channel, lets the
  emulated devices step the simulated plant by ``dt`` and answer, and returns when every
  answer is decoded; time is the plant's simulated time, so a run is deterministic and
  faster than real time.

Callbacks run in the networks' receive threads; they only record (under a small lock of
their own) and never take the driver's lock, which the control thread may hold while it
waits for the bus.
"""

from __future__ import annotations

import logging
import math
import queue
import struct
import threading
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import can
import canopen
import numpy as np
from canopen.emcy import EMCY_STRUCT
from canopen.profiles.p402 import State402
from canopen.sdo.constants import (ABORT_TIMED_OUT, REQUEST_DOWNLOAD, REQUEST_UPLOAD, RESPONSE_ABORTED,
                                   RESPONSE_DOWNLOAD, RESPONSE_UPLOAD)

from drivers.base import SENSOR, DriverError, DriverState, DriverStateError, Fault, MotorCommand, RobotDriver, \
    SensorFrame
from drivers.can.cia402 import CW_DISABLE_VOLTAGE, CW_FAULT_RESET, CW_SHUTDOWN, interpolation_period, \
    state_from_statusword
from drivers.can.config import DRIVE_TYPES, CanConfig, NodeConfig
from drivers.can.pdo_layout import PdoLayout
from drivers.can.protocol import (CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, NMT_BOOTUP, NMT_NAMES, NMT_OPERATIONAL,
                                  NMT_PRE_OP, NMT_PRE_OPERATIONAL, NMT_RESET_COMM, NMT_START, NO_READING,
                                  NOTIFIER_CYCLE, OD_ANALOGUE_INPUT, OD_CONTROLWORD, OD_POSITION_ACTUAL,
                                  OD_STATUSWORD, OD_TARGET_POSITION, SYNC_COB_ID, BusTap, describe_emcy,
                                  log_path_for)
from drivers.can.units import Units
from model.params import ANGLE_NAMES, N_ANGLES, N_CABLES

if TYPE_CHECKING:
    from drivers.can.emulator import CanEmulator

logger = logging.getLogger(__name__)

# Fault codes of this driver (Fault.code).
HEARTBEAT_LOST = "can.heartbeat_lost"
NMT_STATE = "can.nmt_state"
EMCY = "can.emcy"
BUS_OFF = "can.bus_off"
PDO_STALE = "can.pdo_stale"
PDO_MALFORMED = "can.pdo_malformed"
ENABLE_REFUSED = "can.enable_refused"
DRIVE_FAULT = "can.drive_fault"

#: The console's own stalls remembered (the latest ones; older than STALL_MEMORY_S are dropped).
STALL_HISTORY = 32
STALL_MEMORY_S = 60.0
#: A stall of the console lasts until its first SYNC after it, but at most this many SYNC periods.
STALL_RESUME_PERIODS = 5


def stall_tolerant_sdo(sdo: canopen.sdo.SdoClient, slice_s: float = 0.01) -> canopen.sdo.SdoClient:
    """Make ``sdo`` wait ``RESPONSE_TIMEOUT`` s of this process's own running time for an answer,
    and take only the answer to its own request.

    canopen's client waits once for the whole timeout, so a stall of this process (a full
    garbage collection holding the GIL, the process not scheduled) counts against the server,
    which may live in this very process (the emulated bus) and was stalled with it. Here the
    wait is in slices of ``slice_s``: a slice that comes back late by more than its length was
    this process's stall, and extends the deadline by as much. And an answer that comes after
    its request was given up on (timed out, sent again) is the next request's answer for
    canopen: "Node returned a value for 0x6064:00 instead" or "Unexpected response 0x43". Here
    an answer to an initiate request that names another object, or is no initiate answer, is
    dropped (the late answer of an earlier request). The rest (retries, abort) is canopen's.
    """
    def wait_response() -> bytes:
        timeout = sdo.RESPONSE_TIMEOUT
        clock = _time.monotonic
        deadline = clock() + timeout
        while True:
            before = clock()
            wait = min(slice_s, max(deadline - before, 0.0))
            try:
                return sdo.responses.get(block=True, timeout=wait)
            except queue.Empty:
                now = clock()
                late = now - before - wait
                if late > slice_s:
                    deadline += late
                if now >= deadline:
                    raise canopen.SdoCommunicationError("No SDO response received") from None

    def checked(response: bytes) -> bytes:
        if response[0] == RESPONSE_ABORTED:
            abort_code, = struct.unpack_from("<L", response, 4)
            raise canopen.SdoAbortedError(abort_code)
        return response

    def read_response() -> bytes:
        return checked(wait_response())

    def answers(request, response) -> bool:
        ccs = request[0] & 0xE0
        if ccs not in (REQUEST_DOWNLOAD, REQUEST_UPLOAD):
            return True                                  # segments, blocks: canopen checks them
        scs = response[0] & 0xE0
        expected = RESPONSE_DOWNLOAD if ccs == REQUEST_DOWNLOAD else RESPONSE_UPLOAD
        return scs in (expected, RESPONSE_ABORTED) and bytes(response[1:4]) == bytes(request[1:4])

    def read_answer(request) -> bytes:
        while True:
            response = wait_response()
            if answers(request, response):
                return checked(response)
            logger.info("SDO 0x%03X: dropped a late answer to an earlier request: %s", sdo.tx_cobid,
                        bytes(response).hex())

    def request_response(sdo_request):
        retries_left = sdo.MAX_RETRIES
        if not sdo.responses.empty():
            sdo.responses = queue.Queue()
        while True:
            sdo.send_request(sdo_request)
            try:
                return read_answer(sdo_request)
            except canopen.SdoCommunicationError as exc:
                retries_left -= 1
                if not retries_left:
                    sdo.abort(ABORT_TIMED_OUT)
                    raise
                logger.warning(str(exc))

    sdo.read_response = read_response          # instance attributes shadow the methods
    sdo.request_response = request_response
    return sdo


# ---------------------------------------------------------------------------------- node state
@dataclass
class _Tpdo:
    """One TPDO the driver decodes: its layout and where each value goes."""

    k: int                                   # index into the driver's per-TPDO arrays
    node: "_Node"
    layout: PdoLayout
    sinks: list[tuple[str, int]]             # (kind, channel index) per mapped value


@dataclass
class _Node:
    cfg: NodeConfig
    channel: str
    remote: canopen.RemoteNode
    product_code: int
    device_type: int
    drive_index: int | None = None           # 0..17 cable drives, 18 the table drive
    rpdo_target: PdoLayout | None = None
    rpdo_control: PdoLayout | None = None
    tpdos: list[_Tpdo] = field(default_factory=list)
    hb_time: float | None = None             # driver clock of the last heartbeat
    hb_state: int | None = None
    bootups: int = 0
    configured: bool = False
    expect_operational: bool = False
    started_at: float = -math.inf            # driver clock of the NMT start
    emcy_active: tuple[int, int, bytes] | None = None
    emcy_time: float = 0.0
    malformed: str | None = None
    malformed_time: float = -math.inf

    @property
    def label(self) -> str:
        return f"node {self.cfg.id} ({self.cfg.label})"

    @property
    def is_drive(self) -> bool:
        return self.cfg.type in DRIVE_TYPES


_MOTOR, _TABLE, _STATUS, _ANGLE, _FORCE = "motor", "table", "status", "angle", "force"


# ---------------------------------------------------------------------------------- the driver
class CanDriver(RobotDriver):
    """The robot's drives and sensors over CANopen; see the module docstring.

    ``emulator``: a :class:`drivers.can.emulator.CanEmulator` whose virtual channels replace the
    configured ones (the hardware-free robot); ``lockstep`` (emulator only): time advances by
    :meth:`advance`, else in real time. The driver closes the emulator at ``close``.
    """

    def __init__(self, config: CanConfig, *, emulator: "CanEmulator | None" = None, lockstep: bool = False):
        super().__init__()
        if lockstep and emulator is None:
            raise DriverError("lockstep needs the emulated bus (emulator=...)")
        self.config = config
        self.emulator = emulator
        self.lockstep = bool(lockstep)
        if emulator is not None:
            emulator.set_realtime(not self.lockstep)
        self.units: Units = config.units_table
        lo, hi = config.limits.motor_travel_m
        self._motor_travel = np.repeat(np.array([[lo, hi]], dtype=float), N_CABLES, axis=0)
        self._motor_travel.setflags(write=False)
        self._period = config.bus.sync_period
        self._networks: dict[str, canopen.Network] = {}
        self._taps: dict[str, BusTap] = {}
        self._nodes: dict[int, _Node] = {}
        self._tpdos: list[_Tpdo] = []
        self._rx_lock = threading.Lock()
        self._boot_cond = threading.Condition()
        self._bus_off: dict[str, str | None] = {}
        self._t0 = _time.monotonic()
        self._tasks: list = []
        self._monitor: threading.Thread | None = None
        self._monitor_stop = threading.Event()
        self._next_master_hb = 0.0
        self._enabled_wall = math.inf
        self._targets: np.ndarray | None = None     # counts of the 19 drives, sent every cycle while enabled
        self._drive_nodes: list[_Node] = []
        self._drive_by_index: dict[int, _Node] = {}
        self._node_list: list[_Node] = []
        self._cycler: threading.Thread | None = None
        self.cycle_overruns = 0
        # The console's own stalls (driver clock intervals), seen by the monitor thread: see
        # the module docstring. Replaced whole (a tuple), so readers need no lock.
        self._stalls: tuple[tuple[float, float], ...] = ()
        self._stall_open = False                   # the last stall lasts until the next SYNC
        self._stall_lock = threading.Lock()        # (writers: the monitor and the SYNC thread)
        self._monitor_period = 0.01
        self._monitor_due = math.inf               # driver clock by which the monitor runs again
        self._stall_horizon = 1.0                  # s a stall can matter after it ended
        self.stall_count = 0                       # stalls seen since connect, and their total (s)
        self.stalled_s = 0.0
        self._allocate()

    def _allocate(self) -> None:
        self._motor_counts = np.zeros(N_CABLES)
        self._table_counts = np.zeros(1)
        self._status = np.zeros(N_CABLES + 1, dtype=np.int64)
        self._angle_counts = np.zeros(N_ANGLES)
        self._force_counts = np.zeros(N_CABLES)
        self._motor_src = np.zeros(N_CABLES, dtype=np.int64)     # TPDO index per channel
        self._table_src = np.zeros(1, dtype=np.int64)
        self._angle_src = np.zeros(N_ANGLES, dtype=np.int64)
        self._force_src = np.zeros(N_CABLES, dtype=np.int64)
        self._status_src = np.zeros(N_CABLES + 1, dtype=np.int64)
        self._tpdo_rx = np.zeros(0)
        self._tpdo_wall = np.zeros(0)

    # ------------------------------------------------------------------ properties
    @property
    def motor_travel(self) -> np.ndarray:
        return self._motor_travel

    @property
    def table_travel(self) -> tuple[float, float]:
        lo, hi = self.config.limits.table_travel_m
        return float(lo), float(hi)

    @property
    def is_simulated(self) -> bool:
        return self.emulator is not None

    @property
    def time(self) -> float:
        return self._clock()

    def _clock(self) -> float:
        if self.lockstep:
            return self.emulator.time
        return _time.monotonic() - self._t0

    def _now(self) -> float:
        return self._clock()

    def node_ids(self) -> list[int]:
        return [n.id for n in self.config.nodes]

    # ------------------------------------------------------------------ connect / close
    def _open(self) -> None:
        self._t0 = _time.monotonic()
        try:
            self._build_networks()
            self._boot()
            for node in self._nodes.values():
                self._configure(node)
            self._start_nodes(list(self._nodes.values()))
            self._start_cyclic()
            self._prime()
            if self.config.units.force_tare_at_start:
                self._tare()
        except BaseException:
            self._teardown()
            raise

    def _close(self) -> None:
        try:
            for name in self._networks:
                self._send_raw(name, 0x000, bytes([NMT_PRE_OP, 0]))   # stop the PDOs of every node
        except DriverError as exc:
            logger.warning("disconnect: %s", exc)
        finally:
            self._teardown()

    def _shutdown(self) -> None:
        if self.emulator is not None:
            self.emulator.close()

    def _build_networks(self) -> None:
        cfg = self.config
        self._nodes.clear()
        self._tpdos.clear()
        for ch in cfg.channels:
            if self.emulator is not None:
                bus = can.Bus(interface="virtual", channel=self.emulator.channel_ids[ch.name],
                              receive_own_messages=False)
            else:
                try:
                    bus = can.Bus(**ch.bus_kwargs())
                except (can.CanError, OSError, ValueError, ImportError) as exc:
                    raise DriverError(f"cannot open CAN channel {ch.name} ({ch.interface} {ch.channel!r} at "
                                      f"{ch.bitrate} bit/s): {exc}") from exc
            net = canopen.Network(bus)
            net.NOTIFIER_CYCLE = NOTIFIER_CYCLE
            tap = BusTap(bus, ch.name, log_path_for(cfg.bus_log, ch.name),
                         on_error_frame=lambda msg, name=ch.name: self._on_error_frame(name, msg))
            net.listeners.append(tap)
            net.connect()
            self._networks[ch.name] = net
            self._taps[ch.name] = tap
            self._bus_off[ch.name] = None
        for ncfg in cfg.nodes:
            eds = str(cfg.eds_path(ncfg.type))
            remote = canopen.RemoteNode(ncfg.id, eds)
            od = remote.object_dictionary
            node = _Node(ncfg, ncfg.channel, remote, int(od[0x1018][2].default), int(od[0x1000].default))
            remote.sdo.RESPONSE_TIMEOUT = cfg.bus.sdo_timeout_s
            stall_tolerant_sdo(remote.sdo)
            remote.sdo.MAX_RETRIES = cfg.bus.sdo_retries + 1     # canopen counts the first try too
            net = self._networks[ncfg.channel]
            net.add_node(remote)
            # Our own heartbeat / EMCY handlers check the frame first, then pass it on to canopen's.
            net.unsubscribe(0x700 + ncfg.id, remote.nmt.on_heartbeat)
            net.unsubscribe(0x80 + ncfg.id, remote.emcy.on_emcy)
            net.subscribe(0x700 + ncfg.id, lambda cid, data, ts, n=node: self._on_heartbeat(n, data, ts))
            net.subscribe(0x80 + ncfg.id, lambda cid, data, ts, n=node: self._on_emcy(n, data, ts))
            if ncfg.type == "cable_drive":
                node.drive_index = ncfg.cable - 1
            elif ncfg.type == "table_drive":
                node.drive_index = N_CABLES
            self._nodes[ncfg.id] = node
            self._layouts(node)
        self._drive_nodes = [n for n in self._nodes.values() if n.is_drive]
        self._drive_by_index = {n.drive_index: n for n in self._drive_nodes}
        self._node_list = list(self._nodes.values())
        self._tpdo_rx = np.full(len(self._tpdos), -math.inf)
        self._tpdo_wall = np.full(len(self._tpdos), -math.inf)

    def _layouts(self, node: _Node) -> None:
        """Byte layouts and sinks of the node's PDOs, from the config and its EDS."""
        pdos = self.config.pdos_of(node.cfg)
        od = node.remote.object_dictionary
        for p in pdos.rpdo:
            layout = PdoLayout.from_od(od, p.parsed_entries, p.cob_id_for(node.cfg.id, False), p.trans_type)
            if OD_TARGET_POSITION in p.parsed_entries:
                if len(p.parsed_entries) != 1:
                    raise DriverError(f"{node.label}: the target RPDO must map 0x607A alone")
                node.rpdo_target = layout
            if OD_CONTROLWORD in p.parsed_entries:
                if len(p.parsed_entries) != 1:
                    raise DriverError(f"{node.label}: the controlword RPDO must map 0x6040 alone")
                node.rpdo_control = layout
        for p in pdos.tpdo:
            layout = PdoLayout.from_od(od, p.parsed_entries, p.cob_id_for(node.cfg.id, True), p.trans_type)
            k = len(self._tpdos)
            sinks = []
            for entry in p.parsed_entries:
                sink = self._sink(node, entry)
                sinks.append(sink)
                kind, i = sink
                src = {_MOTOR: self._motor_src, _TABLE: self._table_src, _STATUS: self._status_src,
                       _ANGLE: self._angle_src, _FORCE: self._force_src}.get(kind)
                if src is not None:
                    src[i] = k
            tp = _Tpdo(k, node, layout, sinks)
            node.tpdos.append(tp)
            self._tpdos.append(tp)

    def _sink(self, node: _Node, entry: tuple[int, int]) -> tuple[str, int]:
        t = node.cfg.type
        if t in DRIVE_TYPES:
            if entry == OD_POSITION_ACTUAL:
                return (_MOTOR, node.drive_index) if t == "cable_drive" else (_TABLE, 0)
            if entry == OD_STATUSWORD:
                return _STATUS, node.drive_index
            return "", 0                                          # mapped but not used
        index, sub = entry
        if index != OD_ANALOGUE_INPUT or not 1 <= sub <= node.cfg.channel_count:
            return "", 0
        if t == "force_board":
            return _FORCE, node.cfg.cables[sub - 1] - 1
        return _ANGLE, ANGLE_NAMES.index(node.cfg.angles[sub - 1])

    def _teardown(self) -> None:
        self._stop_cyclic()
        for name, net in list(self._networks.items()):
            try:
                net.disconnect()
            except Exception as exc:  # noqa: BLE001 - closing must go on
                logger.warning("closing CAN channel %s: %s", name, exc)
        for tap in self._taps.values():
            tap.stop()
        self._networks.clear()
        self._taps.clear()

    # ------------------------------------------------------------------ boot and configuration
    def _boot(self) -> None:
        """NMT reset communication on every channel; every node must answer with its boot-up."""
        with self._boot_cond:
            before = {i: n.bootups for i, n in self._nodes.items()}
        for name in self._networks:
            self._send_raw(name, 0x000, bytes([NMT_RESET_COMM, 0]))
        missing = self._wait_bootups(before, list(self._nodes), self.config.bus.boot_timeout_s)
        if missing:
            by_channel = {}
            for i in missing:
                by_channel.setdefault(self._nodes[i].channel, []).append(self._nodes[i].label)
            text = "; ".join(f"{ch}: {', '.join(labels)}" for ch, labels in by_channel.items())
            raise DriverError(f"no boot-up within {self.config.bus.boot_timeout_s:g} s from {text} "
                              f"(check power, wiring, bitrate and node ids)")

    def _wait_bootups(self, before: dict[int, int], ids: list[int], timeout: float) -> list[int]:
        end = _time.monotonic() + timeout
        with self._boot_cond:
            while True:
                missing = [i for i in ids if self._nodes[i].bootups <= before[i]]
                left = end - _time.monotonic()
                if not missing or left <= 0:
                    return missing
                self._boot_cond.wait(left)

    @staticmethod
    def _sdo_entry(node: _Node, index: int, sub: int):
        """The SDO variable of 0x<index>:<sub>. (Not ``hasattr(entry, "raw")``: on a variable that
        is the SDO upload itself, which made every read two and every write a read first.)"""
        entry = node.remote.sdo[index]
        return entry if not sub and isinstance(entry, canopen.sdo.SdoVariable) else entry[sub]

    def _sdo_write(self, node: _Node, index: int, sub: int, value) -> None:
        try:
            self._sdo_entry(node, index, sub).raw = value
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError) as exc:
            raise DriverError(f"{node.label}: SDO write of 0x{index:04X}:{sub} = {value!r} failed: {exc}") from exc

    def _sdo_read(self, node: _Node, index: int, sub: int = 0):
        try:
            return self._sdo_entry(node, index, sub).raw
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError) as exc:
            raise DriverError(f"{node.label}: SDO read of 0x{index:04X}:{sub} failed: {exc}") from exc

    def _configure(self, node: _Node) -> None:
        """Check the identity, then write the node's communication and device parameters."""
        cfg, bus = node.cfg, self.config.bus
        product = self._sdo_read(node, 0x1018, 2)
        device_type = self._sdo_read(node, 0x1000)
        if product != node.product_code or device_type != node.device_type:
            raise DriverError(f"{node.label}: the device reports product code 0x{product:08X} and device "
                              f"type 0x{device_type:08X}; its EDS ({cfg.type}) expects 0x{node.product_code:08X} "
                              f"and 0x{node.device_type:08X}: wrong node id or wrong device")
        self._sdo_write(node, 0x1017, 0, int(round(bus.heartbeat_period_s * 1000)))
        self._sdo_write(node, 0x1006, 0, int(round(self._period * 1e6)))
        self._configure_pdos(node)
        if node.is_drive:
            self._sdo_write(node, 0x6060, 0, 8)                       # cyclic synchronous position
            value, index = interpolation_period(self._period)
            self._sdo_write(node, 0x60C2, 1, value)
            self._sdo_write(node, 0x60C2, 2, index)
            if cfg.type == "cable_drive":
                j = cfg.cable - 1
                ends = self.units.drive_counts_from_metres(np.array(self.config.limits.motor_travel_m),
                                                           np.array([j, j]))
            else:
                ends = np.array([self.units.table_counts_from_metres(x) for x in self.config.limits.table_travel_m])
            self._sdo_write(node, 0x607D, 1, int(ends.min()))
            self._sdo_write(node, 0x607D, 2, int(ends.max()))
            consumer = bus.drive_heartbeat_consumer_s if bus.master_heartbeat_period_s > 0 else 0.0
            self._sdo_write(node, 0x1016, 1, (bus.master_node_id << 16) | int(round(consumer * 1000)))
        node.configured = True

    def _configure_pdos(self, node: _Node) -> None:
        """Every PDO of the EDS: the configured ones mapped and enabled, the others disabled."""
        pdos = self.config.pdos_of(node.cfg)
        net = self._networks[node.channel]
        for maps, configured, transmit in ((node.remote.rpdo, pdos.rpdo, False), (node.remote.tpdo, pdos.tpdo, True)):
            wanted = {p.number: p for p in configured}
            for number, pdo_map in maps.map.items():
                p = wanted.pop(number, None)
                pdo_map.clear()
                if p is None:
                    pdo_map.cob_id = pdo_map.predefined_cob_id or (0x180 if transmit else 0x200) + node.cfg.id
                    pdo_map.enabled = False
                    pdo_map.trans_type = None
                else:
                    for index, sub in p.parsed_entries:
                        if pdo_map.add_variable(index, sub) is None:
                            raise DriverError(f"{node.label}: cannot map 0x{index:04X}:{sub} (not in its EDS)")
                    pdo_map.cob_id = p.cob_id_for(node.cfg.id, transmit)
                    pdo_map.trans_type = p.trans_type
                    pdo_map.enabled = True
                pdo_map.rtr_allowed = False
                try:
                    pdo_map.save()
                except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
                    raise DriverError(f"{node.label}: configuring {'T' if transmit else 'R'}PDO{number} "
                                      f"failed: {exc}") from exc
                if pdo_map.enabled:
                    net.unsubscribe(pdo_map.cob_id, pdo_map.on_message)    # we decode ourselves
            if wanted:
                raise DriverError(f"{node.label}: its EDS has no {'T' if transmit else 'R'}PDO "
                                  f"{sorted(wanted)}")
        for tp in node.tpdos:
            net.subscribe(tp.layout.cob_id, lambda cid, data, ts, t=tp: self._on_tpdo(t, data))

    def _start_nodes(self, nodes: list[_Node]) -> None:
        """NMT start (one broadcast per channel when all its nodes start)."""
        now = self._clock()
        for name in self._networks:
            on_channel = [n for n in self._nodes.values() if n.channel == name]
            chosen = [n for n in nodes if n.channel == name]
            if not chosen:
                continue
            if len(chosen) == len(on_channel):
                self._send_raw(name, 0x000, bytes([NMT_START, 0]))
            else:
                for n in chosen:
                    self._send_raw(name, 0x000, bytes([NMT_START, n.cfg.id]))
            for n in chosen:
                n.expect_operational = True
                n.hb_state = NMT_OPERATIONAL       # as canopen's NmtMaster: the next heartbeat confirms
                n.hb_time = now
                n.started_at = now

    def _start_cyclic(self) -> None:
        self._next_master_hb = self._clock()
        self._stalls = ()
        self._stall_open = False
        self.stall_count, self.stalled_s = 0, 0.0
        self._monitor_due = math.inf
        if self.lockstep:
            return
        self._monitor_stop.clear()
        bus = self.config.bus
        self._monitor_period = max(0.002, min(0.01, bus.pdo_timeout / 2))
        self._stall_horizon = 2 * max(bus.heartbeat_timeout_s, bus.pdo_timeout) + STALL_RESUME_PERIODS * self._period
        self._monitor_due = self._clock() + self._monitor_period
        if bus.sync_producer == "periodic":
            for net in self._networks.values():
                self._tasks.append(net.send_periodic(SYNC_COB_ID, b"", self._period))
                if bus.master_heartbeat_period_s > 0:
                    self._tasks.append(net.send_periodic(0x700 + bus.master_node_id, bytes([NMT_OPERATIONAL]),
                                                         bus.master_heartbeat_period_s))
        else:
            self._cycler = threading.Thread(target=self._run_cycle, name="can-sync", daemon=True)
            self._cycler.start()
        self._monitor = threading.Thread(target=self._run_monitor, name="can-monitor", daemon=True)
        self._monitor.start()

    def _stop_cyclic(self) -> None:
        self._monitor_stop.set()
        self._monitor_due = math.inf
        for attr in ("_monitor", "_cycler"):
            thread = getattr(self, attr, None)
            if thread is not None and thread is not threading.current_thread():
                thread.join(timeout=2.0)
            setattr(self, attr, None)
        for task in self._tasks:
            try:
                task.stop()
            except Exception:  # noqa: BLE001
                pass
        self._tasks.clear()

    def _run_cycle(self) -> None:
        """Real time: every SYNC period the targets (RPDOs), then SYNC, on every channel."""
        clock = _time.monotonic
        next_t = clock()
        late = 0
        while not self._monitor_stop.is_set():
            now = clock()
            if now < next_t:
                self._monitor_stop.wait(next_t - now)
                continue
            try:
                self._cycle()
            except DriverError:
                pass                                   # recorded as a bus fault; the monitor raises it
            except Exception as exc:  # noqa: BLE001 - never die silently
                logger.exception("CAN cycle: %s", exc)
            next_t += self._period
            behind = clock() - next_t
            if behind > self._period:
                # Whole cycles missed (a stall): skipped, not sent in a burst, which would have every
                # device answer each SYNC at once. Far behind: counted.
                if behind > 5 * self._period:
                    late += 1
                    self.cycle_overruns = late
                next_t += math.floor(behind / self._period) * self._period

    def _cycle(self) -> None:
        """One bus cycle: the latest targets to every drive (if enabled), SYNC, the console heartbeat."""
        bus = self.config.bus
        with self._rx_lock:
            targets = self._targets
        if targets is not None:
            for n in self._drive_nodes:
                self._send_raw(n.channel, n.rpdo_target.cob_id, n.rpdo_target.pack((int(targets[n.drive_index]),)))
        for name in self._networks:
            self._send_raw(name, SYNC_COB_ID, b"")
        self._sync_sent()
        if bus.master_heartbeat_period_s > 0 and self._clock() >= self._next_master_hb:
            self._next_master_hb = self._clock() + bus.master_heartbeat_period_s
            for name in self._networks:
                self._send_raw(name, 0x700 + bus.master_node_id, bytes([NMT_OPERATIONAL]))

    def _run_monitor(self) -> None:
        """Real time: look at the bus every few ms even if the control loop does not read; and
        notice the console's own stalls. Before each step (the wait, taking the driver's lock,
        the poll) ``_monitor_due`` says by when it is back, counted from the last time it ran; back
        later than that by more than a period, the process was stalled (:meth:`_check_in`)."""
        period = self._monitor_period
        clock = self._clock
        last = clock()
        while True:
            self._monitor_due = last + period
            if self._monitor_stop.wait(max(last + period - clock(), 0.0)):
                break
            last = self._check_in(last + period)
            self._monitor_due = last + period              # the lock is waited for at most a period
            if self._lock.acquire(timeout=period):
                try:
                    last = self._check_in(last + period)
                    self._monitor_due = last + period      # a poll takes far less than a period
                    if self._state in (DriverState.INACTIVE, DriverState.ACTIVE):
                        self._poll()
                except Exception as exc:  # noqa: BLE001 - the monitor must not die silently
                    logger.exception("CAN monitor: %s", exc)
                finally:
                    self._lock.release()
            last = self._check_in(self._monitor_due)

    def _check_in(self, due: float) -> float:
        """The monitor runs again, now (returned). Later than ``due`` by more than its period: the
        console itself was stalled, at some time since the monitor last ran (``due`` less a
        period) until now; all of it is the stall (a node's silence since before is still
        counted up to then, so a stall right after another is not mistaken for the nodes')."""
        now = self._clock()
        if now - due > self._monitor_period:
            self._note_stall(due - self._monitor_period, now)
        return now

    # ------------------------------------------------------------------ the console's own stalls
    def _note_stall(self, start: float, end: float) -> None:
        """The monitor thread ran at ``start`` and, though due a period later, only again at ``end``:
        the console was stalled. With its own SYNC thread, the stall lasts until that thread's
        first SYNC after it (at most ``STALL_RESUME_PERIODS`` SYNC periods more): TPDOs, and the
        emulated devices' heartbeats, answer a SYNC, and none was sent meanwhile."""
        took = end - start
        with self._stall_lock:
            stalls = tuple(s for s in self._stalls if s[1] > end - STALL_MEMORY_S)[-(STALL_HISTORY - 1):]
            if self._stall_open and stalls:
                stalls = self._resumed(stalls, end)
            if stalls and stalls[-1][1] >= start:                 # one stall, not two that overlap
                start = min(start, stalls[-1][0])
                stalls = stalls[:-1]
            self._stalls = stalls + ((start, end),)
            self._stall_open = self._cycler is not None
            self.stall_count += 1
            self.stalled_s += took
        level = logging.WARNING if took > self.config.bus.heartbeat_timeout_s else logging.INFO
        logger.log(level, "CAN: this console was stalled (its own process: e.g. a garbage collection, or "
                   "not scheduled): the monitor, due every %.0f ms, did not run for %.0f ms; node heartbeats "
                   "and TPDOs are not expected meanwhile", self._monitor_period * 1e3, took * 1e3)

    def _resumed(self, stalls, now: float):
        """``stalls`` with the last one, still open, lasting until ``now`` (within its bound)."""
        start, end = stalls[-1]
        return stalls[:-1] + ((start, max(end, min(now, end + STALL_RESUME_PERIODS * self._period))),)

    def _sync_sent(self) -> None:
        """The SYNC thread sent a SYNC: a stall noted before it is over."""
        if self._stall_open:
            with self._stall_lock:
                if self._stall_open and self._stalls:
                    self._stalls = self._resumed(self._stalls, self._clock())
                self._stall_open = False

    def _own_stalls(self, now: float, after: float | None = None) -> tuple[tuple[float, float], ...]:
        """The console's stalls up to ``now``: the last one until the first SYNC after it, and the
        one going on if the monitor is overdue (a poller may run before the monitor that was
        stalled with it has noticed). None at all if the last ended before ``after`` (default:
        ``_stall_horizon`` ago): the console has run since for longer than any timeout, so a
        silence from before is too long whatever its stalls, and the common case is cheap."""
        stalls = self._stalls
        if stalls and self._stall_open:
            stalls = self._resumed(stalls, now)
        due = self._monitor_due
        if now - due > self._monitor_period:
            start = due - self._monitor_period
            if stalls:
                start = max(start, stalls[-1][1])                  # not twice, should it just be noted
            if start < now:
                stalls = stalls + ((start, now),)
        if not stalls or stalls[-1][1] <= (now - self._stall_horizon if after is None else after):
            return ()
        return stalls

    @staticmethod
    def _stalled_between(since, now: float, stalls):
        """Seconds of ``stalls`` within [since, now] (``since`` a float or an array)."""
        if np.ndim(since):
            total = np.zeros(np.shape(since))
            for start, end in stalls:
                total += np.maximum(min(end, now) - np.maximum(start, since), 0.0)
            return total
        return sum(max(min(end, now) - max(start, since), 0.0) for start, end in stalls)

    def _silence(self, since, now: float, stalls=None):
        """Time since ``since`` that the console was able to hear (its own stalls not counted)."""
        stalls = self._own_stalls(now) if stalls is None else stalls
        if not stalls:
            return now - since
        return now - since - self._stalled_between(since, now, stalls)

    def _running_time_since(self, wall0: float) -> float:
        """Seconds since the monotonic time ``wall0`` that the console was running (its stalls not
        counted): what a timeout of waiting for a device is measured in."""
        elapsed = _time.monotonic() - wall0
        if self.lockstep:
            return elapsed
        now = self._clock()
        return float(self._silence(now - elapsed, now, self._own_stalls(now, after=now - elapsed)))

    def stalls(self) -> list[tuple[float, float]]:
        """The console's own stalls the monitor saw (driver clock start, duration s), latest last."""
        return [(start, end - start) for start, end in self._stalls]

    def _prime(self) -> None:
        """Make the first read complete: one SYNC exchange (lockstep) or wait for every TPDO."""
        if self.lockstep:
            self._exchange(0.0)
            return
        t0 = _time.monotonic()
        while self._running_time_since(t0) < max(0.5, 20 * self._period):
            with self._rx_lock:
                if np.all(np.isfinite(self._tpdo_rx)):
                    return
            _time.sleep(self._period)
        silent = sorted({self._tpdos[k].node.label for k in np.flatnonzero(~np.isfinite(self._tpdo_rx))})
        raise DriverError(f"no PDOs after the start from {', '.join(silent)}")

    def _tare(self) -> None:
        """Re-zero the force channels so that they read the configured reference now."""
        u = self.config.units
        samples = []
        for _ in range(u.force_tare_samples):
            if self.lockstep:
                self._exchange(0.0)
            else:
                _time.sleep(self._period)
            with self._rx_lock:
                samples.append(self._force_counts.copy())
        mean = np.mean(samples, axis=0)
        zero = mean - u.force_tare_reference_n / self.units.force_n_per_count
        self.units = self.units.with_force_zero(zero)
        logger.info("force tare: zero counts %s", np.round(zero, 1).tolist())

    # ------------------------------------------------------------------ sending
    def _send_raw(self, channel: str, cob_id: int, data: bytes) -> None:
        net = self._networks[channel]
        try:
            net.send_message(cob_id, data)
        except (can.CanError, OSError) as exc:
            self._bus_off[channel] = f"sending 0x{cob_id:03X} failed: {exc}"
            raise DriverError(f"CAN channel {channel}: {self._bus_off[channel]}") from exc

    def _send_control(self, node: _Node, controlword: int) -> None:
        self._send_raw(node.channel, node.rpdo_control.cob_id, node.rpdo_control.pack((controlword,)))

    # ------------------------------------------------------------------ receive callbacks
    def _on_heartbeat(self, node: _Node, data, timestamp) -> None:
        now = self._clock()
        if len(data) != 1:
            self._note_malformed(node, f"heartbeat of {len(data)} bytes (expected 1)", now)
            return
        state = data[0] & 0x7F
        with self._rx_lock:
            node.hb_time = now
            node.hb_state = NMT_PRE_OPERATIONAL if state == NMT_BOOTUP else state
        if state == NMT_BOOTUP:
            with self._boot_cond:
                node.bootups += 1
                node.configured = False
                self._boot_cond.notify_all()
        node.remote.nmt.on_heartbeat(0x700 + node.cfg.id, data, timestamp)

    def _on_emcy(self, node: _Node, data, timestamp) -> None:
        now = self._clock()
        if len(data) != 8:
            self._note_malformed(node, f"EMCY of {len(data)} bytes (expected 8)", now)
            return
        code, register, extra = EMCY_STRUCT.unpack(bytes(data))
        with self._rx_lock:
            if code & 0xFF00 == 0:
                node.emcy_active = None             # error reset
            else:
                node.emcy_active = (code, register, extra)
                node.emcy_time = now
        try:
            node.remote.emcy.on_emcy(0x80 + node.cfg.id, data, timestamp)
        except Exception:  # noqa: BLE001 - canopen's log is a convenience
            pass

    def _on_error_frame(self, channel: str, msg: can.Message) -> None:
        if msg.arbitration_id & CAN_ERR_RESTARTED:
            self._bus_off[channel] = None
        elif msg.arbitration_id & CAN_ERR_BUSOFF:
            self._bus_off[channel] = "the controller reported bus-off"

    def _note_malformed(self, node: _Node, what: str, now: float) -> None:
        with self._rx_lock:
            if node.malformed is None:
                node.malformed = what
            node.malformed_time = now

    def _on_tpdo(self, tp: _Tpdo, data) -> None:
        now = self._clock()
        try:
            values = tp.layout.unpack(data)
        except ValueError as exc:
            self._note_malformed(tp.node, str(exc), now)
            return
        lim, u = self.config.limits, self.units
        with self._rx_lock:
            seen = math.isfinite(self._tpdo_rx[tp.k])
            dt = max(now - self._tpdo_rx[tp.k], 0.0) + self._period if seen else math.inf
            problem = None
            for (kind, i), v in zip(tp.sinks, values):
                if kind == _MOTOR:
                    if seen and abs(v - self._motor_counts[i]) > lim.motor_speed_max * dt * abs(
                            u.drive_counts_per_m[i]) + 2:
                        problem = f"encoder of C{i + 1} jumped {abs(v - self._motor_counts[i]):.0f} counts"
                elif kind == _TABLE:
                    if seen and abs(v - self._table_counts[0]) > lim.table_speed_max * dt * abs(
                            u.table_counts_per_m) + 2:
                        problem = "table encoder jumped"
                elif kind == _ANGLE and v != NO_READING:
                    a = (v - u.angle_zero[i]) / u.angle_counts_per_rad[i]
                    if abs(a) > lim.angle_range_rad:
                        problem = f"{ANGLE_NAMES[i]} reads {math.degrees(a):.1f} deg"
                    elif seen and self._angle_counts[i] != NO_READING and abs(v - self._angle_counts[i]) > \
                            lim.joint_rate_max * dt * abs(u.angle_counts_per_rad[i]) + 3:
                        problem = f"{ANGLE_NAMES[i]} jumped {abs(v - self._angle_counts[i]):.0f} counts"
                elif kind == _FORCE and v != NO_READING:
                    f = (v - u.force_zero[i]) * u.force_n_per_count[i]
                    if not lim.force_range_n[0] <= f <= lim.force_range_n[1]:
                        problem = f"force of C{i + 1} reads {f:.1f} N"
                if problem:
                    break
            if problem is not None:
                tp.node.malformed = tp.node.malformed or f"TPDO 0x{tp.layout.cob_id:03X}: {problem}"
                tp.node.malformed_time = now
                return
            for (kind, i), v in zip(tp.sinks, values):
                if kind == _MOTOR:
                    self._motor_counts[i] = v
                elif kind == _STATUS:
                    self._status[i] = v
                elif kind == _FORCE:
                    self._force_counts[i] = v
                elif kind == _ANGLE:
                    self._angle_counts[i] = v
                elif kind == _TABLE:
                    self._table_counts[0] = v
            self._tpdo_rx[tp.k] = now
            self._tpdo_wall[tp.k] = _time.monotonic()

    # ------------------------------------------------------------------ faults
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
        """Turn what the callbacks recorded into latched faults (driver lock held)."""
        now = self._clock()
        bus = self.config.bus
        for name, why in self._bus_off.items():
            if why is not None:
                self._raise(BUS_OFF, f"CAN channel {name}: {why}", f"channel {name}", now)
        nodes = self._node_list
        with self._rx_lock:
            state = [(n.hb_time, n.hb_state, n.emcy_active, n.malformed) for n in nodes]
            for n in nodes:
                n.malformed = None
            rx = self._tpdo_rx.copy()
            status = self._status.copy()
            wall = self._tpdo_wall.copy()
        stalls = self._own_stalls(now)
        ages = self._silence(rx, now, stalls)
        stale = ages > bus.pdo_timeout
        timeout = bus.heartbeat_timeout_s
        silences = self._silence(np.array([-math.inf if s[0] is None else s[0] for s in state]), now, stalls)
        for n, (hb_time, hb_state, emcy, malformed), silence in zip(nodes, state, silences.tolist()):
            if not n.expect_operational or (silence <= timeout and hb_state == NMT_OPERATIONAL
                                            and emcy is None and malformed is None):
                continue
            if silence > timeout:
                silent = "never" if hb_time is None else f"{(now - hb_time) * 1e3:.0f} ms"
                if hb_time is not None and now - hb_time - silence > 0.0005:
                    silent += f" ({(now - hb_time - silence) * 1e3:.0f} ms of it this console's own stall)"
                self._raise(HEARTBEAT_LOST, f"{n.label}: no heartbeat for {silent} (timeout "
                            f"{bus.heartbeat_timeout_s * 1e3:.0f} ms)", n.label, now)
            elif hb_state != NMT_OPERATIONAL and now - n.started_at > 1.5 * bus.heartbeat_period_s:
                # (a heartbeat sent just before the node saw our NMT start may still say PRE-OPERATIONAL)
                self._raise(NMT_STATE, f"{n.label} reports {NMT_NAMES.get(hb_state, hb_state)}, not OPERATIONAL "
                            f"(rebooted or stopped)", n.label, now)
            if emcy is not None:
                self._raise(EMCY, f"{n.label}: EMCY {describe_emcy(*emcy)}", n.label, now)
            if malformed is not None:
                self._raise(PDO_MALFORMED, f"{n.label}: {malformed}", n.label, now)
        for k in np.flatnonzero(stale):
            tp = self._tpdos[int(k)]
            if tp.node.expect_operational:
                age = now - rx[tp.k]
                what = "never received" if not math.isfinite(age) else f"{age * 1e3:.1f} ms old"
                if math.isfinite(age) and age - ages[tp.k] > 0.0005:
                    what += f" ({(age - ages[tp.k]) * 1e3:.0f} ms of it this console's own stall)"
                self._raise(PDO_STALE, f"{tp.node.label}: TPDO 0x{tp.layout.cob_id:03X} is {what} (limit "
                            f"{bus.pdo_timeout * 1e3:.1f} ms)", tp.node.label, now)
        if self._state is DriverState.ACTIVE:
            src = self._status_src
            fresh = wall[src] > self._enabled_wall
            bad = np.flatnonzero(fresh & ((status & 0x6F) != 0x27))     # 0x27: OPERATION ENABLED
            for i in bad:
                n = self._drive_by_index[int(i)]
                sw = int(status[i])
                self._raise(DRIVE_FAULT, f"{n.label} left OPERATION ENABLED: {state_from_statusword(sw)} "
                            f"(statusword 0x{sw:04X})", n.label, now)

    def _extra_faults(self) -> list[Fault]:
        out = []
        with self._rx_lock:
            angles = np.flatnonzero(self._angle_counts == NO_READING)
            forces = np.flatnonzero(self._force_counts == NO_READING)
        if angles.size:
            out.append(Fault(SENSOR, f"angle sensor(s) {[ANGLE_NAMES[k] for k in angles]} report no reading",
                             "angle boards", self._clock(), latched=False))
        if forces.size:
            out.append(Fault(SENSOR, f"force channel(s) {[f'C{j + 1}' for j in forces]} report no reading",
                             "force boards", self._clock(), latched=False))
        return out

    def _fault_active(self, fault: Fault) -> bool:
        now = self._clock()
        bus = self.config.bus
        node = next((n for n in self._nodes.values() if n.label == fault.source), None)
        with self._rx_lock:
            if fault.code == BUS_OFF:
                return any(why is not None for name, why in self._bus_off.items() if fault.source == f"channel {name}")
            if node is None:
                return False
            if fault.code == HEARTBEAT_LOST:
                return (node.hb_time is None or self._silence(node.hb_time, now) > bus.heartbeat_timeout_s
                        or not node.configured)
            if fault.code == NMT_STATE:
                return node.hb_state != NMT_OPERATIONAL or not node.configured
            if fault.code == EMCY:
                return node.emcy_active is not None
            if fault.code == PDO_MALFORMED:
                return node.malformed is not None or now - node.malformed_time < bus.pdo_timeout
            if fault.code == PDO_STALE:
                return any(self._silence(self._tpdo_rx[tp.k], now) > bus.pdo_timeout for tp in node.tpdos)
            if fault.code == DRIVE_FAULT:
                return state_from_statusword(int(self._status[node.drive_index])) in ("FAULT", "FAULT REACTION ACTIVE")
        return False

    def reset(self) -> None:
        """Try to remove the causes (see the module docstring), then clear what is gone."""
        with self._lock:
            if self._state in (DriverState.INACTIVE, DriverState.ACTIVE) and self._latched:
                self._recover()
            super().reset()

    def _recover(self) -> None:
        bus = self.config.bus
        now = self._clock()
        codes = {(f.code, f.source) for f in self._latched.values()}
        with self._rx_lock:
            lost = [n for n in self._nodes.values()
                    if not n.configured or n.hb_time is None
                    or self._silence(n.hb_time, now) > bus.heartbeat_timeout_s or n.hb_state != NMT_OPERATIONAL]
        # 1. nodes lost, rebooted or stopped: reset communication, wait for the boot-up, configure, start.
        if lost:
            with self._boot_cond:
                before = {n.cfg.id: n.bootups for n in lost}
            for n in lost:
                try:
                    self._send_raw(n.channel, 0x000, bytes([NMT_RESET_COMM, n.cfg.id]))
                except DriverError:
                    pass
            missing = set(self._wait_bootups(before, [n.cfg.id for n in lost], bus.recover_timeout_s))
            back = [n for n in lost if n.cfg.id not in missing]
            for n in back:
                try:
                    self._configure(n)
                except DriverError as exc:
                    logger.warning("reset: %s", exc)
            self._start_nodes([n for n in back if n.configured])
        # 2. drives in FAULT: fault reset; 3. error registers: an EMCY whose cause is gone.
        for n in self._nodes.values():
            if not n.configured:
                continue
            try:
                if n.is_drive and state_from_statusword(self._sdo_read(n, 0x6041)) in ("FAULT", "FAULT REACTION ACTIVE"):
                    self._sdo_write(n, 0x6040, 0, CW_DISABLE_VOLTAGE)
                    self._sdo_write(n, 0x6040, 0, CW_FAULT_RESET)
                if n.emcy_active is not None or (EMCY, n.label) in codes:
                    if self._sdo_read(n, 0x1001) == 0:
                        with self._rx_lock:
                            n.emcy_active = None
            except DriverError as exc:
                logger.warning("reset: %s", exc)
        # 4. bus errors: the interface's own state where it has one.
        for name, net in self._networks.items():
            if self._bus_off[name] is not None:
                state = getattr(net.bus, "state", None)
                if state is not None and state != can.BusState.ERROR and self.emulator is None:
                    self._bus_off[name] = None
        # Fresh data before judging staleness.
        if self.lockstep:
            self._exchange(0.0)
        else:
            _time.sleep(min(0.05, 3 * self._period))

    # ------------------------------------------------------------------ drives
    def _drives_on(self) -> None:
        self._poll()
        if self._latched:
            raise DriverStateError("enable() refused: " + ", ".join(f"{f.code} ({f.source})"
                                                                     for f in self._latched.values()))
        drives = [n for n in self._nodes.values() if n.is_drive]
        for n in drives:                            # the target where the drive is: nothing jumps
            actual = int(self._sdo_read(n, 0x6064))
            self._sdo_write(n, 0x607A, 0, actual)
            with self._rx_lock:
                if n.drive_index < N_CABLES:
                    self._motor_counts[n.drive_index] = actual
                else:
                    self._table_counts[0] = actual
        refused = self._walk_402(drives, "OPERATION ENABLED")
        if refused:
            now = self._clock()
            for n, st in refused:
                self.raise_fault(Fault(ENABLE_REFUSED, f"{n.label} did not reach OPERATION ENABLED within "
                                       f"{self.config.bus.enable_timeout_s:g} s per step (stuck in {st})",
                                       n.label, now))
            raise DriverError("enable refused by " + ", ".join(f"{n.label} ({st})" for n, st in refused))
        self._enabled_wall = _time.monotonic()

    def _walk_402(self, drives: list[_Node], target: str) -> list[tuple[_Node, str]]:
        """Walk every drive's 402 state machine to ``target`` in parallel steps (SDO); returns the
        drives that did not get there, with the state each is stuck in."""
        timeout = self.config.bus.enable_timeout_s
        pending = {n.cfg.id: n for n in drives}
        current = {n.cfg.id: state_from_statusword(self._sdo_read(n, 0x6041)) for n in drives}
        refused: list[tuple[_Node, str]] = []
        for _ in range(6):
            steps = {}
            for i, n in list(pending.items()):
                st = current[i]
                if st == target:
                    del pending[i]
                    continue
                nxt = target if (st, target) in State402.TRANSITIONTABLE else State402.next_state_indirect(st)
                if (st, nxt) in State402.TRANSITIONTABLE:
                    if st == "FAULT":
                        self._sdo_write(n, 0x6040, 0, CW_DISABLE_VOLTAGE)   # a rising edge of bit 7 follows
                    self._sdo_write(n, 0x6040, 0, State402.TRANSITIONTABLE[(st, nxt)])
                steps[i] = nxt                 # NOT READY TO SWITCH ON moves by itself: just wait
            if not pending:
                break
            t0 = _time.monotonic()
            for i, n in list(pending.items()):
                while True:
                    current[i] = state_from_statusword(self._sdo_read(n, 0x6041))
                    if current[i] == steps[i] or self._running_time_since(t0) > timeout:
                        break
                    _time.sleep(0.001)
                if current[i] != steps[i]:
                    refused.append((n, current[i]))
                    del pending[i]
        return refused + [(n, current[i]) for i, n in pending.items()]

    def _drives_off(self) -> None:
        """Shutdown to every drive by its event-driven controlword RPDO: no waiting, any state."""
        self._enabled_wall = math.inf
        with self._rx_lock:
            self._targets = None
        for n in self._nodes.values():
            if n.is_drive and n.rpdo_control is not None and n.channel in self._networks:
                try:
                    self._send_control(n, CW_SHUTDOWN)
                except DriverError:
                    pass                                     # the bus fault is recorded; keep going
        if self.lockstep and self._taps:                     # deterministic: the devices have seen it
            for name, tap in self._taps.items():
                self.emulator.wait_received(name, tap.tx, timeout=1.0)

    def _write(self, cmd: MotorCommand) -> None:
        """Store the targets; the next bus cycle sends them, just before its SYNC."""
        counts = np.empty(N_CABLES + 1, dtype=np.int64)
        counts[:N_CABLES] = self.units.drive_counts_from_metres(cmd.motor_displacements)
        counts[N_CABLES] = self.units.table_counts_from_metres(cmd.table_target)
        with self._rx_lock:
            self._targets = counts
        if not self.lockstep and self.config.bus.sync_producer == "periodic":
            for n in self._drive_nodes:
                self._send_raw(n.channel, n.rpdo_target.cob_id, n.rpdo_target.pack((int(counts[n.drive_index]),)))

    # ------------------------------------------------------------------ reading
    def _read(self) -> SensorFrame:
        self._poll()
        now = self._clock()
        timeout = self.config.bus.pdo_timeout
        u = self.units
        with self._rx_lock:
            rx = self._tpdo_rx.copy()
            motors = self._motor_counts.copy()
            table = float(self._table_counts[0])
            angles = self._angle_counts.copy()
            forces = self._force_counts.copy()
        ages = self._silence(rx, now)          # the console's own stalls not counted, as for staleness

        def age_valid(src):
            age = ages[src]
            return np.where(np.isfinite(age), np.maximum(age, 0.0), np.inf), np.isfinite(age) & (age <= timeout)

        m_age, m_ok = age_valid(self._motor_src)
        a_age, a_ok = age_valid(self._angle_src)
        f_age, f_ok = age_valid(self._force_src)
        t_age, t_ok = age_valid(self._table_src)
        a_ok &= angles != NO_READING
        f_ok &= forces != NO_READING
        motor_m = np.where(m_ok, u.metres_from_drive_counts(motors), np.nan)
        angle_rad = np.where(a_ok, u.radians_from_angle_counts(angles), np.nan)
        force_n = np.where(f_ok, u.newtons_from_force_counts(forces), np.nan)
        table_m = u.metres_from_table_counts(table) if t_ok[0] else math.nan
        return SensorFrame(
            time=now,
            joint_angles=angle_rad.reshape(6, 2), joint_angles_valid=a_ok.reshape(6, 2),
            joint_angles_age=a_age.reshape(6, 2),
            cable_forces=force_n, cable_forces_valid=f_ok, cable_forces_age=f_age,
            motor_positions=motor_m, motor_positions_valid=m_ok, motor_positions_age=m_age,
            table_position=table_m, table_position_valid=bool(t_ok[0]), table_position_age=float(t_age[0]))

    # ------------------------------------------------------------------ time
    def advance(self, dt: float) -> None:
        """Lockstep (emulated bus): one SYNC exchange with the plant stepped by ``dt`` s."""
        if not self.lockstep:
            raise DriverStateError("advance() is for the emulated bus in lockstep mode; this driver runs "
                                   "in real time (SYNC at the configured rate)")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt >= 0.0):
            raise DriverError(f"advance(dt) needs a finite non-negative number of seconds; got {dt!r}")
        with self._lock:
            if self._state is DriverState.CLOSED:
                raise DriverStateError("advance() on a closed driver")
            if self._state is DriverState.DISCONNECTED:
                self.emulator.step(dt)
                return
            self._exchange(float(dt))
            self._poll()

    def _exchange(self, dt: float) -> None:
        """One bus cycle -> the emulator steps ``dt`` and answers -> all answers decoded."""
        emu = self.emulator
        self._cycle()
        for name, tap in self._taps.items():
            if not emu.wait_received(name, tap.tx, timeout=2.0):
                raise DriverError(f"the emulated bus {name} did not deliver the SYNC within 2 s")
        emu.step(dt)
        for name, tap in self._taps.items():
            if not tap.wait_rx(emu.sent(name), timeout=2.0):
                raise DriverError(f"the emulated devices on {name} did not answer within 2 s")

    # ------------------------------------------------------------------ extras
    def truth(self):
        """The emulated plant's ground truth (``drivers.sim.TruthFrame``); the real robot has none."""
        if self.emulator is None:
            raise DriverError("truth() exists only on the emulated bus: the real robot has no ground truth")
        return self.emulator.truth()

    def bus_statistics(self) -> dict[str, dict[str, int]]:
        """Frames sent and received per channel since connect."""
        return {name: {"tx": tap.tx, "rx": tap.rx} for name, tap in self._taps.items()}

    def node_states(self) -> dict[int, str]:
        """Last NMT state each node reported (by heartbeat)."""
        with self._rx_lock:
            return {i: NMT_NAMES.get(n.hb_state, str(n.hb_state)) for i, n in self._nodes.items()}


