"""The service's singleton: it owns the control loop (in a process of its own), the recorder,
the job runner, the telemetry hub, the 3D scene and the Foxglove server, and starts and stops
them in order.

``Runtime(settings).start()`` brings everything up; ``stop()`` takes it down in reverse (jobs
cancelled and the robot held, recordings closed, the loop process ended with the drives
disabled, the simulated robot's process ended, the ports freed). The FastAPI ``lifespan``
(``backend.app``) calls both.

The loop and its driver run in the loop process (:mod:`backend.loophost`): everything here
reads ``loop.snapshot`` and sends commands through ``loop``'s public methods, the same as
those of an in-process :class:`~backend.control.loop.ControlLoop` (``loop_process = false``,
for debugging). The simulated robot runs in a process of its own too, as hardware would:
it outlives a loop process that dies (:mod:`drivers.sim.device`).
"""

from __future__ import annotations

import gc
import importlib
import logging
import sys
import threading
import time

from backend.auth import LeaseManager, load_or_create_token
from backend.console_state import ConsoleState
from backend.config import Settings, realtime_cpus
from backend.control.loop import ControlLoop, LoopCommandError, LoopConfig
from backend.control.snapshot import LoopState
from backend.loophost.child import LoopSpec
from backend.loophost.client import LoopProcess
from backend.jobs.kinds import HANDLERS
from backend.jobs.model import JobState
from backend.jobs.runner import JobContext, JobRunner
from backend.jobs.store import JobStore
from backend.recording import FoxgloveLive, Recorder
from backend.scene import ConsoleScene, SceneSessions
from backend.telemetry import TelemetryHub
from model.gain_files import GainPreset, gain_library, resolve_gains, unknown_preset_message
from model.gains import ControlGains
from model.params import Payload, RobotParams
from model.warmup import compile_kernels

log = logging.getLogger("csr")
ESTOP_CONFIRM_WAIT = 1.0         # s to wait for the loop's published state to show an e-stop latched
CUSTOM_GAINS = "custom"          # what ``Runtime.gains_in_use`` says of gains set by value


class UnknownGainPreset(ValueError):
    """No preset of that name (the message names it, the presets there are, the broken files)."""


def make_driver(settings: Settings):
    """The driver the settings name, connected, for a loop in this process (``loop_process =
    false``): the simulator paced to the wall clock, the CAN driver, or a factory's."""
    if settings.driver == "sim":
        from drivers.sim.driver import SimDriver

        driver = SimDriver.from_preset(settings.sim_preset, seed=settings.sim_seed, realtime=True)
    elif settings.driver == "can":
        from drivers.can import from_settings

        driver = from_settings(settings)
    else:
        module_name, _, attr = settings.driver.partition(":")
        driver = getattr(importlib.import_module(module_name), attr)(settings)
    driver.connect(owner="csr-serve")
    return driver


class Runtime:
    """See the module docstring."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.params = RobotParams.from_toml(settings.robot_params) if settings.robot_params else RobotParams()
        self.driver = None                     # only with loop_process = false: the loop process owns it
        self.loop: LoopProcess | ControlLoop | None = None
        self.device = None                     # the simulated robot's process (driver = "sim")
        self.can_emulator = None               # the emulated CAN devices' process (driver = "can", emulated)
        self.telemetry = TelemetryHub(settings.loop_rate_hz, settings.telemetry_rate_hz,
                                      wall_time=lambda: None if self.loop is None else self.loop.wall_time,
                                      params=self.params, tension_window=self.tension_window)
        self.leases = LeaseManager(settings.lease_timeout_s, on_change=self._lease_changed)
        self.token, self.token_generated = load_or_create_token(
            settings.token.get_secret_value() if settings.token else None, settings.token_path)
        self.scene_sessions = SceneSessions(self.leases)   # who may act in the 3D scene
        self.store: JobStore | None = None
        self.jobs: JobRunner | None = None
        self.recorder: Recorder | None = None
        self.scene = None
        self.console = ConsoleState()          # the console's tip path draft, obstacles, scene mode
        self.teleop = None                     # backend.teleop.Teleop, once started
        self.follow_teleop = None              # backend.teleop_follow.FollowTeleop, once started
        self.last_route = None                 # backend.jobs.kinds.Route of the last executed tip path
        self.foxglove: FoxgloveLive | None = None
        self.started_at: float | None = None
        self.warmup_s: float | None = None     # s the numba kernels took at start (compiled or cached)
        self._previous_switch_interval = sys.getswitchinterval()
        self._gc_threshold: tuple[int, int, int] | None = None     # while full collections are held off
        self._lock = threading.Lock()
        self.warnings: list[str] = []
        #: the server process's nice value as ``csr serve`` set it (``{"nice", "refused"}``; None:
        #: not set by this process, e.g. a runtime inside a test)
        self.web_priority: dict | None = None
        self.startup_gains: GainPreset | None = None       # the preset ``settings.gains`` names, once started
        self._gains_applied: tuple[str, ControlGains] | None = None   # (name or "custom", gains) last set

    # ------------------------------------------------------------------ gains
    @property
    def payload_kg(self) -> float:
        """The payload mass the controller's robot model declares, kg (0 without one)."""
        return self.params.payload.mass if self.params.payload is not None else 0.0

    def gain_presets(self) -> tuple[dict[str, GainPreset], list[str]]:
        """The presets on offer (built-in, the gain files of ``settings.gains_dir``, the start-up
        preset if it came from a file elsewhere), and the messages of the files that do not load."""
        errors: list[str] = []
        presets = gain_library(self.settings.gains_dir, errors=errors)
        start = self.startup_gains
        if start is not None and start.name not in presets:
            presets[start.name] = start
        return presets, errors

    def set_gains(self, gains: ControlGains, name: str = CUSTOM_GAINS) -> None:
        """Give the loop ``gains``; ``name``: the preset they are (``custom`` for values)."""
        self.loop.set_gains(gains)
        self._gains_applied = (name, gains)

    def use_gain_preset(self, name: str) -> ControlGains:
        """Apply the preset ``name`` (a schedule at the declared payload); :class:`UnknownGainPreset`
        if there is none of that name."""
        presets, errors = self.gain_presets()
        if name not in presets:
            raise UnknownGainPreset(unknown_preset_message(name, presets, errors))
        gains = presets[name].for_payload(self.payload_kg)
        self.set_gains(gains, name)
        return gains

    def gains_in_use(self, gains: ControlGains, presets: dict[str, GainPreset] | None = None) -> str:
        """The name of the preset the loop's ``gains`` are: the one last applied while the loop
        still has its gains, else (a new loop process after a reset) the preset they equal, else
        ``custom``."""
        if self._gains_applied is not None and self._gains_applied[1] == gains:
            return self._gains_applied[0]
        for name, preset in (self.gain_presets()[0] if presets is None else presets).items():
            if preset.for_payload(self.payload_kg) == gains:
                return name
        return CUSTOM_GAINS

    def declare_payload(self, payload: Payload | None) -> ControlGains:
        """Tell the loop what the arm now carries at its tip (None: nothing): its inverse dynamics
        count it from the next tick, and a schedule preset in use is read again at the new mass.
        LoopCommandError (nothing changed) when the loop refuses it. Returns the gains in use."""
        presets = self.gain_presets()[0]
        in_use = self.gains_in_use(self.loop.gains, presets)
        self.params = self.loop.set_payload(payload)
        preset = presets.get(in_use)
        if preset is not None and preset.schedule is not None:
            gains = preset.for_payload(self.payload_kg)
            self.set_gains(gains, in_use)
            return gains
        return self.loop.gains

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Runtime":
        s = self.settings
        s.data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        if s.switch_interval_s is not None:
            sys.setswitchinterval(s.switch_interval_s)
        self.store = JobStore(s.database_path)
        try:
            try:                               # no request waits for the numba compiler
                self.warmup_s = compile_kernels(self.params)
            except Exception as exc:  # noqa: BLE001 - the kernels then compile on first use
                self.warnings.append(f"kernel warm-up failed: {exc!r}")
            self._freeze_garbage(full=True)    # the big collection, before any real-time thread runs
            preset = self.startup_gains = resolve_gains(s.gains, s.gains_dir)   # checked by Settings
            gains = preset.for_payload(self.payload_kg)     # a schedule at the declared payload
            # the loop starts with them (a built-in preset by name, so a new loop process has it too)
            config = LoopConfig(rate_hz=s.loop_rate_hz, mode=s.control_mode, spin_s=s.loop_spin_s,
                                gains=preset.name if preset.path is None else gains)
            self.loop = self._start_loop(config) if s.loop_process else self._in_process_loop(config)
            self._gains_applied = (preset.name, gains)
            self.loop.add_listener(self.telemetry.on_tick)
            if s.foxglove_port is not None:
                try:
                    self.foxglove = FoxgloveLive("127.0.0.1", s.foxglove_port)   # browsers: /foxglove
                except Exception as exc:  # noqa: BLE001 - Foxglove is an extra; the console still runs
                    self.warnings.append(f"Foxglove server not started on port {s.foxglove_port}: {exc}")
            self.recorder = Recorder(self.loop, s.recordings_dir, rate_hz=s.recording_rate_hz,
                                     flush_s=s.recording_flush_s, record_motion=s.record_motion,
                                     motion_idle_s=s.motion_idle_s, live=self.foxglove,
                                     robot_params=self.params)
            self.recorder.start()
            self.jobs = JobRunner(self, self.store, HANDLERS, on_start=self._job_started, on_end=self._job_ended)
            self.jobs.start()
            from backend.teleop import Teleop
            from backend.teleop_follow import FollowTeleop

            self.teleop = Teleop(self)
            self.follow_teleop = FollowTeleop(self)
            if s.viser:
                try:
                    self.scene = ConsoleScene(self, s.host, s.viser_port)
                except Exception as exc:  # noqa: BLE001
                    self.warnings.append(f"3D scene not started: {exc}")
            self._freeze_garbage(full=False)   # start-up's objects since, unwalked: the driver runs
            if not s.loop_process:
                self.loop.start()
            self.started_at = time.time()
        except BaseException:
            self.stop()
            raise
        return self

    def _start_loop(self, config: LoopConfig) -> LoopProcess:
        """The loop process (and, for the simulated robot, its device process first)."""
        s = self.settings
        device = None
        loop_cpus, device_cpus = realtime_cpus(s)
        device_priority = max(s.loop_priority - 10, 0)      # below the loop: it must not delay a tick
        if s.driver == "sim":
            from drivers.sim.device import SimDeviceProcess

            self.device = device = SimDeviceProcess(s.sim_preset, s.sim_seed,
                                                    priority=device_priority, cpus=device_cpus,
                                                    sensor_rate_hz=min(s.loop_rate_hz, 1000.0),
                                                    report_path=s.data_dir / "sim-device.json").start(wait=False)
        can_config = None
        if s.driver == "can":
            from drivers.can import settings_config

            can_cfg, emulated = settings_config(s)
            if emulated:                           # the devices outlive the loop process, as hardware does
                from drivers.can.device import CanEmulatorProcess

                self.can_emulator = CanEmulatorProcess(can_cfg, s.sim_preset, s.sim_seed,
                                                       priority=device_priority, cpus=device_cpus,
                                                       report_path=s.data_dir / "can-emulator.json").start()
                can_config = self.can_emulator.master_config.model_dump(mode="json")
        spec = LoopSpec(ring="", driver=s.driver, loop_config=config.model_dump(mode="json"), can_config=can_config,
                        robot_params=None if s.robot_params is None else str(s.robot_params),
                        sim_device=None if device is None else device.spec,
                        settings=s.model_dump(mode="json", exclude={"token"}),
                        priority=s.loop_priority, cpus=tuple(loop_cpus),
                        cpu_wake_latency_us=s.cpu_wake_latency_us, idle_pollers=s.idle_pollers,
                        report_path=str(s.data_dir / "loop-exit.json"))
        loop = LoopProcess(spec, self.params, config, on_lost=self._loop_lost)
        try:
            loop.start()
        except BaseException:
            loop.stop()
            raise
        refused = loop.realtime.get("refused") or []
        if refused:
            self.warnings.append("the control loop runs without some real-time settings: " + "; ".join(refused))
        # the kernel's preemption model as the loop process read it (its real-time report)
        if loop.realtime.get("policy") != "other" and loop.realtime.get("kernel_model") in ("none", "voluntary"):
            self.warnings.append(f"the control loop runs at real-time priority, but {loop.realtime['kernel']}")
        return loop

    def _in_process_loop(self, config: LoopConfig) -> ControlLoop:
        self.driver = make_driver(self.settings)
        return ControlLoop(self.driver, self.params, config)

    def _loop_lost(self, why: str) -> None:
        """The loop process died: say so, end what was moving (the drives brake by themselves)."""
        log.error(why)
        if self.teleop is not None:
            self.teleop.end(why, stop=False)
        if self.follow_teleop is not None:
            self.follow_teleop.end(why, stop=False)
        if self.jobs is not None:
            self.jobs.abort_robot_jobs(why)
        if self.recorder is not None:
            self.recorder.event("loop.lost", why)

    def _freeze_garbage(self, full: bool) -> None:
        """Collect, then move every object to the permanent generation (``gc_freeze``): later full
        collections then walk only what is new (~1 ms instead of ~150 ms of a stalled interpreter).

        ``full``: a full collection first (100-300 ms holding the GIL: only while nothing real-time
        runs), then none until the second call: an automatic one would stall the driver's threads,
        which run from the driver's connect on (the CAN bus: SYNC, heartbeats, emulated devices).
        Not ``full``: the young generations only (milliseconds); start-up's objects that reached
        the old generation meanwhile are frozen unwalked (measured: ~46,000 garbage, ~5 MB, once).
        """
        if not self.settings.gc_freeze:
            return
        if full:
            gc.collect()
            self._gc_threshold = gc.get_threshold()
            gc.set_threshold(self._gc_threshold[0], self._gc_threshold[1], 1 << 30)   # no full ones
        else:
            gc.collect(1)
        gc.freeze()
        if not full and self._gc_threshold is not None:
            gc.set_threshold(*self._gc_threshold)

    def stop(self) -> None:
        """Everything down, in reverse order; safe to call twice and after a failed start."""
        with self._lock:
            if self.teleop is not None:
                self.teleop.close()            # ends a session and holds; refuses new ones
            if self.follow_teleop is not None:
                self.follow_teleop.close()     # ends a session, stopping along the path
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
                if isinstance(self.loop, LoopProcess):
                    self.loop.stop()            # hold, drives off, the process ended
                else:
                    self.loop.stop(disable=True)
                self.loop = None
            if self.device is not None:
                self.device.stop()              # brakes on, its process ended
                self.device = None
            if self.can_emulator is not None:
                self.can_emulator.stop()        # drives faulted (brakes), its process ended
                self.can_emulator = None
            if self.driver is not None:
                try:
                    self.driver.close()
                finally:
                    self.driver = None
            if self.store is not None:
                self.store.close()
                self.store = None
            sys.setswitchinterval(self._previous_switch_interval)
            if self.settings.gc_freeze:
                gc.unfreeze()
                if self._gc_threshold is not None:
                    gc.set_threshold(*self._gc_threshold)

    # ------------------------------------------------------------------ actions
    def estop(self, reason: str) -> None:
        """Drives off now; then the running robot job fails and queued robot jobs are cancelled."""
        self.estop_drives()
        self.estop_followup(reason)

    def estop_drives(self) -> None:
        """The stop itself, and nothing else: drives off, latched until reset (microseconds; the
        e-stop route calls it on the event loop, never queued behind a thread pool). The loop
        process takes it at its next tick from the ring's e-stop counter."""
        self.loop.request_estop()

    def tension_window(self) -> tuple[float, float] | None:
        """(T_min, T_max) N of the supervisor: a cable below T_min is slack, at T_max overloaded
        (the console's bars, the scene's colours and the telemetry's tension classes)."""
        if self.loop is None:
            return None
        limits = self.loop.limits
        return limits.min_tension, limits.max_tension or self.params.max_tension

    def estop_followup(self, reason: str, confirm_within: float = ESTOP_CONFIRM_WAIT) -> bool:
        """After the stop: the reason recorded with it, teleoperation ends, robot jobs fail or are
        cancelled, the recording notes it. True once the loop's published state shows the latch
        (within ``confirm_within`` s), so that an answer "latched" is what a reader then sees."""
        try:
            self.loop.explain_estop(reason)
        except LoopCommandError:              # a lost loop process: the stop is the drives' own
            pass
        if self.teleop is not None:
            self.teleop.end(f"e-stop: {reason}", stop=False)
        if self.follow_teleop is not None:
            self.follow_teleop.end(f"e-stop: {reason}", stop=False)
        if self.jobs is not None:
            self.jobs.abort_robot_jobs(f"e-stop: {reason}")
        if self.recorder is not None:
            self.recorder.event("estop", reason)
        deadline = time.monotonic() + confirm_within
        snap = self.loop.snapshot
        while snap is None or snap.state is not LoopState.ESTOP:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            snap = self.loop.wait_for_tick(-1 if snap is None else snap.tick, timeout=left)
        return True

    def _lease_changed(self, kind: str, lease, previous) -> None:
        """Every change of the control lease's holder is logged, and noted in the recording."""
        if kind == "takeover":
            text = f"control lease taken over by {lease.operator!r} from {previous.operator!r}"
        elif kind == "taken":
            text = f"control lease taken by {lease.operator!r}"
        else:
            text = f"control lease released by {previous.operator!r}"
        (log.warning if kind == "takeover" else log.info)(text)
        if self.recorder is not None:
            self.recorder.event("lease", text)

    def _job_started(self, ctx: JobContext) -> None:
        if self.scene is not None:
            self.scene.job_started(ctx.job)          # the 3D scene traces an executed path
        lane = self.jobs.lane_of(ctx.job.kind, ctx.job.params)
        if lane == "robot" and self.recorder is not None:
            ctx.recording = self.recorder.begin(ctx.job.id, {"kind": ctx.job.kind, "operator": ctx.job.operator or ""})
            self.store.update(ctx.job.id, recording=ctx.recording)

    def _job_ended(self, ctx: JobContext, state: JobState, message: str) -> None:
        if self.scene is not None:
            self.scene.job_ended(ctx.job, state)     # the 3D scene draws a planned path
        if ctx.recording and self.recorder is not None:
            self.recorder.end(ctx.job.id, f"job {ctx.job.id} {state.value}: {message}")
