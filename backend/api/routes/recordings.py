"""Recordings: the MCAP files of every job and every stretch of motion, listed, downloadable and
replayable (an index, then the snapshots of a window at a time, read by seeking the file)."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path as FilePath
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, Response

from backend.api.deps import RuntimeDep
from backend.api.guard import StrictJsonRoute
from backend.api.schemas import Recording, RecordingList, ReplayFrames, ReplayIndex
from backend.recording import is_complete, replay

router = APIRouter(prefix="/api/recordings", tags=["recordings"], route_class=StrictJsonRoute)
RecordingName = Annotated[str, Path(pattern=r"^[\w\-.]{1,200}\.mcap$", description="file name, e.g. job-....mcap")]
NOT_REPLAYABLE = {404: {"description": "no such recording"},
                  409: {"description": "not replayable: not an MCAP file, no snapshots in it, or not readable; "
                                       "the message says which"}}


@router.get("", response_model=RecordingList, summary="list recordings, newest first")
def list_recordings(runtime: RuntimeDep) -> RecordingList:
    directory = runtime.settings.recordings_dir
    current = runtime.recorder.current if runtime.recorder else None
    out = []
    for path in directory.glob("*.mcap") if directory.is_dir() else ():
        try:
            st = path.stat()
        except OSError:
            continue
        out.append(Recording(name=path.name, size=st.st_size, modified=st.st_mtime, active=path.name == current,
                             complete=path.name != current and is_complete(path)))
    out.sort(key=lambda r: r.modified, reverse=True)
    return RecordingList(recordings=out)


def _recording_path(runtime, name: str) -> FilePath:
    """The file of recording ``name`` in the recordings folder; 404 if there is none."""
    directory = runtime.settings.recordings_dir.resolve()
    path = (directory / name).resolve()
    if path.parent != directory or not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no recording {name}")
    return path


@router.get("/{name}", summary="download a recording (MCAP; open it in Foxglove)",
            response_class=FileResponse, responses={200: {"content": {"application/octet-stream": {}}}})
def download(name: RecordingName, runtime: RuntimeDep) -> FileResponse:
    return FileResponse(_recording_path(runtime, name), media_type="application/octet-stream", filename=name)


@contextmanager
def _replay_errors(name: str):
    """404 for a recording that went, 409 saying why one cannot be replayed."""
    try:
        yield
    except FileNotFoundError:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no recording {name}") from None
    except replay.ReplayError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    except OSError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, f"{name}: cannot be read ({exc.strerror or exc})") from None


def _index(path: FilePath, name: str) -> replay.ReplayIndex:
    """The replay index of a recording with snapshots (409 for one without)."""
    with _replay_errors(name):
        idx = replay.index(path)
    if idx.snapshots == 0:
        raise HTTPException(status.HTTP_409_CONFLICT, f"{name}: {replay.no_snapshots(idx)}")
    return idx


@router.get("/{name}/replay", response_model=ReplayIndex, summary="what a recording holds, for replaying it",
            responses=NOT_REPLAYABLE)
def replay_index(name: RecordingName, runtime: RuntimeDep) -> ReplayIndex:
    """Its time span (the first and last snapshot), snapshot count and rate, chunks, events and
    topics, read from its summary and indexes (cached while the file is unchanged). A torn file
    (a killed server's, before the repair at the next start) is read in order up to its last
    whole chunk (``truncated``); the file being recorded (``active``) up to its last checkpoint."""
    idx = _index(_recording_path(runtime, name), name)
    current = runtime.recorder.current if runtime.recorder else None
    return ReplayIndex(**idx.to_json(), active=name == current)


def _window_error(field: str, value: float, message: str) -> RequestValidationError:
    return RequestValidationError([{"type": "value_error", "loc": ("query", field), "msg": message, "input": value}])


@router.get("/{name}/replay/frames", response_model=ReplayFrames, responses=NOT_REPLAYABLE,
            summary="the snapshots of a window of a recording, as telemetry frames")
def replay_frames(
        name: RecordingName, runtime: RuntimeDep,
        start_s: Annotated[float, Query(ge=0.0, allow_inf_nan=False,
                                        description="window start, s from the recording's first snapshot")],
        end_s: Annotated[float, Query(allow_inf_nan=False, description=f"window end, s; above start_s, at most "
                                      f"{replay.MAX_WINDOW_S:g} s after it")],
        rate_hz: Annotated[float, Query(gt=0.0, le=replay.MAX_RATE_HZ, allow_inf_nan=False,
                                        description="frames per second of recording time at most")] = 25.0,
) -> Response:
    """The ``/csr/snapshot`` messages in [start_s, end_s] (both included), decimated to at most
    ``rate_hz`` a second (the one nearest each point of a ``1 / rate_hz`` grid from the first
    snapshot), each as the live telemetry frame (``Snapshot``: joint centres from the
    recording's robot model, tension classes from the supervisor's tension window) plus ``t_s``.
    Only the chunks holding them are read. A window past the end gives the frames there are
    (maybe none)."""
    if not end_s > start_s:
        raise _window_error("end_s", end_s, f"end_s must be above start_s ({start_s:g} s), got {end_s:g} s")
    if end_s - start_s > replay.MAX_WINDOW_S:
        raise _window_error("end_s", end_s, f"the window end_s - start_s is {end_s - start_s:g} s: at most "
                                            f"{replay.MAX_WINDOW_S:g} s a request (ask for the next window after)")
    path = _recording_path(runtime, name)
    _index(path, name)
    limits = getattr(runtime.loop, "limits", None)
    with _replay_errors(name):
        frames = replay.frames(path, start_s, end_s, rate_hz, params=runtime.params,
                               min_tension=None if limits is None else limits.min_tension,
                               max_tension=None if limits is None else limits.max_tension)
    # the frames are the recorded wire messages (non-finite numbers null): encoded as they are,
    # not validated again one by one (30 s at 100 Hz are 3000 of them)
    out = {"frames": frames, "start_s": start_s, "end_s": end_s}
    try:
        body = json.dumps(out, separators=(",", ":"), allow_nan=False)
    except ValueError:                     # a NaN in a file another writer made: null, as on the wire
        body = json.dumps(replay.finite(out), separators=(",", ":"), allow_nan=False)
    return Response(body, media_type="application/json")
