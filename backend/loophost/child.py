"""The loop process: the control loop and its driver, in a process of their own.

Started by :class:`backend.loophost.client.LoopProcess` (``multiprocessing``, spawned), it

1. makes the real-time settings (:mod:`backend.loophost.realtime`): a death signal from its
   parent, locked memory; the loop thread itself at ``SCHED_FIFO`` priority on the chosen CPUs;
2. connects the driver (the simulated robot device, the CAN bus, or a factory's), clears a
   latched fault its last controller left (the drives brake when their controller goes) and
   starts the :class:`~backend.control.loop.ControlLoop` (hold the measured pose, tension up,
   then the configured mode: the same start as after any reset);
3. publishes every tick into the shared snapshot ring, rings the server's :class:`Doorbell`
   on every ``doorbell_every``-th tick and on a change of state (so that the server's follower
   sleeps until a tick is there, rather than guessing when it will be), and serves the command
   channel: each request is a call of the loop's public methods, answered with its value or its
   error;
4. watches its parent every tick: when the server is gone (its process id changes) it trips a
   protective stop at once, holds for ``HOLD_BEFORE_DRIVES_OFF`` s, turns the drives off,
   closes the driver and exits. An e-stop requested through the ring's counter is taken at the
   next tick, whatever the command channel is doing.

Only this module's :func:`main` runs in the child; it imports nothing of the web side.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from multiprocessing.connection import wait

from drivers import realtime
from backend.loophost.ring import SnapshotRing, Truth

HOLD_BEFORE_DRIVES_OFF = 0.02     # s between the protective stop and the drives off, when the server dies
SWITCH_INTERVAL = 2e-4            # s, Python's thread switch interval here unless the settings say
YOUNG_GC_EVERY = 100              # ticks between two collections of the youngest generation
SERVE_BACKSTOP = 1.0              # s: the command wait's timeout (a request, a signal or the loop wakes it first)


@dataclass(frozen=True)
class LoopSpec:
    """What the loop process needs: JSON-able settings and the names of what it attaches to."""

    ring: str                             # shared memory of the snapshot ring
    driver: str                           # "sim" (the device below), "can", or "module:factory"
    loop_config: dict                     # LoopConfig fields
    robot_params: str | None = None       # TOML path of the controller's model (None: nominal)
    payload_declared: bool = False        # the payload was declared since: ``payload`` replaces the file's
    payload: dict | None = None           # model.params.Payload fields (None: nothing at the tip)
    sim_device: object | None = None      # drivers.sim.device.DeviceSpec when driver == "sim"
    can_config: dict | None = None        # driver == "can": the CanConfig to open (else from the settings)
    settings: dict = field(default_factory=dict)    # the service's settings (CAN config, factories)
    priority: int = 80                    # SCHED_FIFO priority of the loop thread (0: normal)
    cpus: tuple[int, ...] = ()            # CPUs of the loop thread (empty: any)
    lock_memory: bool = True
    cpu_wake_latency_us: int | None = 0   # the PM QoS limit held while the loop runs (None: none)
    idle_pollers: bool = False            # keep the loop's CPUs from halting by idle-priority pollers
    first_tick: int = 1
    report_path: str | None = None        # JSON written at exit: why, and how the robot was left
    doorbell_every: int = 5               # ticks between two rings of the server's doorbell


def poke(fd: int) -> bool:
    """One byte ("look") down the non-blocking pipe ``fd``; False when the pipe did not take it:
    full (its reader is behind, and a byte already waits for it) or its reader closed."""
    try:
        os.write(fd, b"\0")
        return True
    except OSError:                      # BlockingIOError: full; BrokenPipeError: nobody reads
        return False


def drain(fd: int) -> bool:
    """Empty the non-blocking pipe ``fd`` (its bytes say only "look"); False once its write end
    is closed."""
    try:
        while True:
            data = os.read(fd, 4096)
            if not data:
                return False
            if len(data) < 4096:
                return True
    except BlockingIOError:
        return True


class Doorbell:
    """The loop thread's word to the server's follower that a tick it wants is in the ring: one
    byte down a pipe on every ``every``-th tick and on any change of the loop's state. The write
    end is non-blocking: a follower that does not read (stalled, gone) fills the pipe and the
    rings are dropped, never waited for; a closed pipe is left alone. ``fd``: the write end."""

    def __init__(self, fd: int, every: int):
        os.set_blocking(fd, False)
        self.fd = fd
        self.every = max(1, int(every))
        self._state = None
        self.rung = 0
        self.dropped = 0          # rings the pipe did not take (full, or its reader gone)

    def after_publish(self, tick: int, state) -> None:
        """Ring if ``tick`` is one the follower wants or ``state`` changed (the loop thread)."""
        if tick % self.every and state == self._state:
            return
        self._state = state
        if poke(self.fd):
            self.rung += 1
        else:                            # the follower is behind (it reads the newest tick anyway), or gone
            self.dropped += 1


def _make_driver(spec: LoopSpec):
    if spec.driver == "sim":
        from drivers.sim.device_driver import SimDeviceDriver

        return SimDeviceDriver(spec.sim_device)
    if spec.driver == "can":
        from backend.config import Settings
        from drivers.can import CanConfig, CanDriver, from_settings

        if spec.can_config is not None:          # the emulated devices' process, or a given bus
            return CanDriver(CanConfig.model_validate(spec.can_config))
        return from_settings(Settings(**spec.settings))
    import importlib

    from backend.config import Settings

    module_name, _, attr = spec.driver.partition(":")
    return getattr(importlib.import_module(module_name), attr)(Settings(**spec.settings))


class LoopHost:
    """The loop process's side of the boundary: ring publisher, watchdogs, command server."""

    def __init__(self, spec: LoopSpec, conn, doorbell=None):
        """``conn``: the command channel; ``doorbell``: the write end of the follower's doorbell
        pipe (a ``multiprocessing`` connection, written raw), or None."""
        self.spec = spec
        self.conn = conn
        self._doorbell_conn = doorbell               # kept: it owns the file descriptor
        self.doorbell = None if doorbell is None else Doorbell(doorbell.fileno(), spec.doorbell_every)
        self.report = realtime.RealtimeReport()
        self.parent = os.getppid()
        self.ring = SnapshotRing.attach(spec.ring)
        self.ring.records.set("loop_pid", os.getpid())
        self.loop = None
        self.driver = None
        self._estops_seen = self.ring.estop_requests
        self._truth = None
        self._wake_latency_fd: int | None = None     # held open: the CPU wake-up limit lasts while it is
        self._idle_pollers: realtime.IdlePollers | None = None   # with spec.idle_pollers
        self.server_lost_at: float | None = None     # monotonic s
        self.told_to_stop = False                    # SIGTERM: someone (a service manager) stops this process
        # wakes the command wait: the signal handlers' wake-up fd, and the loop thread on noticing
        # the server gone; the wait sleeps otherwise, so that this thread takes the interpreter lock
        # from the loop thread only for a request
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_r, False)
        os.set_blocking(self.wake_w, False)
        self.exit_reason: str | None = None
        self.drives_off_at: float | None = None
        self.drives_off_requested_at: float | None = None
        self.last_server_beat_age: float | None = None

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        from backend.control.loop import ControlLoop, LoopConfig
        from model.params import Payload, RobotParams
        from model.warmup import compile_kernels

        realtime.die_with_parent(self.report)
        # the command thread hands the interpreter back to the loop thread within this (s)
        sys.setswitchinterval(self.spec.settings.get("switch_interval_s") or SWITCH_INTERVAL)
        # process-wide: locked memory, and every thread on the loop's CPUs (the command thread too,
        # so that no process of another CPU can preempt it while it holds the interpreter lock)
        lock = realtime.apply(None, cpus=list(self.spec.cpus) or None, lock_memory=self.spec.lock_memory)
        self.report.memory_locked, self.report.refused = lock.memory_locked, lock.refused
        self._wake_latency_fd, self._idle_pollers = realtime.keep_cpus_awake(
            self.report, self.spec.cpu_wake_latency_us, poll=self.spec.idle_pollers)
        self.report.kernel_model, self.report.kernel = realtime.kernel_preemption()
        params = RobotParams.from_toml(self.spec.robot_params) if self.spec.robot_params else RobotParams()
        if self.spec.payload_declared:
            params = params.model_copy(update={"payload": None if self.spec.payload is None
                                               else Payload(**self.spec.payload)})
        compile_kernels(params)                                            # cached: milliseconds
        # the one full collection, before the driver's threads run (a CAN bus is live from connect)
        realtime.freeze_garbage(self.report)
        self.driver = _make_driver(self.spec)
        self.driver.connect(owner=f"csr-loop-{os.getpid()}")
        if self.driver.faults():
            try:
                self.driver.reset()          # what the last controller's end left latched (brakes on)
            except Exception:  # noqa: BLE001 - a cause still present: the loop starts stopped, and says why
                pass
        capabilities = getattr(self.driver, "capabilities", None)
        self._truth = self.driver.truth if capabilities is not None and capabilities.truth else None
        self.loop = ControlLoop(self.driver, params, LoopConfig(**self.spec.loop_config),
                                first_tick=self.spec.first_tick)
        self.loop.add_listener(self._publish)
        realtime.freeze_new_objects()                                     # no collection: the driver runs
        self.loop.start(thread_started=self._thread_started, before_tick=self._before_tick)

    def _thread_started(self) -> None:
        """In the loop thread: its real-time priority and CPUs (threads it starts inherit them)."""
        got = realtime.apply(self.spec.priority, cpus=list(self.spec.cpus) or None, lock_memory=False)
        self.report.policy, self.report.priority, self.report.cpus = got.policy, got.priority, got.cpus
        self.report.refused += got.refused
        if got.refused:
            print("csr loop: " + "; ".join(got.refused), file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ every tick (loop thread)
    def _before_tick(self) -> None:
        if self.server_lost_at is None and os.getppid() != self.parent:
            self.server_lost_at = time.monotonic()
            self.last_server_beat_age = self.server_lost_at - self.ring.server_heartbeat
            self.loop.trip("server.lost", "the server process died: protective stop, then drives off")
            self._wake()
        requests = self.ring.estop_requests
        if requests != self._estops_seen:
            self._estops_seen = requests
            self.loop.estop("e-stop requested by the server")

    def _publish(self, snap) -> None:
        truth = None
        if self._truth is not None:
            try:
                t = self._truth()
                truth = Truth(t.angles, t.table_position)
            except Exception:  # noqa: BLE001 - no truth this tick
                truth = None
        self.ring.write(snap, time.time(), truth, self.loop.last_compute, self.loop.last_start_wall)
        if self.doorbell is not None:
            self.doorbell.after_publish(snap.tick, snap.state)
        if snap.tick % YOUNG_GC_EVERY == 0:
            realtime.collect_young()

    # ------------------------------------------------------------------ commands (main thread)
    def serve(self) -> None:
        """Answer requests until told to shut down, the channel closes, or the server is lost."""
        self.conn.send(("ready", {"pid": os.getpid(), "realtime": self.report.as_dict()}))
        while self.exit_reason is None:
            if self.server_lost_at is not None:
                self._stop_after_server_loss()
                return
            try:
                ready = wait([self.conn, self.wake_r], timeout=SERVE_BACKSTOP)
                if self.wake_r in ready:
                    drain(self.wake_r)
                if self.conn not in ready:
                    continue
                request = self.conn.recv()
            except (EOFError, OSError):              # a killed server's pipe closes before it is reaped
                if self.server_lost_at is None:
                    self.server_lost_at = time.monotonic()
                    self.last_server_beat_age = self.server_lost_at - self.ring.server_heartbeat
                    self.loop.trip("server.lost", "the server's command channel closed: protective stop")
                continue
            self.conn.send(self._handle(*request))
        self._shutdown()

    def _wake(self) -> None:
        poke(self.wake_w)                        # a full pipe wakes the wait anyway

    def _handle(self, req_id: int, method: str, args: tuple, kwargs: dict):
        try:
            if method == "shutdown":
                self.exit_reason = "stopped by the server"
                return (req_id, "ok", None)
            if method == "status":
                return (req_id, "ok", {"pid": os.getpid(), "realtime": self.report.as_dict()})
            if method not in LOOP_METHODS:
                raise AttributeError(f"the control loop has no command {method!r}")
            value = getattr(self.loop, method)
            if method not in LOOP_PROPERTIES:
                value = value(*args, **kwargs)
            return (req_id, "ok", value)
        except Exception as exc:  # noqa: BLE001 - every refusal goes back, typed, with its message
            return (req_id, "error", type(exc).__name__, str(exc))

    # ------------------------------------------------------------------ the end
    def _stop_after_server_loss(self) -> None:
        deadline = self.server_lost_at + HOLD_BEFORE_DRIVES_OFF
        while time.monotonic() < deadline:
            time.sleep(0.001)
        self.exit_reason = "told to stop (SIGTERM)" if self.told_to_stop else "the server died"
        self._shutdown(hold=False, before_report=None if self.told_to_stop else self._label_server_loss)

    def _label_server_loss(self) -> None:
        """Its death, or only its channel closing (it lives on: the robot is not its any more).
        A killed process's pipe closes a moment before its children are handed to init."""
        deadline = time.monotonic() + 0.5
        while os.getppid() == self.parent and time.monotonic() < deadline:
            time.sleep(0.005)
        if os.getppid() == self.parent:
            self.exit_reason = "the server's command channel closed"

    def _shutdown(self, hold: bool = True, before_report=None) -> None:
        loop = self.loop
        if hold:
            try:
                loop.hold()
                loop.wait_for_tick(loop.snapshot.tick if loop.snapshot else 0, timeout=0.5)
            except Exception:  # noqa: BLE001
                pass
        self.drives_off_requested_at = time.monotonic()
        loop.stop(disable=True)                  # the loop thread joined, then the drives off
        self.drives_off_at = time.monotonic()    # answered (a device that is itself exiting answers late)
        try:
            self.driver.close()
        except Exception:  # noqa: BLE001 - a device already gone
            pass
        if before_report is not None:
            before_report()
        self._write_report()
        self.ring.close()
        if self._wake_latency_fd is not None:
            os.close(self._wake_latency_fd)
            self._wake_latency_fd = None
        if self._idle_pollers is not None:
            self._idle_pollers.stop()
            self._idle_pollers = None

    def _write_report(self) -> None:
        if not self.spec.report_path:
            return
        out = {"exit": self.exit_reason, "pid": os.getpid(), "realtime": self.report.as_dict()}
        if self.server_lost_at is not None:
            out["server_lost"] = {"last_heartbeat_age_s": self.last_server_beat_age,
                                  "drives_off_requested_after_s": (self.drives_off_requested_at
                                                                   or time.monotonic()) - self.server_lost_at,
                                  "drives_off_after_s": (self.drives_off_at or time.monotonic()) - self.server_lost_at}
        snap = self.loop.snapshot if self.loop is not None else None
        if snap is not None:
            out["last_tick"] = snap.tick
            out["state"] = snap.state.value
            out["trips"] = [t.code for t in snap.trips]
        try:
            with open(self.spec.report_path, "w") as f:
                json.dump(out, f, indent=1)
        except OSError:
            pass


#: What the command channel may call on the loop: its command methods, and a few properties.
LOOP_PROPERTIES = frozenset({"gains", "last_reference_id", "tensioning"})
LOOP_METHODS = frozenset({"set_mode", "set_gains", "set_payload", "set_joint_target", "run_trajectory", "hold", "estop",
                          "explain_estop", "reset", "trip"}) | LOOP_PROPERTIES


def main(spec: LoopSpec, conn, doorbell=None) -> None:
    """The loop process (the ``multiprocessing`` target): ``conn`` the command channel,
    ``doorbell`` the write end of the follower's doorbell pipe."""
    host = LoopHost(spec, conn, doorbell)

    def on_signal(signum, frame):        # the parent's death signal, or someone stopping this process
        # the death signal also comes when the server *thread* that started this process ends
        # (Linux ties it to the creating thread): only a changed parent id is the server gone
        if signum == realtime.PARENT_DEATH_SIGNAL and os.getppid() == host.parent:
            return
        if signum == signal.SIGTERM:
            host.told_to_stop = True
        if host.server_lost_at is None:
            host.server_lost_at = time.monotonic()
            host.last_server_beat_age = host.server_lost_at - host.ring.server_heartbeat
            if host.loop is not None:
                why = ("the server process died" if signum == realtime.PARENT_DEATH_SIGNAL
                       else "the loop process was told to stop")
                host.loop.trip("server.lost", f"{why}: protective stop, then drives off")
    signal.signal(signal.SIGINT, signal.SIG_IGN)          # Ctrl-C is the server's to handle
    signal.set_wakeup_fd(host.wake_w, warn_on_full_buffer=False)    # a signal wakes the command wait
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(realtime.PARENT_DEATH_SIGNAL, on_signal)
    try:
        host.start()
    except Exception as exc:  # noqa: BLE001 - the server reports it
        try:
            conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        finally:
            if host.driver is not None:
                try:
                    host.driver.close()
                except Exception:  # noqa: BLE001
                    pass
        return
    host.serve()
