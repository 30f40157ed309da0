"""Commands to the control loop: mode, joint and tip targets, hold, e-stop, reset, gains.

All need the operator token; all but the e-stop need the control lease. A target outside the
joint limits or the table travel answers 422 naming the joint and the limit, and nothing
moves. Commands that start motion answer 409 while the loop is stopped (reset first) or while
a job runs on the robot.
"""

from __future__ import annotations

import asyncio

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError
from starlette.requests import ClientDisconnect

from backend.api.deps import Operator, RuntimeDep, get_runtime, require_robot_free, require_running
from backend.api.guard import StrictJsonRoute, brief_errors, parse_json_strict
from backend.auth import bearer_token, token_matches
from backend.api.schemas import (CommandResponse, EstopRequest, GainPresetInfo, GainsRequest, GainsResponse,
                                 JointTargetRequest, ModeRequest, PayloadRequest, PayloadResponse,
                                 TipTargetRequest)
from backend.control.loop import LoopCommandError
from backend.runtime import ESTOP_CONFIRM_WAIT, UnknownGainPreset
from model.gains import ControlGains, gain_bounds_json, gain_warnings
from model.kinematics import KinematicsError, check_table_within_travel
from model.params import Payload
from model.tip_ik import solve_tip_ik

router = APIRouter(prefix="/api", tags=["commands"], route_class=StrictJsonRoute)


def _ok(runtime, message: str = "", reference_id: int | None = None) -> CommandResponse:
    snap = runtime.loop.snapshot
    return CommandResponse(accepted=True, message=message, tick=None if snap is None else snap.tick,
                           reference_id=reference_id)


@router.post("/commands/mode", response_model=CommandResponse, summary="set the control mode")
def set_mode(body: ModeRequest, runtime: RuntimeDep, lease: Operator) -> CommandResponse:
    require_robot_free(runtime, "change the mode")
    runtime.loop.set_mode(body.mode)
    return _ok(runtime, f"mode {body.mode}")


@router.post("/commands/joint-target", response_model=CommandResponse,
             summary="move the joints (and the table) to a target", responses={422: {"description": "outside the limits"}})
def joint_target(body: JointTargetRequest, runtime: RuntimeDep, lease: Operator) -> CommandResponse:
    """A synchronised smooth move to ``angles`` (rad) or ``angles_deg``; ``table`` in m."""
    require_running(runtime, "move")
    require_robot_free(runtime, "move")
    ref = runtime.loop.set_joint_target(np.asarray(body.radians()), body.table)
    return _ok(runtime, "moving", ref)


@router.post("/commands/tip-target", response_model=CommandResponse, summary="move the tip to a point",
             responses={422: {"description": "unreachable"}})
def tip_target(body: TipTargetRequest, runtime: RuntimeDep, lease: Operator) -> CommandResponse:
    """Solve the tip inverse kinematics near the current reference and move there (world frame, m)."""
    require_running(runtime, "move")
    require_robot_free(runtime, "move")
    snap = runtime.loop.snapshot
    table = snap.table_desired if body.table is None else body.table
    try:
        check_table_within_travel(table, runtime.params)
    except KinematicsError as exc:
        raise LoopCommandError(str(exc)) from None
    target = np.asarray(body.position, dtype=float) - np.array([table, 0.0, 0.0])
    try:
        angles = solve_tip_ik(target, np.asarray(snap.desired_angles), runtime.params, direction=body.direction)
    except ValueError as exc:
        raise HTTPException(422,
                            [{"loc": ["body", "position"], "msg": str(exc), "type": "unreachable"}]) from None
    ref = runtime.loop.set_joint_target(angles, None if body.table is None else table)
    return _ok(runtime, "moving the tip", ref)


@router.post("/commands/hold", response_model=CommandResponse, summary="stop smoothly where the reference is")
def hold(runtime: RuntimeDep, lease: Operator) -> CommandResponse:
    ref = runtime.loop.hold()
    return _ok(runtime, "holding", ref)


@router.post("/commands/estop", response_model=CommandResponse, summary="emergency stop (token, no lease)",
             openapi_extra={"requestBody": {"required": False, "content": {"application/json": {
                 "schema": EstopRequest.model_json_schema()}}}})
async def estop(request: Request) -> CommandResponse:
    """Drives off at once, latched until reset; the running robot job fails, queued ones are cancelled.

    Stops first, validates after: any request with the operator token stops the robot, whatever
    its body (none, malformed, too large, of another type). A ``reason`` of up to 200 characters
    is recorded with the stop; a body that is not ``{"reason": "..."}`` is reported in the
    answer's message, after the stop. Refused (401) only for a missing or wrong token.
    """
    runtime = get_runtime(request)
    if not token_matches(runtime.token, bearer_token(request.headers.get("authorization"))):
        raise HTTPException(401, "the e-stop needs the operator token: send 'Authorization: Bearer <token>' "
                                 "(or press the hardware e-stop)", headers={"WWW-Authenticate": "Bearer"})
    runtime.estop_drives()                             # first, on the event loop: nothing queues it
    reason, problem = await _estop_reason(request)
    latched = await run_in_threadpool(runtime.estop_followup, reason or DEFAULT_ESTOP_REASON)
    message = ("e-stop latched" if latched else
               f"e-stop sent; the control loop has not shown it latched within {ESTOP_CONFIRM_WAIT:g} s "
               "(check /api/state and the hardware e-stop)")
    message += f"; the request body was ignored: {problem}" if problem else ""
    snap = runtime.loop.snapshot if runtime.loop is not None else None
    return CommandResponse(accepted=True, message=message, tick=None if snap is None else snap.tick)


DEFAULT_ESTOP_REASON = "e-stop pressed"
ESTOP_BODY_LIMIT = 4096          # bytes of an e-stop body read (after the stop); the rest is discarded
ESTOP_BODY_WAIT = 0.5            # s to wait for a body that trickles in


async def _estop_reason(request: Request) -> tuple[str | None, str | None]:
    """The reason an e-stop body gives, or (None, what is wrong with the body). Reads at most
    ESTOP_BODY_LIMIT bytes within ESTOP_BODY_WAIT s."""
    data, truncated = b"", False

    async def read() -> None:
        nonlocal data, truncated
        async for chunk in request.stream():
            if len(data) < ESTOP_BODY_LIMIT:
                data += chunk[:ESTOP_BODY_LIMIT - len(data)]
            else:
                truncated = True

    try:
        await asyncio.wait_for(read(), ESTOP_BODY_WAIT)
    except (asyncio.TimeoutError, ClientDisconnect):
        return None, f"it did not arrive within {ESTOP_BODY_WAIT:g} s"
    if truncated or len(data) >= ESTOP_BODY_LIMIT:
        return None, f"it is larger than {ESTOP_BODY_LIMIT} bytes"
    if not data.strip():
        return None, None
    try:
        body = EstopRequest.model_validate(parse_json_strict(data))
    except HTTPException as exc:
        return None, "; ".join(e["msg"] for e in exc.detail)
    except ValidationError as exc:
        return None, "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}" for e in exc.errors())
    return body.reason, None


@router.post("/commands/reset", response_model=CommandResponse, summary="clear an e-stop or a protective stop")
def reset(runtime: RuntimeDep, lease: Operator) -> CommandResponse:
    """Resumes from the measured state once the cause is gone (driver faults still present keep it stopped)."""
    runtime.loop.reset()        # a new loop process starts with the start-up gains (its LoopConfig's)
    return _ok(runtime, "reset requested")


def _gains_dict(gains: ControlGains) -> dict:
    return gains.model_dump(mode="json")


def _preset_info(preset, payload: float) -> GainPresetInfo:
    schedule = preset.schedule
    return GainPresetInfo(description=preset.description, source=None if preset.path is None else str(preset.path),
                          schedule_payloads_kg=None if schedule is None else list(schedule.payloads),
                          covers_payload=None if schedule is None else schedule.covers(payload))


def _gains_response(runtime, gains: ControlGains) -> GainsResponse:
    """The gains in use, what they are (a preset's name or custom), the presets at the declared
    payload, each preset's description and schedule, the gain files that do not load, the bounds."""
    presets, errors = runtime.gain_presets()
    payload = runtime.payload_kg
    info = {name: _preset_info(p, payload) for name, p in presets.items()}
    return GainsResponse(gains=_gains_dict(gains), in_use=runtime.gains_in_use(gains, presets), payload_kg=payload,
                         presets={k: _gains_dict(p.for_payload(payload)) for k, p in presets.items()},
                         preset_info=info, preset_errors=errors, bounds=gain_bounds_json(),
                         warnings=gain_warnings(gains, rate_hz=runtime.loop.config.rate_hz))


@router.get("/gains", response_model=GainsResponse, summary="the gains in use, the presets and the bounds")
def get_gains(runtime: RuntimeDep) -> GainsResponse:
    """``presets``: the built-in ones and the gain files in ``data_dir/gains`` (a schedule's gains
    at the declared payload ``payload_kg``); ``preset_errors``: the gain files that do not load."""
    return _gains_response(runtime, runtime.loop.gains)


@router.put("/gains", response_model=GainsResponse, summary="set the gains (a preset or values)",
            responses={422: {"description": "invalid gains: the message names the gain, the value and the bound; "
                             "an unknown preset: the message names it, the presets there are and the gain "
                             "files that do not load"}})
def put_gains(body: GainsRequest, runtime: RuntimeDep, lease: Operator) -> GainsResponse:
    """Values outside their bounds (see ``bounds`` in ``GET /api/gains``) are refused and nothing
    changes; ``warnings`` name accepted combinations beyond the measured dynamic limits. A
    schedule preset is applied at the payload the robot model declares (0 kg without one)."""
    if body.preset is not None:
        try:
            gains = runtime.use_gain_preset(body.preset)
        except UnknownGainPreset as exc:
            raise HTTPException(422, [{"loc": ["body", "preset"], "type": "value_error", "msg": str(exc)}]) from None
    else:
        merged = {**runtime.loop.gains.model_dump(), **body.gains.model_dump(exclude_none=True)}
        try:
            gains = ControlGains(**merged)
        except ValidationError as exc:
            raise HTTPException(422, brief_errors([{**e, "loc": ("body", "gains", *e.get("loc", ()))}
                                                   for e in exc.errors()])) from None
        runtime.set_gains(gains)
    return _gains_response(runtime, gains)


@router.put("/robot/payload", response_model=PayloadResponse, summary="declare what the arm carries at its tip",
            responses={422: {"description": "not a real body (the message names the field), or a payload whose "
                             "static tensions at the reference pose exceed T_max"}})
def put_payload(body: PayloadRequest, runtime: RuntimeDep, lease: Operator) -> PayloadResponse:
    """The controller's inverse dynamics count the payload from the next tick (the cables' tension
    references, and so their preload, change with it); a schedule preset in use is read again at
    the new mass. ``mass_kg = 0`` clears it. Nothing changes when it is refused."""
    if body.mass_kg == 0.0:
        if body.com_m is not None or body.inertia_kgm2 is not None:
            raise HTTPException(422, [{"loc": ["body", "mass_kg"], "type": "value_error",
                                       "msg": "com_m and inertia_kgm2 describe a payload: give its mass_kg > 0"}])
        payload = None
    else:
        fields = {"mass": body.mass_kg, "com": None if body.com_m is None else tuple(body.com_m)}
        if body.inertia_kgm2 is not None:
            fields["inertia"] = tuple(tuple(row) for row in body.inertia_kgm2)
        try:
            payload = Payload(**fields)
        except ValidationError as exc:
            # the body's names; an error of the whole payload is its inertia's (the only cross-check)
            names = {"mass": "mass_kg", "com": "com_m"}
            raise HTTPException(422, [{"loc": ["body", names.get(e["loc"][0] if e["loc"] else "", "inertia_kgm2")],
                                       "type": "value_error", "msg": e["msg"].removeprefix("Value error, ")}
                                      for e in exc.errors()]) from None
    gains = runtime.declare_payload(payload)
    return PayloadResponse(payload_kg=runtime.payload_kg, robot_model=runtime.params.describe(),
                           gains_in_use=runtime.gains_in_use(gains), gains=_gains_dict(gains))
