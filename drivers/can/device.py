"""The emulated CAN devices in a process of their own: hardware that outlives its master.

On the in-process ``virtual`` bus the emulated drives die with the process that drives them;
real drives do not. Here :class:`CanEmulatorProcess` runs the
:class:`~drivers.can.emulator.CanEmulator` (every drive and sensor board, backed by the
simulated robot) in a child process, on a CAN bus between the processes of
this host (:mod:`drivers.can.hostbus`, one port per channel), and gives the master a :class:`CanConfig` whose
channels open that bus: the master's :class:`~drivers.can.driver.CanDriver` builds it as it
would for hardware (it does not know the devices are emulated).

In the device process the plant runs in real time on the master's SYNC; when no SYNC comes, an
idle stepper keeps the plant and the devices' heartbeats going on the wall clock, so that the
drives' heartbeat consumers (CiA 301 object 0x1016, set by the master at start-up) see a dead
master and fault (EMCY 0x8130): drives off, brakes holding, as real drives do. A new master
(a restarted loop process) resets and re-enables them.

The process ends with its parent (the service), its drives faulted first, and writes a JSON
report of how it left them.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

from drivers.can.config import CanConfig

MULTICAST_GROUP = "239.74.163.2"          # organisation-local scope; the host bus keeps it on this host
IDLE_CHECK = 0.005                        # s between two looks of the idle stepper


def loopback_config(config: CanConfig, ports: list[int] | None = None) -> CanConfig:
    """``config`` with every channel on a host-local UDP multicast bus (a free port each)."""
    if ports is None:
        ports = [_free_udp_port() for _ in config.channels]
    channels = []
    for ch, port in zip(config.channels, ports):
        channels.append({**ch.model_dump(), "interface": "csr_host", "channel": MULTICAST_GROUP,
                         "options": {"port": port}})
    return config.with_updates(channels=channels)


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bus_kwargs(config: CanConfig) -> dict[str, dict]:
    out = {}
    for ch in config.channels:
        kw = ch.bus_kwargs()
        kw.pop("bitrate", None)
        out[ch.name] = {**kw, "receive_own_messages": False}
    return out


@dataclass(frozen=True)
class EmulatorSpec:
    config: dict                     # the loopback CanConfig, as JSON-able data
    preset: str
    seed: int
    priority: int = 0                # SCHED_FIFO priority of the device process (0: normal)
    cpus: tuple[int, ...] = ()       # CPUs it runs on (empty: any)
    report_path: str | None = None
    parent_pid: int = 0              # the service's process: the devices fault and end when it is gone


def run_emulator(spec: EmulatorSpec, conn) -> None:
    """The device process's main: emulate until the parent goes, SIGTERM, or ``stop``."""
    from drivers.can.emulator import CanEmulator
    from drivers import realtime

    report = realtime.RealtimeReport()
    realtime.die_with_parent(report)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    realtime.apply_or_say("csr can emulator", spec.priority, spec.cpus)
    config = CanConfig.model_validate(spec.config)
    parent = spec.parent_pid or os.getppid()
    stop = threading.Event()
    why = {"exit": None}

    def on_signal(signum, frame):
        if signum == realtime.PARENT_DEATH_SIGNAL and os.getppid() == parent:
            return                       # only the service thread that started this process ended
        why["exit"] = "the service is gone" if signum == realtime.PARENT_DEATH_SIGNAL else "stopped by the service"
        stop.set()
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(realtime.PARENT_DEATH_SIGNAL, on_signal)
    try:
        emu = CanEmulator(config, preset=spec.preset, seed=spec.seed, realtime=True, buses=_bus_kwargs(config))
    except Exception as exc:  # noqa: BLE001 - the service reports it
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    realtime.freeze_startup_objects()               # once, before it says ready: no 30 ms one later
    after = max(3.0 * config.bus.sync_period, 0.02)

    def idle() -> None:
        while not stop.wait(IDLE_CHECK):
            if os.getppid() != parent:
                why["exit"] = "the service is gone"
                stop.set()
                return
            emu.idle_step(time.monotonic(), after)
    stepper = threading.Thread(target=idle, name="can-emulator-idle", daemon=True)
    stepper.start()
    conn.send(("ready", {"pid": os.getpid()}))
    try:
        while not stop.is_set():
            try:
                if not conn.poll(0.05):
                    continue
                method = conn.recv()
            except (EOFError, OSError):
                why["exit"] = why["exit"] or "the service's channel closed"
                break
            if method == "status":
                conn.send(("ok", status_of(emu)))
            elif method == "stop":
                why["exit"] = "stopped by the service"
                conn.send(("ok", None))
                break
            else:
                conn.send(("error", f"no request {method!r}"))
    finally:
        stop.set()
        for d in emu.drives:                   # the service is gone: drives off, brakes holding
            with emu._lock:
                if d.state != "FAULT" and d.alive:
                    d.fault(0x8130, 0x11)
        out = {"exit": why["exit"], **status_of(emu)}
        emu.close()
        if spec.report_path:
            try:
                with open(spec.report_path, "w") as f:
                    json.dump(out, f, indent=1)
            except OSError:
                pass


def status_of(emu) -> dict[str, Any]:
    """Each drive's CiA 402 state and last error code; the plant's drives and simulated time."""
    with emu._lock:
        drives = {str(d.cfg.id): {"state": d.state, "error_code": d.error_code, "label": d.cfg.label}
                  for d in emu.drives}
        truth = emu.sim.truth()
        return {"drives": drives, "plant_drives_on": bool(emu.sim.plant.drives_on), "time": truth.time,
                "table_position": truth.table_position, "angles": truth.angles.tolist()}


class CanEmulatorProcess:
    """The service's handle on the emulated CAN devices in their process.

    ``CanEmulatorProcess(config, preset, seed).start()``; :attr:`master_config` is what the
    master's driver opens; :meth:`status` asks the devices how they are; :meth:`stop` ends them."""

    def __init__(self, config: CanConfig, preset: str = "prototype", seed: int = 0, *, priority: int = 0,
                 cpus=(), report_path=None):
        self.master_config = loopback_config(config)
        self.spec = EmulatorSpec(config=self.master_config.model_dump(mode="json"), preset=preset, seed=seed,
                                 priority=priority, cpus=tuple(cpus), parent_pid=os.getpid(),
                                 report_path=None if report_path is None else str(report_path))
        self._ctx = get_context("spawn")
        self._process = None
        self._conn = None
        self._lock = threading.Lock()

    def start(self, timeout: float = 120.0) -> "CanEmulatorProcess":
        parent, child = self._ctx.Pipe()
        self._process = self._ctx.Process(target=run_emulator, args=(self.spec, child), name="csr-can-emulator",
                                          daemon=True)
        self._process.start()
        child.close()
        if not parent.poll(timeout):
            self._process.kill()
            raise RuntimeError(f"the CAN emulator process did not start in {timeout:g} s")
        kind, info = parent.recv()
        if kind != "ready":
            self._process.join(5)
            raise RuntimeError(f"the CAN emulator process could not start: {info}")
        self._conn = parent
        return self

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def status(self, timeout: float = 2.0) -> dict | None:
        """The devices' states (see :func:`status_of`), or None if the process does not answer."""
        with self._lock:
            if self._conn is None or not self.alive:
                return None
            try:
                self._conn.send("status")
                if not self._conn.poll(timeout):
                    return None
                kind, value = self._conn.recv()
            except (EOFError, OSError):
                return None
        return value if kind == "ok" else None

    def stop(self) -> None:
        with self._lock:
            if self._conn is not None and self.alive:
                try:
                    self._conn.send("stop")
                    self._conn.poll(5.0)
                except (EOFError, OSError):
                    pass
            if self._process is not None:
                self._process.join(10.0)
                if self._process.is_alive():
                    self._process.kill()
                    self._process.join(5.0)
            if self._conn is not None:
                self._conn.close()
                self._conn = None
