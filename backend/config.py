"""The service's settings: one pydantic-settings object, from a TOML file and ``CSR_*`` variables.

Sources, strongest first: keyword arguments (the ``csr serve`` flags), environment variables
``CSR_<FIELD>`` (``CSR_PORT=8001``, ``CSR_TOKEN=...``; lists as JSON), the TOML file named by
``config_file`` or ``CSR_CONFIG`` (top-level keys are the field names), the defaults below.
Every field is documented by its ``description`` (``csr serve --print-config`` shows them all).
SI units; rates in Hz, durations in s.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import (BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict,
                               TomlConfigSettingsSource)

from model.control import ControlMode
from model.gains import GAIN_PRESETS

REPO_ROOT = Path(__file__).resolve().parents[1]


def default_data_dir() -> Path:
    """The data dir the command-line tools use: ``CSR_DATA_DIR`` as ``csr serve`` reads it, else
    ``var/`` in the checkout (:attr:`Settings.data_dir`'s default)."""
    return Path(os.environ.get("CSR_DATA_DIR") or REPO_ROOT / "var")


LOOPBACK_NAMES = ("localhost",)
MIN_REMOTE_TOKEN_LENGTH = 16        # characters of a token that guards a non-loopback bind


class Settings(BaseSettings):
    """Everything ``csr serve`` needs; see the module docstring for where values come from."""

    model_config = SettingsConfigDict(env_prefix="CSR_", extra="forbid", frozen=True,
                                      validate_default=True)

    config_file: Path | None = Field(None, description="TOML file these settings were read from "
                                     "(also from CSR_CONFIG)")
    # --- network
    host: str = Field("127.0.0.1", description="address the HTTP API binds to; a non-loopback "
                      "address requires `token` to be set")
    port: int = Field(8000, ge=1, le=65535, description="TCP port of the HTTP API and the console")
    allowed_origins: list[str] = Field(default_factory=list, description="extra browser origins "
                                       "(e.g. 'http://robot.lab:8000') allowed to open WebSockets; the "
                                       "server's own origin and loopback origins always are")
    allowed_hosts: list[str] = Field(default_factory=list, description="host names (the Host header) this "
                                     "service answers to besides loopback names, IP addresses and the "
                                     "machine's own name, e.g. 'robot.lab' or the name of a TLS reverse "
                                     "proxy; any other Host is refused (DNS rebinding)")
    max_request_bytes: int = Field(1 << 20, ge=1024, le=64 << 20, description="largest request body "
                                   "accepted, bytes; larger ones answer 413 before they are parsed "
                                   "(the e-stop is exempt)")
    # --- robot
    driver: str = Field("sim", description="robot driver: 'sim' (the simulated robot), 'can' (the CAN "
                        "hardware), or 'package.module:factory' (a callable settings -> driver)")
    can_config: Path | None = Field(None, description="CAN driver: its TOML configuration (channels, node ids, "
                                    "PDO mappings, units); the default is drivers/can/robot.toml")
    can_emulate: bool = Field(False, description="CAN driver: emulate every device on python-can's virtual bus, "
                              "backed by the simulated robot (no hardware needed; use a loop rate of 100-200 Hz)")
    can_bus_log: Path | None = Field(None, description="CAN driver: write the raw bus traffic to this .blf/.asc file")
    sim_preset: str = Field("prototype", description="simulator preset (prototype, ideal)")
    sim_seed: int = Field(0, description="seed of the simulated as-built robot and its sensor noise")
    robot_params: Path | None = Field(None, description="TOML file of the robot model used by the "
                                      "controller (RobotParams); the nominal model if unset")
    # --- control loop
    loop_rate_hz: float = Field(500.0, gt=0.0, le=5000.0, description="control loop rate, Hz")
    loop_process: bool = Field(True, description="run the control loop and its driver in a real-time process "
                               "of their own (false: a thread of the server's process, for debugging)")
    loop_priority: int = Field(80, ge=0, le=99, description="SCHED_FIFO priority of the loop thread (0: the "
                               "normal scheduler); refused without root or CAP_SYS_NICE, and said so")
    loop_cpu: list[int] | None = Field(None, description="CPUs the loop process runs on (e.g. [1]), and with it "
                                       "the simulated robot's (or emulated CAN devices') process: a virtual "
                                       "machine's CPU the host stops then stops both, and the loop never ticks "
                                       "on while the device is silent. None: any CPU (on a kernel without "
                                       "preemption a pinned loop waits for the kernel work of whatever else runs "
                                       "on its CPU: its period error p99 beside a software-rendering browser "
                                       "went from 0.1 to 0.47 ms on 2 CPUs)")
    cpu_wake_latency_us: int | None = Field(0, ge=0, le=1_000_000, description="while the loop process "
                                            "runs, idle CPUs wake within this (µs; Linux PM QoS, "
                                            "/dev/cpu_dma_latency, root only; 0: they poll rather than halt); "
                                            "\"off\" (None): the kernel's choice. A halted CPU of a virtual "
                                            "machine takes ~0.1 ms to wake, which a loop sleeping between ticks "
                                            "pays at every tick; this costs power, not CPU time. It acts through "
                                            "the kernel's cpuidle driver: without one /api/health says it has no "
                                            "effect (see idle_pollers)")
    idle_pollers: bool = Field(False, description="while the loop process runs, keep each of its CPUs from "
                               "halting by a process at SCHED_IDLE that spins when nothing else runs: what "
                               "cpu_wake_latency_us 0 does on a kernel without a cpuidle driver. Off: on a "
                               "virtual machine the host reads CPUs kept busy as load and stops them more "
                               "often (measured: p99 wake-up lateness halved, but stalls of both CPUs at once "
                               "of 6-25 ms, which trip or hold the loop, and 2-3x the steal time)")
    loop_spin_s: float = Field(0.0, ge=0.0, le=2e-3, description="s before each tick the loop stops sleeping "
                               "and waits on the clock (0: sleep only). Waking a halted CPU costs ~0.1 ms on a "
                               "virtual machine; spinning buys that back for this fraction of a CPU's time")
    control_mode: ControlMode = Field(ControlMode.DUAL, description="control mode at start: open, single, dual")
    gains: str = Field("tuned", description="gain preset at start: " + ", ".join(GAIN_PRESETS) + ", a gain "
                       "file's preset in data_dir/gains (by its name), or a gain file's path (.toml); a schedule "
                       "is applied at the payload robot_params declares")
    switch_interval_s: float | None = Field(0.0005, gt=0.0, le=0.1, description="Python's thread switch "
                                            "interval (sys.setswitchinterval), s: a short one lets the "
                                            "loop thread take the GIL sooner; None leaves Python's 5 ms")
    gc_freeze: bool = Field(True, description="after start-up, move every object to the garbage collector's "
                            "permanent generation (gc.freeze): a full collection then takes ~1 ms, not ~150 ms "
                            "that would stall the loop")
    move_timeout_s: float = Field(120.0, gt=0.0, description="longest a move-to or path job may take "
                                  "before it fails, s")
    # --- the priorities of the other processes (the loop process's: loop_priority above)
    web_nice: int | None = Field(-5, ge=-20, le=19, description="nice value of the server's process (the web "
                                 "side: API, telemetry, the e-stop's way in, the 3D scene) under the normal "
                                 "scheduler, where permitted (root or CAP_SYS_NICE; else said in /api/health); "
                                 "below 0 it gets a larger share of the CPUs than a browser or a job on the "
                                 "same machine. The jobs that compute run at job_nice, the loop process real "
                                 "time. \"off\" (None): as started")
    job_nice: int = Field(10, ge=0, le=19, description="nice value of the jobs' computing processes "
                        "(experiments, the calibration's fit, tuning and its Ray): they take every CPU they "
                        "get, and yield it to the web side and the robot's processes")
    # --- telemetry and recordings
    ws_compression: bool = Field(False, description="per-message deflate on the WebSocket routes (telemetry, "
                                 "the scene through the API port). Off: deflating each 4.5 KB telemetry "
                                 "frame once per client nearly doubled the frames' latency with 20 clients "
                                 "on 2 cores; on: 2.8x less traffic (1.7 KB a frame), for a slow link")
    telemetry_rate_hz: float = Field(50.0, gt=0.0, le=500.0, description="WebSocket telemetry rate, Hz "
                                     "(a client may ask for less with ?rate=)")
    recording_rate_hz: float = Field(100.0, gt=0.0, le=1000.0, description="rate of the snapshots written "
                                     "to the MCAP recordings, Hz")
    recording_flush_s: float = Field(0.5, gt=0.0, le=1.0, description="a recording is flushed to disk at "
                                     "least this often, s: a killed server loses at most this much")
    record_motion: bool = Field(True, description="record every stretch of motion outside jobs")
    motion_idle_s: float = Field(1.5, ge=0.0, description="a motion recording ends this long after the "
                                 "motion stopped, s")
    data_dir: Path = Field(REPO_ROOT / "var", description="where the job database (jobs.sqlite), the "
                           "recordings (recordings/*.mcap) and the generated token (token) live")
    # --- 3D scene and Foxglove
    viser: bool = Field(True, description="start the viser 3D scene server")
    viser_port: int = Field(0, ge=0, le=65535, description="loopback port of the viser server behind the "
                            "console's /scene/ (browsers reach it through the API's port, with the token "
                            "and the lease checked there); 0: any free port")
    scene_software_fps: float = Field(6.0, ge=0.0, le=240.0, description="the most frames per second "
                                      "the 3D view draws where the browser renders WebGL in software (no "
                                      "GPU: SwiftShader, llvmpipe) while the scene moves by itself (the robot; "
                                      "its updates come at 12/s), leaving CPU to the control service on the "
                                      "same machine; 0: no cap. A view's ?maxFps=N sets its own cap")
    scene_software_interactive_fps: float = Field(24.0, ge=0.0, le=240.0, description="the same while the "
                                                  "operator moves the camera (a button held, the wheel, a key, "
                                                  "a touch) and for 0.5 s after; never below scene_software_fps; "
                                                  "0: no cap then")
    foxglove_port: int | None = Field(8765, ge=0, le=65535, description="loopback port of the Foxglove "
                                      "WebSocket server with the recording channels live (others connect to "
                                      "ws://<host>:<port>/foxglove, where Host and Origin are checked); 0: any "
                                      "free port; None disables it")
    # --- access control
    token: SecretStr | None = Field(None, description="operator token; if unset, one is generated at "
                                    "first start, stored in data_dir/token and printed once")
    lease_timeout_s: float | None = Field(None, gt=0.0, description="a control lease not used for this "
                                          "long lapses, s; None: it lasts until released or taken over")

    @model_validator(mode="after")
    def _known_gains(self) -> "Settings":
        """``gains``: a built-in preset, a gain file's preset in ``data_dir/gains``, or a gain
        file's path (.toml) whose name no other preset has; a file that does not load is named."""
        from model.gain_files import resolve_gains

        if self.gains not in GAIN_PRESETS:
            try:
                resolve_gains(self.gains, self.gains_dir)
            except ValueError as exc:
                raise ValueError(f"gains: {exc}") from None
        return self

    @field_validator("robot_params")
    @classmethod
    def _loadable_robot_params(cls, value: Path | None) -> Path | None:
        if value is not None:
            from model.params import RobotParams

            RobotParams.from_toml(value)          # a ValueError naming the file and the field
        return value

    @field_validator("token")
    @classmethod
    def _usable_token(cls, value: SecretStr | None) -> SecretStr | None:
        if value is None:
            return None
        text = value.get_secret_value()
        if not text.strip():
            raise ValueError("the operator token is empty or blank: set a real one, or unset it to have "
                             "one generated")
        if any(c.isspace() for c in text) or not text.isprintable():
            raise ValueError("the operator token must not contain spaces or control characters")
        return value

    @field_validator("allowed_hosts")
    @classmethod
    def _host_names(cls, value: list[str]) -> list[str]:
        for name in value:
            if not name or any(c in name for c in "/: @") or name != name.strip():
                raise ValueError(f"allowed_hosts: {name!r} is not a host name (give names like "
                                 f"'robot.lab', without scheme or port)")
        return [n.lower() for n in value]

    @field_validator("cpu_wake_latency_us", "web_nice", mode="before")
    @classmethod
    def _wake_limit_off(cls, value):
        """``off`` (or ``none``, or empty) from the environment or a TOML file: no limit (as started)."""
        if isinstance(value, str) and value.strip().lower() in ("", "off", "none", "null"):
            return None
        return value

    @field_validator("driver")
    @classmethod
    def _known_driver(cls, value: str) -> str:
        if value not in ("sim", "can") and ":" not in value:
            raise ValueError(f"unknown driver {value!r}; use 'sim', 'can' or 'package.module:factory'")
        return value

    @model_validator(mode="after")
    def _rates(self) -> "Settings":
        if self.telemetry_rate_hz > self.loop_rate_hz:
            raise ValueError(f"telemetry_rate_hz ({self.telemetry_rate_hz:g}) cannot exceed "
                             f"loop_rate_hz ({self.loop_rate_hz:g})")
        return self

    # ------------------------------------------------------------------ derived
    @property
    def is_loopback(self) -> bool:
        """True when ``host`` only accepts connections from this machine."""
        if self.host in LOOPBACK_NAMES:
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def check_safe_to_serve(self) -> None:
        """Refuse a non-loopback bind without a configured token of at least
        ``MIN_REMOTE_TOKEN_LENGTH`` characters (raises ValueError)."""
        if self.is_loopback:
            return
        if self.token is None:
            raise ValueError(f"refusing to bind to {self.host}: listening beyond this machine requires an "
                             f"operator token to be configured (set CSR_TOKEN or `token` in the config file)")
        if len(self.token.get_secret_value()) < MIN_REMOTE_TOKEN_LENGTH:
            raise ValueError(f"refusing to bind to {self.host}: the operator token is shorter than "
                             f"{MIN_REMOTE_TOKEN_LENGTH} characters, too easy to guess for a network "
                             f"service (e.g. python -c 'import secrets; print(secrets.token_urlsafe(24))')")

    @property
    def recordings_dir(self) -> Path:
        return self.data_dir / "recordings"

    @property
    def database_path(self) -> Path:
        return self.data_dir / "jobs.sqlite"

    @property
    def gains_dir(self) -> Path:
        """Gain files (``csr tune``'s presets, :mod:`model.gain_files`) the console offers."""
        return self.data_dir / "gains"

    @property
    def token_path(self) -> Path:
        return self.data_dir / "token"

    # ------------------------------------------------------------------ sources
    @classmethod
    def settings_customise_sources(cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
                                   env_settings: PydanticBaseSettingsSource,
                                   dotenv_settings: PydanticBaseSettingsSource,
                                   file_secret_settings: PydanticBaseSettingsSource):
        init = getattr(init_settings, "init_kwargs", {}) or {}
        path = init.get("config_file") or os.environ.get("CSR_CONFIG")
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if path:
            path = Path(path)
            if not path.is_file():
                raise FileNotFoundError(f"config file {path} does not exist")
            sources.append(_TomlWithPath(settings_cls, path))
        return tuple(sources)


class _TomlWithPath(TomlConfigSettingsSource):
    """The TOML file source, which also records the file's path in ``config_file``."""

    def __init__(self, settings_cls: type[BaseSettings], path: Path):
        super().__init__(settings_cls, toml_file=path)
        self._path = path

    def __call__(self) -> dict[str, Any]:
        data = dict(super().__call__())
        data.setdefault("config_file", str(self._path))
        return data


def describe_settings() -> str:
    """Every field with its default and description, as TOML comments (for --print-config)."""
    lines = ["# csr serve settings: TOML keys, or environment variables CSR_<KEY>"]
    for name, info in Settings.model_fields.items():
        default = info.get_default(call_default_factory=True)
        if isinstance(default, Path):
            default = str(default)
        if hasattr(default, "value"):
            default = default.value
        lines.append(f"# {info.description}")
        lines.append(f"# {name} = {default!r}" if default is not None else f"# {name} = (unset)")
    return "\n".join(lines)


def realtime_cpus(settings: "Settings") -> tuple[list[int], list[int]]:
    """(CPUs of the loop process, CPUs of the device process) for ``settings.loop_cpu``; an empty
    list: any CPU. The device process (the simulated robot, the emulated CAN devices) runs on the
    loop's CPUs: a virtual machine's CPU that the host stops then stops both together, and the
    loop never sees the device fall silent while it ticks on another CPU."""
    if not settings.loop_cpu:
        return [], []
    loop = list(settings.loop_cpu)
    return loop, list(loop)
