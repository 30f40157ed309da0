"""Recordings: the MCAP files of every job and every stretch of motion, listed and downloadable."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, status
from fastapi.responses import FileResponse

from backend.api.guard import StrictJsonRoute
from backend.api.deps import RuntimeDep
from backend.api.schemas import Recording, RecordingList
from backend.recording import is_complete

router = APIRouter(prefix="/api/recordings", tags=["recordings"], route_class=StrictJsonRoute)
RecordingName = Annotated[str, Path(pattern=r"^[\w\-.]{1,200}\.mcap$", description="file name, e.g. job-....mcap")]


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


@router.get("/{name}", summary="download a recording (MCAP; open it in Foxglove)",
            response_class=FileResponse, responses={200: {"content": {"application/octet-stream": {}}}})
def download(name: RecordingName, runtime: RuntimeDep) -> FileResponse:
    directory = runtime.settings.recordings_dir.resolve()
    path = (directory / name).resolve()
    if path.parent != directory or not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no recording {name}")
    return FileResponse(path, media_type="application/octet-stream", filename=name)
