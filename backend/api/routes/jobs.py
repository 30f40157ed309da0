"""Jobs: move-to, tip-following path (plan, preview, execute), retract along it, calibration of the
live robot, the section 6 experiments, tuning the gains (``csr tune``) with its report plot.

Submitting answers 202 with the job (id, state ``queued``); poll ``GET /api/jobs/{id}`` for
its state, progress and result. Jobs on the robot run one at a time in submission order;
planning and experiments run in a second lane. Submitting and cancelling need the token and
the lease; reading does not.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Path, Query, status
from fastapi.responses import FileResponse

from backend.api.guard import StrictJsonRoute
from backend.api.deps import Operator, RuntimeDep, require_running
from backend.api.schemas import (CalibrateRequest, ExperimentRequest, Job, JobList, JobState, MoveToRequest,
                                 RetractRequest, TipPathRequest, TuneJobRequest)
from backend.control.loop import LoopCommandError
from backend.jobs.kinds import tune_report_png
from model import kinematics

router = APIRouter(prefix="/api/jobs", tags=["jobs"], route_class=StrictJsonRoute)
JobId = Annotated[str, Path(pattern=r"^[0-9a-f]{12}$", description="job id")]


def _submit(runtime, kind: str, params: dict, operator: str) -> Job:
    return runtime.jobs.submit(kind, params, operator)


@router.post("/move-to", response_model=Job, status_code=status.HTTP_202_ACCEPTED,
             summary="move the robot to joint angles", responses={422: {"description": "outside the limits"}})
def move_to(body: MoveToRequest, runtime: RuntimeDep, lease: Operator) -> Job:
    """Validated now (a target outside the limits is a 422 and nothing is queued), run in turn."""
    angles = np.asarray(body.radians(), dtype=float)
    try:
        kinematics.check_within_limits(angles, runtime.params, name="joint target")
        if body.table is not None:
            kinematics.check_table_within_travel(body.table, runtime.params)
    except kinematics.KinematicsError as exc:
        raise LoopCommandError(str(exc)) from None
    require_running(runtime, "queue a move")
    params = {"angles": angles.tolist(), "table": body.table, "settle_s": body.settle_s, "timeout_s": body.timeout_s}
    return _submit(runtime, "move_to", params, lease.operator)


@router.post("/tip-path", response_model=Job, status_code=status.HTTP_202_ACCEPTED,
             summary="plan, preview or execute a tip-following path")
def tip_path(body: TipPathRequest, runtime: RuntimeDep, lease: Operator) -> Job:
    """Plans from the reference the loop holds when the job runs; ``execute`` then follows it."""
    if body.action == "execute":
        require_running(runtime, "queue a path")
    return _submit(runtime, "tip_path", body.model_dump(mode="json"), lease.operator)


@router.post("/retract", response_model=Job, status_code=status.HTTP_202_ACCEPTED,
             summary="retract to the start of the path the robot came in by")
def retract(body: RetractRequest, runtime: RuntimeDep, lease: Operator) -> Job:
    """Back along the last executed tip path, or the last follow-the-leader teleoperation path
    (the one whose end the robot is at), to where it started: the same poses in reverse. Fails
    (the job, with the reason) when the robot has left the end of both."""
    require_running(runtime, "queue a retract")
    return _submit(runtime, "retract", body.model_dump(mode="json"), lease.operator)


@router.post("/calibrate", response_model=Job, status_code=status.HTTP_202_ACCEPTED,
             summary="calibrate the live robot as built: hold excitation poses in dual loop, identify, "
                     "write a calibrated robot model (its TOML under the data dir)")
def calibrate(body: CalibrateRequest, runtime: RuntimeDep, lease: Operator) -> Job:
    """Refused (409, with why) unless the loop runs, the cables are tensioned and the mode is dual;
    the job checks again when it starts. It takes ``poses`` x (move + settle + average) s."""
    require_running(runtime, "calibrate")
    snap = runtime.loop.snapshot
    if snap.tensioning:
        raise HTTPException(status.HTTP_409_CONFLICT, "cannot calibrate: the cables are still being tensioned up")
    if snap.mode != "dual":
        raise HTTPException(status.HTTP_409_CONFLICT, f"cannot calibrate: the loop is in {snap.mode} mode; the "
                            f"calibration holds its poses in dual loop (POST /api/commands/mode with mode dual first)")
    return _submit(runtime, "calibrate", body.model_dump(mode="json"), lease.operator)


@router.post("/experiment", response_model=Job, status_code=status.HTTP_202_ACCEPTED,
             summary="run a section 6 experiment (on fresh simulated robots, not the live one)")
def experiment(body: ExperimentRequest, runtime: RuntimeDep, lease: Operator) -> Job:
    presets, errors = runtime.gain_presets()
    if body.gains not in presets:
        from model.gain_files import unknown_preset_message

        raise HTTPException(422, [{"loc": ["body", "gains"], "type": "value_error",
                                   "msg": unknown_preset_message(body.gains, presets, errors)}])
    params = body.model_dump(mode="json")
    path = presets[body.gains].path
    if path is not None:                    # a gain file's: the subprocess reads it by path
        params["gains_file"] = str(path)
    return _submit(runtime, "experiment", params, lease.operator)


@router.post("/tune", response_model=Job, status_code=status.HTTP_202_ACCEPTED,
             summary="tune the control gains (csr tune: Optuna on Ray, on fresh simulated robots, not the live "
                     "one); write a gains preset and a report")
def tune(body: TuneJobRequest, runtime: RuntimeDep, lease: Operator) -> Job:
    """The preset goes to data_dir/gains/NAME.toml (then in ``GET /api/gains``), the report to
    data_dir/tuning/NAME/. The result, while it runs too: trials finished, the best so far and
    every trial's state and value (``history``). A cancel stops it resumable: the same name resumes."""
    return _submit(runtime, "tune", body.model_dump(mode="json"), lease.operator)


@router.get("", response_model=JobList, summary="list jobs, newest first")
def list_jobs(runtime: RuntimeDep, state: JobState | None = None,
              kind: Annotated[str | None, Query(max_length=32)] = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> JobList:
    return JobList(jobs=runtime.store.list(state=state, kind=kind, limit=limit))


@router.get("/{job_id}", response_model=Job, summary="one job: state, progress, result")
def get_job(job_id: JobId, runtime: RuntimeDep) -> Job:
    job = runtime.store.get(job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id}")
    return job


@router.get("/{job_id}/report.png", summary="a finished tune job's report plot (PNG)", response_class=FileResponse,
            responses={200: {"content": {"image/png": {}}}})
def tune_report(job_id: JobId, runtime: RuntimeDep,
                load_kg: Annotated[float | None, Query(ge=0.0, le=1.0, description="the study of this payload, "
                                                       "kg, when the tune had several (default: the heaviest)")] = None
                ) -> FileResponse:
    job = runtime.store.get(job_id)
    if job is None or job.kind != "tune":
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no tune job {job_id}")
    if job.state is not JobState.SUCCEEDED:          # a later tune of the same name may have written one
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"tune job {job_id} is {job.state.value}: no report plot")
    loads = [float(m) for m in job.params.get("loads") or [0.0]]
    path = tune_report_png(runtime.settings.data_dir, str(job.params.get("name", "")), loads, load_kg)
    if path is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"tune job {job_id} has no report plot"
                            + (f" of {load_kg:g} kg" if load_kg is not None else "") + " (yet)")
    return FileResponse(path, media_type="image/png", headers={"Cache-Control": "no-cache"})


@router.post("/{job_id}/cancel", response_model=Job, summary="cancel a queued or running job")
def cancel_job(job_id: JobId, runtime: RuntimeDep, lease: Operator) -> Job:
    """A queued job is cancelled at once; a running one stops (the robot holds where it is)."""
    job = runtime.jobs.cancel(job_id)
    if job is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {job_id}")
    return job
