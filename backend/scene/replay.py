"""A recording replayed in the 3D scene, for one console's views only (a part of :class:`ConsoleScene`).

A console in replay mode sends the frame it shows (``PUT /api/console/replay``, about 12 a
second) with its scene session id (:mod:`backend.scene.sessions`); every viser client of that
session then shows the recorded arm instead of the live one, and no other client changes. It
uses viser 1.1's client-scoped scene (``ClientHandle.scene``): a client-scoped node shadows the
server's node of the same name for that one client, children hang from the name's node the
client shows, and the server's node, with its latest state, shows again once the client's is
removed. Per client:

- hidden frames named :data:`HIDDEN` hide the live arm (``/robot``: measured, ghost, cables, tip,
  frames, truth), the plan and the executed trace, the follow-the-leader path, the
  teleoperation gizmo and the waypoints;
- a frame named ``/table`` at the recorded table position carries the table's drawings there;
- ``/replay``: an :class:`~backend.scene.bodies.Arm` in the recorded pose (measured, and the
  commanded ghost as the view flags say), its cables coloured by the recorded tension classes,
  and a label at its tip naming the replay and its time.

A session's replay lasts until the console ends it (``frame: null``) or no client of the session
has been connected for :data:`IDLE_S` (the console's page was closed); a client that joins the
session meanwhile (a reloaded view) gets it from the update thread. A client that shows a replay
acts on nothing: its clicks and drags are refused (:meth:`SceneReplay.shows_replay`).
:class:`SceneReplay` is a mixin of :class:`backend.scene.server.ConsoleScene`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from backend.scene.bodies import Arm
from backend.scene.geometry import tension_colours
from backend.scene.sessions import MAX_SESSIONS

#: the server's nodes a replaying client does not see (hidden by a client-scoped frame of the name)
HIDDEN = ("/robot", "/plan", "/follow", "/teleop", "/waypoints")
IDLE_S = 120.0          # s without a connected client after which a session's replay is forgotten


@dataclass(frozen=True)
class ReplayPose:
    """What the scene draws of one replayed frame (SI: rad, m, N; time in the recording, s)."""

    t_s: float | None
    measured_angles: np.ndarray           # (6, 2)
    desired_angles: np.ndarray            # (6, 2)
    table_measured: float
    table_desired: float
    tensions: np.ndarray                  # (18,), NaN where the recording has none
    classes: tuple[str, ...] | None       # the recorded tension classes (None: classified here)

    @classmethod
    def of(cls, *, measured_angles, desired_angles, table_measured, table_desired, measured_tensions,
           tension_classes=None, t_s=None) -> "ReplayPose":
        """From a frame's fields, where a reading may be null (non-finite in the recording): a null
        measured angle or table is drawn at the commanded one, a null commanded at the measured
        one (0 when both are null); a null tension counts as slack."""
        def rows(a):
            return np.array([[np.nan if v is None else float(v) for v in row] for row in a], dtype=float)

        measured, desired = rows(measured_angles), rows(desired_angles)
        measured = np.where(np.isnan(measured), desired, measured)
        desired = np.where(np.isnan(desired), measured, desired)
        tables = [v for v in (table_measured, table_desired) if v is not None]
        table_m = float(table_measured if table_measured is not None else tables[0] if tables else 0.0)
        table_d = float(table_desired if table_desired is not None else table_m)
        return cls(t_s=None if t_s is None else float(t_s), measured_angles=np.nan_to_num(measured),
                   desired_angles=np.nan_to_num(desired), table_measured=table_m, table_desired=table_d,
                   tensions=np.array([np.nan if v is None else float(v) for v in measured_tensions], dtype=float),
                   classes=None if tension_classes is None else tuple(tension_classes))


@dataclass
class _SessionReplay:
    pose: ReplayPose
    seen: float = field(default_factory=time.monotonic)     # monotonic s a client of the session was last connected


class _ClientReplay:
    """One viser client's replay: the live nodes hidden, the table moved, the recorded arm drawn."""

    def __init__(self, client, params):
        scene = client.scene
        with client.atomic():
            self.hidden = [scene.add_frame(name, show_axes=False, visible=False) for name in HIDDEN]
            self.table = scene.add_frame("/table", show_axes=False)
            self.root = scene.add_frame("/replay", show_axes=False)
            self.arm = Arm(scene, "/replay", params)
            self.label = scene.add_label("/replay/tip/label", "REPLAY", position=(0.0, 0.0, 0.03))
        self.tip: np.ndarray | None = None           # the measured tip drawn, world frame, m
        self._drawn: tuple | None = None             # (pose, view version) drawn

    def draw(self, client, pose: ReplayPose, version: int, view: dict, window: tuple[float, float]) -> None:
        if self._drawn is not None and self._drawn[0] is pose and self._drawn[1] == version:
            return
        self._drawn = (pose, version)
        colours = tension_colours(pose.tensions, *window, classes=pose.classes)
        with client.atomic():
            self.table.position = (pose.table_measured, 0.0, 0.0)
            _, tip, _ = self.arm.draw(pose.measured_angles, pose.desired_angles, pose.table_measured,
                                      pose.table_desired, colours, ghost=view["ghost"], cables=view["cables"])
            self.label.text = "REPLAY" if pose.t_s is None else f"REPLAY {pose.t_s:.1f} s"
        self.tip = tip

    def remove(self) -> None:
        for handle in (*self.hidden, self.table, self.root):      # /replay takes the arm and the label
            handle.remove()


class SceneReplay:
    """The per-session replays; see the module docstring."""

    def _build_replays(self) -> None:
        self._replays: dict[str, _SessionReplay] = {}             # scene session -> its replay
        self._replay_drawings: dict[int, _ClientReplay] = {}      # viser client id -> its drawing

    def set_replay(self, session_id: str, pose: ReplayPose | None) -> dict:
        """Show ``pose`` in the views of ``session_id`` (None: the live arm again); what they show now."""
        with self._lock:
            if pose is None:
                self._replays.pop(session_id, None)
            else:
                replay = self._replays.pop(session_id, None) or _SessionReplay(pose)
                replay.pose = pose
                self._replays[session_id] = replay                 # the newest last: evicted last
                while len(self._replays) > MAX_SESSIONS:
                    self._replays.pop(next(iter(self._replays)))
            self._sync_replays()
            return self.replay_state(session_id)

    def replay_state(self, session_id: str) -> dict:
        """The replay of ``session_id``: its time, how many views draw it and the tip they draw."""
        with self._lock:
            replay = self._replays.get(session_id)
            drawn = [d for cid, d in self._replay_drawings.items()
                     if self._session_of.get(cid) == session_id and d.tip is not None]
            return {"session": session_id, "active": replay is not None,
                    "t_s": None if replay is None else replay.pose.t_s, "clients": len(drawn),
                    "tip": [float(v) for v in drawn[0].tip] if drawn else None,
                    "table": float(drawn[0].table.position[0]) if drawn else None}

    def replay_pose_of(self, client_id: int) -> ReplayPose | None:
        """The replayed frame this viser client shows (None: the live arm)."""
        with self._lock:
            if client_id not in self._replay_drawings:
                return None
            replay = self._replays.get(self._session_of.get(client_id))
            return None if replay is None else replay.pose

    def shows_replay(self, client_id: int) -> bool:
        """Whether this viser client shows a replay (its gestures then act on nothing)."""
        return client_id in self._replay_drawings

    def _sync_replays(self) -> None:
        """Draw each session's replay in its clients, remove it where it ended (lock held)."""
        if not self._replays and not self._replay_drawings:
            return
        clients = self.server.get_clients()
        for cid, drawing in list(self._replay_drawings.items()):
            if cid not in clients or self._session_of.get(cid) not in self._replays:
                del self._replay_drawings[cid]
                if cid in clients:
                    try:
                        drawing.remove()
                    except Exception:  # noqa: BLE001 - a client that went meanwhile
                        pass
        now = time.monotonic()
        window = self._tension_window()
        for cid, client in clients.items():
            replay = self._replays.get(self._session_of.get(cid))
            if replay is None:
                continue
            replay.seen = now
            drawing = self._replay_drawings.get(cid)
            if drawing is None:
                drawing = self._replay_drawings[cid] = _ClientReplay(client, self.params)
            drawing.draw(client, replay.pose, self.state.version, self.state.view, window)
        for sid, replay in list(self._replays.items()):
            if now - replay.seen > IDLE_S:
                del self._replays[sid]
