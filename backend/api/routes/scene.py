"""The 3D scene through the service's own port: viser's client page and its WebSocket, proxied.

The viser server listens on loopback only (``Settings.viser_port``, any free port by default)
and talks to nobody but this proxy. Here, the same checks as the rest of the API apply: the
Host allow-list (middleware), the Origin of the WebSocket, and the token (through a scene
session, :mod:`backend.scene.sessions`):

- ``GET /scene/`` and ``WS /scene``: a view of the scene (nothing it sends changes anything);
- ``POST /api/console/scene-session``: with the token, a session id; with the lease as well, the
  session acts for it (``{"session": id}`` rebinds an existing session to the lease this request
  carries, or to none);
- ``GET /scene/s/{id}/`` and ``WS /scene/s/{id}``: the scene of that session.
"""

from __future__ import annotations

import html
import json
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path as PathParam, WebSocket, status
from fastapi.responses import HTMLResponse
from pydantic import BaseModel, Field

from backend.api.deps import Authenticated, RuntimeDep, optional_lease_id
from backend.api.guard import StrictJsonRoute
from backend.api.wsproxy import relay
from backend.api.schemas import Request
from backend.auth import LeaseError
from backend.config import REPO_ROOT

router = APIRouter(tags=["console"], route_class=StrictJsonRoute)
SessionId = Annotated[str, PathParam(pattern=r"^[A-Za-z0-9_\-]{16,64}$", description="scene session id")]
LeaseId = Annotated[str | None, Depends(optional_lease_id)]


class SceneSessionBody(Request):
    session: str | None = Field(None, max_length=64, description="an existing session to rebind (null: a new one)")


class SceneSessionOut(BaseModel):
    session: str = Field(description="the session id: the 3D view at /scene/s/<session>/")
    path: str = Field(description="where the 3D view of this session is served")
    acts_for_lease: bool = Field(description="drags and clicks in this view act for the lease this request "
                                             "carried; false: view only")


@router.post("/api/console/scene-session", response_model=SceneSessionOut,
             summary="a 3D view that may act for your control lease", responses={404: {"description": "no 3D scene"}})
def scene_session(runtime: RuntimeDep, _: Authenticated, lease_id: LeaseId,
                  body: SceneSessionBody | None = None) -> SceneSessionOut:
    """With the token: a scene session. With ``X-CSR-Lease`` as well (it must be the current
    lease, else 403), gizmo drags and clicks in its view act for that lease while it lasts.
    Send ``{"session": id}`` again whenever the console's lease changes."""
    if runtime.scene is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "the 3D scene is not running (csr serve --no-viser)")
    if lease_id is not None:
        try:
            runtime.leases.check(lease_id)
        except LeaseError as exc:
            raise HTTPException(status.HTTP_403_FORBIDDEN, str(exc)) from None
    sessions = runtime.scene_sessions
    session = None
    if body is not None and body.session is not None:
        session = sessions.bind(body.session, lease_id)
        if session is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, "no such scene session (the service restarted?): "
                                                           "ask for a new one")
    if session is None:
        session = sessions.mint(lease_id)
    return SceneSessionOut(session=session.id, path=f"/scene/s/{session.id}/", acts_for_lease=lease_id is not None)


SOFTWARE_RENDERING_SCRIPT = REPO_ROOT / "frontend" / "scene-software.js"


@lru_cache(maxsize=4)
def _viser_page(software_fps: float, software_interactive_fps: float) -> bytes:
    """viser's client page with ``frontend/scene-software.js`` ahead of viser's code: where the
    browser renders WebGL in software, no multisampling and at most ``software_fps`` frames/s
    (``software_interactive_fps`` while the camera is being moved)."""
    import viser

    page = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_text(encoding="utf-8")
    config = html.escape(json.dumps({"software_fps": software_fps,
                                     "software_interactive_fps": software_interactive_fps}), quote=True)
    script = f'<script data-config="{config}">\n{SOFTWARE_RENDERING_SCRIPT.read_text(encoding="utf-8")}</script>'
    head = page.index("<head>") + len("<head>")
    return (page[:head] + script + page[head:]).encode("utf-8")


def _page(runtime) -> HTMLResponse:
    if runtime.scene is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "the 3D scene is not running (csr serve --no-viser)")
    # framed by the console, possibly from another of this machine's names (?sceneHost=): no
    # X-Frame-Options; a session page acts only for whoever knows its unguessable id
    return HTMLResponse(_viser_page(runtime.settings.scene_software_fps,
                                    runtime.settings.scene_software_interactive_fps),
                        headers={"Cache-Control": "no-cache", "Referrer-Policy": "no-referrer"})


@router.get("/scene/", response_class=HTMLResponse, include_in_schema=False)
def view_page(runtime: RuntimeDep) -> HTMLResponse:
    return _page(runtime)


@router.get("/scene/s/{session}/", response_class=HTMLResponse, include_in_schema=False)
def session_page(session: SessionId, runtime: RuntimeDep) -> HTMLResponse:
    return _page(runtime)


@router.websocket("/scene")
async def view_socket(websocket: WebSocket):
    await _proxy(websocket, None)


@router.websocket("/scene/s/{session}")
async def session_socket(websocket: WebSocket, session: str):
    await _proxy(websocket, session)


async def _proxy(websocket: WebSocket, session_id: str | None) -> None:
    """Check the session (the Origin was checked by the middleware), then relay frames between
    the browser and viser."""
    runtime = getattr(websocket.app.state, "runtime", None)
    if runtime is None or runtime.scene is None:
        await websocket.close(code=1013)
        return
    sessions = runtime.scene_sessions
    if session_id is not None and sessions.get(session_id) is None:
        await websocket.close(code=1008)          # before accept: the handshake gets HTTP 403
        return
    headers = {"X-CSR-Scene-Proxy": sessions.proxy_secret}
    if session_id is not None:
        headers["X-CSR-Scene-Session"] = session_id
    await relay(websocket, f"ws://127.0.0.1:{runtime.scene.port}/", headers)
