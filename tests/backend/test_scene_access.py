"""The 3D scene's port does not bypass the token and the lease, and the loopback servers behind the
API's port (viser, Foxglove) are reached through its Host and Origin checks only (issue 11).

A real ``csr serve`` with its viser scene; the tests speak viser's wire protocol (viserwire.py) as
a second browser or an attacker would: only a scene session bound to the current control lease
can drag the teleoperation gizmo or add waypoints; a view, a token-only session, a foreign
origin, an unknown session and a direct connection to viser's own port cannot.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from model.kinematics import pose_from_angles
from model.params import RobotParams
from serverproc import ServerProcess, free_port, snapshot, wait_running
from viserwire import click, drag

GIZMO = "/teleop/gizmo"


@pytest.fixture(scope="module")
def scene_server(tmp_path_factory):
    srv = ServerProcess(tmp_path_factory.mktemp("scene") / "var", "--viser-port", str(free_port()),
                        "--foxglove-port", str(free_port()), "--scene-software-fps", "12",
                        "--scene-software-interactive-fps", "30")
    srv.viser_port = httpx.get(srv.url + "/api/health").json()["viser_port"]
    yield srv
    assert srv.stop() in (0, -15), srv.log()
    assert "Traceback" not in srv.log(), srv.log()


def _ws(srv, path: str) -> str:
    return srv.url.replace("http://", "ws://") + path.rstrip("/")


def _tip(snap) -> np.ndarray:
    pose = pose_from_angles(np.asarray(snap["desired_angles"]), RobotParams())
    return pose.joint_centers[-1] + np.array([snap["table_desired"], 0.0, 0.0])


def _session(srv, headers) -> str:
    r = httpx.post(srv.url + "/api/console/scene-session", headers=headers, json={})
    assert r.status_code == 200, r.text
    return r.json()["path"]


def _drag_moves_the_tip(srv, url: str, headers: dict | None = None) -> tuple[str, float]:
    """Drag the gizmo 10 mm sideways through ``url``; (outcome, how far the commanded tip moved, m).
    Starts once the commanded tip is at rest (the hold that ended an earlier drag brings it to
    rest along a quintic: on a loaded machine that can still run when the next drag starts)."""
    with srv.client() as c:
        deadline = time.monotonic() + 5.0
        while not snapshot(c)["reference_done"] and time.monotonic() < deadline:
            time.sleep(0.05)
        start = _tip(snapshot(c))
        outcome = drag(url, GIZMO, [start + [0.0, 0.002 * k, 0.0] for k in range(1, 6)], headers, hold_s=0.6)
        time.sleep(0.3)
        return outcome, float(np.linalg.norm(_tip(snapshot(c)) - start))


def test_viser_listens_on_loopback_only_and_refuses_direct_connections(scene_server):
    port = scene_server.viser_port
    listening = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = open(table).read().splitlines()[1:]
        except FileNotFoundError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:       # LISTEN
                listening.add(local.rsplit(":", 1)[0])
    assert listening and listening <= {"0100007F", "00000000000000000000000001000000"}, listening
    outcome, moved = _drag_moves_the_tip(scene_server, f"ws://127.0.0.1:{port}/")
    assert outcome == "closed 1008" and moved < 1e-6, (outcome, moved)


def test_foreign_origins_and_unknown_sessions_are_refused(scene_server):
    op = scene_server.operator("scene")
    path = _session(scene_server, op)
    for url in (_ws(scene_server, "/scene"), _ws(scene_server, path)):
        assert drag(url, GIZMO, [], {"Origin": "http://evil.example"}) == "refused 403"
    assert drag(_ws(scene_server, "/scene/s/AAAAAAAAAAAAAAAAAAAAAAAA"), GIZMO, []) == "refused 403"
    assert httpx.get(scene_server.url + "/scene/", headers={"Host": "evil.example"}).status_code == 421


def test_only_a_session_bound_to_the_current_lease_can_teleoperate(scene_server):
    srv = scene_server
    op = srv.operator("ana")
    with srv.client() as c:
        wait_running(c, op)
        assert c.put("/api/console/scene/mode", headers=op, json={"mode": "teleop"}).json()["mode"] == "teleop"
    token_only = _session(srv, srv.auth())
    ana = _session(srv, op)
    for url, headers in ((_ws(srv, "/scene"), None), (_ws(srv, token_only), None),
                         (_ws(srv, ana), {"Origin": "http://evil.example"})):
        outcome, moved = _drag_moves_the_tip(srv, url, headers)
        assert moved < 1e-6, (url, outcome, moved)
        assert httpx.get(srv.url + "/api/console/teleop").json()["last_end"] is None
    outcome, moved = _drag_moves_the_tip(srv, _ws(srv, ana))                    # positive control
    assert outcome == "sent" and moved > 0.003, (outcome, moved)
    assert httpx.get(srv.url + "/api/console/teleop").json()["last_end"]["owner"].startswith("viser:")
    # the lease changes hands: ana's session no longer acts (the mode lapses too; re-armed by ben)
    ben = srv.operator("ben")
    with srv.client() as c:
        wait_running(c, ben)
        c.put("/api/console/scene/mode", headers=ben, json={"mode": "teleop"})
    outcome, moved = _drag_moves_the_tip(srv, _ws(srv, ana))
    assert moved < 1e-6, (outcome, moved)
    # rebinding the same session to ben's lease makes it act again
    session_id = ana.strip("/").rsplit("/", 1)[1]
    r = httpx.post(srv.url + "/api/console/scene-session", headers=ben, json={"session": session_id})
    assert r.status_code == 200 and r.json()["acts_for_lease"], r.text
    outcome, moved = _drag_moves_the_tip(srv, _ws(srv, ana))
    assert moved > 0.003, (outcome, moved)
    # a stale lease cannot bind a session
    r = httpx.post(srv.url + "/api/console/scene-session", headers=op, json={"session": session_id})
    assert r.status_code == 403, r.text


def test_only_a_session_bound_to_the_current_lease_can_add_waypoints(scene_server):
    srv = scene_server
    op = srv.operator("wendy")
    with srv.client() as c:
        c.put("/api/console/waypoints", headers=op, json={"waypoints": [[0.45, 0.0, 0.05]]})
        assert c.put("/api/console/scene/mode", headers=op, json={"mode": "waypoints"}).json()["mode"] == "waypoints"
    ray = ([0.5, 0.0, 0.5], [0.0, 0.0, -1.0])                  # straight down onto the waypoints' plane
    for url in (_ws(srv, "/scene"), _ws(srv, _session(srv, srv.auth()))):
        assert click(url, *ray) == "sent"
        assert len(httpx.get(srv.url + "/api/console/scene").json()["waypoints"]) == 1
    assert click(_ws(srv, _session(srv, op)), *ray) == "sent"
    waypoints = httpx.get(srv.url + "/api/console/scene").json()["waypoints"]
    assert len(waypoints) == 2 and np.allclose(waypoints[1], [0.5, 0.0, 0.05]), waypoints
    with srv.client() as c:
        c.put("/api/console/scene/mode", headers=op, json={"mode": "view"})
        c.put("/api/console/waypoints", headers=op, json={"waypoints": []})


def test_the_scene_page_sets_its_software_rendering_ahead_of_viser(scene_server):
    """viser's page comes with its rendering without a GPU (frontend/scene-software.js) inlined
    before viser's own code, carrying the frame caps of --scene-software-fps and
    --scene-software-interactive-fps (what the browser does with them: tests/ui/test_console.py)."""
    for path in ("/scene/", _session(scene_server, scene_server.auth())):
        page = httpx.get(scene_server.url + path).text
        ours = page.index('<script data-config="{&quot;software_fps&quot;: 12.0, '
                          '&quot;software_interactive_fps&quot;: 30.0}">')
        assert "window.__csrSceneRendering" in page[ours:page.index("</script>", ours)]
        assert ours < page.index("<script data-p="), "it must run before viser's code"


def test_the_scene_session_endpoint_needs_the_token(scene_server):
    r = httpx.post(scene_server.url + "/api/console/scene-session", json={})
    assert r.status_code == 401


def test_foxglove_is_served_through_the_api_port_with_its_origin_check(scene_server):
    import json

    from websockets.sync.client import connect

    url = _ws(scene_server, "/foxglove")
    with pytest.raises(Exception, match="403"):
        connect(url, subprotocols=["foxglove.sdk.v1"], origin="http://evil.example").close()
    with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=5) as ws:   # Foxglove's desktop app
        info = json.loads(ws.recv(timeout=5))
        assert info["op"] == "serverInfo", info
        advertised = json.loads(ws.recv(timeout=5))
        assert {"/csr/snapshot", "/csr/events"} <= {c["topic"] for c in advertised["channels"]}
