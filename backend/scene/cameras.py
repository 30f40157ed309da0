"""The 3D scene's camera presets (a part of :class:`ConsoleScene`).

A preset is a camera position and look-at point computed from the commanded pose (``arm``,
``tip``, ``top``, ``side``, ``travel``) and, for ``scene``, the obstacles (a loaded course);
``POST /api/console/camera`` moves every connected client's camera to one, and the scene's
initial camera is the ``arm`` preset. A client that shows a replay (:mod:`backend.scene.replay`)
gets the preset of the replayed commanded pose instead.
:class:`SceneCameras` is a mixin of :class:`backend.scene.server.ConsoleScene` (it reads
``runtime``, ``params`` and ``server`` from it).
"""

from __future__ import annotations

import numpy as np

from backend.scene.geometry import X_AXIS
from model.kinematics import pose_from_angles


class SceneCameras:
    """The camera presets; see the module docstring."""

    CAMERA_PRESETS = ("arm", "tip", "top", "side", "travel", "scene")

    def camera_preset(self, name: str, pose: tuple[np.ndarray, float] | None = None) -> tuple[tuple, tuple]:
        """Camera position and look-at point (world, m) of a preset, from the commanded pose
        (``pose``: (6, 2) angles in rad and the table in m; None: the live loop's): ``arm``
        three-quarter view of the arm, ``tip`` close to the tip, ``top`` from above, ``side`` from
        -Y, ``travel`` the whole table travel, ``scene`` the arm and every obstacle (the ``arm``
        view's direction, far enough back for all of them)."""
        p = self.params
        if pose is None:
            loop = self.runtime.loop
            snap = None if loop is None else loop.snapshot
            angles = np.zeros((6, 2)) if snap is None else np.asarray(snap.desired_angles)
            table = p.table_travel[0] if snap is None else float(snap.table_desired)
        else:
            angles, table = np.asarray(pose[0], dtype=float), float(pose[1])
        centres = pose_from_angles(angles, p).joint_centers + table * X_AXIS
        tip = centres[-1]
        mid = np.array([table + 0.5 * float(centres[-1, 0] - table), 0.0, 0.0])
        if name == "tip":
            position, look_at = tip + (0.10, -0.32, 0.16), tip + (-0.08, 0.0, -0.02)
        elif name == "top":
            position, look_at = mid + (0.0, -0.06, 1.05), mid
        elif name == "side":
            position, look_at = mid + (0.0, -0.95, 0.04), mid
        elif name == "travel":
            lo, hi = p.table_travel
            centre = np.array([0.5 * (lo - 0.2 + hi + float(p.link_length_array().sum())), 0.0, 0.0])
            position, look_at = centre + (0.25, -0.95, 0.45), centre + (-0.05, 0.0, -0.04)
        elif name == "scene":
            points = [np.vstack([[table, 0.0, 0.0], centres])]
            points += [np.asarray(o.center) + o.radius * np.vstack([np.eye(3), -np.eye(3)]) for o in self.state.obstacles]
            points = np.vstack(points)
            lo, hi = points.min(axis=0), points.max(axis=0)
            look_at = 0.5 * (lo + hi)
            direction = np.array([0.3, -0.62, 0.32]) / np.linalg.norm([0.3, -0.62, 0.32])
            # far enough back that the sphere around the box fits the view with a margin (viser's
            # default field of view is 50 degrees vertical: the sphere is seen within 22 degrees)
            radius = 0.5 * float(np.linalg.norm(hi - lo))
            position = look_at + direction * max(0.35, radius / np.sin(np.radians(22)))
        elif name == "arm":
            position, look_at = mid + (0.3, -0.62, 0.32), mid + (0.0, 0.0, -0.04)
        else:
            raise ValueError(f"unknown camera preset {name!r}; use one of {', '.join(self.CAMERA_PRESETS)}")
        return tuple(float(v) for v in position), tuple(float(v) for v in look_at)

    def set_camera(self, name: str) -> int:
        """Move every connected client's camera to a preset (a replaying client's to the replayed
        pose's); the number of clients moved."""
        live = self.camera_preset(name)
        clients = self.server.get_clients()
        for cid, client in clients.items():
            replayed = self.replay_pose_of(cid)
            position, look_at = live if replayed is None else self.camera_preset(
                name, (replayed.desired_angles, replayed.table_desired))
            point_camera(client, position, look_at)
        return len(clients)


def point_camera(client, position, look_at) -> None:
    """Put a viser client's camera at ``position`` looking at ``look_at`` (world, m). The order
    matters: viser moves the look-at point with the position (to keep the orientation), so the
    position goes first and the look-at point after it."""
    with client.atomic():
        client.camera.position = position
        client.camera.look_at = look_at
