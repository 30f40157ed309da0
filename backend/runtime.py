"""The service's singleton: it owns the driver, the control loop, the recorder, the job runner,
the telemetry hub, the 3D scene and the Foxglove server, and starts and stops them in order.

``Runtime(settings).start()`` brings everything up; ``stop()`` takes it down in reverse (jobs
cancelled and the robot held, recordings closed, the loop joined with the drives disabled,
the driver closed, the ports freed). The FastAPI ``lifespan`` (``backend.app``) calls both.
The control loop's thread owns the driver; everything else reads ``loop.snapshot`` and sends
commands through the loop's public methods.
"""

from __future__ import annotations

import gc
import importlib
import inspect
import sys
import threading
import time

import numpy as np

from backend.auth import LeaseManager, load_or_create_token
from backend.console_state import ConsoleState
from backend.config import Settings
from backend.control.loop import ControlLoop, LoopConfig
from backend.control.snapshot import Snapshot
from backend.jobs.kinds import HANDLERS
from backend.jobs.runner import JobContext, JobRunner
from backend.jobs.store import JobStore
from backend.api.schemas import JobState
from backend.recording import FoxgloveLive, Recorder
from backend.telemetry import TelemetryHub
from model.params import RobotParams
from model.warmup import compile_kernels


def make_driver(settings: Settings):
    """The driver the settings name, connected and (for the simulator) paced to the wall clock."""
    if settings.driver == "sim":
        from drivers.sim.driver import SimDriver

        kwargs = {"seed": settings.sim_seed}
        accepts_realtime = "realtime" in inspect.signature(SimDriver.from_preset).parameters
        if accepts_realtime:
            kwargs["realtime"] = True
        driver = SimDriver.from_preset(settings.sim_preset, **kwargs)
        driver.connect(owner="csr-serve")
        if not accepts_realtime and hasattr(driver, "start_realtime"):
            driver.start_realtime()
        return driver
    if settings.driver == "can":
        try:
            module = importlib.import_module("drivers.can")
        except ImportError as exc:
            raise ValueError(f"the CAN driver is not available ({exc}); use driver = 'sim'") from None
        factory = getattr(module, "from_settings", None) or getattr(module, "CanDriver", None)
        if factory is None:
            raise ValueError("drivers.can has no from_settings() or CanDriver")
        driver = factory(settings) if factory.__name__ == "from_settings" else factory()
        driver.connect(owner="csr-serve")
        return driver
    module_name, _, attr = settings.driver.partition(":")
    factory = getattr(importlib.import_module(module_name), attr)
    driver = factory(settings)
    driver.connect(owner="csr-serve")
    return driver


class TimingMonitor:
    """Wall-clock time of every tick in a ring (a loop listener: O(1)); period errors from it."""

    def __init__(self, period: float, size: int = 60_000):
        self.period = period
        self._t = np.zeros(size)
        self._n = 0

    def on_tick(self, snap: Snapshot) -> None:
        self._t[self._n % len(self._t)] = time.perf_counter()
        self._n += 1

    def window(self, seconds: float) -> np.ndarray:
        """Tick times (s, perf_counter) of the last ``seconds``, oldest first."""
        n = min(self._n, len(self._t))
        end = self._n % len(self._t)
        t = np.concatenate([self._t[end:], self._t[:end]]) if self._n >= len(self._t) else self._t[:n].copy()
        t = t[-n:]
        if len(t) == 0:
            return t
        return t[t >= time.perf_counter() - seconds]

    def errors(self, seconds: float) -> np.ndarray:
        t = self.window(seconds)
        return np.abs(np.diff(t) - self.period) if len(t) > 1 else np.zeros(0)


class Runtime:
    """See the module docstring."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.params = RobotParams.from_toml(settings.robot_params) if settings.robot_params else RobotParams()
        self.driver = None
        self.loop: ControlLoop | None = None
        self.telemetry = TelemetryHub(settings.loop_rate_hz, settings.telemetry_rate_hz)
        self.leases = LeaseManager(settings.lease_timeout_s)
        self.token, self.token_generated = load_or_create_token(
            settings.token.get_secret_value() if settings.token else None, settings.token_path)
        self.store: JobStore | None = None
        self.jobs: JobRunner | None = None
        self.recorder: Recorder | None = None
        self.scene = None
        self.console = ConsoleState()          # the console's tip path draft, obstacles, scene mode
        self.teleop = None                     # backend.teleop.Teleop, once started
        self.foxglove: FoxgloveLive | None = None
        self.timing: TimingMonitor | None = None
        self.started_at: float | None = None
        self.warmup_s: float | None = None     # s the numba kernels took at start (compiled or cached)
        self._previous_switch_interval = sys.getswitchinterval()
        self._lock = threading.Lock()
        self.warnings: list[str] = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Runtime":
        s = self.settings
        s.data_dir.mkdir(parents=True, exist_ok=True)
        if s.switch_interval_s is not None:
            sys.setswitchinterval(s.switch_interval_s)
        self.store = JobStore(s.database_path)
        try:
            try:                               # no request waits for the numba compiler
                self.warmup_s = compile_kernels(self.params)
            except Exception as exc:  # noqa: BLE001 - the kernels then compile on first use
                self.warnings.append(f"kernel warm-up failed: {exc!r}")
            self.driver = make_driver(s)
            config = LoopConfig(rate_hz=s.loop_rate_hz, mode=s.control_mode, gains=s.gains)
            self.loop = ControlLoop(self.driver, self.params, config)
            self.timing = TimingMonitor(self.loop.period)
            self.loop.add_listener(self.timing.on_tick)
            self.loop.add_listener(self.telemetry.on_tick)
            self.loop.start()
            if s.foxglove_port is not None:
                try:
                    self.foxglove = FoxgloveLive(s.host, s.foxglove_port)
                except Exception as exc:  # noqa: BLE001 - Foxglove is an extra; the console still runs
                    self.warnings.append(f"Foxglove server not started on port {s.foxglove_port}: {exc}")
            self.recorder = Recorder(self.loop, s.recordings_dir, rate_hz=s.recording_rate_hz,
                                     flush_s=s.recording_flush_s, record_motion=s.record_motion,
                                     motion_idle_s=s.motion_idle_s, live=self.foxglove)
            self.recorder.start()
            self.jobs = JobRunner(self, self.store, HANDLERS, on_start=self._job_started, on_end=self._job_ended)
            self.jobs.start()
            from backend.teleop import Teleop

            self.teleop = Teleop(self)
            if s.viser:
                from backend.console_scene import ConsoleScene

                try:
                    self.scene = ConsoleScene(self, s.host, s.viser_port)
                except Exception as exc:  # noqa: BLE001
                    self.warnings.append(f"3D scene not started: {exc}")
            if s.gc_freeze:
                gc.collect()
                gc.freeze()
            self.started_at = time.time()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Everything down, in reverse order; safe to call twice and after a failed start."""
        with self._lock:
            if self.teleop is not None:
                self.teleop.close()            # ends a session and holds; refuses new ones
            if self.jobs is not None:
                self.jobs.stop()
                self.jobs = None
            if self.scene is not None:
                self.scene.stop()
                self.scene = None
            if self.loop is not None:
                try:
                    self.loop.hold()
                    self.loop.wait_for_tick(self.loop.snapshot.tick if self.loop.snapshot else 0, timeout=0.5)
                except Exception:  # noqa: BLE001
                    pass
            if self.recorder is not None:
                self.recorder.stop()
                self.recorder = None
            if self.foxglove is not None:
                try:
                    self.foxglove.stop()
                finally:
                    self.foxglove = None
            self.telemetry.detach()
            if self.loop is not None:
                self.loop.stop(disable=True)
                self.loop = None
            if self.driver is not None:
                try:
                    if hasattr(self.driver, "stop_realtime"):
                        self.driver.stop_realtime()
                    self.driver.close()
                finally:
                    self.driver = None
            if self.store is not None:
                self.store.close()
                self.store = None
            sys.setswitchinterval(self._previous_switch_interval)
            if self.settings.gc_freeze:
                gc.unfreeze()

    # ------------------------------------------------------------------ actions
    def estop(self, reason: str) -> None:
        """Drives off now; the running robot job fails and queued robot jobs are cancelled."""
        self.loop.estop(reason)
        if self.teleop is not None:
            self.teleop.end(f"e-stop: {reason}", hold=False)
        if self.jobs is not None:
            self.jobs.abort_robot_jobs(f"e-stop: {reason}")
        if self.recorder is not None:
            self.recorder.event("estop", reason)

    def _job_started(self, ctx: JobContext) -> None:
        if self.scene is not None and hasattr(self.scene, "job_started"):
            self.scene.job_started(ctx.job)          # the 3D scene traces an executed path
        lane = self.jobs.lane_of(ctx.job.kind, ctx.job.params)
        if lane == "robot" and self.recorder is not None:
            ctx.recording = self.recorder.begin(ctx.job.id, {"kind": ctx.job.kind, "operator": ctx.job.operator or ""})
            self.store.update(ctx.job.id, recording=ctx.recording)

    def _job_ended(self, ctx: JobContext, state: JobState, message: str) -> None:
        if self.scene is not None and hasattr(self.scene, "job_ended"):
            self.scene.job_ended(ctx.job, state)     # the 3D scene draws a planned path
        if ctx.recording and self.recorder is not None:
            self.recorder.end(ctx.job.id, f"job {ctx.job.id} {state.value}: {message}")
