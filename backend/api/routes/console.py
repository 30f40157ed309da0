"""What the browser console needs beyond the robot API: its settings, the 3D scene's shared state
(tip path draft, obstacles, view flags, scene mode) and teleoperation with a deadman.

Reading is open. Changing the draft, the obstacles or the scene mode, and teleoperating, need
the token and the control lease; view flags, the preview animation, clearing the trace and a
replay in the 3D views (``PUT /api/console/replay``: it moves nothing, and acts on the views of
the scene session it names only) need the token. SI units (m, rad, N, s) like the rest of the API.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Path, Query, status
from pydantic import BaseModel, Field, model_validator

from backend.api.guard import StrictJsonRoute
from backend.api.deps import Authenticated, Operator, RuntimeDep
from backend.api.schemas import Point3, Request, SphereObstacle
from backend.console_state import MODES, ConsoleStateError, console_of, current_lease_id
from backend.deadman import TeleopRefused
from backend.scene.replay import ReplayPose
from backend.teleop import teleop_of
from backend.courses import CourseError, course_names, load_course
from backend.teleop_follow import follow_teleop_of
from model.params import CalibrationRecord

router = APIRouter(prefix="/api/console", tags=["console"], route_class=StrictJsonRoute)
Index = Annotated[int, Path(ge=0, le=199, description="0-based waypoint index")]


# ============================================================================ models
class ConsoleConfig(BaseModel):
    """Limits and settings the console draws and validates with (SI units)."""

    angle_names: list[str]
    joint_limits: list[list[list[float]]] = Field(description="6 x 2 x [lower, upper], rad")
    table_travel: list[float] = Field(description="[lower, upper], m")
    link_lengths: list[float] = Field(description="l_0..l_6, m")
    pretension: float = Field(description="T_pre, N")
    max_tension: float = Field(description="T_max, N")
    min_tension: float = Field(description="below it a cable counts as slack (the supervisor's T_min), N")
    loop_rate_hz: float
    telemetry_rate_hz: float
    max_joint_rate: float = Field(description="rad/s of operator moves")
    modes: list[str]
    gain_presets: list[str] = Field(description="built-in gain presets and the gain files' in data_dir/gains "
                                    "(GET /api/gains has their gains)")
    scene_modes: list[str]
    scene_path: str | None = Field(description="where the 3D scene is served on this port (a view; "
                                   "POST /api/console/scene-session for one that acts); null: no scene")
    teleop_timeout_s: float = Field(description="the deadman: teleoperation holds after this long without an update")
    driver: str
    robot_model: str = Field(description="the controller's robot model: nominal, or as built naming its "
                                         "calibrated parts (disc geometry, cables, sensors)")
    robot_params_file: str | None = Field(None, description="the TOML file it was loaded from (csr serve "
                                                            "--robot-params); null: the built-in nominal model")
    robot_calibration: CalibrationRecord | None = Field(
        None, description="where the calibrated model came from (source, created) and how well it fits its data "
                          "(residual RMS of motor position, m, overall and per cable); null: not from csr calibrate")


class ObstacleOut(BaseModel):
    center: list[float]
    radius: float
    name: str


class SceneState(BaseModel):
    waypoints: list[list[float]] = Field(description="tip path draft, world frame, m")
    obstacles: list[ObstacleOut]
    view: dict[str, bool] = Field(description="what the 3D scene draws")
    mode: str = Field(description="scene mode in force: view, waypoints, teleop (armed by the current lease)")
    requested_mode: str = Field(description="the mode last set (it lapses with the lease that set it)")
    version: int = Field(description="bumped by every change")


class ModeBody(Request):
    mode: Literal["view", "waypoints", "teleop"]


class ViewBody(Request):
    frames: bool | None = Field(None, description="joint frames")
    ghost: bool | None = Field(None, description="the robot as commanded")
    cables: bool | None = None
    path: bool | None = Field(None, description="the last planned tip path")
    swept: bool | None = Field(None, description="the backbone swept along the planned path")
    trace: bool | None = Field(None, description="the tip's executed trace")
    obstacles: bool | None = None
    truth: bool | None = Field(None, description="the simulator's true pose (sim driver only)")


class WaypointsBody(Request):
    waypoints: Annotated[list[Point3], Field(max_length=200)]


class WaypointBody(Request):
    position: Point3
    index: int | None = Field(None, ge=0, le=200, description="insert before this index (null: append)")


class ObstaclesBody(Request):
    obstacles: Annotated[list[SphereObstacle], Field(max_length=50)]


class CameraBody(Request):
    view: Literal["arm", "tip", "top", "side", "travel", "scene"] = Field(
        description="arm: three-quarter view of the arm; tip: close to the tip; top; side; travel: the whole "
                    "table travel; scene: the arm and every obstacle (a loaded course)")


class CameraResult(BaseModel):
    view: str
    clients: int = Field(description="3D views moved")


class TeleopBody(Request):
    """A new tip target (``position``, world frame, m) or a step of the current one (``delta``, m)."""

    position: Point3 | None = None
    delta: Point3 | None = None

    @model_validator(mode="after")
    def _one(self) -> "TeleopBody":
        if (self.position is None) == (self.delta is None):
            raise ValueError("give exactly one of 'position' and 'delta' (m)")
        return self


class TeleopStatus(BaseModel):
    active: bool
    owner: str | None = None
    source: str | None = Field(None, description="gizmo or keyboard")
    target: list[float] | None = Field(None, description="tip target, world frame, m")
    goal_angles: list[list[float]] | None = Field(None, description="its IK solution, 6 x [alpha, beta], rad")
    age_s: float | None = Field(None, description="time since the last update, s")
    updates: int | None = None
    unreachable: str | None = None
    timeout_s: float
    last_end: dict[str, Any] | None = Field(None, description="why the last session ended")


class FollowBody(Request):
    """The follow-the-leader command: feed along the path and steer the tip's heading."""

    feed: Annotated[float, Field(ge=-0.05, le=0.05, allow_inf_nan=False,
                                 description="m/s along the path: positive advances (the table feeds), "
                                             "negative retracts along the path it came in by")]
    yaw_rate: Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False,
                                     description="rad/s the heading turns towards the tip frame's +y")] = 0.0
    pitch_rate: Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False,
                                       description="rad/s the heading turns towards the tip frame's +z")] = 0.0


class FollowStatus(BaseModel):
    active: bool
    owner: str | None = None
    feed: float | None = Field(None, description="commanded feed, m/s")
    yaw_rate: float | None = Field(None, description="rad/s")
    pitch_rate: float | None = Field(None, description="rad/s")
    age_s: float | None = Field(None, description="time since the last update, s")
    updates: int | None = None
    timeout_s: float
    stopped_by: str | None = Field(None, description="what stops or slows the feed now (a joint limit, the "
                                   "table's travel, the start of the path, ...), in plain words")
    start_table: float | None = Field(None, description="table position where the session's path starts, m")
    fed: float | None = Field(None, description="m fed along the path since its start")
    path_length: float | None = Field(None, description="arc length of the recorded path, m")
    table_travel_left: float | None = Field(None, description="m the table can still feed")
    min_bend_radius: float | None = Field(None, description="the sharpest curve the chain can follow, m")
    curvature: list[float] | None = Field(None, description="the path's curvature where it ends (ahead of the "
                                          "tip), tip frame [y, z], 1/m: positive y turns left, positive z up")
    heading: list[list[float]] | None = Field(None, description="the tip frame where the path ends (at the tip "
                                              "while feeding in): its tangent, y and z axes, unit vectors in "
                                              "the world frame; steering turns the tangent towards y (yaw) and "
                                              "z (pitch)")
    tip: list[float] | None = Field(None, description="the commanded tip (Link_6's distal end), world frame, m")
    plan_time: dict[str, float] | None = Field(None, description="s the last 100 trajectories took to plan (look-"
                                               "ahead with every limit check): median and max, against the "
                                               "period they are posted at")
    deviation_measured: float | None = Field(None, description="largest distance of the measured joint centres "
                                             "from the path, m")
    deviation_true: float | None = Field(None, description="the same of the true ones (the simulator's ground "
                                         "truth; null on hardware), m")
    clearance: float | None = Field(None, description="least clearance of the measured link tubes to an obstacle, "
                                    "m (null without obstacles)")
    last_end: dict[str, Any] | None = Field(None, description="why the last session ended")


SceneSessionId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]{16,64}$",
                                      description="the console's scene session (POST /api/console/scene-session)")]
ReplayAngle = Annotated[float, Field(ge=-3.2, le=3.2, allow_inf_nan=False, description="rad")]
ReplayAngles = Annotated[list[Annotated[list[ReplayAngle | None], Field(min_length=2, max_length=2)]],
                         Field(min_length=6, max_length=6, description="6 rows [alpha_i, beta_i], rad; null: "
                               "no reading (drawn at the other pose's angle)")]
ReplayTable = Annotated[float, Field(ge=-10.0, le=10.0, allow_inf_nan=False, description="m")]
ReplayTension = Annotated[float, Field(ge=-1e5, le=1e5, allow_inf_nan=False, description="N")]


class ReplayFrameBody(Request):
    """The part of a replayed frame the 3D scene draws: the fields of the recording's frame (a
    telemetry frame, ``GET /api/recordings/{name}/replay/frames``) of the same names."""

    t_s: Annotated[float, Field(ge=0.0, le=1e7, allow_inf_nan=False)] | None = Field(
        None, description="time in the recording, s (shown at the replayed tip)")
    measured_angles: ReplayAngles
    desired_angles: ReplayAngles
    table_measured: ReplayTable | None
    table_desired: ReplayTable | None
    measured_tensions: Annotated[list[ReplayTension | None], Field(min_length=18, max_length=18,
                                                                   description="C1 first, N; null: slack")]
    tension_classes: Annotated[list[Literal["slack", "nominal", "high", "overload"]],
                               Field(min_length=18, max_length=18)] | None = Field(
        None, description="the recorded class of each cable (its colour); null: classified from the tensions")


class ReplayBody(Request):
    session: SceneSessionId
    frame: ReplayFrameBody | None = Field(description="the frame the console shows; null: leave the replay "
                                                      "(the session's views show the live arm again)")


class ReplayState(BaseModel):
    session: str
    active: bool = Field(description="the session's views show a replay")
    t_s: float | None = Field(description="the time in the recording they show, s")
    clients: int = Field(description="3D views of the session drawing it now")
    tip: list[float] | None = Field(description="the replayed arm's measured tip as drawn in them, world frame, m")
    table: float | None = Field(description="the replayed table position drawn, m")


def _unprocessable(exc: Exception, loc: str = "body") -> HTTPException:
    return HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                         [{"loc": [loc], "msg": str(exc), "type": "value_error"}])


def _refused(exc: TeleopRefused) -> HTTPException:
    """A refused teleoperation command as the HTTP error its status names (422 for the body)."""
    return _unprocessable(exc, "body") if exc.status == 422 else HTTPException(exc.status, str(exc))


def _scene(runtime) -> SceneState:
    return SceneState(**console_of(runtime).as_dict(current_lease_id(runtime)))


# ============================================================================ settings
@router.get("/config", response_model=ConsoleConfig, summary="limits and settings of the console")
def get_config(runtime: RuntimeDep) -> ConsoleConfig:
    from model.control import ControlMode
    from model.params import ANGLE_NAMES

    p, loop = runtime.params, runtime.loop
    t_min, t_max = runtime.tension_window()
    return ConsoleConfig(
        angle_names=list(ANGLE_NAMES), joint_limits=p.joint_limit_array().tolist(),
        table_travel=list(p.table_travel), link_lengths=p.link_length_array().tolist(),
        pretension=p.pretension, max_tension=t_max, min_tension=t_min, loop_rate_hz=loop.config.rate_hz,
        telemetry_rate_hz=runtime.settings.telemetry_rate_hz, max_joint_rate=loop.config.max_joint_rate,
        modes=[m.value for m in ControlMode], gain_presets=list(runtime.gain_presets()[0]), scene_modes=list(MODES),
        scene_path=None if runtime.scene is None else "/scene/",
        teleop_timeout_s=teleop_of(runtime).timeout, driver=runtime.settings.driver,
        robot_model=p.describe(),
        robot_params_file=None if runtime.settings.robot_params is None else str(runtime.settings.robot_params),
        robot_calibration=p.calibration_record)


# ============================================================================ scene state
@router.get("/scene", response_model=SceneState, summary="the 3D scene's shared state")
def get_scene(runtime: RuntimeDep) -> SceneState:
    return _scene(runtime)


@router.put("/scene/mode", response_model=SceneState, summary="what pointer input in the 3D scene does")
def set_mode(body: ModeBody, runtime: RuntimeDep, lease: Operator) -> SceneState:
    """``waypoints``: clicks add waypoints, gizmos drag them; ``teleop``: the tip gizmo drives the
    robot. Armed by this lease: the mode lapses to ``view`` when the lease changes hands."""
    console_of(runtime).set_mode(body.mode, lease.lease_id)
    if body.mode != "teleop":
        teleop_of(runtime).end("teleoperation disarmed")       # no session: nothing happens
    return _scene(runtime)


@router.put("/view", response_model=SceneState, summary="what the 3D scene draws")
def set_view(body: ViewBody, runtime: RuntimeDep, _: Authenticated) -> SceneState:
    console_of(runtime).set_view(**body.model_dump(exclude_none=True))
    return _scene(runtime)


@router.put("/waypoints", response_model=SceneState, summary="replace the tip path draft")
def put_waypoints(body: WaypointsBody, runtime: RuntimeDep, lease: Operator) -> SceneState:
    try:
        console_of(runtime).set_waypoints(body.waypoints)
    except ConsoleStateError as exc:
        raise _unprocessable(exc) from None
    return _scene(runtime)


@router.post("/waypoints", response_model=SceneState, summary="add a waypoint")
def add_waypoint(body: WaypointBody, runtime: RuntimeDep, lease: Operator) -> SceneState:
    try:
        console_of(runtime).add_waypoint(body.position, body.index)
    except ConsoleStateError as exc:
        raise _unprocessable(exc) from None
    return _scene(runtime)


@router.put("/waypoints/{index}", response_model=SceneState, summary="move a waypoint",
            responses={404: {"description": "no such waypoint"}})
def move_waypoint(index: Index, body: WaypointBody, runtime: RuntimeDep, lease: Operator) -> SceneState:
    state = console_of(runtime)
    if index >= len(state.waypoints):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no waypoint {index + 1} (there are {len(state.waypoints)})")
    try:
        state.move_waypoint(index, body.position)
    except ConsoleStateError as exc:
        raise _unprocessable(exc) from None
    return _scene(runtime)


@router.delete("/waypoints/{index}", response_model=SceneState, summary="delete a waypoint",
               responses={404: {"description": "no such waypoint"}})
def delete_waypoint(index: Index, runtime: RuntimeDep, lease: Operator) -> SceneState:
    state = console_of(runtime)
    try:
        state.delete_waypoint(index)
    except ConsoleStateError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    return _scene(runtime)


@router.put("/obstacles", response_model=SceneState, summary="replace the obstacles shown and planned around")
def put_obstacles(body: ObstaclesBody, runtime: RuntimeDep, lease: Operator) -> SceneState:
    try:
        console_of(runtime).set_obstacles([o.model_dump() for o in body.obstacles])
    except ConsoleStateError as exc:
        raise _unprocessable(exc) from None
    return _scene(runtime)


class CourseOut(BaseModel):
    name: str
    description: str
    obstacles: int = Field(description="spheres in it")
    gates: list[list[float]] = Field(description="the centres of its rings in order, world frame, m: the points "
                                     "to steer the tip through")


class CourseBody(Request):
    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[\w.-]+$",
                               description="a course of GET /api/console/courses")]


@router.get("/courses", response_model=list[CourseOut], summary="the confined-space courses (obstacle presets)")
def list_courses() -> list[CourseOut]:
    out = []
    for name in course_names():
        course = load_course(name)
        out.append(CourseOut(name=name, description=course.description, obstacles=len(course.obstacles),
                             gates=course.gates))
    return out


@router.put("/course", response_model=SceneState, summary="load a confined-space course as the obstacles",
            responses={422: {"description": "no such course"}})
def put_course(body: CourseBody, runtime: RuntimeDep, lease: Operator) -> SceneState:
    """Replaces the obstacles by the course's spheres (``backend/courses/<name>.toml``)."""
    try:
        console_of(runtime).set_obstacles(load_course(body.name).obstacles)
    except (CourseError, ConsoleStateError) as exc:
        raise _unprocessable(exc, "name") from None
    return _scene(runtime)


@router.post("/preview/play", response_model=SceneState, summary="animate the last planned path in the scene")
def play_preview(runtime: RuntimeDep, _: Authenticated) -> SceneState:
    console_of(runtime).request_preview_play()
    return _scene(runtime)


@router.post("/trace/clear", response_model=SceneState, summary="clear the executed tip trace")
def clear_trace(runtime: RuntimeDep, _: Authenticated) -> SceneState:
    console_of(runtime).request_trace_clear()
    return _scene(runtime)


@router.post("/camera", response_model=CameraResult, summary="point the 3D views' cameras at a preset",
             responses={404: {"description": "no 3D scene"}})
def set_camera(body: CameraBody, runtime: RuntimeDep, _: Authenticated) -> CameraResult:
    scene = runtime.scene
    if scene is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "the 3D scene is not running (csr serve --no-viser)")
    return CameraResult(view=body.view, clients=scene.set_camera(body.view))


# ============================================================================ replay in the 3D views
def _replay_scene(runtime, session: str):
    if runtime.scene is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "the 3D scene is not running (csr serve --no-viser)")
    if runtime.scene_sessions.get(session) is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no such scene session (the service restarted?): "
                                                       "ask for a new one")
    return runtime.scene


@router.put("/replay", response_model=ReplayState, summary="show a replayed frame in this console's 3D views",
            responses={404: {"description": "no 3D scene, or no such scene session"}})
def put_replay(body: ReplayBody, runtime: RuntimeDep, _: Authenticated) -> ReplayState:
    """The views of scene session ``session`` (those at ``/scene/s/<session>/``) show the recorded
    arm of ``frame`` (its measured pose, the commanded ghost, the cables coloured by the recorded
    tension classes) instead of the live one, and act on nothing; every other view keeps showing
    the live arm. ``frame: null`` ends it. Moves nothing: no lease needed. The console sends the
    frame it shows, about 12 a second while it plays."""
    scene = _replay_scene(runtime, body.session)
    pose = None if body.frame is None else ReplayPose.of(**body.frame.model_dump())
    return ReplayState(**scene.set_replay(body.session, pose))


@router.get("/replay", response_model=ReplayState, summary="what a scene session's 3D views show of a replay",
            responses={404: {"description": "no 3D scene, or no such scene session"}})
def get_replay(session: Annotated[str, Query(pattern=r"^[A-Za-z0-9_\-]{16,64}$", description="scene session id")],
               runtime: RuntimeDep, _: Authenticated) -> ReplayState:
    return ReplayState(**_replay_scene(runtime, session).replay_state(session))


# ============================================================================ teleoperation
@router.get("/teleop", response_model=TeleopStatus, summary="the teleoperation session, if any")
def get_teleop(runtime: RuntimeDep) -> TeleopStatus:
    return TeleopStatus(**teleop_of(runtime).status())


@router.post("/teleop", response_model=TeleopStatus, summary="drive the tip (deadman: send again within the timeout)",
             responses={422: {"description": "unreachable target"}})
def teleop(body: TeleopBody, runtime: RuntimeDep, lease: Operator) -> TeleopStatus:
    """Each call refreshes the deadman; with no call for ``teleop_timeout_s`` (see /config) the
    robot holds. The tip follows through the tip inverse kinematics; the table stays."""
    t = teleop_of(runtime)
    owner = f"http:{lease.operator}"
    try:
        if body.position is not None:
            out = t.update(body.position, owner=owner, source="keyboard")
        else:
            out = t.nudge(body.delta, owner=owner, source="keyboard")
    except TeleopRefused as exc:
        raise _refused(exc) from None
    return TeleopStatus(**out)


@router.delete("/teleop", response_model=TeleopStatus, summary="end teleoperation now and hold")
def stop_teleop(runtime: RuntimeDep, lease: Operator) -> TeleopStatus:
    t = teleop_of(runtime)
    t.end("stopped by the operator")
    return TeleopStatus(**t.status())


# ============================================================================ follow-the-leader
@router.get("/follow", response_model=FollowStatus, summary="the follow-the-leader teleoperation session, if any")
def get_follow(runtime: RuntimeDep) -> FollowStatus:
    return FollowStatus(**follow_teleop_of(runtime).status())


@router.post("/follow", response_model=FollowStatus,
             summary="steer the tip and feed along the path (deadman: send again within the timeout)")
def follow(body: FollowBody, runtime: RuntimeDep, lease: Operator) -> FollowStatus:
    """Follow-the-leader: the path grows where the tip is steered and every joint centre stays on
    it as the table feeds; a negative feed retracts along it, down to where the session started.
    Each call refreshes the deadman; with no call for ``teleop_timeout_s`` (see /config) the
    robot comes to rest on the path. ``stopped_by`` says what stops the feed."""
    try:
        out = follow_teleop_of(runtime).steer(feed=body.feed, yaw_rate=body.yaw_rate, pitch_rate=body.pitch_rate,
                                              owner=f"http:{lease.operator}")
    except TeleopRefused as exc:
        raise _refused(exc) from None
    return FollowStatus(**out)


@router.delete("/follow", response_model=FollowStatus, summary="end follow-the-leader now (the robot stops on the path)")
def stop_follow(runtime: RuntimeDep, lease: Operator) -> FollowStatus:
    t = follow_teleop_of(runtime)
    t.end("stopped by the operator")
    return FollowStatus(**t.status())
