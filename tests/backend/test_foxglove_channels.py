"""The channels of Foxglove's conventions in every recording and on the live Foxglove server:
``/robot_description`` (the URDF), ``/tf`` (the measured and the commanded trees), ``/csr/cables``,
``/csr/scene``, ``/csr/angles`` and ``/csr/tensions``, checked against the kinematics, the scene's
colours and the recorded snapshots, read back with mcap's reader and protobuf from the file's schemas."""

from __future__ import annotations

import base64
import io
import json
import struct
import time

import jsonschema_rs
import numpy as np
import pinocchio as pin
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from websockets.sync.client import connect

from backend.control.snapshot import LoopState, Snapshot, frozen
from backend.recording import foxglove_messages as fox
from backend.recording.channels import recording_channels
from backend.scene.geometry import HIGH_COLOUR, OVERLOAD_COLOUR, SLACK_COLOUR, tension_colours
from backend.telemetry import tension_classes
from model.export import to_urdf
from model.kinematics import pose_from_angles, world_joint_centres
from model.params import ANGLE_NAMES, CABLE_JOINT, N_CABLES, DiscGeometry, RobotParams
from serverproc import REPO, ServerProcess, free_port, wait_job, wait_running

P = RobotParams()
STAMP = 1_700_000_000_123_456_789
EXPECTED_CHANNELS = {                      # topic -> (schema name, schema encoding, message encoding)
    "/csr/snapshot": ("csr.Snapshot", "jsonschema", "json"), "/csr/events": ("csr.Event", "jsonschema", "json"),
    "/robot_description": ("std_msgs/String", "jsonschema", "json"),
    "/tf": ("foxglove.FrameTransforms", "protobuf", "protobuf"),
    "/csr/cables": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/csr/scene": ("foxglove.SceneUpdate", "protobuf", "protobuf"),
    "/csr/angles": ("csr.Angles", "jsonschema", "json"), "/csr/tensions": ("csr.Tensions", "jsonschema", "json")}


# ----------------------------------------------------------------------------- helpers
def proto_class(name: str, data: bytes):
    """The protobuf message class ``name`` from a schema's FileDescriptorSet (a file's or the SDK's)."""
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _sdk_class(topic: str):
    spec = next(s for s in recording_channels() if s.topic == topic)
    return proto_class(spec.schema_name, spec.schema_data)


def _rotation(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def world_poses(msg) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every frame's (rotation, position) in ``world``, composed along the message's transforms."""
    edges = {t.child_frame_id: t for t in msg.transforms}
    assert len(edges) == len(msg.transforms)                     # one transform per child frame
    out = {"world": (np.eye(3), np.zeros(3))}

    def pose(frame):
        if frame not in out:
            t = edges[frame]
            r, p = pose(t.parent_frame_id)
            out[frame] = (r @ _rotation(t.rotation), p + r @ np.array([t.translation.x, t.translation.y,
                                                                        t.translation.z]))
        return out[frame]

    for frame in edges:
        pose(frame)
    return out


def assert_tree_is_the_pose(poses: dict, angles, table: float, prefix: str = "") -> None:
    """The composed frames equal model.kinematics.pose_from_angles moved by the table along X."""
    pose = pose_from_angles(np.asarray(angles), P)
    shift = np.array([table, 0.0, 0.0])
    expected = {"link_0": (np.eye(3), shift), "tip": (pose.link_frames[6], pose.joint_centers[6] + shift)}
    for i in range(1, 7):
        expected[f"ring_{i}"] = (pose.ring_frames[i - 1], pose.joint_centers[i - 1] + shift)
        expected[f"link_{i}"] = (pose.link_frames[i], pose.joint_centers[i - 1] + shift)
    assert {f for f in poses if f.startswith(prefix) and f != "world"} >= {prefix + f for f in expected}
    for frame, (r, p) in expected.items():
        got_r, got_p = poses[prefix + frame]
        np.testing.assert_allclose(got_r, r, atol=1e-12, err_msg=prefix + frame)
        np.testing.assert_allclose(got_p, p, atol=1e-12, err_msg=prefix + frame)


def make_snapshot(measured, desired, table_measured=0.05, table_desired=0.06, tensions=None) -> Snapshot:
    t = np.linspace(5.0, 30.0, N_CABLES) if tensions is None else np.asarray(tensions, dtype=float)
    return Snapshot(tick=1, time=0.0, state=LoopState.RUNNING, mode="dual", desired_angles=frozen(desired),
                    measured_angles=frozen(measured), desired_tensions=frozen(t + 1.0), measured_tensions=frozen(t),
                    theory_lengths=frozen(np.zeros(N_CABLES)), measured_distances=frozen(np.zeros(N_CABLES)),
                    motor_command=frozen(np.zeros(N_CABLES)), motor_positions=frozen(np.zeros(N_CABLES)),
                    table_desired=table_desired, table_measured=table_measured, reference_done=True)


def hole_polylines(pose, table: float) -> list[np.ndarray]:
    """Each cable's holes P_0j, D_1j, P_1j, ..., D_tj, P_tj of a pose (model.kinematics), world frame."""
    out = []
    for j in range(N_CABLES):
        pts = [pose.holes_p[0, j]]
        for i in range(1, int(CABLE_JOINT[j]) + 1):
            pts += [pose.holes_d[i - 1, j], pose.holes_p[i, j]]
        out.append(np.array(pts) + [table, 0.0, 0.0])
    return out


def cable_colours(entity) -> tuple[str, float, str, np.ndarray]:
    meta = {kv.key: kv.value for kv in entity.metadata}
    (line,) = entity.lines
    rgb = np.array([line.color.r, line.color.g, line.color.b]) * 255.0
    return entity.id, float(meta["tension_N"]), meta["class"], rgb


# ----------------------------------------------------------------------------- the messages
def test_the_transform_trees_compose_to_the_kinematics_pose(rng):
    """Composing /tf from world to each link gives pose_from_angles of the measured angles (and
    the table), and, under ``desired/``, of the commanded ones; a non-finite pose is left out."""
    frame_transforms = _sdk_class("/tf")
    lim = P.joint_limit_array() * 0.95
    for _ in range(10):
        measured, desired = rng.uniform(lim[..., 0], lim[..., 1], size=(2, 6, 2))
        tm, td = rng.uniform(0.0, 0.3, size=2)
        msg = frame_transforms.FromString(fox.transforms(make_snapshot(measured, desired, tm, td), P, STAMP))
        assert len(msg.transforms) == 2 * (1 + 13)              # world -> link_0 and the URDF's 13 joints, twice
        assert {(t.timestamp.seconds, t.timestamp.nanos) for t in msg.transforms} == {divmod(STAMP, 10 ** 9)}
        poses = world_poses(msg)
        assert_tree_is_the_pose(poses, measured, tm)
        assert_tree_is_the_pose(poses, desired, td, "desired/")
    # one transform per URDF joint: its parent and child links, its origin
    urdf = fox.chain(P)
    first = {t.child_frame_id: t for t in msg.transforms}
    for parent, child, xyz in zip(urdf.parents, urdf.children, urdf.origin_xyz):
        assert first[child].parent_frame_id == parent
        np.testing.assert_array_equal([first[child].translation.x, first[child].translation.y,
                                       first[child].translation.z], xyz)
    bad = np.array(measured)
    bad[2, 1] = np.nan
    msg = frame_transforms.FromString(fox.transforms(make_snapshot(bad, desired, tm, td), P, STAMP))
    assert {t.child_frame_id for t in msg.transforms} == {"desired/" + c for c in ("link_0", *urdf.children)}


def test_the_cables_run_through_their_holes_coloured_as_the_scene_colours_them(rng):
    """On an as-built robot (its own hole geometry): each cable's line strip goes through its holes
    in the measured pose; its colour is the console scene's colour of its tension class."""
    d, r = P.disc_offset, P.hole_circle_radius
    geometry = DiscGeometry(offsets=tuple(tuple(d + rng.uniform(-3e-4, 3e-4, 2)) for _ in range(6)),
                            radii=tuple(tuple(r + rng.uniform(-2e-4, 2e-4, 2)) for _ in range(6)),
                            clockings=tuple(tuple(rng.uniform(-0.02, 0.02, 2)) for _ in range(6)))
    params = RobotParams(disc_geometry=geometry)
    t_min, t_max = 0.5, params.max_tension
    tensions = np.linspace(5.0, 0.7 * t_max, N_CABLES)
    tensions[[0, 5, 9, 13, 17]] = [np.nan, 0.2, 0.85 * t_max, t_max, 1.2 * t_max]
    measured = rng.uniform(-0.3, 0.3, size=(6, 2))
    snap = make_snapshot(measured, np.zeros((6, 2)), 0.08, 0.0, tensions)
    msg = _sdk_class("/csr/cables").FromString(fox.cables(snap, params, (t_min, t_max), STAMP))
    assert not msg.deletions and len(msg.entities) == N_CABLES
    holes = hole_polylines(pose_from_angles(measured, params), 0.08)
    expected_rgb = tension_colours(tensions, t_min, t_max)
    classes = tension_classes(tensions, t_min, t_max)
    assert classes[0] == classes[5] == "slack" and classes[9] == "high" and classes[13] == classes[17] == "overload"
    for j, entity in enumerate(msg.entities):
        name, tension, cls, rgb = cable_colours(entity)
        assert (name, entity.frame_id, cls) == (f"C{j + 1}", "world", classes[j])
        assert tension == tensions[j] or (np.isnan(tension) and np.isnan(tensions[j]))
        np.testing.assert_allclose(rgb, expected_rgb[j], atol=1e-9)
        pts = np.array([[p.x, p.y, p.z] for p in entity.lines[0].points])
        np.testing.assert_allclose(pts, holes[j], atol=1e-12)
        assert entity.lines[0].scale_invariant and entity.lines[0].thickness == 2.0
    by_class = {"slack": SLACK_COLOUR, "high": HIGH_COLOUR, "overload": OVERLOAD_COLOUR}
    for j in (0, 5, 9, 13, 17):
        np.testing.assert_allclose(cable_colours(msg.entities[j])[3], by_class[classes[j]], atol=1e-9)


# The messages as the Foxglove SDK's own classes build them (what the hand encoding replaced): the reference.
def _sdk_transforms(snap, params, stamp_ns: int) -> bytes:
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3

    urdf = fox.chain(params)
    ts = Timestamp(*divmod(stamp_ns, 10 ** 9))
    out = []
    for angles, table, prefix in ((snap.measured_angles, snap.table_measured, ""),
                                  (snap.desired_angles, snap.table_desired, "desired/")):
        if not (np.isfinite(angles).all() and np.isfinite(table)):
            continue
        out.append(FrameTransform(timestamp=ts, parent_frame_id="world", child_frame_id=prefix + urdf.root,
                                  translation=Vector3(x=float(table), y=0.0, z=0.0),
                                  rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
        for parent, child, (x, y, z), (qx, qy, qz, qw) in zip(urdf.parents, urdf.children, urdf.origin_xyz.tolist(),
                                                               fox.joint_rotations(urdf, angles).tolist()):
            out.append(FrameTransform(timestamp=ts, parent_frame_id=prefix + parent, child_frame_id=prefix + child,
                                      translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)))
    return FrameTransforms(transforms=out).encode()


def _sdk_cables(snap, params, window, stamp_ns: int) -> bytes:
    from foxglove.messages import (Color, KeyValuePair, LinePrimitive, LinePrimitiveLineType, Point3, SceneEntity,
                                   SceneUpdate, Timestamp)

    if not (np.isfinite(snap.measured_angles).all() and np.isfinite(snap.table_measured)):
        return SceneUpdate().encode()
    ts = Timestamp(*divmod(stamp_ns, 10 ** 9))
    t = np.asarray(snap.measured_tensions, dtype=float)
    classes = tension_classes(t, *window)
    entities = []
    for j, (pts, rgb, cls) in enumerate(zip(fox.cable_points(snap.measured_angles, snap.table_measured, params),
                                            tension_colours(t, *window, classes).tolist(), classes)):
        r, g, b = (int(c) / 255.0 for c in rgb)
        line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                             points=[Point3(x=x, y=y, z=z) for x, y, z in pts.tolist()],
                             color=Color(r=r, g=g, b=b, a=1.0))
        entities.append(SceneEntity(timestamp=ts, frame_id="world", id=f"C{j + 1}", lines=[line],
                                    metadata=[KeyValuePair(key="tension_N", value=repr(t[j].item())),
                                              KeyValuePair(key="class", value=cls)]))
    return SceneUpdate(entities=entities).encode()


def test_the_hand_encoded_messages_are_the_sdks_byte_for_byte(rng):
    """/tf and /csr/cables, encoded by hand (backend.recording.protobuf_wire), are the bytes the
    Foxglove SDK's classes make of the same snapshot: random poses, and the edges where fields are
    left out (the straight arm's exact zeros, -0.0, a table at 0, a stamp on a whole second, a
    non-finite pose, tensions of every class, an as-built robot)."""
    lim = P.joint_limit_array() * 0.95
    window = (0.5, P.max_tension)
    d = P.disc_offset
    as_built = RobotParams(disc_geometry=DiscGeometry(
        offsets=tuple(tuple(d + rng.uniform(-3e-4, 3e-4, 2)) for _ in range(6)),
        radii=tuple(tuple(P.hole_circle_radius + rng.uniform(-2e-4, 2e-4, 2)) for _ in range(6)),
        clockings=tuple(tuple(rng.uniform(-0.02, 0.02, 2)) for _ in range(6))))
    tensions = np.linspace(5.0, 0.7 * P.max_tension, N_CABLES)
    tensions[[0, 5, 9, 13, 17]] = [np.nan, 0.2, 0.85 * P.max_tension, P.max_tension, 1.2 * P.max_tension]
    cases = [(rng.uniform(lim[..., 0], lim[..., 1], size=(6, 2)), rng.uniform(lim[..., 0], lim[..., 1], size=(6, 2)),
              *rng.uniform(0.0, 0.3, size=2), rng.uniform(0.0, P.max_tension, N_CABLES), P, STAMP) for _ in range(20)]
    straight = np.zeros((6, 2))
    cases += [(straight, straight, 0.0, 0.0, None, P, STAMP),                   # exact zeros everywhere
              (-straight, straight, -0.0, 0.1, tensions, P, 1_700_000_000_000_000_000),   # -0.0, whole second
              (straight + [[0.2, 0.0]] * 6, straight, 0.05, 0.0, tensions, as_built, 0),   # one axis only, stamp 0
              (np.full((6, 2), np.nan), straight, 0.1, 0.1, None, P, STAMP)]             # a non-finite pose
    for measured, desired, tm, td, t, params, stamp in cases:
        snap = make_snapshot(measured, desired, tm, td, t)
        assert fox.transforms(snap, params, stamp) == _sdk_transforms(snap, params, stamp)
        assert fox.cables(snap, params, window, stamp) == _sdk_cables(snap, params, window, stamp)


def test_the_scene_replaces_what_it_showed_with_the_path_and_the_obstacles():
    scene_update = _sdk_class("/csr/scene")
    path = np.column_stack([np.linspace(0.7, 0.8, 50), np.linspace(0.0, 0.02, 50), np.zeros(50)])
    msg = scene_update.FromString(fox.scene(path, [((0.75, 0.05, 0.0), 0.01), ((0.9, -0.02, 0.01), 0.02)], STAMP))
    assert [d.type for d in msg.deletions] == [scene_update.DESCRIPTOR.fields_by_name["deletions"].message_type
                                                .enum_types_by_name["Type"].values_by_name["ALL"].number]
    path_entity, *obstacles = msg.entities
    assert path_entity.id == "tip_path"
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in path_entity.lines[0].points], path, atol=0)
    assert [(o.id, o.spheres[0].pose.position.x, o.spheres[0].size.x) for o in obstacles] == [
        ("obstacle_0", 0.75, 0.02), ("obstacle_1", 0.9, 0.04)]
    assert not scene_update.FromString(fox.scene(None, [], STAMP)).entities     # cleared: only the deletion


# ----------------------------------------------------------------------------- the live server
def _advertised(ws) -> dict:
    channels, deadline = {}, time.monotonic() + 5
    while len(channels) < len(EXPECTED_CHANNELS) and time.monotonic() < deadline:
        message = ws.recv(timeout=5)
        if isinstance(message, str) and json.loads(message).get("op") == "advertise":
            channels.update({ch["topic"]: ch for ch in json.loads(message)["channels"]})
    return channels


def _first_message(ws, subscription: int, timeout: float = 5.0) -> bytes:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        message = ws.recv(timeout=timeout)
        if isinstance(message, bytes) and message[0] == 1 and struct.unpack_from("<I", message, 1)[0] == subscription:
            return message[13:]                  # opcode, subscription id, log time: then the message
    raise AssertionError(f"nothing on subscription {subscription}")


def test_the_live_foxglove_server_publishes_the_same_channels(tmp_path):
    """Foxglove's WebSocket (foxglove-sdk's server speaks ``foxglove.sdk.v1``) advertises every
    recording channel with its schema; a client that subscribes late still gets the URDF, and /tf
    and /csr/cables stream."""
    srv = ServerProcess(tmp_path / "var", "--foxglove-port", str(free_port()))
    try:
        with srv.client() as c:
            port = c.get("/api/health").json()["foxglove_port"]
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5) as ws:
            channels = _advertised(ws)
            assert {t: (c["schemaName"], c["schemaEncoding"], c["encoding"]) for t, c in channels.items()} == \
                EXPECTED_CHANNELS
            for spec in recording_channels():
                schema = channels[spec.topic]["schema"]
                got = schema.encode() if spec.schema_encoding == "jsonschema" else base64.b64decode(schema)
                assert got == spec.schema_data, spec.topic
            time.sleep(0.5)                       # well after the URDF was first logged: a late subscriber
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": channels["/robot_description"]["id"]},
                {"id": 2, "channelId": channels["/tf"]["id"]}, {"id": 3, "channelId": channels["/csr/cables"]["id"]}]}))
            urdf = json.loads(_first_message(ws, 1))["data"]
            assert urdf == to_urdf(P)
            poses = world_poses(_sdk_class("/tf").FromString(_first_message(ws, 2)))
            assert {"link_0", "tip", "desired/link_0", "desired/tip"} <= set(poses)
            assert len(_sdk_class("/csr/cables").FromString(_first_message(ws, 3)).entities) == N_CABLES
    finally:
        srv.stop()
    assert "Traceback" not in srv.log() and "Callback failed" not in srv.log(), srv.log()


# ----------------------------------------------------------------------------- a real job's recording
def _read(client, name: str):
    reader = make_reader(io.BytesIO(client.get(f"/api/recordings/{name}").content))
    summary = reader.get_summary()
    classes = {s.id: proto_class(s.name, s.data) for s in summary.schemas.values() if s.encoding == "protobuf"}
    messages = []
    for schema, channel, m in reader.iter_messages(log_time_order=False):
        data = classes[schema.id].FromString(m.data) if schema.id in classes else json.loads(m.data)
        messages.append((channel.topic, m.log_time, data))
    return summary, messages, reader


def test_a_tip_path_job_recording_follows_foxglove_conventions(server, op):
    with server.client() as c:
        wait_running(c, op)
        window = c.get("/api/console/config").json()
        window = (window["min_tension"], window["max_tension"])
        start = wait_job(c, c.post("/api/jobs/move-to", headers=op, json={
            "angles": [[0.0, 0.0]] * 6, "table": 0.1, "settle_s": 0.2}).json()["id"])
        assert start["state"] == "succeeded", start
        tip = world_joint_centres(np.zeros((6, 2)), 0.1, P)[-1]
        waypoints = [[tip[0] + 0.03, 0.01, 0.0], [tip[0] + 0.06, 0.025, 0.005]]
        obstacle = {"center": [tip[0] + 0.05, 0.12, 0.0], "radius": 0.02}
        job = wait_job(c, c.post("/api/jobs/tip-path", headers=op, json={
            "action": "execute", "waypoints": waypoints, "obstacles": [obstacle]}).json()["id"], timeout=120)
        assert job["state"] == "succeeded", job
        back = wait_job(c, c.post("/api/jobs/move-to", headers=op, json={
            "angles": [[0.0, 0.0]] * 6, "table": 0.1, "settle_s": 0.2}).json()["id"])
        assert back["state"] == "succeeded", back["message"]
        summary, messages, reader = _read(c, job["recording"])
        _, first_messages, _ = _read(c, start["recording"])
        _, later_messages, _ = _read(c, back["recording"])

    # the channels, their schemas and encodings
    assert {ch.topic: (summary.schemas[ch.schema_id].name, summary.schemas[ch.schema_id].encoding,
                       ch.message_encoding) for ch in summary.channels.values()} == EXPECTED_CHANNELS
    by_topic: dict[str, list] = {}
    for topic, log_time, data in messages:
        by_topic.setdefault(topic, []).append((log_time, data))
    snaps = dict(by_topic["/csr/snapshot"])
    assert len(snaps) > 100
    # /robot_description: once, the URDF of the recording's robot model, which Pinocchio loads
    ((_, description),) = by_topic["/robot_description"]
    params = RobotParams.model_validate_json(next(md for md in reader.iter_metadata()
                                                  if md.name == "robot_model").metadata["params"])
    assert description["data"] == to_urdf(params)
    model = pin.buildModelFromXML(description["data"])
    assert model.nq == 12 and [model.names[i] for i in range(1, model.njoints)] == list(ANGLE_NAMES)
    # /tf with every snapshot: composed, the kinematics of its measured and commanded angles;
    # and Pinocchio's placements of the URDF at the measured angles
    assert sorted(t for t, _ in by_topic["/tf"]) == sorted(snaps)
    data = model.createData()
    moved = [(t, m) for t, m in by_topic["/tf"] if np.abs(snaps[t]["measured_angles"]).max() > 0.01]
    assert len(moved) > 20
    for t, msg in moved[:: max(1, len(moved) // 15)]:
        snap, poses = snaps[t], world_poses(msg)
        assert_tree_is_the_pose(poses, snap["measured_angles"], snap["table_measured"])
        assert_tree_is_the_pose(poses, snap["desired_angles"], snap["table_desired"], "desired/")
        pin.framesForwardKinematics(model, data, np.ravel(snap["measured_angles"]))
        for link in ("ring_3", "link_4", "tip"):
            placement = data.oMf[model.getFrameId(link)]
            r, p = poses[link]
            np.testing.assert_allclose(r, placement.rotation, atol=1e-12)
            np.testing.assert_allclose(p - [snap["table_measured"], 0, 0], placement.translation, atol=1e-12)
    # /csr/cables: at 25 Hz (or when a class changes), coloured by the recorded tensions' classes
    cables = by_topic["/csr/cables"]
    assert len(snaps) / 5 < len(cables) <= len(snaps) / 3 + 5
    for t, msg in cables[:: max(1, len(cables) // 10)]:
        tensions = np.array([np.nan if v is None else v for v in snaps[t]["measured_tensions"]])
        classes = tension_classes(tensions, *window)
        expected_rgb = tension_colours(tensions, *window)
        holes = hole_polylines(pose_from_angles(np.array(snaps[t]["measured_angles"]), params),
                               snaps[t]["table_measured"])
        for j, entity in enumerate(msg.entities):
            name, tension, cls, rgb = cable_colours(entity)
            assert (name, cls, tension) == (f"C{j + 1}", classes[j], tensions[j])
            np.testing.assert_allclose(rgb, expected_rgb[j], atol=1e-9)
            np.testing.assert_allclose([[p.x, p.y, p.z] for p in entity.lines[0].points], holes[j], atol=1e-12)
    # /csr/angles and /csr/tensions: the snapshot's values in degrees, mm and N, by name
    validators = {s.name: jsonschema_rs.validator_for(json.loads(s.data)) for s in summary.schemas.values()
                  if s.encoding == "jsonschema"}
    for topic, schema in (("/csr/angles", "csr.Angles"), ("/csr/tensions", "csr.Tensions")):
        assert sorted(t for t, _ in by_topic[topic]) == sorted(snaps)
        for _, msg in by_topic[topic]:
            assert validators[schema].is_valid(msg)
    for t, msg in by_topic["/csr/angles"][::25]:
        snap = snaps[t]
        for key, name in (("measured_deg", "measured_angles"), ("desired_deg", "desired_angles")):
            np.testing.assert_allclose([msg[key][n] for n in ANGLE_NAMES], np.degrees(np.ravel(snap[name])),
                                       rtol=1e-12, atol=1e-12)
        assert msg["table_measured_mm"] == pytest.approx(1000 * snap["table_measured"], rel=1e-12)
        assert msg["table_desired_mm"] == pytest.approx(1000 * snap["table_desired"], rel=1e-12)
    for t, msg in by_topic["/csr/tensions"][::25]:
        for key, name in (("measured_N", "measured_tensions"), ("desired_N", "desired_tensions")):
            assert [msg[key][f"C{j + 1}"] for j in range(N_CABLES)] == snaps[t][name]
    # /csr/scene: the job's path (through its waypoints, to the last) and its obstacle, once it is
    # known; and at the start of the next recording; the recording before had none
    ((_, scene),) = by_topic["/csr/scene"]
    path, sphere = scene.entities
    points = np.array([[p.x, p.y, p.z] for p in path.lines[0].points])
    assert path.id == "tip_path" and len(points) == 200
    np.testing.assert_allclose(points[-1], waypoints[-1], atol=1e-9)
    assert min(np.linalg.norm(points - waypoints[0], axis=1)) < 2e-3
    np.testing.assert_allclose([sphere.spheres[0].pose.position.x, sphere.spheres[0].pose.position.y,
                                sphere.spheres[0].size.x], [obstacle["center"][0], 0.12, 0.04], atol=1e-12)
    assert not any(topic == "/csr/scene" for topic, _, _ in first_messages)
    later = [(topic, data) for topic, _, data in later_messages if topic == "/csr/scene"]
    assert len(later) == 1

    def shapes(update):                       # (classes of two files differ: compare their bytes)
        return [(e.id, [p.SerializeToString() for p in (*e.lines, *e.spheres)]) for e in update.entities]

    assert shapes(later[0][1]) == shapes(scene)


# ----------------------------------------------------------------------------- the layout
def test_the_foxglove_layout_shows_the_recording_channels():
    """docs/foxglove-layout.json: the 3D panel follows ``world`` with the URDF of /robot_description,
    the commanded tree as a second URDF under ``desired/``, /csr/cables and /csr/scene; the Plot
    panels plot the 18 measured tensions and the 12 measured angles, by the channels' own names."""
    layout = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels) == ["3D!csr", "Plot!angles", "Plot!tensions"]
    three_d = panels["3D!csr"]
    topics = {spec.topic for spec in recording_channels()}
    assert three_d["followTf"] == fox.WORLD_FRAME and set(three_d["topics"]) <= topics
    assert all(three_d["topics"][t]["visible"] for t in ("/robot_description", "/csr/cables", "/csr/scene"))
    (desired,) = [layer for layer in three_d["layers"].values() if layer["layerId"] == "foxglove.Urdf"]
    assert (desired["sourceType"], desired["topic"], desired["framePrefix"]) == ("topic", "/robot_description",
                                                                                  fox.DESIRED_PREFIX)
    assert desired["opacity"] < 1 and len(desired["fallbackColor"]) == 9          # translucent: #rrggbbaa
    tf = _sdk_class("/tf").FromString(fox.transforms(make_snapshot(np.zeros((6, 2)), np.zeros((6, 2))), P, STAMP))
    assert {key.removeprefix("frame:") for key in three_d["transforms"]} <= set(world_poses(tf))
    for panel, topic, field, names, schema in (
            ("Plot!tensions", "/csr/tensions", "measured_N", fox.CABLE_NAMES, fox.tensions_schema()),
            ("Plot!angles", "/csr/angles", "measured_deg", ANGLE_NAMES, fox.angles_schema())):
        assert [p["value"] for p in panels[panel]["paths"]] == [f"{topic}.{field}.{n}" for n in names]
        assert list(schema["properties"][field]["properties"]) == list(names)
    assert len(fox.CABLE_NAMES) == 18 and len(ANGLE_NAMES) == 12
