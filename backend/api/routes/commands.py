"""Commands to the control loop: mode, joint and tip targets, hold, e-stop, reset, gains.

All need the operator token; all but the e-stop need the control lease. A target outside the
joint limits or the table travel answers 422 naming the joint and the limit, and nothing
moves. Commands that start motion answer 409 while the loop is stopped (reset first) or while
a job runs on the robot.
"""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, HTTPException

from backend.api.deps import Authenticated, Operator, RuntimeDep, require_robot_free, require_running
from backend.api.schemas import (CommandResponse, EstopRequest, GainsRequest, GainsResponse, JointTargetRequest,
                                 ModeRequest, TipTargetRequest)
from backend.control.loop import LoopCommandError
from model.control import GAIN_PRESETS, ControlGains
from model.tip_ik import solve_tip_ik

router = APIRouter(prefix="/api", tags=["commands"])


def _ok(runtime, message: str = "") -> CommandResponse:
    snap = runtime.loop.snapshot
    return CommandResponse(accepted=True, message=message, tick=None if snap is None else snap.tick)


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
    runtime.loop.set_joint_target(np.asarray(body.radians()), body.table)
    return _ok(runtime, "moving")


@router.post("/commands/tip-target", response_model=CommandResponse, summary="move the tip to a point",
             responses={422: {"description": "unreachable"}})
def tip_target(body: TipTargetRequest, runtime: RuntimeDep, lease: Operator) -> CommandResponse:
    """Solve the tip inverse kinematics near the current reference and move there (world frame, m)."""
    require_running(runtime, "move")
    require_robot_free(runtime, "move")
    snap = runtime.loop.snapshot
    table = snap.table_desired if body.table is None else body.table
    lo, hi = runtime.params.table_travel
    if not lo <= table <= hi:
        raise LoopCommandError(f"table target {table!r} m is outside the table travel [{lo:g}, {hi:g}] m")
    target = np.asarray(body.position, dtype=float) - np.array([table, 0.0, 0.0])
    try:
        angles = solve_tip_ik(target, np.asarray(snap.desired_angles), runtime.params, direction=body.direction)
    except ValueError as exc:
        raise HTTPException(422,
                            [{"loc": ["body", "position"], "msg": str(exc), "type": "unreachable"}]) from None
    runtime.loop.set_joint_target(angles, None if body.table is None else table)
    return _ok(runtime, "moving the tip")


@router.post("/commands/hold", response_model=CommandResponse, summary="stop smoothly where the reference is")
def hold(runtime: RuntimeDep, lease: Operator) -> CommandResponse:
    runtime.loop.hold()
    return _ok(runtime, "holding")


@router.post("/commands/estop", response_model=CommandResponse, summary="emergency stop (token, no lease)")
def estop(runtime: RuntimeDep, _: Authenticated, body: EstopRequest | None = None) -> CommandResponse:
    """Drives off at once, latched until reset; the running robot job fails, queued ones are cancelled."""
    reason = body.reason if body is not None else "e-stop pressed"
    runtime.estop(reason)
    return _ok(runtime, "e-stop latched")


@router.post("/commands/reset", response_model=CommandResponse, summary="clear an e-stop or a protective stop")
def reset(runtime: RuntimeDep, lease: Operator) -> CommandResponse:
    """Resumes from the measured state once the cause is gone (driver faults still present keep it stopped)."""
    runtime.loop.reset()
    return _ok(runtime, "reset requested")


def _gains_dict(gains: ControlGains) -> dict:
    return gains.model_dump(mode="json")


@router.get("/gains", response_model=GainsResponse, summary="the gains in use and the presets")
def get_gains(runtime: RuntimeDep) -> GainsResponse:
    return GainsResponse(gains=_gains_dict(runtime.loop.controller.gains),
                         presets={k: _gains_dict(v) for k, v in GAIN_PRESETS.items()})


@router.put("/gains", response_model=GainsResponse, summary="set the gains (a preset or values)",
            responses={422: {"description": "invalid gains"}})
def put_gains(body: GainsRequest, runtime: RuntimeDep, lease: Operator) -> GainsResponse:
    if body.preset is not None:
        if body.preset not in GAIN_PRESETS:
            raise HTTPException(422,
                                [{"loc": ["body", "preset"], "type": "value_error",
                                  "msg": f"unknown gain preset {body.preset!r}; use one of {', '.join(GAIN_PRESETS)}"}])
        gains = GAIN_PRESETS[body.preset]
    else:
        merged = {**runtime.loop.controller.gains.model_dump(), **body.gains.model_dump(exclude_none=True)}
        try:
            gains = ControlGains(**merged)
        except ValueError as exc:
            errors = getattr(exc, "errors", None)
            detail = ([{"loc": ["body", "gains", *e.get("loc", ())], "msg": e.get("msg", ""), "type": e.get("type", "")}
                       for e in errors()] if callable(errors) else str(exc))
            raise HTTPException(422, detail) from None
    runtime.loop.set_gains(gains)
    return GainsResponse(gains=_gains_dict(gains), presets={k: _gains_dict(v) for k, v in GAIN_PRESETS.items()})
