"""The viser 3D scene server, started by the runtime beside the HTTP API.

The scene's real content belongs to the console; for now it shows the arm's backbone as line
segments (measured pose in blue, reference in grey, world frame: ``x_arm + table X``) and the
tip frame, updated at about 20 Hz from the loop's snapshots in a thread of its own.
viser takes the next free port when the requested one is busy: :attr:`Scene.port` is the one
it got (``server.get_port()``).
"""

from __future__ import annotations

import threading

import numpy as np

from model.kinematics import pose_from_angles

_X = np.array([1.0, 0.0, 0.0])


def _rotation_to_wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    m = np.asarray(r)
    w = np.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2.0
    x = np.copysign(np.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2.0, m[2, 1] - m[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2.0, m[0, 2] - m[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2.0, m[1, 0] - m[0, 1])
    q = np.array([w, x, y, z])
    return tuple(float(v) for v in q / np.linalg.norm(q))


def backbone_segments(angles: np.ndarray, table: float, params) -> tuple[np.ndarray, np.ndarray]:
    """Segments (7, 2, 3) m of Link_0..Link_6 in the world frame, and the tip frame (3, 3)."""
    pose = pose_from_angles(np.asarray(angles), params)
    points = np.vstack([np.zeros((1, 3)), pose.joint_centers]) + table * _X       # (8, 3)
    return np.stack([points[:-1], points[1:]], axis=1), pose.link_frames[-1]


class Scene:
    """A viser server showing the robot; see the module docstring."""

    def __init__(self, runtime, host: str, port: int, rate_hz: float = 20.0):
        import viser

        self.runtime = runtime
        self.server = viser.ViserServer(host=host, port=port, label="CSR console", verbose=False)
        self.port = self.server.get_port()
        self._period = 1.0 / rate_hz
        params = runtime.params
        zero = np.zeros((6, 2))
        segments, _ = backbone_segments(zero, 0.0, params)
        scene = self.server.scene
        scene.add_grid("/ground", width=1.5, height=0.6, cell_size=0.05, position=(0.55, 0.0, -0.05))
        self._desired = scene.add_line_segments("/robot/desired", segments, (150, 150, 150), thickness=0.004)
        self._measured = scene.add_line_segments("/robot/measured", segments, (40, 110, 230), thickness=0.008)
        self._tip = scene.add_frame("/robot/tip", axes_length=0.04, axes_radius=0.002)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scene", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last = -1
        params = self.runtime.params
        while not self._stop.wait(self._period):
            loop = self.runtime.loop
            snap = None if loop is None else loop.snapshot
            if snap is None or snap.tick == last:
                continue
            last = snap.tick
            try:
                measured, tip_frame = backbone_segments(snap.measured_angles, snap.table_measured, params)
                desired, _ = backbone_segments(snap.desired_angles, snap.table_desired, params)
                self._measured.points = measured
                self._desired.points = desired
                self._tip.position = tuple(float(v) for v in measured[-1, 1])
                self._tip.wxyz = _rotation_to_wxyz(tip_frame)
            except Exception:  # noqa: BLE001 - a bad frame must not end the scene
                continue

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()
