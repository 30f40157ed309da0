"""The FastAPI application: ``create_app(settings)``.

Its ``lifespan`` owns the :class:`~backend.runtime.Runtime` (driver, control loop, recorder,
job runner, telemetry, viser and Foxglove servers): started before the first request, stopped
after the last one (uvicorn runs it on Ctrl-C and SIGTERM), so the motors are disabled, files
closed, threads joined and ports freed. One process only: the loop and the viser server are
singletons (never run it with uvicorn's ``--workers`` or ``--reload``).
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager

from typing import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import BaseModel

from backend.api.guard import BodyLimit, HostGuard, host_policy, validation_error_response
from backend.api.routes import auth, commands, console, jobs, recordings, scene, state
from backend.config import REPO_ROOT, Settings
from backend.control.loop import LoopCommandError
from backend.loophost.client import LoopUnavailable
from backend.runtime import Runtime
from backend.wire import add_to_openapi


class Message(BaseModel):
    detail: str


_ERRORS = {401: {"model": Message, "description": "no or wrong operator token"},
           403: {"model": Message, "description": "the control lease is not yours"},
           409: {"model": Message, "description": "not now: the loop is stopped, a job runs, or the lease is held"}}
_READ_ERRORS = {503: {"model": Message, "description": "the service is starting or stopping"}}


def create_app(settings: Settings | None = None, on_started: Callable[[Runtime], None] | None = None,
               on_stopped: Callable[[Runtime], None] | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        runtime = Runtime(settings)
        await run_in_threadpool(runtime.start)
        await run_in_threadpool(app.openapi)      # built once here, not by the first client that asks
        runtime.telemetry.attach(asyncio.get_running_loop())
        app.state.runtime = runtime
        if on_started is not None:
            on_started(runtime)
        try:
            yield
        finally:
            app.state.runtime = None
            await run_in_threadpool(runtime.stop)
            if on_stopped is not None:
                on_stopped(runtime)

    app = FastAPI(title="CSR console", version="0.1.0", lifespan=lifespan,
                  responses={400: {"model": Message, "description": "the request body is not valid JSON"}},
                  description="Operator console of the cable-driven snake-like robot. SI units (rad, m, N, s); "
                              "fields in degrees end in `_deg`. Reading is open; commands need "
                              "`Authorization: Bearer <token>` and the control lease (`X-CSR-Lease`).")
    app.state.runtime = None
    app.state.settings = settings
    app.state.host_policy = host_policy(settings)
    # outermost first: the Host check, then the size limit (backend/api/guard.py)
    app.add_middleware(BodyLimit, max_bytes=settings.max_request_bytes)
    app.add_middleware(HostGuard, policy=app.state.host_policy)
    app.add_exception_handler(RequestValidationError, validation_error_response)
    app.include_router(state.router, responses=_READ_ERRORS)
    app.include_router(commands.router, responses={**_ERRORS, **_READ_ERRORS})
    app.include_router(jobs.router, responses={**_ERRORS, 404: {"model": Message, "description": "no such job"},
                                               **_READ_ERRORS})
    app.include_router(recordings.router, responses={404: {"model": Message, "description": "no such recording"},
                                                     **_READ_ERRORS})
    app.include_router(auth.router, responses={**_ERRORS, **_READ_ERRORS})
    app.include_router(scene.router, responses={**_ERRORS, **_READ_ERRORS})
    app.include_router(console.router, responses={**_ERRORS, 404: {"model": Message, "description": "no such waypoint"},
                                                  **_READ_ERRORS})

    @app.exception_handler(LoopUnavailable)
    async def _unavailable(request: Request, exc: LoopUnavailable):
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(LoopCommandError)
    async def _refused(request: Request, exc: LoopCommandError):
        return JSONResponse(status_code=422, content={"detail": [{"loc": ["body"], "msg": str(exc),
                                                                  "type": "value_error"}]})

    _add_wire_schemas(app)
    _mount_console(app)
    return app


def _add_wire_schemas(app: FastAPI) -> None:
    """The OpenAPI document also defines the streamed messages (:mod:`backend.wire`): the telemetry
    frames, the telemetry client's message and the recordings' channels."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = add_to_openapi(build())
        return app.openapi_schema

    app.openapi = openapi


def _mount_console(app: FastAPI) -> None:
    """The browser console at ``/`` (``frontend/``), else a placeholder page; its 3D view is
    ``/scene/`` (``backend/api/routes/scene.py``)."""
    for candidate in (REPO_ROOT / "frontend" / "dist", REPO_ROOT / "frontend"):
        if (candidate / "index.html").is_file():
            from fastapi.staticfiles import StaticFiles

            page = candidate / "index.html"

            @app.get("/", response_class=HTMLResponse, include_in_schema=False)
            @app.get("/index.html", response_class=HTMLResponse, include_in_schema=False)
            def console_page() -> HTMLResponse:
                return HTMLResponse(page.read_text(), headers={"Cache-Control": "no-cache",
                                                               "X-Frame-Options": "DENY"})

            app.mount("/", StaticFiles(directory=str(candidate), html=True), name="console")
            return

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index(request: Request) -> str:
        runtime = request.app.state.runtime
        scene = ('<iframe src="/scene/" style="width:100%;height:70vh;border:0"></iframe>'
                 if runtime is not None and runtime.scene is not None else "<p>3D scene disabled</p>")
        return (f"<!doctype html><title>CSR console</title><h1>CSR console</h1>"
                f'<p><a href="/docs">API (OpenAPI)</a> · <a href="/api/state">state</a> · '
                f'<a href="/api/recordings">recordings</a></p>{scene}')
