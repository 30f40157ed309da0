"""Request and response models of the HTTP API (the streamed messages are :mod:`backend.wire`'s).

The API is SI: angles in rad, lengths in m, tensions in N, times in s. A field in degrees says
so in its name (``_deg``). Joint angles are 6 rows ``[alpha_i, beta_i]``, joint 1 first; cable
vectors have 18 entries, C1 first.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from backend.jobs.model import Job, JobState  # noqa: F401 - the API's job models are the domain's
from backend.wire import Snapshot  # the streamed messages are one schema for the wire
from model.gain_files import PRESET_NAME
from model.gains import GAIN_PRESETS

Finite = Annotated[float, Field(allow_inf_nan=False)]
Row = Annotated[list[Finite], Field(min_length=2, max_length=2)]
JointAngles = Annotated[list[Row], Field(min_length=6, max_length=6, description="6 rows [alpha_i, beta_i], rad")]
JointAnglesDeg = Annotated[list[Row], Field(min_length=6, max_length=6, description="6 rows [alpha_i, beta_i], deg")]
CableVector = Annotated[list[float | None], Field(min_length=18, max_length=18)]
Point3 = Annotated[list[Finite], Field(min_length=3, max_length=3, description="x, y, z in m")]
Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[\w.@\-]([\w .@\-]*[\w.@\-])?$",
                            description="letters, digits, '_', '.', '@', '-' and inner spaces")]


class Request(BaseModel):
    """A request body: unknown fields are refused, and types are strict (no "0.01" for a
    number, no 1.0 for an integer, no "true" for a boolean)."""

    model_config = ConfigDict(extra="forbid", strict=True)


# ============================================================================ state
class LeaseInfo(BaseModel):
    operator: str = Field(description="who holds the control lease")
    since: float = Field(description="when it was taken, s since the epoch")


class RecorderStats(BaseModel):
    recorded: int = Field(description="snapshots written to recordings since the service started")
    dropped: int = Field(description="snapshots the recorder should have written but lost (it fell more "
                                     "than the ring's length behind the loop); 0 is the norm")


class LoopProcessStatus(BaseModel):
    alive: bool = Field(description="the loop process runs")
    pid: int | None = None
    lost: str | None = Field(None, description="why it does not, in plain words (reset starts a new one)")
    restarts: int = Field(0, description="loop processes started by a reset after one died")
    lost_at: float | None = Field(None, description="when the server noticed it died (monotonic clock, s)")
    noticed_after_s: float | None = Field(None, description="s from its last tick to the server noticing")
    realtime: dict[str, Any] = Field(default_factory=dict, description="scheduling policy and priority, "
                                     "CPUs, locked memory, garbage collector; 'refused': what the OS refused")


class StateResponse(BaseModel):
    snapshot: Snapshot | None = Field(description="latest snapshot (null before the first tick)")
    lease: LeaseInfo | None = Field(description="who holds the control lease (null: free)")
    active_jobs: list[str] = Field(description="ids of the running jobs")
    recording: str | None = Field(description="name of the recording being written, if any")
    recorder: RecorderStats | None = None
    loop_process: LoopProcessStatus | None = Field(None, description="the loop process (null: the loop runs "
                                                                      "in the server's process)")


class RobotInfo(BaseModel):
    angle_names: list[str] = Field(description="alpha_1, beta_1, ..., beta_6")
    joint_limits: list[list[list[float]]] = Field(description="6 x 2 x [lower, upper], rad")
    table_travel: list[float] = Field(description="[lower, upper], m")
    link_lengths: list[float] = Field(description="l_0..l_6, m")
    loop_rate_hz: float
    modes: list[str]
    gain_presets: list[str] = Field(description="built-in gain presets and the gain files' in data_dir/gains")
    driver: str


class LoopTiming(BaseModel):
    """Period error |measured period - nominal| of the control loop over a recent window."""

    window_s: float = Field(description="length of the window, s")
    ticks: int
    period: float = Field(description="nominal period, s")
    error_p50: float = Field(description="median period error, s")
    error_p99: float
    error_max: float
    late: int = Field(description="ticks in the window that came more than a whole period late")
    compute_p50: float = Field(description="median tick compute time (sense to command), s")
    compute_p99: float
    compute_max: float
    overruns: int = Field(description="overruns since the loop started")


# ============================================================================ commands
class ModeRequest(Request):
    mode: Literal["open", "single", "dual"]


class JointTargetRequest(Request):
    """A joint target, in rad (``angles``) or in degrees (``angles_deg``); exactly one of them."""

    angles: JointAngles | None = None
    angles_deg: JointAnglesDeg | None = None
    table: Finite | None = Field(None, description="sliding-table target, m (unchanged if null)")

    @model_validator(mode="after")
    def _one(self) -> "JointTargetRequest":
        if (self.angles is None) == (self.angles_deg is None):
            raise ValueError("give exactly one of 'angles' (rad) and 'angles_deg' (deg)")
        return self

    def radians(self) -> list[list[float]]:
        import math

        if self.angles is not None:
            return self.angles
        return [[math.radians(a), math.radians(b)] for a, b in self.angles_deg]


class TipTargetRequest(Request):
    position: Point3 = Field(description="tip target in the world frame (x_arm + table X), m")
    table: Finite | None = Field(None, description="sliding-table position to solve at, m (current if null)")
    direction: Point3 | None = Field(None, description="tip direction (the last link's axis), any length; "
                                     "free if null")


class EstopRequest(Request):
    reason: str = Field("e-stop pressed", max_length=200)


class CommandResponse(BaseModel):
    accepted: bool = True
    message: str = ""
    tick: int | None = Field(None, description="tick of the snapshot when the command was queued")
    reference_id: int | None = Field(None, description="a move's or a hold's reference: it is done when a "
                                     "snapshot (/api/state) has reference_id at least this and reference_done "
                                     "(a snapshot read just after the command may still be from before it)")


class GainsModel(Request):
    """Gains of eqs 29-34; each one value for all cables or a list of 18 (m/N for k_pf, k_df; m for clamps)."""

    k_pf: float | list[float] | None = None
    k_df: float | list[float] | None = None
    e1_clamp: float | list[float] | None = None
    k_pp: float | list[float] | None = None
    k_dp: float | list[float] | None = None
    e2_clamp: float | list[float] | None = None
    k_pa: float | list[float] | None = None
    k_da: float | list[float] | None = None
    k_ia: float | list[float] | None = None
    rho: float | list[float] | None = None
    preload: bool | None = None
    force_error: Literal["cable", "joint_common"] | None = Field(
        None, description="what the force loop acts on: each cable's error, or each joint's common mode")


class GainsRequest(Request):
    """Either a preset by name, or gains (fields left out keep their current values)."""

    preset: str | None = Field(None, max_length=200, description="gain preset name: built-in, or a gain file's in "
                               "data_dir/gains (see GET /api/gains); a schedule is applied at the declared payload")
    gains: GainsModel | None = None

    @model_validator(mode="after")
    def _one(self) -> "GainsRequest":
        if (self.preset is None) == (self.gains is None):
            raise ValueError("give exactly one of 'preset' and 'gains'")
        return self


class GainBoundOut(BaseModel):
    min: float
    max: float
    min_exclusive: bool = Field(False, description="the value must be above min, not equal to it")
    unit: str
    reason: str = Field(description="why the bound is where it is (docs/control.md, 'Gain bounds')")


class GainPresetInfo(BaseModel):
    description: str = ""
    source: str | None = Field(None, description="the gain file it was read from; null for a built-in preset")
    schedule_payloads_kg: list[float] | None = Field(None, description="a schedule's payload masses, kg (its "
                                                     "gains are interpolated between them); null: fixed gains")
    covers_payload: bool | None = Field(None, description="a schedule: whether the declared payload lies within "
                                        "its payloads (else the nearest end's gains apply); null: fixed gains")


class PayloadRequest(Request):
    """What the arm carries at its tip, declared to the controller's model (mass 0: nothing)."""

    mass_kg: float = Field(ge=0.0, le=2.0, description="kg; 0 clears the payload")
    com_m: Point3 | None = Field(None, description="its centre of mass in Link_6's frame, m (None: at the tip O_m7)")
    inertia_kgm2: Annotated[list[Point3], Field(min_length=3, max_length=3)] | None = Field(
        None, description="its inertia about that centre in Link_6's axes, kg m^2, 3 rows (None: a point mass)")


class PayloadResponse(BaseModel):
    payload_kg: float = Field(ge=0.0, description="the declared payload mass, kg (0: none)")
    robot_model: str = Field(description="the controller's robot model, as the Control panel shows it")
    gains_in_use: str = Field(description="the preset the gains in use are (a schedule is read again at the new "
                              "payload), or 'custom'")
    gains: dict[str, Any] = Field(description="the gains in use")


class GainsResponse(BaseModel):
    gains: dict[str, Any] = Field(description="the gains in use")
    in_use: str = Field(description="the preset the gains in use are (the one last applied, the start-up "
                        "preset at first), or 'custom' after values were set")
    payload_kg: float = Field(ge=0.0, description="the payload mass the robot model declares, kg (0: none); "
                              "schedule presets are read at it")
    presets: dict[str, dict[str, Any]] = Field(description="built-in presets and the gain files in data_dir/gains, "
                                               "by name: their gains at the declared payload")
    preset_info: dict[str, GainPresetInfo] = Field(default_factory=dict, description="each preset's description, "
                                                   "source file and schedule")
    preset_errors: list[str] = Field(default_factory=list, description="gain files in data_dir/gains that do "
                                     "not load (or whose name is taken), and why; they are not offered")
    bounds: dict[str, GainBoundOut] = Field(default_factory=dict, description="what each gain may be: values "
                                            "outside are refused (422)")
    warnings: list[str] = Field(default_factory=list, description="combinations beyond the measured dynamic "
                                "stability limits of the simulated robot: accepted, but expect trips")


# ============================================================================ auth
class LeaseRequest(Request):
    operator: Name = Field(description="who takes the lease (shown to the others)")
    takeover: bool = Field(False, description="take the lease even if another operator holds it")


class LeaseResponse(BaseModel):
    operator: str
    lease_id: str = Field(description="send it as the X-CSR-Lease header with every command")
    since: float


class LeaseStatus(BaseModel):
    held: bool
    holder: LeaseInfo | None


class WhoAmI(BaseModel):
    authenticated: bool
    holds_lease: bool
    lease: LeaseInfo | None


# ============================================================================ jobs
class JobList(BaseModel):
    jobs: list[Job]


class MoveToRequest(Request):
    """Move every joint (and the table) to a target by a synchronised smooth move, then settle."""

    angles: JointAngles | None = None
    angles_deg: JointAnglesDeg | None = None
    table: Finite | None = Field(None, description="sliding-table target, m (unchanged if null)")
    settle_s: float = Field(0.5, ge=0.0, le=30.0, description="time to wait after the move ends, s")
    timeout_s: float | None = Field(None, gt=0.0, le=3600.0, description="fail after this long, s")

    @model_validator(mode="after")
    def _one(self) -> "MoveToRequest":
        if (self.angles is None) == (self.angles_deg is None):
            raise ValueError("give exactly one of 'angles' (rad) and 'angles_deg' (deg)")
        return self

    def radians(self) -> list[list[float]]:
        return JointTargetRequest(angles=self.angles, angles_deg=self.angles_deg).radians()


class SphereObstacle(Request):
    center: Point3
    radius: Annotated[float, Field(gt=0.0, le=10.0, allow_inf_nan=False, description="m")]
    name: Name = "sphere"


class PathLimits(Request):
    path_speed: float | None = Field(None, gt=0.0, le=1.0, description="tip speed along the path, m/s")
    path_accel: float | None = Field(None, gt=0.0, le=10.0, description="m/s^2")
    joint_rate: float | None = Field(None, gt=0.0, le=10.0, description="rad/s")
    table_speed: float | None = Field(None, gt=0.0, le=1.0, description="m/s")
    table_accel: float | None = Field(None, gt=0.0, le=10.0, description="m/s^2")
    min_clearance: float | None = Field(None, ge=-1.0, le=1.0, description="m")
    max_deviation: float | None = Field(None, gt=0.0, le=0.1, description="m")


class TipPathRequest(Request):
    """Follow-the-leader path through ``waypoints`` (world frame, m), fed by the sliding table."""

    action: Literal["plan", "preview", "execute"] = Field(
        "plan", description="plan: feasibility report only; preview: also the sampled trajectory; "
        "execute: plan and run it on the robot")
    waypoints: Annotated[list[Point3], Field(min_length=1, max_length=200)]
    directions: Annotated[list[Point3 | None], Field(max_length=200)] | None = Field(
        None, description="tip direction at each waypoint (unit vector) or null")
    obstacles: Annotated[list[SphereObstacle], Field(max_length=50)] = Field(default_factory=list)
    limits: PathLimits = Field(default_factory=PathLimits)
    preview_samples: int = Field(200, ge=2, le=5000, description="samples in a preview")
    timeout_s: float | None = Field(None, gt=0.0, le=3600.0)

    @model_validator(mode="after")
    def _directions(self) -> "TipPathRequest":
        if self.directions is not None and len(self.directions) != len(self.waypoints):
            raise ValueError(f"directions: give one per waypoint ({len(self.waypoints)}), "
                             f"got {len(self.directions)}")
        return self


class RetractRequest(Request):
    """Retract along the path the robot came in by, to its start."""

    timeout_s: float | None = Field(None, gt=0.0, le=3600.0, description="fail after this long, s")


class ExperimentRequest(Request):
    """A section 6 experiment on fresh simulated robots (never the live one), in a subprocess."""

    protocol: Literal["single-joint", "multi-pitch", "multi-yaw", "composite", "continuous", "all"]
    mode: Literal["open", "single", "dual", "all"] = "all"
    seed: int = Field(0, ge=0, le=2**31 - 1)
    preset: Literal["prototype", "ideal", "prototype-load"] = "prototype"
    gains: str = Field("tuned", min_length=1, max_length=200, description="gain preset: built-in, or a gain "
                       "file's in data_dir/gains (GET /api/gains lists them; a schedule is read at the payload the "
                       "robot model declares)")
    timeout_s: float | None = Field(None, gt=0.0, le=86400.0)


class CalibrateRequest(Request):
    """Calibrate the live robot as built: excitation poses held in dual loop, then identified."""

    poses: int = Field(150, ge=8, le=1000, description="excitation poses (the straight arm first)")
    amplitude_deg: float = Field(15.0, gt=0.0, le=30.0, description="largest angle of a pose, degrees")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="seed of the poses")
    per_hole: bool = Field(True, description="also fit each hole's own position (252 more parameters; they "
                                             "need many poses: false fits per disc only, for fewer than ~100)")
    settle_s: float = Field(1.5, ge=0.2, le=30.0, description="s held at each pose before averaging")
    average_s: float = Field(0.5, ge=0.1, le=30.0, description="s of readings averaged at each pose")


Seed = Annotated[int, Field(ge=0, le=2**31 - 1)]
PayloadKg = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False, description="payload at the tip, kg")]


class TuneJobRequest(Request):
    """``csr tune`` as a job: search control gains on simulated robots (never the live one), write
    the best as a gains preset (data_dir/gains/NAME.toml) and a report (data_dir/tuning/NAME/)."""

    name: str = Field("auto-tuned", pattern=PRESET_NAME.pattern,
                      description="the preset written and the study's name: the same name resumes the study")
    trials: int = Field(60, ge=1, le=500, description="trials the study (of each load) should have")
    seeds: Annotated[list[Seed], Field(min_length=1, max_length=8)] = Field(
        [1, 2, 3], description="as-built seeds of the simulated robots searched on")
    loads: Annotated[list[PayloadKg], Field(min_length=1, max_length=5)] = Field(
        [0.0], description="payloads at the tip, kg: one study each; several write a schedule by payload")
    ideal: bool = Field(True, description="also search on the least-damped ideal plant (the stability check)")
    short: bool = Field(False, description="a short protocol (one case, 2 s): for trying it, not for gains to use")
    compare: bool = Field(True, description="compare the result with tuned and paper on the held-out seeds")
    held_out: Annotated[list[Seed], Field(max_length=8)] = Field(
        [21, 22, 23], description="seeds of the comparison: none of the search's seeds")
    sampler: Literal["cmaes", "tpe"] = "cmaes"
    seed: Seed = Field(0, description="the sampler's seed")
    workers: int | None = Field(None, ge=1, le=64, description="CPUs of the local Ray (default: all but one, "
                                "leaving one to the control loop; at most the machine's)")

    @field_validator("name")
    @classmethod
    def _not_built_in(cls, name: str) -> str:
        if name in GAIN_PRESETS:
            raise ValueError(f"{name!r} is a built-in preset's name; choose another")
        return name

    @field_validator("seeds", "held_out", "loads")
    @classmethod
    def _distinct(cls, values: list, info: ValidationInfo) -> list:
        if len(set(values)) != len(values):
            unit = " kg" if info.field_name == "loads" else ""
            raise ValueError(f"{'loads' if unit else 'seeds'} must differ, got {values}{unit}")
        return values

    @field_validator("held_out")
    @classmethod
    def _disjoint(cls, held_out: list[int], info: ValidationInfo) -> list[int]:
        overlap = sorted(set(held_out) & set(info.data.get("seeds") or ()))
        if overlap:
            raise ValueError(f"held_out seeds {overlap} are also in seeds: the comparison must be on robots "
                             f"the search never saw")
        return held_out


# ============================================================================ recordings
class Recording(BaseModel):
    name: str
    size: int = Field(description="bytes")
    modified: float = Field(description="s since the epoch")
    active: bool = Field(description="being written now")
    complete: bool = Field(description="closed properly (has its summary); an incomplete file is still readable")


class RecordingList(BaseModel):
    recordings: list[Recording]


class ReplayChunk(BaseModel):
    start_s: float = Field(description="its first message, s from the recording's first snapshot")
    end_s: float = Field(description="its last message, s from the recording's first snapshot")
    messages: int = Field(description="messages in it (every topic)")


class ReplayEvent(BaseModel):
    t_s: float = Field(description="s from the recording's first snapshot (negative if logged before it)")
    kind: str = Field(description="e.g. 'job.start', 'job.end', 'state'")
    message: str
    job: str | None = Field(None, description="id of the job it belongs to")


class ReplayIndex(BaseModel):
    """What a recording holds, for replaying it (``GET /api/recordings/{name}/replay``); times relative
    to the first snapshot are what ``/replay/frames`` takes."""

    name: str
    start_time: float = Field(description="log time of the first /csr/snapshot message, s since the epoch")
    end_time: float = Field(description="log time of the last /csr/snapshot message, s since the epoch")
    duration_s: float = Field(description="end_time - start_time, s")
    snapshots: int = Field(description="/csr/snapshot messages")
    rate_hz: float | None = Field(description="their median rate, 1/s (null with a single one)")
    chunks: list[ReplayChunk] = Field(description="the file's chunks (the unit a seek reads), in file order")
    events: list[ReplayEvent] = Field(description="the /csr/events messages, in time order")
    topics: dict[str, int] = Field(description="messages per topic (every channel of the file, 0 for one without)")
    complete: bool = Field(description="a whole MCAP file (summary, indexes and last chunk intact)")
    truncated: bool = Field(description="its summary could not be used (a torn file): it was read in order, "
                                        "and replays, up to its last whole chunk")
    active: bool = Field(description="the recorder is still writing it: it is readable up to its last "
                                     "checkpoint (0.5 s ago at most), and grows")


class ReplayFrame(Snapshot):
    """A recorded snapshot as the live telemetry frame (joint centres and tension classes included)."""

    t_s: float = Field(description="s from the recording's first snapshot")


class ReplayFrames(BaseModel):
    frames: list[ReplayFrame] = Field(description="the snapshots in [start_s, end_s], at most rate_hz a second "
                                      "of recording time, in time order (none past the end)")
    start_s: float = Field(description="the window asked for, s from the recording's first snapshot")
    end_s: float
