"""The messages of the channels that follow Foxglove's conventions, beside ``/csr/snapshot``.

Pure functions of a :class:`~backend.control.snapshot.Snapshot` and the robot's
:class:`~model.params.RobotParams` to the bytes of one message; what is constant for a robot (the
URDF's joints and origins, the holes in their links' frames, the cables' polylines) is built once
per params object. Lengths are m, in the fixed frame ``world`` (Z up; the arm's frame, at
Link_0's proximal end, is ``world`` moved by the sliding table along X), except where a name says
otherwise (``_deg``, ``_mm``, ``_N``).

- :func:`robot_description`: ``{"data": <URDF>}`` (``std_msgs/String``, JSON);
- :func:`transforms`: ``foxglove.FrameTransforms`` (protobuf) of the measured and the commanded
  pose, one transform per URDF joint plus ``world`` -> the URDF's root, the commanded tree's frames
  prefixed ``desired/``;
- :func:`cables`: ``foxglove.SceneUpdate`` (protobuf), one line strip per cable through its holes
  in the measured pose, coloured as the console's scene colours it, encoded by hand
  (:mod:`backend.recording.protobuf_wire`: the SDK's bytes exactly, in a third of the time of
  building the SDK's objects for its ~170 points);
- :func:`scene`: ``foxglove.SceneUpdate`` of the tip path and the obstacles;
- :func:`angles` and :func:`tensions`: JSON for the Plot panel (:func:`angles_schema`,
  :func:`tensions_schema`).
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np
from foxglove.messages import (Color, FrameTransform, FrameTransforms, KeyValuePair, LinePrimitive,
                               LinePrimitiveLineType, Point3, Pose, Quaternion, SceneEntity, SceneEntityDeletion,
                               SceneEntityDeletionType, SceneUpdate, SpherePrimitive, Timestamp, Vector3)

from backend.recording import protobuf_wire as wire
from backend.telemetry import tension_classes, to_json
from model._kinematics_kernels import forward_chain
from model._per_params import per_params
from model.export import hole_site_positions, to_urdf
from model.params import ANGLE_NAMES, CABLE_JOINT, N_CABLES, N_JOINTS, RobotParams

WORLD_FRAME = "world"
DESIRED_PREFIX = "desired/"            # the commanded pose's frames: desired/link_0, desired/ring_1, ...
#: the cables' names, C1..C18 (1-based, as the paper numbers them)
CABLE_NAMES = tuple(f"C{j + 1}" for j in range(N_CABLES))
CABLE_THICKNESS_PX = 2.0               # as the console's scene draws them
PATH_THICKNESS_PX = 4.0
OBSTACLE_OPACITY = 0.35


# ---------------------------------------------------------------------------- schemas of the JSON channels
def robot_description_schema() -> dict:
    """JSON schema of ``std_msgs/String``: ``{"data": string}``."""
    return {"title": "std_msgs/String", "type": "object", "properties": {"data": {"type": "string"}},
            "required": ["data"], "additionalProperties": False}


def _named_numbers(names: Sequence[str], unit: str) -> dict:
    return {"type": "object", "description": unit, "additionalProperties": False, "required": list(names),
            "properties": {n: {"type": ["number", "null"]} for n in names}}


def angles_schema() -> dict:
    """JSON schema of ``/csr/angles`` (see :func:`angles`)."""
    angles = _named_numbers(ANGLE_NAMES, "joint angles, degrees (null: no reading)")
    mm = {"type": ["number", "null"], "description": "sliding table position, mm"}
    return {"title": "csr.Angles", "type": "object", "additionalProperties": False,
            "required": ["measured_deg", "desired_deg", "table_measured_mm", "table_desired_mm"],
            "properties": {"measured_deg": angles, "desired_deg": angles, "table_measured_mm": mm,
                           "table_desired_mm": mm}}


def tensions_schema() -> dict:
    """JSON schema of ``/csr/tensions`` (see :func:`tensions`)."""
    newtons = _named_numbers(CABLE_NAMES, "cable tensions, N (null: no reading)")
    return {"title": "csr.Tensions", "type": "object", "additionalProperties": False,
            "required": ["measured_N", "desired_N"], "properties": {"measured_N": newtons, "desired_N": newtons}}


# ---------------------------------------------------------------------------- what is constant per robot
@dataclass(frozen=True, eq=False)
class Chain:
    """The URDF's kinematic tree as :func:`transforms` needs it, in the URDF's joint order.

    ``root``: the link no joint has as child; ``parents``, ``children``: the joints' link names;
    ``angle_index`` (n,): each joint's entry in the flattened angles (6, 2) (``ANGLE_NAMES``), 12
    for a fixed joint; ``axes`` (n, 3): unit joint axes; ``origin_xyz`` (n, 3) m and
    ``origin_quat`` (n, 4) (x, y, z, w): the joints' origins in their parent links.
    """

    root: str
    parents: tuple[str, ...]
    children: tuple[str, ...]
    angle_index: np.ndarray
    axes: np.ndarray
    origin_xyz: np.ndarray
    origin_quat: np.ndarray

    joints: tuple = field(init=False, repr=False)          # (angle index, axis) per joint, as Python numbers
    origins_identity: bool = field(init=False, repr=False)  # every origin without rotation

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple((int(k), tuple(float(v) for v in a))
                                                 for k, a in zip(self.angle_index, self.axes)))
        object.__setattr__(self, "origins_identity", bool(np.all(self.origin_quat == [0.0, 0.0, 0.0, 1.0])))


def _quat_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(x, y, z, w) of URDF's rpy: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def chain_from_urdf(urdf: str) -> Chain:
    """The :class:`Chain` of a URDF text (revolute, continuous and fixed joints)."""
    robot = ET.fromstring(urdf)
    parents, children, index, axes, xyz, quat = [], [], [], [], [], []
    for joint in robot.iter("joint"):
        name, kind = joint.get("name"), joint.get("type")
        if kind not in ("revolute", "continuous", "fixed"):
            raise ValueError(f"joint {name}: type {kind} is not supported")
        parents.append(joint.find("parent").get("link"))
        children.append(joint.find("child").get("link"))
        origin = joint.find("origin")
        xyz.append([float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()])
        rpy = [float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
        quat.append(_quat_rpy(*rpy))
        if kind == "fixed":
            index.append(2 * N_JOINTS)
            axes.append([1.0, 0.0, 0.0])
        else:
            index.append(ANGLE_NAMES.index(name))
            axis = joint.find("axis")
            a = np.array([float(v) for v in (axis.get("xyz") if axis is not None else "1 0 0").split()])
            axes.append(a / np.linalg.norm(a))
    roots = [link.get("name") for link in robot.iter("link") if link.get("name") not in children]
    if len(roots) != 1:
        raise ValueError(f"the URDF has {len(roots)} root links: {roots}")
    return Chain(roots[0], tuple(parents), tuple(children), np.array(index), np.array(axes, dtype=float),
                 np.array(xyz, dtype=float), np.array(quat, dtype=float))


@dataclass(frozen=True, eq=False)
class _Robot:
    """Per params: the URDF and its chain, the constant parts of the transforms, the holes."""

    urdf: str
    chain: Chain
    frames: dict            # prefix -> (root, parents, children) frame ids
    origins: list           # Vector3 of each joint's origin (constant)
    holes_local: np.ndarray  # (13, 18, 3) m: P holes on Link_0..Link_6, then D holes on Link_0..Link_5
    hole_link: np.ndarray    # (13,) the link (0..6) of each row of ``holes_local``
    cable_order: np.ndarray  # the rows of every cable's polyline in the flattened (13 * 18, 3) holes, cable by cable
    cable_ends: tuple        # (19,) where each cable's rows start in ``cable_order`` (and the last ends)
    lengths: np.ndarray      # (7,) m


@per_params
def _robot(params: RobotParams) -> _Robot:
    urdf = to_urdf(params)
    chain = chain_from_urdf(urdf)
    frames = {prefix: (prefix + chain.root, tuple(prefix + p for p in chain.parents),
                       tuple(prefix + c for c in chain.children)) for prefix in ("", DESIRED_PREFIX)}
    origins = [Vector3(x=float(x), y=float(y), z=float(z)) for x, y, z in chain.origin_xyz]
    p, d = hole_site_positions(params)                    # (7, 18, 3) P on Link_i, (6, 18, 3) D_(i+1) on Link_i
    holes = np.concatenate([p, d])
    link = np.concatenate([np.arange(N_JOINTS + 1), np.arange(N_JOINTS)])
    rows = []
    for j in range(N_CABLES):                             # P_0j, D_1j, P_1j, ..., D_tj, P_tj
        r = [j]
        for i in range(1, int(CABLE_JOINT[j]) + 1):       # D_ij is row 7 + (i - 1), P_ij row i
            r += [(N_JOINTS + i) * N_CABLES + j, i * N_CABLES + j]
        rows.append(np.array(r))
    return _Robot(urdf, chain, frames, origins, holes, link, np.concatenate(rows),
                  tuple(np.cumsum([0] + [len(r) for r in rows]).tolist()), params.link_length_array())


def chain(params: RobotParams) -> Chain:
    """The :class:`Chain` of ``to_urdf(params)`` (built once per params object)."""
    return _robot(params).chain


# ---------------------------------------------------------------------------- messages
def _timestamp(stamp_ns: int) -> Timestamp:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return Timestamp(sec, nsec)


def robot_description(params: RobotParams) -> bytes:
    """``{"data": model.export.to_urdf(params)}`` as JSON bytes."""
    return json.dumps({"data": _robot(params).urdf}).encode()


def _joint_quaternions(chain_: Chain, angles) -> list[tuple[float, float, float, float]]:
    q = np.asarray(angles, dtype=float).ravel().tolist()
    q.append(0.0)                                        # a fixed joint's angle
    out = []
    for k, (ax, ay, az) in chain_.joints:
        h = 0.5 * q[k]
        s = math.sin(h)
        out.append((ax * s, ay * s, az * s, math.cos(h)))
    if chain_.origins_identity:
        return out
    result = []
    for (bx, by, bz, bw), (ax, ay, az, aw) in zip(out, chain_.origin_quat.tolist()):
        result.append((aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                       aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz))
    return result


def joint_rotations(chain_: Chain, angles) -> np.ndarray:
    """(n, 4) (x, y, z, w): each URDF joint's rotation in its parent link, its origin's rotation
    then the rotation by its angle (from ``angles`` (6, 2) rad) about its axis."""
    return np.array(_joint_quaternions(chain_, angles))


_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _tree(robot: _Robot, angles, table: float, prefix: str, ts: Timestamp) -> list:
    root, parents, children = robot.frames[prefix]
    out = [FrameTransform(timestamp=ts, parent_frame_id=WORLD_FRAME, child_frame_id=root,
                          translation=Vector3(x=float(table), y=0.0, z=0.0), rotation=_IDENTITY)]
    for parent, child, origin, (x, y, z, w) in zip(parents, children, robot.origins,
                                                    _joint_quaternions(robot.chain, angles)):
        out.append(FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child, translation=origin,
                                  rotation=Quaternion(x=x, y=y, z=z, w=w)))
    return out


def _finite(angles, table) -> bool:
    return bool(np.isfinite(angles).all()) and math.isfinite(table)


def transforms(snap, params: RobotParams, stamp_ns: int) -> bytes:
    """``foxglove.FrameTransforms``: ``world`` -> the URDF's root (``link_0``) translated by the
    table's measured position (m along X), then one transform per URDF joint (parent link ->
    child link, the joint's origin, its measured angle about its axis), and the same for the
    commanded pose (``desired_angles``, ``table_desired``) with the frames prefixed ``desired/``
    (``world`` -> ``desired/link_0``, ...). A pose with a non-finite value is left out. Stamped
    ``stamp_ns`` (ns since the epoch)."""
    robot = _robot(params)
    ts = _timestamp(stamp_ns)
    out = []
    for angles, table, prefix in ((snap.measured_angles, snap.table_measured, ""),
                                  (snap.desired_angles, snap.table_desired, DESIRED_PREFIX)):
        if _finite(angles, table):
            out += _tree(robot, angles, table, prefix, ts)
    return FrameTransforms(transforms=out).encode()


def cable_points(angles, table: float, params: RobotParams) -> list[np.ndarray]:
    """Each cable's polyline (2 t_j + 1, 3) m, world frame, through the hole centres P_0j, D_1j,
    P_1j, ..., D_tj, P_tj of the pose ``angles`` (6, 2) rad with the table at ``table`` m."""
    points = _cable_points_flat(angles, table, params)
    ends = _robot(params).cable_ends
    return [points[start:end] for start, end in zip(ends[:-1], ends[1:])]


def _cable_points_flat(angles, table: float, params: RobotParams) -> np.ndarray:
    """Every cable's polyline of :func:`cable_points`, one after the other: (sum of 2 t_j + 1, 3) m;
    cable j's are rows ``cable_ends[j]:cable_ends[j + 1]`` of ``_robot(params)``."""
    robot = _robot(params)
    rot, centres = np.empty((N_JOINTS + 1, 3, 3)), np.empty((N_JOINTS + 1, 3))
    # a writable copy: numba would compile another specialisation for a read-only array (the snapshot's)
    forward_chain(np.array(angles, dtype=float), robot.lengths, rot, centres, np.empty((N_JOINTS, 2, 3)))
    origins = np.vstack([np.zeros((1, 3)), centres[:-1]])            # link_i's frame at O_mi (link_0's at 0)
    origins[:, 0] += table
    link = robot.hole_link
    holes = (robot.holes_local @ rot[link].transpose(0, 2, 1) + origins[link, None, :]).reshape(-1, 3)
    return holes[robot.cable_order]


_colour_cache: dict[tuple, tuple[Color, bytes]] = {}


def _colour_pair(rgb, alpha: float) -> tuple[Color, bytes]:
    """The ``Color`` of ``rgb`` (0-255) and ``alpha``, as the SDK's object and as its encoded fields."""
    key = (int(rgb[0]), int(rgb[1]), int(rgb[2]), alpha)
    pair = _colour_cache.get(key)
    if pair is None:
        if len(_colour_cache) > 4096:
            _colour_cache.clear()
        r, g, b = key[0] / 255.0, key[1] / 255.0, key[2] / 255.0
        pair = _colour_cache[key] = (Color(r=r, g=g, b=b, a=alpha), wire.doubles((r, g, b, alpha)))
    return pair


def _colour(rgb, alpha: float = 1.0) -> Color:
    return _colour_pair(rgb, alpha)[0]


def _colour_fields(rgb, alpha: float = 1.0) -> bytes:
    """The encoded ``Color`` of ``rgb`` (0-255) and ``alpha``, as :func:`_colour` makes it."""
    return _colour_pair(rgb, alpha)[1]


def _tension_colours(tensions, t_min: float, t_max: float, classes) -> np.ndarray:
    # the scene's own rule and colours; imported here, not at the top: backend.scene imports viser
    from backend.scene.geometry import tension_colours

    return tension_colours(tensions, t_min, t_max, classes)


def cables(snap, params: RobotParams, tension_window: tuple[float, float], stamp_ns: int) -> bytes:
    """``foxglove.SceneUpdate``: one entity per cable (id ``C1``..``C18``, frame ``world``), a line
    strip through its holes in the measured pose (:func:`cable_points`), coloured by its measured
    tension as the console's scene colours it (``backend.scene.geometry.tension_colours`` on
    :func:`backend.telemetry.tension_classes` with ``tension_window`` (T_min, T_max) N), with
    metadata ``tension_N`` and ``class``. Empty when the measured pose has a non-finite value."""
    if not _finite(snap.measured_angles, snap.table_measured):
        return b""                                           # an empty SceneUpdate
    stamp = wire.submessage(1, wire.timestamp(stamp_ns))
    t = np.asarray(snap.measured_tensions, dtype=float)
    classes = tension_classes(t, *tension_window)
    colours = _tension_colours(t, *tension_window, classes)
    ends = _robot(params).cable_ends
    points, at = wire.points(5, _cable_points_flat(snap.measured_angles, snap.table_measured, params))
    at = at[list(ends)].tolist()                             # where each cable's points start in ``points``
    out = []
    for j, (fields, rgb, tension, cls) in enumerate(zip(_CABLE_FIELDS, colours.tolist(), t.tolist(), classes)):
        line = _CABLE_LINE + points[at[j]:at[j + 1]] + wire.submessage(6, _colour_fields(rgb))
        metadata = (wire.submessage(6, _TENSION_KEY + wire.string(2, repr(tension)))
                    + wire.submessage(6, _CLASS_KEY + wire.string(2, cls)))
        out.append(wire.submessage(2, stamp + fields + metadata + wire.submessage(11, line)))
    return b"".join(out)                 # SceneUpdate: its entities, field 2


# the constant fields of /csr/cables' entities: frame and id (SceneEntity 2, 3), the line's width and
# scale invariance (LinePrimitive 3, 4; its type, LINE_STRIP, is 0: left out), the metadata's keys
_CABLE_FIELDS = tuple(wire.string(2, WORLD_FRAME) + wire.string(3, name) for name in CABLE_NAMES)
_CABLE_LINE = wire.double(3, CABLE_THICKNESS_PX) + wire.key(4, wire.VARINT) + b"\x01"
_TENSION_KEY, _CLASS_KEY = wire.string(1, "tension_N"), wire.string(1, "class")


def scene(path_points, obstacles: Iterable, stamp_ns: int) -> bytes:
    """``foxglove.SceneUpdate`` replacing whatever it showed before (a deletion of all its entities
    first): the tip path ``path_points`` (N, 3) m world frame (None: none) as entity ``tip_path``,
    a line strip, and each obstacle (centre (3,) m, radius m) as ``obstacle_<k>``, a sphere; the
    console scene's colours."""
    from backend.scene.geometry import OBSTACLE_COLOUR, PATH_COLOUR

    ts = _timestamp(stamp_ns)
    entities = []
    if path_points is not None and len(path_points):
        pts = np.asarray(path_points, dtype=float).reshape(-1, 3)
        entities.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="tip_path", lines=[LinePrimitive(
            type=LinePrimitiveLineType.LineStrip, thickness=PATH_THICKNESS_PX, scale_invariant=True,
            points=[Point3(x=x, y=y, z=z) for x, y, z in pts.tolist()], color=_colour(PATH_COLOUR))]))
    for k, (centre, radius) in enumerate(obstacles):
        (x, y, z), size = (float(v) for v in centre), 2.0 * float(radius)
        entities.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id=f"obstacle_{k}", spheres=[SpherePrimitive(
            pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=_IDENTITY), size=Vector3(x=size, y=size, z=size),
            color=_colour(OBSTACLE_COLOUR, OBSTACLE_OPACITY))],
            metadata=[KeyValuePair(key="radius_m", value=f"{float(radius):.6g}")]))
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)],
                       entities=entities).encode()


_ANGLE_SCALE = np.concatenate([np.full(4 * N_JOINTS, 180.0 / math.pi), [1000.0, 1000.0]])


def angles(snap) -> bytes:
    """JSON ``{"measured_deg": {"alpha_1": .., "beta_1": .., ..., "beta_6": ..}, "desired_deg": {..},
    "table_measured_mm": .., "table_desired_mm": ..}``: the joint angles in degrees and the table
    in mm (null for a non-finite value)."""
    values = (np.concatenate([np.ravel(snap.measured_angles), np.ravel(snap.desired_angles),
                              [snap.table_measured, snap.table_desired]]) * _ANGLE_SCALE).tolist()
    n = len(ANGLE_NAMES)
    return to_json({"measured_deg": dict(zip(ANGLE_NAMES, values[:n])),
                    "desired_deg": dict(zip(ANGLE_NAMES, values[n:2 * n])),
                    "table_measured_mm": values[-2], "table_desired_mm": values[-1]})


def tensions(snap) -> bytes:
    """JSON ``{"measured_N": {"C1": .., ..., "C18": ..}, "desired_N": {..}}``: the cable tensions in N
    (null for a non-finite value)."""
    values = np.concatenate([np.ravel(snap.measured_tensions), np.ravel(snap.desired_tensions)]).astype(float).tolist()
    n = len(CABLE_NAMES)
    return to_json({"measured_N": dict(zip(CABLE_NAMES, values[:n])), "desired_N": dict(zip(CABLE_NAMES, values[n:]))})
