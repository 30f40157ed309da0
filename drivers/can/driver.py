"""The robot over CAN: :class:`CanDriver`, the :class:`drivers.base.RobotDriver` of the hardware.

It is the CANopen master of the base box (python-can for the buses, ``canopen`` for the
devices), one ``canopen.Network`` per configured channel, on the buses its bus factory opens
and in the time of its clock (:mod:`drivers.can.timing`); it does not know what is on the
other end (drives and boards, or their emulation: :mod:`drivers.can.emulator`).

- ``connect``: NMT *reset communication* on every channel, wait for every node's boot-up,
  configure each node by SDO (:func:`drivers.can.nodes.configure`), NMT *start*, then wait for
  every TPDO so the first ``read`` is complete (and the force tare, if configured).
- ``enable``: each CiA 402 drive from wherever it is (a fault is reset first) through READY
  TO SWITCH ON and SWITCHED ON to OPERATION ENABLED (:data:`~drivers.can.cia402.TOWARDS_OPERATION_ENABLED`),
  its target set to its actual position first, so nothing jumps. A drive that does not get
  there in time is ``can.enable_refused``. The controlword is written and the statusword read
  by SDO, all drives a step at a time (canopen's ``BaseNode402.state`` waits for the
  statusword's cyclic TPDO, which needs a running SYNC, and walks one drive after the other).
- the cycle (:meth:`CanDriver._cycle`): each drive's latest target in its RPDO, then the SYNC,
  which makes every drive take it and every device sample and send its TPDOs, decoded into SI
  units (:mod:`drivers.can.sensors`). ``disable`` sends *shutdown* by the drives'
  event-driven controlword RPDO: it acts at once, without waiting for a SYNC.
- faults: :mod:`drivers.can.recovery` (heartbeats, EMCYs, bus errors, stale or malformed
  TPDOs, drives leaving OPERATION ENABLED; what ``reset`` does about each), judged against the
  console's running time (:mod:`drivers.can.stalls`).

Time: on a free-running clock (real time, the default) a cycle thread sends every SYNC
period the latest targets (``write`` only stores them), the SYNC of every channel and the
console heartbeat, and a monitor thread checks the bus even when nobody reads and notices the
console's own stalls. (``bus.sync_producer = "periodic"`` uses python-can periodic tasks
instead, which SocketCAN runs in the kernel; targets then go out as they are written.) On a
stepped clock the clock's owner runs every cycle and the driver starts no thread.

Callbacks run in the networks' receive threads; they only record (under the sensor image's
lock) and never take the driver's lock, which the control thread may hold while it waits for
the bus.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from drivers.base import DriverError, DriverState, DriverStateError, Fault, MotorCommand, RobotDriver, SensorFrame
from drivers.can.channels import Channels
from drivers.can.cia402 import CW_SHUTDOWN
from drivers.can.config import CanConfig
from drivers.can.nodes import RemoteDevice, Tpdo, configure, walk_to_operation_enabled
from drivers.can.protocol import (EMCY_BASE, HEARTBEAT_BASE, NMT_BOOTUP, NMT_COB_ID, NMT_NAMES, NMT_OPERATIONAL,
                                  NMT_PRE_OP, NMT_PRE_OPERATIONAL, NMT_RESET_COMM, NMT_START, SYNC_COB_ID,
                                  decode_emcy, is_error_reset)
from drivers.can.recovery import ENABLE_REFUSED, CanFaults
from drivers.can.sensors import FORCE, MOTOR, TABLE, SensorImage
from drivers.can.stalls import STALL_RESUME_PERIODS, StallLedger
from drivers.can.timing import BusFactory, Clock, RealTimeClock, open_bus
from model.params import N_CABLES

logger = logging.getLogger(__name__)


class CanDriver(CanFaults, RobotDriver):
    """The robot's drives and sensors over CANopen; see the module docstring.

    ``bus_factory`` opens the bus of each configured channel (default: ``can.Bus`` of the
    channel's configuration); ``clock`` gives the driver's time and the pace of its bus cycle
    (default: real time).
    """

    def __init__(self, config: CanConfig, *, bus_factory: BusFactory = open_bus, clock: Clock | None = None):
        super().__init__()
        self.config = config
        self.clock: Clock = clock if clock is not None else RealTimeClock()
        self._open_bus = bus_factory
        self.units = config.units_table
        lo, hi = config.limits.motor_travel_m
        self._motor_travel = np.repeat(np.array([[lo, hi]], dtype=float), N_CABLES, axis=0)
        self._motor_travel.setflags(write=False)
        self._period = config.bus.sync_period
        self._channels = Channels()
        self._devices: dict[int, RemoteDevice] = {}
        self._drives: list[RemoteDevice] = []
        self._drive_by_index: dict[int, RemoteDevice] = {}
        self._sensors = SensorImage(config.limits)
        self._boot_cond = threading.Condition()
        self._stalls = StallLedger(self.clock.now)
        self._tasks: list = []                      # python-can periodic tasks (sync_producer "periodic")
        self._monitor: threading.Thread | None = None
        self._cycler: threading.Thread | None = None
        self._stop_threads = threading.Event()
        self._next_master_hb = 0.0
        self._enabled_wall = math.inf               # monotonic time of the last enable
        self._targets: np.ndarray | None = None     # counts of the 19 drives, sent every cycle while enabled
        self.cycle_overruns = 0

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
        return False

    @property
    def time(self) -> float:
        """Driver time, s (the clock's)."""
        return self.clock.now()

    def _now(self) -> float:
        return self.clock.now()

    def node_ids(self) -> list[int]:
        return [n.id for n in self.config.nodes]

    # ------------------------------------------------------------------ connect / close
    def _open(self) -> None:
        self.clock.restart()
        try:
            self._build()
            self._boot()
            for device in self._devices.values():
                self._configure(device)
            self._start_devices(list(self._devices.values()))
            self._start_cyclic()
            self._prime()
            if self.config.units.force_tare_at_start:
                self._tare()
        except BaseException:
            self._teardown()
            raise

    def _close(self) -> None:
        try:
            self._channels.send_all(NMT_COB_ID, bytes([NMT_PRE_OP, 0]))    # stop the PDOs of every node
        except DriverError as exc:
            logger.warning("disconnect: %s", exc)
        finally:
            self._teardown()

    def _build(self) -> None:
        """Open the channels and know every node on them (nothing is sent yet)."""
        cfg = self.config
        self._channels.open(cfg, self._open_bus)
        self._devices.clear()
        self._sensors.clear()
        for ncfg in cfg.nodes:
            device = RemoteDevice.from_config(ncfg, cfg)
            net = self._channels.networks[ncfg.channel]
            net.add_node(device.remote)
            # Our own heartbeat / EMCY handlers check the frame first, then pass it on to canopen's.
            net.unsubscribe(HEARTBEAT_BASE + ncfg.id, device.remote.nmt.on_heartbeat)
            net.unsubscribe(EMCY_BASE + ncfg.id, device.remote.emcy.on_emcy)
            net.subscribe(HEARTBEAT_BASE + ncfg.id, lambda cid, data, ts, d=device: self._on_heartbeat(d, data, ts))
            net.subscribe(EMCY_BASE + ncfg.id, lambda cid, data, ts, d=device: self._on_emcy(d, data, ts))
            for layout in device.tpdo_layouts(cfg):
                self._sensors.add_tpdo(device, layout)
            self._devices[ncfg.id] = device
        self._drives = [d for d in self._devices.values() if d.is_drive]
        self._drive_by_index = {d.drive_index: d for d in self._drives}
        self._sensors.reset_times()

    def _teardown(self) -> None:
        self._stop_cyclic()
        self._channels.close()

    # ------------------------------------------------------------------ boot and configuration
    def _boot(self) -> None:
        """NMT reset communication on every channel; every node must answer with its boot-up."""
        with self._boot_cond:
            before = {i: d.bootups for i, d in self._devices.items()}
        self._channels.send_all(NMT_COB_ID, bytes([NMT_RESET_COMM, 0]))
        missing = self._wait_bootups(before, list(self._devices), self.config.bus.boot_timeout_s)
        if missing:
            by_channel: dict[str, list[str]] = {}
            for i in missing:
                by_channel.setdefault(self._devices[i].channel, []).append(self._devices[i].label)
            text = "; ".join(f"{ch}: {', '.join(labels)}" for ch, labels in by_channel.items())
            raise DriverError(f"no boot-up within {self.config.bus.boot_timeout_s:g} s from {text} "
                              f"(check power, wiring, bitrate and node ids)")

    def _wait_bootups(self, before: dict[int, int], ids: list[int], timeout: float) -> list[int]:
        """The nodes of ``ids`` that did not boot (again) within ``timeout`` s (wall clock)."""
        end = time.monotonic() + timeout
        with self._boot_cond:
            while True:
                missing = [i for i in ids if self._devices[i].bootups <= before[i]]
                left = end - time.monotonic()
                if not missing or left <= 0:
                    return missing
                self._boot_cond.wait(left)

    def _configure(self, device: RemoteDevice) -> None:
        configure(device, self.config, self.units, self._channels.networks[device.channel], self._on_tpdo)

    def _start_devices(self, devices: list[RemoteDevice]) -> None:
        """NMT start (one broadcast per channel when all its nodes start)."""
        now = self.clock.now()
        for name in self._channels.names():
            on_channel = [d for d in self._devices.values() if d.channel == name]
            chosen = [d for d in devices if d.channel == name]
            if not chosen:
                continue
            if len(chosen) == len(on_channel):
                self._channels.send(name, NMT_COB_ID, bytes([NMT_START, 0]))
            else:
                for d in chosen:
                    self._channels.send(name, NMT_COB_ID, bytes([NMT_START, d.cfg.id]))
            for d in chosen:
                d.expect_operational = True
                d.hb_state = NMT_OPERATIONAL       # as canopen's NmtMaster: the next heartbeat confirms
                d.hb_time = now
                d.started_at = now

    def _prime(self) -> None:
        """Make the first read complete: wait for every TPDO."""
        t0 = time.monotonic()
        while True:
            with self._sensors.lock:
                if np.all(np.isfinite(self._sensors.rx)):
                    return
            if self._stalls.running_time_since(t0) >= max(0.5, 20 * self._period):
                break
            self.clock.wait(self._period, self._cycle)
        silent = sorted({tp.device.label for tp in self._sensors.tpdos if not math.isfinite(self._sensors.rx[tp.k])})
        raise DriverError(f"no PDOs after the start from {', '.join(silent)}")

    def _tare(self) -> None:
        """Re-zero the force channels so that they read the configured reference now."""
        u = self.config.units
        samples = []
        for _ in range(u.force_tare_samples):
            self.clock.wait(self._period, self._cycle)
            with self._sensors.lock:
                samples.append(self._sensors.counts[FORCE].copy())
        zero = np.mean(samples, axis=0) - u.force_tare_reference_n / self.units.force_n_per_count
        self.units = self.units.with_force_zero(zero)
        logger.info("force tare: zero counts %s", np.round(zero, 1).tolist())

    # ------------------------------------------------------------------ the cycle and the monitor
    def _start_cyclic(self) -> None:
        self._next_master_hb = self.clock.now()
        self._stalls.clear()
        if not self.clock.free_running:
            return                                  # a stepped clock: its owner runs every cycle
        self._stop_threads.clear()
        bus = self.config.bus
        periodic = bus.sync_producer == "periodic"
        self._stalls.start(max(0.002, min(0.01, bus.pdo_timeout / 2)), self._period,
                           2 * max(bus.heartbeat_timeout_s, bus.pdo_timeout) + STALL_RESUME_PERIODS * self._period,
                           own_sync=not periodic, warn_above=bus.heartbeat_timeout_s)
        if periodic:
            for net in self._channels.networks.values():
                self._tasks.append(net.send_periodic(SYNC_COB_ID, b"", self._period))
                if bus.master_heartbeat_period_s > 0:
                    self._tasks.append(net.send_periodic(HEARTBEAT_BASE + bus.master_node_id,
                                                         bytes([NMT_OPERATIONAL]), bus.master_heartbeat_period_s))
        else:
            self._cycler = threading.Thread(target=self._run_cycle, name="can-sync", daemon=True)
            self._cycler.start()
        self._monitor = threading.Thread(target=self._run_monitor, name="can-monitor", daemon=True)
        self._monitor.start()

    def _stop_cyclic(self) -> None:
        self._stop_threads.set()
        self._stalls.due = math.inf
        for attr in ("_monitor", "_cycler"):
            thread = getattr(self, attr)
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
        next_t = time.monotonic()
        late = 0
        while not self._stop_threads.is_set():
            now = time.monotonic()
            if now < next_t:
                self._stop_threads.wait(next_t - now)
                continue
            try:
                self._cycle()
            except DriverError:
                pass                                   # recorded as a bus fault; the monitor raises it
            except Exception as exc:  # noqa: BLE001 - never die silently
                logger.exception("CAN cycle: %s", exc)
            next_t += self._period
            behind = time.monotonic() - next_t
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
        with self._sensors.lock:
            targets = self._targets
        if targets is not None:
            self._send_targets(targets)
        self._channels.send_all(SYNC_COB_ID, b"")
        self._stalls.sync_sent()
        if bus.master_heartbeat_period_s > 0 and self.clock.now() >= self._next_master_hb:
            self._next_master_hb = self.clock.now() + bus.master_heartbeat_period_s
            self._channels.send_all(HEARTBEAT_BASE + bus.master_node_id, bytes([NMT_OPERATIONAL]))

    def _run_monitor(self) -> None:
        """Real time: look at the bus every few ms even if the control loop does not read; and
        notice the console's own stalls. Before each step (the wait, taking the driver's lock,
        the poll) the ledger's ``due`` says by when it is back, counted from the last time it
        ran; back later than that by more than a period, the process was stalled."""
        stalls = self._stalls
        period = stalls.monitor_period
        last = self.clock.now()
        while True:
            stalls.due = last + period
            if self._stop_threads.wait(max(last + period - self.clock.now(), 0.0)):
                break
            last = stalls.check_in(last + period)
            stalls.due = last + period              # the lock is waited for at most a period
            if self._lock.acquire(timeout=period):
                try:
                    last = stalls.check_in(last + period)
                    stalls.due = last + period      # a poll takes far less than a period
                    if self._state in (DriverState.INACTIVE, DriverState.ACTIVE):
                        self._poll()
                except Exception as exc:  # noqa: BLE001 - the monitor must not die silently
                    logger.exception("CAN monitor: %s", exc)
                finally:
                    self._lock.release()
            last = stalls.check_in(stalls.due)

    def stalls(self) -> list[tuple[float, float]]:
        """The console's own stalls the monitor saw (driver clock start, duration s), latest last."""
        return self._stalls.intervals()

    # ------------------------------------------------------------------ sending
    def _send_targets(self, counts: np.ndarray) -> None:
        for d in self._drives:
            self._channels.send(d.channel, d.rpdo_target.cob_id, d.rpdo_target.pack((int(counts[d.drive_index]),)))

    # ------------------------------------------------------------------ receive callbacks
    def _on_heartbeat(self, device: RemoteDevice, data, timestamp) -> None:
        now = self.clock.now()
        if len(data) != 1:
            self._sensors.note_malformed(device, f"heartbeat of {len(data)} bytes (expected 1)", now)
            return
        state = data[0] & 0x7F
        with self._sensors.lock:
            device.hb_time = now
            device.hb_state = NMT_PRE_OPERATIONAL if state == NMT_BOOTUP else state
        if state == NMT_BOOTUP:
            with self._boot_cond:
                device.bootups += 1
                device.configured = False
                self._boot_cond.notify_all()
        device.remote.nmt.on_heartbeat(HEARTBEAT_BASE + device.cfg.id, data, timestamp)

    def _on_emcy(self, device: RemoteDevice, data, timestamp) -> None:
        now = self.clock.now()
        if len(data) != 8:
            self._sensors.note_malformed(device, f"EMCY of {len(data)} bytes (expected 8)", now)
            return
        code, register, extra = decode_emcy(data)
        with self._sensors.lock:
            if is_error_reset(code):
                device.emcy_active = None
            else:
                device.emcy_active = (code, register, extra)
                device.emcy_time = now
        try:
            device.remote.emcy.on_emcy(EMCY_BASE + device.cfg.id, data, timestamp)
        except Exception:  # noqa: BLE001 - canopen's log is a convenience
            pass

    def _on_tpdo(self, tp: Tpdo, data) -> None:
        self._sensors.take(tp, data, self.clock.now(), self.units, self._period)

    # ------------------------------------------------------------------ drives
    def _drives_on(self) -> None:
        self._poll()
        if self._latched:
            raise DriverStateError("enable() refused: " + ", ".join(f"{f.code} ({f.source})"
                                                                     for f in self._latched.values()))
        for d in self._drives:                      # the target where the drive is: nothing jumps
            actual = int(d.sdo_read(0x6064))
            d.sdo_write(0x607A, 0, actual)
            with self._sensors.lock:
                if d.drive_index < N_CABLES:
                    self._sensors.counts[MOTOR][d.drive_index] = actual
                else:
                    self._sensors.counts[TABLE][0] = actual
        refused = walk_to_operation_enabled(self._drives, self.config.bus.enable_timeout_s,
                                           self._stalls.running_time_since)
        if refused:
            now = self.clock.now()
            for d, st in refused:
                self.raise_fault(Fault(ENABLE_REFUSED, f"{d.label} did not reach OPERATION ENABLED within "
                                       f"{self.config.bus.enable_timeout_s:g} s per step (stuck in {st})",
                                       d.label, now))
            raise DriverError("enable refused by " + ", ".join(f"{d.label} ({st})" for d, st in refused))
        self._enabled_wall = time.monotonic()

    def _drives_off(self) -> None:
        """Shutdown to every drive by its event-driven controlword RPDO: no waiting, any state."""
        self._enabled_wall = math.inf
        with self._sensors.lock:
            self._targets = None
        for d in self._drives:
            if d.rpdo_control is not None and d.channel in self._channels:
                try:
                    self._channels.send(d.channel, d.rpdo_control.cob_id, d.rpdo_control.pack((CW_SHUTDOWN,)))
                except DriverError:
                    pass                                     # the bus fault is recorded; keep going
        if self._channels.names():
            self.clock.wait_delivered()

    def _write(self, cmd: MotorCommand) -> None:
        """Store the targets; the next bus cycle sends them, just before its SYNC (with python-can's
        periodic SYNC tasks: now)."""
        counts = np.empty(N_CABLES + 1, dtype=np.int64)
        counts[:N_CABLES] = self.units.drive_counts_from_metres(cmd.motor_displacements)
        counts[N_CABLES] = self.units.table_counts_from_metres(cmd.table_target)
        with self._sensors.lock:
            self._targets = counts
        if self._tasks:
            self._send_targets(counts)

    # ------------------------------------------------------------------ reading
    def _read(self) -> SensorFrame:
        self._poll()
        now = self.clock.now()
        # the console's own stalls not counted in the ages, as for staleness
        return self._sensors.frame(now, lambda rx: self._stalls.silence(rx, now), self.config.bus.pdo_timeout,
                                   self.units)

    # ------------------------------------------------------------------ extras
    def bus_statistics(self) -> dict[str, dict[str, int]]:
        """Frames sent and received per channel since connect."""
        return self._channels.statistics()

    def node_states(self) -> dict[int, str]:
        """Last NMT state each node reported (by heartbeat)."""
        with self._sensors.lock:
            return {i: NMT_NAMES.get(d.hb_state, str(d.hb_state)) for i, d in self._devices.items()}
