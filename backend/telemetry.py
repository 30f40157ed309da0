"""Live telemetry: the loop's snapshots fanned out to WebSocket clients at the telemetry rate.

The loop thread does almost nothing for it: its listener (:meth:`TelemetryHub.on_tick`) keeps a
reference to the newest snapshot and, every ``loop_rate / telemetry_rate`` ticks, asks the
asyncio loop to publish (``call_soon_threadsafe``, which never blocks). On the asyncio side the
snapshot is encoded once and put in every client's one-slot mailbox; each client's sender task
sends whatever its mailbox holds when it is ready. A slow or stalled client therefore only
skips frames (the slot is overwritten); it never delays the loop or the other clients.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import orjson

from backend.control.snapshot import Snapshot
from model.kinematics import world_joint_centres
from model.params import RobotParams


def _clean(value):
    """JSON-safe: arrays to lists, non-finite floats to None."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            return np.where(np.isfinite(value), value, None).tolist()
        return value.tolist()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return _clean(value.item())
    return value


HIGH_TENSION_FRACTION = 0.8        # of T_max: from here on a cable's tension counts as high


def tension_classes(tensions, t_min: float, t_max: float) -> list[str]:
    """'slack' (below ``t_min``, or no reading), 'nominal', 'high' (from 0.8 T_max) or 'overload'
    (``t_max`` and above) for each tension (N): the one rule behind the scene's cable colours, the
    console's tension bars and its alarms."""
    t = np.asarray(tensions, dtype=float)
    out = np.full(t.shape, "nominal", dtype=object)
    out[t >= HIGH_TENSION_FRACTION * t_max] = "high"
    out[t >= t_max] = "overload"
    out[~np.isfinite(t) | (t < t_min)] = "slack"
    return out.tolist()


def _encode_other(value):
    """What orjson does not take itself: arrays of other dtypes, numpy scalars."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def to_json(value) -> bytes:
    """Compact JSON (UTF-8) of ``value``: numpy arrays and scalars, dataclasses and enums
    included; a non-finite float (NaN, inf) as null. A few µs for a snapshot, where ``json.dumps``
    of its lists took over 100 µs."""
    return orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY, default=_encode_other)


def _trips(items) -> list[dict]:
    return [{"code": t.code, "message": t.message, "time": getattr(t, "time", None)} for t in items]


def snapshot_json(snap: Snapshot, wall_time: float | None = None, params: RobotParams | None = None,
                  tension_window: tuple[float, float] | None = None, sent_time: float | None = None) -> bytes:
    """The snapshot as the JSON object of :class:`backend.wire.Snapshot` (UTF-8). With the robot's
    ``params``, also the joint centres of the commanded and the measured pose in the world frame;
    with the ``tension_window`` (T_min, T_max) N, each cable's :func:`tension_classes` (computed
    here, once per message, so that no client needs kinematics or the rule of its own); with
    ``sent_time`` (s since the epoch), that too."""
    out = dict(snap.__dict__)              # the arrays, the state (an enum) and the stats (a dataclass) as they are
    out["trips"], out["faults"] = _trips(snap.trips), _trips(snap.faults)
    out["tension_problems"] = [str(p) for p in snap.tension_problems]
    out["wall_time"] = wall_time
    if tension_window is not None:
        out["tension_classes"] = tension_classes(snap.measured_tensions, *tension_window)
    if params is not None:
        out["joint_centres_desired"] = world_joint_centres(snap.desired_angles, snap.table_desired, params)
        out["joint_centres_measured"] = world_joint_centres(snap.measured_angles, snap.table_measured, params)
    if sent_time is not None:
        out["sent_time"] = sent_time
    return to_json(out)


def snapshot_message(snap: Snapshot, wall_time: float | None = None, params: RobotParams | None = None,
                     tension_window: tuple[float, float] | None = None) -> dict:
    """:func:`snapshot_json` as JSON-safe Python values (lists, floats, None), for a response model."""
    return orjson.loads(snapshot_json(snap, wall_time, params, tension_window))


def _frame_text(latest: tuple[Snapshot, float], params: RobotParams | None,
                tension_window: tuple[float, float] | None) -> str:
    """A telemetry frame: the snapshot's JSON with ``sent_time``, when the service encoded it (s
    since the epoch): a client splits its latency into the service's part (``sent_time -
    wall_time``) and the way to it."""
    return snapshot_json(*latest, params=params, tension_window=tension_window, sent_time=time.time()).decode()


def jsonable(value):
    """Any result (numpy arrays, dataclasses of them) as JSON-safe Python values."""
    if hasattr(value, "__dataclass_fields__"):
        return {k: jsonable(getattr(value, k)) for k in value.__dataclass_fields__}
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return _clean(value)


@dataclass(eq=False)
class _Client:
    min_interval: float
    slot: tuple[int, str] | None = None       # (frame number, JSON text): the one-frame mailbox
    last_frame: int = -1
    last_sent: float = 0.0
    sent: int = 0
    dropped: int = 0
    event: asyncio.Event = field(default_factory=asyncio.Event)


class TelemetryHub:
    """Fan-out of snapshots to WebSocket clients; see the module docstring."""

    def __init__(self, loop_rate_hz: float, telemetry_rate_hz: float,
                 wall_time: Callable[[], float | None] | None = None, params: RobotParams | None = None,
                 tension_window: Callable[[], tuple[float, float] | None] | None = None):
        """``wall_time()``: when the snapshot given to :meth:`on_tick` was published (the loop
        process's clock, s since the epoch); by default, when ``on_tick`` is called. ``params``:
        the robot's, for the joint centres in every frame; ``tension_window()``: (T_min, T_max) N
        for the tension classes in every frame (None: none)."""
        self.params = params
        self._tension_window = tension_window or (lambda: None)
        self.rate_hz = telemetry_rate_hz
        self._every = max(1, int(round(loop_rate_hz / telemetry_rate_hz)))
        self._wall_time = wall_time
        self._latest: tuple[Snapshot, float] | None = None
        self._next_due = -(1 << 62)         # the tick at which the next frame is due (a grid of ``_every``)
        self._state = None                  # the loop state of the last publish
        self._aio: asyncio.AbstractEventLoop | None = None
        self._wake_pending = False
        self._clients: set[_Client] = set()
        self.frames = 0

    # ------------------------------------------------------------------ loop thread
    def on_tick(self, snap: Snapshot) -> None:
        """The loop's listener (every tick, or the newest one now and then): O(1), never blocks.
        Publishes on a grid of ``loop_rate / telemetry_rate`` ticks (so a listener called every few
        ticks still gives the telemetry rate on average), and at once when the state changes."""
        wall = self._wall_time() if self._wall_time is not None else None
        self._latest = (snap, time.time() if wall is None else wall)
        due = snap.tick >= self._next_due or snap.state != self._state
        if due and self._aio is not None and not self._wake_pending:
            # the next grid point; after a gap (or a state change off the grid) restart the grid here
            grid = self._next_due + self._every
            self._next_due = grid if snap.tick < grid <= snap.tick + self._every else snap.tick + self._every
            self._state = snap.state
            self._wake_pending = True
            try:
                self._aio.call_soon_threadsafe(self._publish)
            except RuntimeError:          # the asyncio loop is closing
                self._wake_pending = False

    # ------------------------------------------------------------------ asyncio side
    def attach(self, aio: asyncio.AbstractEventLoop) -> None:
        self._aio = aio

    def detach(self) -> None:
        """No more frames: every client's sender ends (:meth:`next_frame` returns None). Any thread
        may call it: the clients' events are set on the asyncio loop, whose objects they are."""
        aio, self._aio = self._aio, None
        if aio is None:
            return
        try:
            aio.call_soon_threadsafe(self._end_all)
        except RuntimeError:            # the asyncio loop is closed: nothing waits there any more
            self._end_all()

    def _end_all(self) -> None:
        for client in list(self._clients):
            client.slot = None
            client.event.set()          # next_frame returns None: the sender ends

    def _publish(self) -> None:
        self._wake_pending = False
        latest = self._latest
        if latest is None or not self._clients:
            return
        text = _frame_text(latest, self.params, self._tension_window())
        self.frames += 1
        frame = self.frames
        now = time.monotonic()
        slack = 0.5 / self.rate_hz           # publishes come with the loop's jitter: half a frame of slack
        for client in self._clients:
            if client.min_interval > slack * 2.0 and now - client.last_sent < client.min_interval - slack:
                continue
            if client.slot is not None:
                client.dropped += 1
            client.slot = (frame, text)
            client.event.set()

    @property
    def client_count(self) -> int:
        return len(self._clients)

    def add_client(self, rate_hz: float | None) -> _Client:
        rate = self.rate_hz if rate_hz is None else min(rate_hz, self.rate_hz)
        client = _Client(min_interval=1.0 / rate)
        latest = self._latest
        if latest is not None:                    # the first frame at once
            client.slot = (self.frames, _frame_text(latest, self.params, self._tension_window()))
            client.event.set()
        self._clients.add(client)
        return client

    def remove_client(self, client: _Client) -> None:
        self._clients.discard(client)

    async def next_frame(self, client: _Client) -> str | None:
        """Wait for the client's next frame (None when the hub is shutting down)."""
        while True:
            await client.event.wait()
            client.event.clear()
            slot, client.slot = client.slot, None
            if slot is None:
                return None
            frame, text = slot
            if frame > client.last_frame:
                client.last_frame = frame
                client.last_sent = time.monotonic()
                client.sent += 1
                return text

    @property
    def attached(self) -> bool:
        return self._aio is not None
