"""Who may act in the 3D scene, and what the clients' gestures do (a part of :class:`ConsoleScene`).

Each viser connection is admitted only through the service's own proxy and carries the scene
session it came through (:mod:`backend.scene.sessions`); a drag or click that changes
something is accepted only from a session bound to the current control lease, any other client
is told its view does not act. The gestures: waypoint gizmos drag waypoints, a click adds one
on the horizontal plane at the last waypoint's height and a shift-click deletes the nearest
(``waypoints`` mode), the tip gizmo drives the robot through :mod:`backend.teleop`
(``teleop`` mode). :class:`SceneInputs` is a mixin of :class:`backend.scene.server.ConsoleScene`.
The hooks on viser's connections (:func:`on_raw_connect`, :func:`on_raw_disconnect`) are here too.
"""

from __future__ import annotations

import numpy as np

from backend.deadman import TeleopRefused
from model.kinematics import pose_from_angles


class SceneInputs:
    """Admission, the lease check and the GUI/gizmo callbacks; see the module docstring."""

    # ------------------------------------------------------------------ who may act
    async def _admit(self, client_id: int, request_headers) -> bool:
        """A new viser connection: the service's proxy only (else refused); note its session."""
        if not self.sessions.is_proxy(request_headers.get("X-CSR-Scene-Proxy")):
            return False
        self._session_of[client_id] = request_headers.get("X-CSR-Scene-Session")
        return True

    def _may_act(self, event, what: str) -> bool:
        """Whether the event's client may change something; if not, it is told why (once per gesture).
        A client that shows a replay (:mod:`backend.scene.replay`) acts on nothing."""
        replaying = self.shows_replay(event.client_id)
        if not replaying and self.sessions.may_control(self._session_of.get(event.client_id)):
            return True
        if event.client is not None and getattr(event, "phase", "start") in ("start", None):
            event.client.add_notification(
                f"{what}: view only",
                "This 3D view shows a replay: leave the replay in the console to act." if replaying else
                "This 3D view does not act for the control lease: sign in and take control in the console.",
                auto_close_seconds=5.0, color="yellow")
        return False

    # ------------------------------------------------------------------ waypoints
    def _waypoint_callback(self, index: int):
        def on_update(event) -> None:
            if self._mode != "waypoints" or not self._may_act(event, "Moving a waypoint"):
                return
            position = np.asarray(event.target.position, dtype=float)
            with self._lock:
                self._dragging_waypoint = None if event.phase == "end" else index
                try:
                    self.state.move_waypoint(index, position)
                except ValueError:
                    pass
        return on_update

    def _on_click(self, event) -> None:
        if self._mode != "waypoints" or not self._may_act(event, "Adding a waypoint"):
            return
        origin = np.asarray(event.ray_origin, dtype=float)
        direction = np.asarray(event.ray_direction, dtype=float)
        points = self.state.waypoints
        snap = self.runtime.loop.snapshot if self.runtime.loop is not None else None
        if points:
            z = points[-1][2]
        elif snap is not None:
            z = float(pose_from_angles(np.asarray(snap.desired_angles), self.params).joint_centers[-1, 2])
        else:
            z = 0.0
        if abs(direction[2]) < 1e-6:
            return
        s = (z - origin[2]) / direction[2]
        if s <= 0:
            return
        point = origin + s * direction
        try:
            self.state.add_waypoint(point)
        except ValueError as exc:
            event.client.add_notification("Waypoint not added", str(exc), auto_close_seconds=4.0, color="red")

    def _on_shift_click(self, event) -> None:
        if self._mode != "waypoints" or not self.state.waypoints or not self._may_act(event, "Deleting a waypoint"):
            return
        origin = np.asarray(event.ray_origin, dtype=float)
        direction = np.asarray(event.ray_direction, dtype=float)
        direction /= np.linalg.norm(direction)
        pts = np.asarray(self.state.waypoints)
        rel = pts - origin
        along = rel @ direction
        dist = np.linalg.norm(rel - along[:, None] * direction, axis=1)
        dist[along < 0] = np.inf
        k = int(np.argmin(dist))
        if dist[k] < 0.03:
            try:
                self.state.delete_waypoint(k)
            except ValueError:
                pass

    # ------------------------------------------------------------------ teleoperation
    def _on_gizmo(self, event) -> None:
        owner = f"viser:{event.client_id}"
        if self._mode != "teleop":
            return
        position = np.asarray(event.target.position, dtype=float)
        if event.phase != "end" and not self._may_act(event, "Teleoperation"):
            return
        if event.phase == "end":
            self._gizmo_owner = None
            self.teleop.end("drag ended", owner=owner)
            return
        self._gizmo_owner = owner
        try:
            self.teleop.update(position, owner=owner, source="gizmo")
        except TeleopRefused as exc:
            if event.phase == "start" and event.client is not None:
                event.client.add_notification("Teleoperation refused", str(exc), auto_close_seconds=5.0,
                                              color="red")

    def _on_disconnect(self, client) -> None:
        owner = f"viser:{client.client_id}"
        if self._gizmo_owner == owner:
            self._gizmo_owner = None
        self.teleop.disconnected(owner)


# ---------------------------------------------------------------------------- viser's connections
# viser (1.1) has no public hook that sees a connection's handshake. These reach its WebSocket
# server, where each connection's request is kept, and fail loudly at start if viser changes:
# then the scene does not start, rather than start without checking its clients.
def _websock_server(server):
    ws = getattr(server, "_websock_server", None)
    if ws is None or not hasattr(ws, "_live_connections") or not hasattr(ws, "on_client_connect"):
        import viser

        raise RuntimeError(f"viser {viser.__version__} does not expose its connections as 1.1 did: the 3D "
                           f"scene cannot check who connects to it (pin viser 1.1)")
    return ws


def on_raw_connect(server, admit) -> None:
    """``await admit(client_id, headers)`` for every new connection, before any of its messages is
    handled; a False answer closes it (code 1008)."""
    ws = _websock_server(server)

    async def check(conn) -> None:
        connection = ws._live_connections.get(conn.client_id)
        request = getattr(connection, "request", None)
        if connection is None:
            return
        if request is None or not await admit(conn.client_id, request.headers):
            await connection.close(1008, "connect through the console's /scene/ (token and lease checked there)")

    ws.on_client_connect(check)


def on_raw_disconnect(server, forget) -> None:
    _websock_server(server).on_client_disconnect(lambda conn: forget(conn.client_id))
