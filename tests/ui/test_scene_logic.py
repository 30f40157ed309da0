"""The console's server side without a browser: the 3D scene's input handling and teleoperation.

An in-process :class:`~backend.runtime.Runtime` (the simulated robot in real time, the viser
scene on a free port). The gizmo drags, scene clicks and client disconnects a browser would
cause are fed to the scene's callbacks directly, and the teleoperation deadman, its smooth
streaming, takeovers and refusals are checked on the live control loop.
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from backend.config import Settings
from backend.control.snapshot import LoopState
from backend.runtime import Runtime
from backend.deadman import TeleopRefused
from serverproc import free_port

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def runtime(tmp_path_factory):
    settings = Settings(data_dir=tmp_path_factory.mktemp("scene") / "var", viser_port=free_port(),
                        foxglove_port=None, sim_preset="ideal", control_mode="open", token="t")
    rt = Runtime(settings).start()
    deadline = time.monotonic() + 30
    while (rt.loop.snapshot is None or rt.loop.tensioning) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert rt.scene is not None, rt.warnings
    yield rt
    rt.stop()


def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def settle(rt, timeout: float = 15.0) -> None:
    """Running, at rest, no teleoperation session."""
    rt.teleop.end("test reset")
    if rt.loop.snapshot.state is not LoopState.RUNNING:
        rt.loop.reset()
        wait_for(lambda: rt.loop.snapshot.state is LoopState.RUNNING and not rt.loop.snapshot.tensioning,
                 timeout, "the loop to run, its cables tensioned")
    rt.loop.set_joint_target(np.zeros((6, 2)))
    wait_for(lambda: rt.loop.snapshot.reference_done and np.abs(rt.loop.snapshot.desired_angles).max() < 1e-9,
             timeout, "the arm to straighten")


def commanded_tip(rt) -> np.ndarray:
    snap = rt.loop.snapshot
    return rt.teleop.tip_of(snap.desired_angles, snap.table_desired)


def gizmo_event(phase: str, position, client_id: int = 7):
    notes = []
    client = SimpleNamespace(client_id=client_id, add_notification=lambda *a, **k: notes.append((a, k)))
    return SimpleNamespace(phase=phase, client_id=client_id, client=client,
                           target=SimpleNamespace(position=tuple(float(v) for v in position))), notes


SCENE_CLIENTS = (1, 7, 9)          # the viser client ids the tests' events come from


def arm(rt, mode: str) -> str:
    """Take the lease, arm ``mode`` with it, and let the test's viser clients act for it (as if they
    had connected through the console's /scene/ proxy with a scene session bound to the lease)."""
    lease = rt.leases.acquire("tester", takeover=True)
    session = rt.scene_sessions.mint(lease.lease_id)
    for client_id in SCENE_CLIENTS:
        rt.scene._session_of[client_id] = session.id
    rt.console.set_mode(mode, lease.lease_id)
    wait_for(lambda: rt.scene._mode == mode, 2, f"the scene to enter {mode} mode")
    return lease.lease_id


def test_gizmo_drag_drives_the_tip_and_release_holds(runtime):
    rt = runtime
    settle(rt)
    arm(rt, "teleop")
    start = commanded_tip(rt)
    target = start + np.array([-0.01, 0.0, 0.02])
    ev, notes = gizmo_event("start", start)
    rt.scene._on_gizmo(ev)
    for k in range(1, 31):                          # a drag of 1.5 s to the target, updates at 20 Hz
        p = start + (target - start) * min(k / 20, 1.0)
        rt.scene._on_gizmo(gizmo_event("update", p)[0])
        time.sleep(0.05)
    assert not notes, notes
    status = rt.teleop.status()
    assert status["active"] and status["owner"] == "viser:7"
    wait_for(lambda: np.linalg.norm(commanded_tip(rt) - target) < 1e-3, 5, "the commanded tip to reach the gizmo")
    rt.scene._on_gizmo(gizmo_event("end", target)[0])
    assert not rt.teleop.status()["active"]
    assert rt.teleop.last_end["reason"] == "drag ended"
    time.sleep(0.1)
    a = rt.loop.snapshot.desired_angles
    time.sleep(0.3)
    assert np.array_equal(a, rt.loop.snapshot.desired_angles), "the reference moves after the drag ended"


def test_the_streamed_reference_is_smooth(runtime):
    """Re-targeting every 50 ms, the reference keeps moving (no stop at each new target), within the
    rate limit, without position steps where one trajectory hands over to the next."""
    rt = runtime
    settle(rt)
    owner = "http:tester"
    start = commanded_tip(rt)
    cursor = rt.loop.ring.head                      # every tick from here on, from the snapshot ring
    final = start + np.array([-0.005, 0.0, 0.02])
    try:
        for k in range(50):                         # the target sweeps 20 mm in z in 2 s, then stays
            rt.teleop.update(start + np.array([-0.005, 0.0, 0.0]) * min(k + 1, 40) / 40
                             + np.array([0.0, 0.0, 0.0005 * min(k + 1, 40)]), owner=owner, source="keyboard")
            time.sleep(0.05)
        tracked = np.linalg.norm(commanded_tip(rt) - final)
        records, _, lost = rt.loop.read_since(cursor)  # (before the hold that ends the session)
    finally:
        rt.teleop.end("done", owner=owner)
    assert tracked < 1e-3, f"the commanded tip is {tracked * 1e3:.2f} mm from the target"
    assert lost == 0
    # on the references' clock (a stall of the loop on this loaded machine delays it)
    t_all = np.array([float(r["reference_time"]) for r in records])
    keep = np.concatenate([[True], np.diff(t_all) > 1e-6])
    t = t_all[keep]
    a = np.array([r["desired_angles"].ravel() for r in records])[keep]      # (n, 12) rad
    # rates over 10 ms (the simulated clock advances in uneven steps of 1-5 ms)
    grid = np.arange(t[0], t[-1], 0.01)
    r = np.diff(np.stack([np.interp(grid, t, a[:, k]) for k in range(12)], axis=1), axis=0) / 0.01
    assert np.abs(r).max() < rt.loop.config.max_joint_rate * 1.1, "a joint went faster than the limit"
    # where a new target takes over a moving reference, the motion goes on at about its speed
    # (a trajectory restarted from rest at each new target would crawl off from zero)
    ids = np.array([int(r["reference_id"]) for r in records])[keep]
    speed = lambda t0, t1: np.abs(np.stack([np.interp(t1, t, a[:, k]) - np.interp(t0, t, a[:, k])
                                            for k in range(12)])).max() / (t1 - t0)   # rad/s
    # (while the target sweeps: once it stands, the reference rightly slows down to it; and so it
    # does when a new target comes late, this test's 50 ms sleep stretched by the machine's load:
    # only the handovers that came on time, within 80 ms of the one before, are judged)
    ratios = {}
    handovers = t[1:][np.diff(ids) != 0]
    for before, h in zip(handovers[:-1], handovers[1:]):
        if t[0] + 0.3 < h < t[0] + 1.9 and h - before < 0.08 and speed(h - 0.01, h) > 1e-3:
            ratios[round(h - t[0], 3)] = speed(h, h + 0.01) / speed(h - 0.01, h)
    assert len(ratios) >= 10, f"only {len(ratios)} handovers of a moving reference on time: the targets did not stream"
    slowest = min(ratios, key=ratios.get)
    assert ratios[slowest] > 0.5, (f"the reference slowed to {ratios[slowest]:.2f} of its speed at a new target "
                                   f"{slowest:.3f} s into the sweep: {ratios}")
    # where one trajectory takes over from the next, the position may be off by the rate times a
    # step or two of the simulated clock (1-5 ms, more under load): never a real step
    dt = np.diff(t)
    v = np.diff(a, axis=0) / dt[:, None]
    jumps = np.abs(a[2:] - (a[1:-1] + v[:-1] * dt[1:, None])).max(axis=1)
    allowed = 2.0 * np.abs(v).max() * dt.max() + 1e-4
    assert jumps.max() < allowed, f"the reference steps by {jumps.max():.2e} rad (allowed {allowed:.2e})"


def test_a_segment_in_flight_when_the_session_ends_is_held(runtime):
    """The keys let go while the teleoperation thread is posting a segment: the end waits for it,
    and its hold stops that segment (it used to hold the one before, or nothing, and the robot
    ran the in-flight segment to its target after the deadman had ended the session)."""
    rt = runtime
    settle(rt)
    owner = "http:tester"
    start = commanded_tip(rt)
    real = rt.loop.run_trajectory
    posting, release = threading.Event(), threading.Event()

    def slow_post(*args, **kwargs):
        posting.set()
        release.wait(2.0)
        return real(*args, **kwargs)

    rt.loop.run_trajectory = slow_post
    try:
        rt.teleop.update(start + np.array([-0.005, 0.0, 0.02]), owner=owner, source="keyboard")
        assert posting.wait(2.0), "the teleoperation thread posted no segment"
        ender = threading.Thread(target=rt.teleop.end, args=("keys released",), kwargs={"owner": owner})
        ender.start()
        time.sleep(0.1)                               # the end is waiting for the segment in flight
        release.set()
        ender.join(5.0)
    finally:
        del rt.loop.run_trajectory
    assert not rt.teleop.status()["active"]
    time.sleep(0.1)
    a = rt.loop.snapshot.desired_angles
    time.sleep(0.4)
    assert np.array_equal(a, rt.loop.snapshot.desired_angles), "the robot ran on after the session ended"


def test_the_deadman_holds_when_updates_stop(runtime):
    rt = runtime
    settle(rt)
    start = commanded_tip(rt)
    rt.teleop.update(start + np.array([-0.01, 0.0, 0.03]), owner="http:tester", source="keyboard")
    time.sleep(0.1)
    assert rt.teleop.status()["active"]
    wait_for(lambda: not rt.teleop.status()["active"], 1.0, "the deadman")
    assert rt.teleop.last_end["reason"].startswith("deadman")
    time.sleep(0.05)
    a = rt.loop.snapshot.desired_angles
    time.sleep(0.3)
    assert np.array_equal(a, rt.loop.snapshot.desired_angles), "the robot did not hold"
    assert np.linalg.norm(commanded_tip(rt) - start) < 0.02, "it held short of the 30 mm target, as it should"


def test_a_disconnecting_client_holds_the_robot(runtime):
    rt = runtime
    settle(rt)
    arm(rt, "teleop")
    start = commanded_tip(rt)
    rt.scene._on_gizmo(gizmo_event("start", start, client_id=9)[0])
    rt.scene._on_gizmo(gizmo_event("update", start + [-0.005, 0.01, 0.0], client_id=9)[0])
    assert rt.teleop.status()["owner"] == "viser:9"
    rt.scene._on_disconnect(SimpleNamespace(client_id=9))
    assert not rt.teleop.status()["active"] and rt.teleop.last_end["reason"] == "the client disconnected"


def test_other_commands_and_the_estop_end_teleoperation(runtime):
    rt = runtime
    settle(rt)
    start = commanded_tip(rt)
    owner = "http:tester"
    keep = {"run": True}

    def feed():                                     # keep the deadman happy
        k = 0
        while keep["run"] and rt.teleop.status()["active"]:
            k += 1
            try:
                rt.teleop.update(start + [-0.005, 0.0, min(0.0005 * k, 0.01)], owner=owner)
            except TeleopRefused:
                return
            time.sleep(0.05)
    rt.teleop.update(start + [-0.005, 0.0, 0.0005], owner=owner)
    t = threading.Thread(target=feed)
    t.start()
    time.sleep(0.3)
    rt.loop.set_joint_target(np.zeros((6, 2)))      # someone else commands the robot
    wait_for(lambda: not rt.teleop.status()["active"], 1.0, "the takeover to end the session")
    keep["run"] = False
    t.join()
    assert rt.teleop.last_end["reason"] == "another command took over the robot", \
        (rt.teleop.last_end, rt.loop.snapshot.trips)
    settle(rt)
    rt.teleop.update(start + [-0.005, 0.0, 0.002], owner=owner)
    rt.estop("test")
    assert not rt.teleop.status()["active"] and rt.teleop.last_end["reason"].startswith("e-stop")
    wait_for(lambda: rt.loop.snapshot.state is LoopState.ESTOP, 1, "the e-stop to latch")
    with pytest.raises(TeleopRefused, match="estop; reset it first"):
        rt.teleop.update(start, owner=owner)
    settle(rt)


def test_unreachable_targets_and_the_disarmed_gizmo(runtime):
    rt = runtime
    settle(rt)
    with pytest.raises(TeleopRefused, match="beyond the arm's reach") as exc:
        rt.teleop.update([3.0, 0.0, 0.0], owner="http:tester")
    assert exc.value.status == 422
    rt.teleop.end("test")
    lease_id = arm(rt, "teleop")
    rt.leases.release(lease_id)                     # the lease lapses: the gizmo is disarmed
    wait_for(lambda: rt.scene._mode == "view", 2, "the scene to disarm")
    rt.scene._on_gizmo(gizmo_event("start", commanded_tip(rt) + [-0.005, 0.0, 0.01])[0])
    assert not rt.teleop.status()["active"], "a disarmed gizmo moved the robot"


def test_clicks_add_and_shift_clicks_delete_waypoints(runtime):
    rt = runtime
    settle(rt)
    rt.console.set_waypoints([])
    click = SimpleNamespace(ray_origin=(0.9, -0.5, 0.3), ray_direction=(0.0, 0.5, -0.3), client=None,
                            client_id=1)
    rt.scene._on_click(click)                       # view mode: nothing happens
    assert rt.console.waypoints == []
    arm(rt, "waypoints")
    rt.scene._on_click(click)
    (w,) = rt.console.waypoints
    tip_z = commanded_tip(rt)[2]
    assert w[2] == pytest.approx(tip_z, abs=1e-9) and w[1] == pytest.approx(-0.5 + 0.5 * (0.3 - tip_z) / 0.3)
    wait_for(lambda: len(rt.scene._waypoints) == 1, 2, "the waypoint to be drawn")
    gizmo = rt.scene._waypoints[0]["gizmo"]
    assert gizmo.visible
    moved = (w[0] + 0.01, w[1], w[2] + 0.01)        # its gizmo drags it
    rt.scene._waypoint_callback(0)(SimpleNamespace(phase="end", target=SimpleNamespace(position=moved),
                                                   client_id=1, client=None))
    assert rt.console.waypoints[0] == pytest.approx(moved)
    direction = np.asarray(moved) - np.array([0.9, -0.5, 0.3])
    rt.scene._on_shift_click(SimpleNamespace(ray_origin=(0.9, -0.5, 0.3), ray_direction=tuple(direction),
                                             client_id=1, client=None))
    assert rt.console.waypoints == []


def test_a_preview_job_is_drawn_and_an_execution_traced(runtime):
    rt = runtime
    settle(rt)
    tip = commanded_tip(rt)
    job = rt.jobs.submit("tip_path", {"action": "preview", "waypoints": [(tip + [0.03, 0.0, 0.0]).tolist()],
                                      "preview_samples": 50}, "tester")
    wait_for(lambda: rt.scene._plan_job == job.id, 30, "the scene to draw the plan")
    assert rt.scene._path.visible and rt.scene._swept.visible
    rt.console.request_preview_play()
    wait_for(lambda: rt.scene._preview.visible, 2, "the preview animation")
    job = rt.jobs.submit("tip_path", {"action": "execute", "waypoints": [(tip + [0.03, 0.0, 0.0]).tolist()]},
                         "tester")
    wait_for(lambda: rt.store.get(job.id).state.value in ("succeeded", "failed"), 60, "the path to run")
    assert rt.store.get(job.id).state.value == "succeeded", rt.store.get(job.id).error
    wait_for(lambda: rt.scene._trace_job is None and len(rt.scene._trace_points) > 10, 3, "the trace")
    trace = np.array(rt.scene._trace_points)
    assert trace[-1][0] - trace[0][0] > 0.02, "the trace does not follow the tip"


def test_a_follow_session_draws_its_path_and_swept_backbone(runtime):
    """Fed in while steering left, the scene draws the traced path and the backbone of the chain
    every centimetre of feed: every drawn joint centre lies on the path, the first backbone is the
    start pose and the last one the pose at the furthest point fed."""
    from model.kinematics import world_joint_centres

    rt = runtime
    settle(rt)
    follow = rt.follow_teleop
    start = rt.loop.snapshot.table_desired
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        follow.steer(feed=0.02, yaw_rate=0.15, pitch_rate=0.0, owner="tester")
        time.sleep(0.1)
    follow.end("test: fed in")
    steered = follow.last_path
    assert steered.fed_to - start > 0.03
    wait_for(lambda: rt.scene._follow_drawn == (id(steered), round(steered.fed_to, 4), steered.start_table),
             3, "the scene to draw the session's path")
    assert rt.scene._follow_path.visible and rt.scene._follow_swept.visible
    segments = np.asarray(rt.scene._follow_swept.points, dtype=float)        # (M, 2, 3): 7 a backbone
    backbones = segments.reshape(-1, 7, 2, 3)
    assert len(backbones) >= 4                                   # one a centimetre of the feed
    centres = backbones[:, :, 1].reshape(-1, 3)                  # each segment's distal end: a joint centre
    assert steered.path.closest(centres)[1].max() < 1e-4         # float32 in the scene
    p = rt.params
    first = world_joint_centres(steered.start_angles, steered.start_table, p)
    assert np.abs(backbones[0, :, 1] - first).max() < 1e-5
    assert backbones[-1, 0, 0, 0] == pytest.approx(steered.fed_to, abs=1e-6)     # the furthest fed
    wait_for(lambda: rt.loop.snapshot.reference_done, 3, "the hold to come to rest")
    last = world_joint_centres(rt.loop.snapshot.desired_angles, rt.loop.snapshot.table_desired, p)
    assert steered.path.closest(last)[1].max() < 1e-6 and last[0, 0] <= backbones[-1, 0, 1, 0] + 1e-6
    assert backbones[-1, -1, 1, 1] > 0.001                       # the tip went left
    rt.console.set_view(swept=False)
    wait_for(lambda: not rt.scene._follow_swept.visible, 2, "the swept backbone to hide")
    rt.console.set_view(swept=True)
    settle(rt)


def test_the_scene_camera_frames_the_arm_and_a_loaded_course(runtime):
    """The ``scene`` preset (the console's "All" view, taken when a course is loaded) has the
    arm's base, its tip and every sphere of the course inside a 44 degree cone of view."""
    from backend.courses import load_course
    from model.kinematics import world_joint_centres

    rt = runtime
    settle(rt)
    rt.console.set_obstacles(load_course("rings-bent").obstacles)
    try:
        position, look_at = map(np.array, rt.scene.camera_preset("scene"))
        axis = (look_at - position) / np.linalg.norm(look_at - position)
        snap = rt.loop.snapshot
        points = np.vstack([[[snap.table_desired, 0, 0]], world_joint_centres(snap.desired_angles, snap.table_desired,
                                                                               rt.params),
                            [o.center for o in rt.console.obstacles]])
        rays = (points - position) / np.linalg.norm(points - position, axis=1)[:, None]
        assert np.degrees(np.arccos(rays @ axis)).max() < 22.0
        far = max(np.linalg.norm(np.array(o.center) - look_at) for o in rt.console.obstacles)
        assert far > 0.2                                          # (the course is not where the arm is)
        assert rt.scene.set_camera("scene") == 0                  # (no browser connected here)
    finally:
        rt.console.set_obstacles([])


def test_a_camera_preset_puts_a_connected_client_where_it_says():
    """A real viser server and a client on its WebSocket (as a browser's viser client speaks):
    pointing the client's camera from one preset to another leaves it at the preset's position
    looking at the preset's point (viser shifts the look-at point with a new position)."""
    import asyncio

    import viser
    import websockets

    from backend.scene.cameras import point_camera
    from viserwire import PROTOCOL, camera_message

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    done = threading.Event()

    async def browser():
        async with websockets.connect(f"ws://127.0.0.1:{server.get_port()}", subprotocols=[PROTOCOL],
                                      max_size=None) as ws:
            await ws.send(camera_message())                 # a browser reports its camera first
            while not done.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.1)
                except asyncio.TimeoutError:
                    pass

    thread = threading.Thread(target=asyncio.run, args=(browser(),), daemon=True)
    thread.start()
    try:
        wait_for(lambda: any(c.camera._state.update_timestamp for c in server.get_clients().values()), 10,
                 "the client to connect and report its camera")
        client = next(iter(server.get_clients().values()))
        for position, look_at in [((0.5, -0.9, 0.4), (0.3, 0.0, 0.0)), ((0.35, -0.06, 1.05), (0.35, 0.0, 0.0))]:
            point_camera(client, position, look_at)
            assert np.allclose(client.camera.position, position) and np.allclose(client.camera.look_at, look_at)
    finally:
        done.set()
        thread.join(5)
        server.stop()


def test_a_camera_preset_aims_a_replaying_view_at_the_replayed_arm(runtime):
    """Two viser clients of the runtime's scene, as the service's proxy admits them, each of its
    own scene session; one session shows a replayed frame (the arm bent): a preset puts that
    client's camera at the preset of the replayed commanded pose, the other's at the live one's."""
    import asyncio

    import websockets

    from backend.scene.replay import ReplayPose
    from viserwire import PROTOCOL, camera_message

    rt = runtime
    settle(rt)
    scene = rt.scene
    replaying, live = rt.scene_sessions.mint(None).id, rt.scene_sessions.mint(None).id
    done = threading.Event()

    async def browser(session_id):
        headers = {"X-CSR-Scene-Proxy": rt.scene_sessions.proxy_secret, "X-CSR-Scene-Session": session_id}
        async with websockets.connect(f"ws://127.0.0.1:{scene.server.get_port()}", subprotocols=[PROTOCOL],
                                      additional_headers=headers, max_size=None) as ws:
            await ws.send(camera_message())
            while not done.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.1)
                except asyncio.TimeoutError:
                    pass

    threads = [threading.Thread(target=asyncio.run, args=(browser(s),), daemon=True) for s in (replaying, live)]
    for t in threads:
        t.start()

    def client_of(session_id):
        return next((c for cid, c in scene.server.get_clients().items()
                     if scene._session_of.get(cid) == session_id and c.camera._state.update_timestamp), None)

    bent = np.radians([[15.0, 0.0], [0.0, 10.0], [0.0, 0.0], [-8.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    try:
        wait_for(lambda: client_of(replaying) and client_of(live), 10, "both clients to connect")
        pose = ReplayPose.of(measured_angles=bent.tolist(), desired_angles=bent.tolist(), table_measured=0.2,
                             table_desired=0.2, measured_tensions=[10.0] * 18, t_s=1.0)
        assert scene.set_replay(replaying, pose)["clients"] == 1
        assert scene.set_camera("tip") >= 2
        expected = {replaying: scene.camera_preset("tip", (bent, 0.2)), live: scene.camera_preset("tip")}
        assert np.linalg.norm(np.subtract(expected[replaying][1], expected[live][1])) > 0.1   # far apart
        for session_id, (position, look_at) in expected.items():
            camera = client_of(session_id).camera
            assert np.allclose(camera.position, position) and np.allclose(camera.look_at, look_at), session_id
        scene.set_replay(replaying, None)
        scene.set_camera("tip")
        assert np.allclose(client_of(replaying).camera.look_at, scene.camera_preset("tip")[1])
    finally:
        scene.set_replay(replaying, None)
        done.set()
        for t in threads:
            t.join(5)


def test_drawing_helpers():
    """Quaternions against SciPy, the cable segments hole to hole, the tension colour classes."""
    from scipy.spatial.transform import Rotation

    from backend.scene.geometry import (CABLE_SEGMENTS, OVERLOAD_COLOUR, SLACK_COLOUR, cable_segments,
                                        tension_colours, wxyz_from_matrices)
    from backend.telemetry import tension_classes
    from model.kinematics import pose_from_angles
    from model.params import CABLE_JOINT, RobotParams

    rot = Rotation.random(500, random_state=1)
    q = wxyz_from_matrices(rot.as_matrix())
    ref = rot.as_quat()[:, [3, 0, 1, 2]]
    assert np.allclose(np.abs((q * ref).sum(axis=1)), 1.0, atol=1e-12)
    params = RobotParams()
    angles = np.random.default_rng(2).uniform(-0.3, 0.3, (6, 2))
    pose = pose_from_angles(angles, params)
    segs = cable_segments(pose, 0.1)
    assert len(segs) == sum(2 * int(t) + 1 for t in CABLE_JOINT)
    for n, (j, k) in enumerate(CABLE_SEGMENTS):
        if k == 2 * int(CABLE_JOINT[j]):                 # each cable ends on the proximal disc of Link_t
            assert np.allclose(segs[n, 1], pose.holes_p[CABLE_JOINT[j], j] + [0.1, 0.0, 0.0])
        if k > 0:                                         # the segments of a cable join up
            assert np.allclose(segs[n, 0], segs[n - 1, 1])
    c = tension_colours(np.array([0.1, 10.0, 170.0, 250.0] + [10.0] * 14), 0.5, 200.0)
    assert (c[0] == SLACK_COLOUR).all() and (c[3] == OVERLOAD_COLOUR).all()
    assert tension_classes([0.1, 10.0, 170.0, 250.0, float("nan")], 0.5, 200.0) == \
        ["slack", "nominal", "high", "overload", "slack"]


def test_the_ground_is_a_grid_of_lines_every_5_cm_darker_every_25_cm():
    from backend.scene.build import ground_lines

    g = ground_lines((-0.4, 2.2), (-0.4, 0.4), -0.09)
    cells, sections = g["cells"][0], g["sections"][0]
    everything = np.concatenate([cells, sections])
    assert np.allclose(everything[..., 2], -0.09)
    along_y = everything[np.isclose(everything[:, 0, 0], everything[:, 1, 0])]      # lines of constant x
    xs = np.sort(along_y[:, 0, 0])
    assert np.allclose(np.diff(xs), 0.05) and xs[0] == pytest.approx(-0.4) and xs[-1] == pytest.approx(2.2)
    assert np.allclose(along_y[:, :, 1].min(), -0.4) and np.allclose(along_y[:, :, 1].max(), 0.4)
    section_x = sections[np.isclose(sections[:, 0, 0], sections[:, 1, 0]), 0, 0]
    assert np.allclose(np.round(section_x / 0.25) * 0.25, section_x) and len(section_x) == 10   # -0.25 .. 2.0
    assert len(everything) == len(xs) + 17                  # and 17 lines of constant y, -0.4 .. 0.4


def test_a_still_robot_is_not_redrawn_for_its_sensors_noise_and_a_visible_change_is():
    """The scene redraws the robot (and the browser renders, software WebGL costing about a CPU
    for a second per few frames) only for a visible change: the angle readings toggling over their
    quantisation steps and a tension's noise moving a cable's colour by a level or two at rest are
    none; a move, a cable changing class (slack, high, overload), a drifting colour and any change
    of the scene's own state are."""
    from backend.control.snapshot import Snapshot
    from backend.scene.server import ANGLE_STEP, RobotLook

    window = (5.0, 200.0)
    rng = np.random.default_rng(4)
    base_angles = np.full((6, 2), 0.1)
    base_tensions = np.linspace(20.0, 120.0, 18)

    def snap(angles=base_angles, tensions=base_tensions, table=0.1):
        return Snapshot(tick=1, time=0.0, state=LoopState.RUNNING, mode="dual", measured_angles=angles,
                        desired_angles=base_angles, table_measured=table, table_desired=0.1,
                        measured_tensions=tensions, desired_tensions=tensions, motor_command=np.zeros(18),
                        motor_positions=np.zeros(18), theory_lengths=np.zeros(18), measured_distances=np.zeros(18),
                        reference_done=True)

    def look(s, state=(0, "view", False, None)):
        return RobotLook.of(s, window, state)

    drawn = look(snap())
    step = 2 * np.pi / 2 ** 15                                  # the prototype's angle resolution
    for _ in range(200):                                        # noise at rest: never a redraw
        noisy_angles = base_angles + step * rng.integers(-2, 3, (6, 2))
        noisy_tensions = base_tensions + rng.normal(0.0, 0.5, 18)
        assert not look(snap(noisy_angles, noisy_tensions)).visibly_differs(drawn)
    moved = base_angles.copy()
    moved[3, 0] += 1.5 * ANGLE_STEP
    assert look(snap(moved)).visibly_differs(drawn)                         # a move
    assert look(snap(table=0.1 + 1e-4)).visibly_differs(drawn)              # the table
    slack = base_tensions.copy()
    slack[0] = 4.0                                                          # 20 N -> slack
    assert look(snap(tensions=slack)).visibly_differs(drawn)
    drift = base_tensions + 10.0                                            # a colour drifts
    assert look(snap(tensions=drift)).visibly_differs(drawn)
    assert look(snap(), (1, "view", False, None)).visibly_differs(drawn)    # the view changed
    assert look(snap(), (0, "teleop", True, None)).visibly_differs(look(snap(), (0, "teleop", True, None)))


def test_an_idle_session_ending_never_stops_another_commands_move(runtime):
    """A refused first target starts no session; a session that never moved the robot, ended by
    its deadman, does not hold the move someone else started meanwhile."""
    rt = runtime
    settle(rt)
    with pytest.raises(TeleopRefused, match="reach"):
        rt.teleop.update([5.0, 0.0, 0.0], owner="http:far")
    assert not rt.teleop.status()["active"], "a refused first target left a session behind"
    rt.teleop.update(commanded_tip(rt), owner="http:idle")          # where the tip is: nothing to move
    assert rt.teleop.status()["active"]
    goal = np.zeros((6, 2))
    goal[0, 0] = np.radians(15.0)
    ref = rt.loop.set_joint_target(goal)                             # about a second of motion
    wait_for(lambda: not rt.teleop.status()["active"], 2, "the idle session to end")
    assert rt.teleop.last_end["reason"].startswith("deadman")
    wait_for(lambda: rt.loop.snapshot.reference_id >= ref and rt.loop.snapshot.reference_done, 10, "the move")
    assert np.allclose(rt.loop.snapshot.desired_angles, goal), "the deadman's hold stopped the other move"
    settle(rt)


def test_the_scene_is_lit_without_an_environment_map_or_shadows(runtime):
    """What a browser joining the scene is sent (viser's buffer of the scene's state): default lights
    that cast no shadow, the environment map switched off (its prefiltering cost software WebGL
    seconds of a CPU at each page load) and a hemisphere light from above in its place."""
    from viser import _messages

    buffer = runtime.scene.server._websock_server._broadcast_buffer
    with buffer.buffer_lock:
        sent = list(buffer.message_from_id.values())
    lights = [m for m in sent if isinstance(m, _messages.EnableLightsMessage)]
    maps = [m for m in sent if isinstance(m, _messages.EnvironmentMapMessage)]
    sky = [m for m in sent if isinstance(m, _messages.HemisphereLightMessage)]
    assert len(lights) == 1 and lights[0].enabled and not lights[0].cast_shadow, lights
    assert len(maps) == 1 and maps[0].hdri_data is None, [m.hdri_data is None for m in maps]
    assert len(sky) == 1 and sky[0].props.intensity > 0, sky
    position = [m for m in sent if isinstance(m, _messages.SetPositionMessage) and m.name == sky[0].name]
    assert position and np.allclose(position[-1].position, (0.0, 0.0, 1.0)), position
