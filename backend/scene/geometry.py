"""The 3D scene's geometry and colours: pure numpy, no viser.

It owns the colours of everything the scene draws, the meshes its bodies are made of
(:func:`cylinder_mesh`), rotation matrices as viser's quaternions (:func:`wxyz_from_matrices`),
the cables' colours by tension class (:func:`tension_colours`, on the one rule of
:func:`backend.telemetry.tension_classes`), and the line segments of the cables, the backbone
and polylines in the world frame (``x_arm + table X``, m; Z up).
"""

from __future__ import annotations

import numpy as np

from backend.telemetry import HIGH_TENSION_FRACTION, tension_classes
from model.params import CABLE_JOINT, N_CABLES

X_AXIS = np.array([1.0, 0.0, 0.0])          # the table moves the arm along it

# colours (RGB 0..255)
LINK_COLOUR = (35, 85, 215)
DISC_COLOUR = (185, 195, 215)
RING_COLOUR = (60, 60, 70)
GHOST_COLOUR = (235, 150, 40)
TIP_COLOUR = (30, 60, 160)
SLACK_COLOUR = np.array([70, 130, 255])
NOMINAL_LOW = np.array([40, 175, 80])
NOMINAL_HIGH = np.array([225, 205, 40])
HIGH_COLOUR = np.array([245, 140, 30])
OVERLOAD_COLOUR = np.array([225, 30, 30])
WAYPOINT_COLOUR = (250, 120, 20)
PATH_COLOUR = (20, 160, 90)
PATH_BAD_COLOUR = (220, 60, 60)
SWEPT_COLOUR = (120, 170, 140)
TRACE_COLOUR = (200, 40, 160)
FOLLOW_COLOUR = (10, 140, 200)        # the path a follow-the-leader session traced
PREVIEW_COLOUR = (150, 70, 220)
OBSTACLE_COLOUR = (220, 60, 60)
TRUTH_COLOUR = (230, 40, 230)


def wxyz_from_matrices(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) as (w, x, y, z) of rotation matrices (..., 3, 3).

    The magnitudes from the diagonal, the signs from the off-diagonal differences (w >= 0):
    exact for rotation matrices, and a few microseconds for the scene's batches.
    """
    m = np.asarray(r, dtype=float)
    d0, d1, d2 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    w = 0.5 * np.sqrt(np.maximum(0.0, 1.0 + d0 + d1 + d2))
    x = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1.0 + d0 - d1 - d2)), m[..., 2, 1] - m[..., 1, 2])
    y = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1.0 - d0 + d1 - d2)), m[..., 0, 2] - m[..., 2, 0])
    z = np.copysign(0.5 * np.sqrt(np.maximum(0.0, 1.0 - d0 - d1 + d2)), m[..., 1, 0] - m[..., 0, 1])
    q = np.stack([w, x, y, z], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def cylinder_mesh(segments: int = 20, centred: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A closed unit cylinder along +X (radius 1, length 1; from x=0, or centred), vertices and faces."""
    a = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    x0, x1 = (-0.5, 0.5) if centred else (0.0, 1.0)
    v = np.concatenate([np.column_stack([np.full(segments, x0), ring]),
                        np.column_stack([np.full(segments, x1), ring]),
                        [[x0, 0.0, 0.0], [x1, 0.0, 0.0]]])
    faces = []
    c0, c1 = 2 * segments, 2 * segments + 1
    for k in range(segments):
        n = (k + 1) % segments
        faces += [[k, n, segments + n], [k, segments + n, segments + k],      # side
                  [c0, n, k], [c1, segments + k, segments + n]]             # caps
    return v.astype(np.float32), np.asarray(faces, dtype=np.uint32)


_CLASS_COLOUR = {"slack": SLACK_COLOUR, "high": HIGH_COLOUR, "overload": OVERLOAD_COLOUR}


def tension_colours(tensions: np.ndarray, t_min: float, t_max: float, classes=None) -> np.ndarray:
    """RGB (18, 3) uint8 for measured tensions (N), by their :func:`~backend.telemetry.tension_classes`:
    slack, nominal (green to yellow with the tension up to the high threshold), high, overload.
    ``classes`` (18 names) are used instead of classifying again when given (a recording's)."""
    t = np.asarray(tensions, dtype=float)
    frac = np.clip(np.nan_to_num(t, nan=0.0) / (HIGH_TENSION_FRACTION * t_max), 0.0, 1.0)[:, None]
    out = NOMINAL_LOW + frac * (NOMINAL_HIGH - NOMINAL_LOW)
    classes = np.asarray(tension_classes(t, t_min, t_max) if classes is None else classes)
    for name, colour in _CLASS_COLOUR.items():
        out[classes == name] = colour
    return out.astype(np.uint8)


# cable j runs through holes P_0j, D_1j, P_1j, ..., D_tj, P_tj: the segments it has
CABLE_SEGMENTS = [(j, k) for j in range(N_CABLES) for k in range(2 * int(CABLE_JOINT[j]) + 1)]
CABLE_OF_SEGMENT = np.array([j for j, _ in CABLE_SEGMENTS])      # the cable each segment belongs to
BASE_STUB = 0.06        # m: each cable is drawn this far into the base box behind Link_0


def _cable_segment_index() -> tuple[np.ndarray, np.ndarray]:
    """For every cable segment, the rows of its two ends in ``holes`` = [P (7 x 18); D (6 x 18)]."""
    def p(i, j):
        return i * N_CABLES + j

    def d(i, j):                                             # D_(i+1)j: distal disc of Link_i
        return (7 + i) * N_CABLES + j

    start, end = [], []
    for j, k in CABLE_SEGMENTS:
        if k == 0:                                           # into Link_0 from the motor side
            start.append(p(0, j)), end.append(p(0, j))
            continue
        i = (k - 1) // 2                                     # through Link_i, then across joint i+1
        if (k - 1) % 2 == 0:
            start.append(p(i, j)), end.append(d(i, j))
        else:
            start.append(d(i, j)), end.append(p(i + 1, j))
    return np.array(start), np.array(end)


_SEG_START, _SEG_END = _cable_segment_index()
_SEG_STUB = np.array([k == 0 for _, k in CABLE_SEGMENTS])


def cable_segments(pose, table: float) -> np.ndarray:
    """Line segments (n, 2, 3) of all 18 cables, world frame, in the order of ``CABLE_SEGMENTS``:
    P_0j, D_1j, P_1j, ..., D_tj, P_tj (the hole centres), and a stub into the base box."""
    holes = np.concatenate([pose.holes_p, pose.holes_d]).reshape(-1, 3) + table * X_AXIS
    out = np.stack([holes[_SEG_START], holes[_SEG_END]], axis=1)
    out[_SEG_STUB, 0, 0] -= BASE_STUB
    return out


def backbone_points(pose, table: float) -> np.ndarray:
    """Link_0's proximal end and O_m1..O_m7, world frame (8, 3)."""
    return np.vstack([np.zeros((1, 3)), pose.joint_centers]) + table * X_AXIS


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """Line segments (n - 1, 2, 3) joining consecutive points; one degenerate segment for fewer than two."""
    pts = np.asarray(points, dtype=float)
    if len(pts) < 2:
        return np.zeros((1, 2, 3))
    return np.stack([pts[:-1], pts[1:]], axis=1)

