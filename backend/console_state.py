"""What the browser console and the 3D scene share: the path being edited, obstacles, view flags.

One :class:`ConsoleState` per service (``console_of(runtime)``). The HTML panels change it over
the API (``backend/api/routes/console.py``), the viser scene (``backend/scene/``)
changes it from gizmo drags and clicks and draws it; both see the same list of waypoints.

- **Waypoints** (world frame, m; at most 200) and **obstacles** (spheres, world frame, m) are
  the draft of the next tip path; planning and executing still go through the jobs API.
- **Scene mode** says what pointer input in the 3D scene does: ``view`` (nothing but the
  camera), ``waypoints`` (clicks add waypoints, their gizmos drag them), ``teleop`` (the tip
  gizmo drives the robot). Any mode but ``view`` is *armed* by the control lease that set it and
  lapses the moment that lease is no longer the current one (released, taken over, expired):
  the 3D scene has no token of its own, so a viewer cannot move anything.
- **View flags**: what the scene draws (joint frames, the commanded ghost, cables, the planned
  path and swept backbone, the executed trace, the simulator's truth).

Every change bumps :attr:`ConsoleState.version`; readers compare it to redraw only on change.
Thread-safe.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

MODES = ("view", "waypoints", "teleop")
VIEW_FLAGS = {"frames": False, "ghost": True, "cables": True, "path": True, "swept": True, "trace": True,
              "obstacles": True, "truth": False}
MAX_WAYPOINTS = 200
MAX_OBSTACLES = 50


class ConsoleStateError(ValueError):
    """A change the console state refuses; the message names the field."""


@dataclass(frozen=True)
class Obstacle:
    center: tuple[float, float, float]
    radius: float
    name: str = "sphere"

    def as_dict(self) -> dict:
        return {"center": list(self.center), "radius": self.radius, "name": self.name}


def _point(value, what: str) -> tuple[float, float, float]:
    a = np.asarray(value, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ConsoleStateError(f"{what} must be 3 finite numbers (m); got {value!r}")
    if np.abs(a).max() > 10.0:
        raise ConsoleStateError(f"{what} {a.round(4).tolist()} m is more than 10 m from the origin")
    return tuple(float(v) for v in a)


@dataclass
class ConsoleState:
    """See the module docstring."""

    waypoints: list[tuple[float, float, float]] = field(default_factory=list)
    obstacles: list[Obstacle] = field(default_factory=list)
    view: dict[str, bool] = field(default_factory=lambda: dict(VIEW_FLAGS))
    mode: str = "view"
    armed_by: str | None = None          # lease id that armed the mode
    version: int = 0
    preview_play: int = 0                # bumped to ask the scene to animate the last preview
    trace_clear: int = 0                 # bumped to ask the scene to clear the executed trace

    def __post_init__(self):
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ changes
    def _bump(self) -> None:
        self.version += 1

    def set_waypoints(self, points) -> list[tuple[float, float, float]]:
        pts = [_point(p, f"waypoint {i + 1}") for i, p in enumerate(points)]
        if len(pts) > MAX_WAYPOINTS:
            raise ConsoleStateError(f"at most {MAX_WAYPOINTS} waypoints; got {len(pts)}")
        with self._lock:
            self.waypoints = pts
            self._bump()
            return list(self.waypoints)

    def add_waypoint(self, point, index: int | None = None) -> int:
        p = _point(point, "waypoint")
        with self._lock:
            if len(self.waypoints) >= MAX_WAYPOINTS:
                raise ConsoleStateError(f"at most {MAX_WAYPOINTS} waypoints")
            index = len(self.waypoints) if index is None else max(0, min(int(index), len(self.waypoints)))
            self.waypoints.insert(index, p)
            self._bump()
            return index

    def move_waypoint(self, index: int, point) -> None:
        p = _point(point, f"waypoint {index + 1}")
        with self._lock:
            self._check_index(index)
            if self.waypoints[index] != p:
                self.waypoints[index] = p
                self._bump()

    def delete_waypoint(self, index: int) -> None:
        with self._lock:
            self._check_index(index)
            del self.waypoints[index]
            self._bump()

    def _check_index(self, index: int) -> None:
        if not 0 <= index < len(self.waypoints):
            raise ConsoleStateError(f"no waypoint {index + 1} (there are {len(self.waypoints)})")

    def set_obstacles(self, obstacles) -> list[Obstacle]:
        out = []
        for i, o in enumerate(obstacles):
            center = _point(o["center"], f"obstacle {i + 1}: center")
            radius = float(o["radius"])
            if not (np.isfinite(radius) and 0.0 < radius <= 10.0):
                raise ConsoleStateError(f"obstacle {i + 1}: radius must be in (0, 10] m; got {o['radius']!r}")
            out.append(Obstacle(center, radius, str(o.get("name") or f"sphere {i + 1}")))
        if len(out) > MAX_OBSTACLES:
            raise ConsoleStateError(f"at most {MAX_OBSTACLES} obstacles; got {len(out)}")
        with self._lock:
            self.obstacles = out
            self._bump()
            return list(out)

    def set_view(self, **flags: bool) -> dict[str, bool]:
        unknown = set(flags) - set(VIEW_FLAGS)
        if unknown:
            raise ConsoleStateError(f"unknown view flag(s) {sorted(unknown)}; use {sorted(VIEW_FLAGS)}")
        with self._lock:
            self.view.update({k: bool(v) for k, v in flags.items()})
            self._bump()
            return dict(self.view)

    def set_mode(self, mode: str, lease_id: str | None) -> None:
        if mode not in MODES:
            raise ConsoleStateError(f"unknown scene mode {mode!r}; use one of {', '.join(MODES)}")
        with self._lock:
            self.mode = mode
            self.armed_by = None if mode == "view" else lease_id
            self._bump()

    def request_preview_play(self) -> None:
        with self._lock:
            self.preview_play += 1
            self._bump()

    def request_trace_clear(self) -> None:
        with self._lock:
            self.trace_clear += 1
            self._bump()

    # ------------------------------------------------------------------ reading
    def effective_mode(self, current_lease_id: str | None) -> str:
        """The mode in force: an armed mode lapses when its lease is not the current one."""
        with self._lock:
            if self.mode != "view" and (current_lease_id is None or current_lease_id != self.armed_by):
                return "view"
            return self.mode

    def as_dict(self, current_lease_id: str | None = None) -> dict:
        with self._lock:
            return {"waypoints": [list(p) for p in self.waypoints],
                    "obstacles": [o.as_dict() for o in self.obstacles],
                    "view": dict(self.view), "mode": self.effective_mode(current_lease_id),
                    "requested_mode": self.mode, "version": self.version}


_CREATE_LOCK = threading.Lock()


def console_of(runtime) -> ConsoleState:
    """The runtime's console state (created on first use)."""
    state = getattr(runtime, "console", None)
    if state is None:
        with _CREATE_LOCK:
            state = getattr(runtime, "console", None)
            if state is None:
                state = ConsoleState()
                runtime.console = state
    return state


def current_lease_id(runtime) -> str | None:
    holder = runtime.leases.holder
    return None if holder is None else holder.lease_id
