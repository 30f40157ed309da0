"""Read-only state: the latest snapshot, the robot's limits, the loop's timing, live telemetry."""

from __future__ import annotations

import asyncio
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from backend.api.guard import StrictJsonRoute
from backend.api.deps import RuntimeDep
from backend.api.wsproxy import relay
from backend.api.schemas import LeaseInfo, LoopTiming, RobotInfo, StateResponse
from backend.telemetry import snapshot_message
from backend.wire import TelemetryRate
from model.control import ControlMode
from model.params import ANGLE_NAMES

router = APIRouter(tags=["state"], route_class=StrictJsonRoute)


def lease_info(runtime) -> LeaseInfo | None:
    holder = runtime.leases.holder
    return None if holder is None else LeaseInfo(operator=holder.operator, since=holder.since)


@router.get("/api/state", response_model=StateResponse, summary="latest snapshot of the control loop")
def get_state(runtime: RuntimeDep) -> StateResponse:
    """Desired and measured angles (rad), tensions (N), motor positions (m), table (m), mode,
    trips and faults, loop statistics; plus who holds the lease and what runs."""
    snap = runtime.loop.snapshot
    data = None
    if snap is not None:
        data = snapshot_message(snap, runtime.loop.wall_time, runtime.params, runtime.tension_window())
    recorder = runtime.recorder
    return StateResponse(snapshot=data, lease=lease_info(runtime),
                         active_jobs=runtime.jobs.active() if runtime.jobs else [],
                         recording=None if recorder is None else recorder.current,
                         recorder=None if recorder is None else recorder.stats(),
                         loop_process=runtime.loop.status())


@router.get("/api/robot", response_model=RobotInfo, summary="the robot's limits and the loop's settings")
def get_robot(runtime: RuntimeDep) -> RobotInfo:
    p = runtime.params
    return RobotInfo(angle_names=list(ANGLE_NAMES), joint_limits=p.joint_limit_array().tolist(),
                     table_travel=list(p.table_travel), link_lengths=p.link_length_array().tolist(),
                     loop_rate_hz=runtime.loop.config.rate_hz, modes=[m.value for m in ControlMode],
                     gain_presets=list(runtime.gain_presets()[0]), driver=runtime.settings.driver)


@router.get("/api/state/timing", response_model=LoopTiming, summary="period error of the control loop")
def get_timing(runtime: RuntimeDep,
               seconds: Annotated[float, Query(gt=0.0, le=60.0, description="window, s")] = 10.0) -> LoopTiming:
    """|measured period - nominal| between consecutive ticks' starts, and
    the ticks' compute times (sense to command), over the last ``seconds``."""
    t = runtime.loop.tick_times(seconds)
    err = np.abs(np.diff(t["wall_time"]) - runtime.loop.period) if len(t) > 1 else np.zeros(1)
    compute = t["compute"] if len(t) else np.zeros(1)
    stats = runtime.loop.snapshot.stats if runtime.loop.snapshot else None
    return LoopTiming(window_s=seconds, ticks=int(len(t)), period=runtime.loop.period,
                      error_p50=float(np.median(err)), error_p99=float(np.percentile(err, 99)),
                      error_max=float(err.max()), late=int(np.count_nonzero(err > runtime.loop.period)),
                      compute_p50=float(np.median(compute)), compute_p99=float(np.percentile(compute, 99)),
                      compute_max=float(compute.max()), overruns=0 if stats is None else stats.overruns)


@router.get("/api/health", summary="liveness")
def health(runtime: RuntimeDep) -> dict:
    """The service answers; the loop's state; whether the loop process lives (and why not), with
    its real-time settings (what the OS refused, the kernel's preemption model); the web side's
    nice value (``csr serve``'s ``web_nice``, and whether the OS refused it); the recorder's
    lost records; the ports; the warnings of the service's start."""
    snap = runtime.loop.snapshot
    recorder = runtime.recorder
    return {"ok": True, "state": None if snap is None else snap.state.value,
            "loop_process": runtime.loop.status(),
            "web_priority": runtime.web_priority,       # the server process's nice value, and any refusal
            "sim_device": None if runtime.device is None else {"pid": runtime.device.pid,
                                                               "alive": runtime.device.alive},
            "can_emulator": None if runtime.can_emulator is None else {
                "pid": runtime.can_emulator.pid, "alive": runtime.can_emulator.alive,
                "devices": runtime.can_emulator.status(timeout=1.0)},
            "recorder": None if recorder is None else recorder.stats(),
            "tick": None if snap is None else snap.tick,
            "tensioning": bool(runtime.loop.tensioning), "telemetry_clients": runtime.telemetry.client_count,
            "scene_path": None if runtime.scene is None else "/scene/",
            "viser_port": None if runtime.scene is None else runtime.scene.port,   # loopback, behind /scene/
            "foxglove_port": None if runtime.foxglove is None else runtime.foxglove.port,
            "warnings": list(runtime.warnings)}     # what the service started without, in plain words


@router.websocket("/api/telemetry")
async def telemetry(websocket: WebSocket, rate: float | None = None):
    """Snapshots as JSON text frames at ``rate`` Hz (default and most: the telemetry rate).

    A client that reads slowly skips frames; it never slows the loop or the other clients.
    Read-only: no token needed. Connections from foreign origins are refused.
    """
    runtime = getattr(websocket.app.state, "runtime", None)
    if runtime is None or not runtime.telemetry.attached:
        await websocket.close(code=1013)
        return
    if rate is not None and not (0.0 < rate <= 1000.0):
        await websocket.close(code=1008)
        return
    await websocket.accept()
    hub = runtime.telemetry
    client = hub.add_client(rate)

    async def send():
        while True:
            text = await hub.next_frame(client)
            if text is None:
                return
            await websocket.send_text(text)

    async def receive():
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text:
                try:
                    new_rate = TelemetryRate.model_validate_json(text).rate
                except ValidationError:
                    continue                # not a rate message (backend.wire): ignored, the stream goes on
                client.min_interval = 1.0 / min(new_rate, hub.rate_hz)

    tasks = [asyncio.create_task(send()), asyncio.create_task(receive())]
    try:
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in pending:
            t.cancel()
        for t in done:
            exc = t.exception()
            if exc is not None and not isinstance(exc, (WebSocketDisconnect, RuntimeError, OSError)):
                raise exc
    finally:
        for t in tasks:
            t.cancel()
        hub.remove_client(client)
        try:
            await websocket.close()
        except Exception:  # noqa: BLE001 - already closed
            pass


@router.websocket("/foxglove")
async def foxglove(websocket: WebSocket):
    """The Foxglove live server (the recordings' channels, live) through this port: connect
    Foxglove to ``ws://<host>:<port>/foxglove``. Read-only; foreign origins are refused (add
    ``https://app.foxglove.dev`` to ``allowed_origins`` to use Foxglove's web app)."""
    runtime = getattr(websocket.app.state, "runtime", None)
    if runtime is None or runtime.foxglove is None:
        await websocket.close(code=1013)
        return
    await relay(websocket, f"ws://127.0.0.1:{runtime.foxglove.port}/")
