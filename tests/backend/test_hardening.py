"""Safety and access hardening against a real ``csr serve`` (issue 11), probed as an attacker or a
careless script would: the e-stop stops whatever its body, bad numbers and huge bodies get brief
422/413 answers naming the field, lease ids are bearer secrets, foreign Host names are refused,
and command bodies are strictly typed.
"""

from __future__ import annotations

import json
import socket
import time

import httpx
import pytest
from websockets.sync.client import connect

from backend.app import create_app
from backend.config import Settings
from serverproc import ServerProcess, snapshot, wait_running

ALPHA3 = (2, 0)           # row, column of alpha_3 in the 6 x 2 angle arrays


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    server = ServerProcess(tmp_path_factory.mktemp("hard") / "var")
    yield server
    assert server.stop() in (0, -15), server.log()
    assert "Traceback" not in server.log(), server.log()


@pytest.fixture
def op(srv):
    return srv.operator("hardening")


def _angles(alpha3_deg: float) -> list[list[float]]:
    a = [[0.0, 0.0] for _ in range(6)]
    a[ALPHA3[0]][ALPHA3[1]] = alpha3_deg
    return a


def _start_a_move(c: httpx.Client, op: dict) -> None:
    """A move well under way (open loop on the ideal robot: it goes where it is told)."""
    wait_running(c, op)
    here = snapshot(c)["desired_angles"][ALPHA3[0]][ALPHA3[1]]
    target = -12.0 if here > 0 else 12.0
    r = c.post("/api/commands/joint-target", headers=op, json={"angles_deg": _angles(target)})
    assert r.status_code == 200, r.text
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        s = snapshot(c)
        if s["state"] == "running" and not s["reference_done"]:
            return
        time.sleep(0.02)
    raise AssertionError(f"the move did not start: {snapshot(c)}")


def _come_to_rest(c: httpx.Client, op: dict) -> None:
    """Hold whatever move an earlier test left under way and wait until the reference stands."""
    wait_running(c, op)
    assert c.post("/api/commands/hold", headers=op).status_code == 200
    deadline = time.monotonic() + 10.0
    while not snapshot(c)["reference_done"]:
        if time.monotonic() > deadline:
            raise AssertionError(f"the reference did not come to rest: {snapshot(c)}")
        time.sleep(0.05)


ESTOP_BODIES = {
    "no body": (None, {}),
    "a reason over 200 characters": (json.dumps({"reason": "x" * 201}), {"content-type": "application/json"}),
    "an unknown field": (json.dumps({"reason": "r", "force": True}), {"content-type": "application/json"}),
    "null": ("null", {"content-type": "application/json"}),
    "a JSON array": ("[1, 2]", {"content-type": "application/json"}),
    "text/plain": ("stop!", {"content-type": "text/plain"}),
    "a truncated object": ("{", {"content-type": "application/json"}),
    "a raw NaN": ('{"reason": NaN}', {"content-type": "application/json"}),
    "a number for the reason": ('{"reason": 5}', {"content-type": "application/json"}),
    "five megabytes": ('{"reason": "' + "y" * 5_000_000 + '"}', {"content-type": "application/json"}),
    "a foreign Host": (json.dumps({"reason": "r"}), {"content-type": "application/json", "host": "evil.example"}),
}


@pytest.mark.parametrize("variant", list(ESTOP_BODIES))
def test_the_estop_stops_the_robot_whatever_its_body(srv, op, variant):
    body, headers = ESTOP_BODIES[variant]
    with srv.client() as c:
        _start_a_move(c, op)
        r = c.post("/api/commands/estop", content=body, headers={**srv.auth(), **headers})
        assert r.status_code == 200, (variant, r.status_code, r.text[:300])
        assert r.json()["message"].startswith("e-stop latched"), r.text
        if variant != "no body" and variant != "a foreign Host":
            assert "ignored" in r.json()["message"], r.text          # the bad body is reported
        assert len(r.content) < 2000, len(r.content)                  # and never echoed
        assert snapshot(c)["state"] == "estop"
        wait_running(c, op)


def test_a_valid_estop_reason_is_recorded_with_the_stop(srv, op):
    with srv.client() as c:
        _start_a_move(c, op)
        r = c.post("/api/commands/estop", headers=srv.auth(), json={"reason": "ana saw smoke"})
        assert r.json()["message"] == "e-stop latched"
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and "ana saw smoke" not in str(snapshot(c)["trips"]):
            time.sleep(0.02)
        trips = snapshot(c)["trips"]
        assert any(t["code"] == "estop" and t["message"] == "ana saw smoke" for t in trips), trips
        wait_running(c, op)


def test_an_estop_without_the_token_is_refused_and_nothing_stops(srv, op):
    with srv.client() as c:
        _start_a_move(c, op)
        for headers in ({}, {"Authorization": "Bearer wrong"}):
            r = c.post("/api/commands/estop", headers=headers, json={"reason": "prank"})
            assert r.status_code == 401, r.text
        assert snapshot(c)["state"] == "running"


# ----------------------------------------------------------------------------- non-finite numbers
def _body_operations():
    """(method, path) of every operation of the API that takes a JSON body."""
    spec = create_app(Settings(viser=False, foxglove_port=None)).openapi()
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            if "requestBody" in operation:
                yield method.upper(), path


def _concrete(path: str) -> str:
    return path.replace("{index}", "0").replace("{job_id}", "0123456789ab")


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e999", "-1e999"])
def test_raw_non_finite_numbers_are_refused_on_every_body_naming_the_field(srv, op, token):
    operations = list(_body_operations())
    assert len(operations) >= 15, operations
    with srv.client() as c:
        for method, path in operations:
            if path == "/api/commands/estop":
                continue                      # stops first: tested above with a raw NaN
            r = c.request(method, _concrete(path), headers={**op, "content-type": "application/json"},
                          content='{"value": {"deep": [1.0, ' + token + "]}}")
            assert r.status_code == 422, (method, path, r.status_code, r.text[:300])
            detail = r.json()["detail"]
            assert detail[0]["loc"] == ["body", "value", "deep", 1], (path, detail)
            assert "not a finite number" in detail[0]["msg"], (path, detail)


REAL_FIELDS = [
    ("/api/commands/joint-target", '{"angles": [[0, 0], [0, 0], [0, %s], [0, 0], [0, 0], [0, 0]]}', ["angles", 2, 1]),
    ("/api/commands/joint-target", '{"angles_deg": [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]], "table": %s}',
     ["table"]),
    ("/api/commands/tip-target", '{"position": [0.3, %s, 0.0]}', ["position", 1]),
    ("/api/jobs/move-to", '{"angles": [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]], "timeout_s": %s}',
     ["timeout_s"]),
    ("/api/jobs/tip-path", '{"waypoints": [[0.4, 0.0, %s]]}', ["waypoints", 0, 2]),
    ("/api/console/teleop", '{"delta": [0.001, 0.0, %s]}', ["delta", 2]),
]


@pytest.mark.parametrize("path,template,loc", REAL_FIELDS, ids=[f[0] + ":" + f[2][0] for f in REAL_FIELDS])
def test_non_finite_numbers_in_real_fields_move_nothing(srv, op, path, template, loc):
    with srv.client() as c:
        wait_running(c, op)
        before = snapshot(c)["desired_angles"]
        jobs_before = len(c.get("/api/jobs").json()["jobs"])
        for token in ("NaN", "Infinity", "-Infinity", "1e999"):
            r = c.post(path, headers={**op, "content-type": "application/json"}, content=template % token)
            assert r.status_code == 422, (path, token, r.text)
            assert r.json()["detail"][0]["loc"] == ["body", *loc], r.text
        time.sleep(0.1)
        assert snapshot(c)["desired_angles"] == before
        assert len(c.get("/api/jobs").json()["jobs"]) == jobs_before


# ----------------------------------------------------------------------------- size
def test_a_million_element_body_is_answered_briefly_and_the_loop_keeps_running(srv, op):
    with srv.client() as c:
        _start_a_move(c, op)
        angles = "[" + ",".join(["0.0"] * 1_000_000) + "]"
        r = c.post("/api/commands/joint-target", headers={**op, "content-type": "application/json"},
                   content='{"angles": ' + angles + "}")
        assert r.status_code == 413, r.text[:300]
        assert len(r.content) < 500 and "max_request_bytes" in r.json()["detail"], r.text
        # the same without a declared length (chunked) is refused the same way
        r = c.post("/api/commands/joint-target", headers={**op, "content-type": "application/json"},
                   content=iter([b'{"angles": ', angles.encode(), b"}"]))
        assert r.status_code == 413, r.text[:300]
        # within the limit, a wrong long list gets a brief 422 that does not echo it
        r = c.post("/api/commands/joint-target", headers={**op, "content-type": "application/json"},
                   content='{"angles": [' + ",".join(["0.5"] * 100_000) + "]}")
        assert r.status_code == 422 and len(r.content) < 2000, (r.status_code, len(r.content))
        assert r.json()["detail"][0]["input"] == "a list of 100000 items", r.text
        s = snapshot(c)
        assert s["state"] == "running", s["trips"]


# ----------------------------------------------------------------------------- leases
def test_taking_the_lease_by_the_holders_name_gets_a_409_not_the_holders_id(srv):
    with srv.client() as c:
        held = c.post("/api/auth/lease", headers=srv.auth(), json={"operator": "ana", "takeover": True}).json()
        holder = c.get("/api/auth/lease").json()["holder"]["operator"]
        assert holder == "ana"
        r = c.post("/api/auth/lease", headers=srv.auth(), json={"operator": holder})
        assert r.status_code == 409 and held["lease_id"] not in r.text, r.text
        renewed = c.post("/api/auth/lease", headers={**srv.auth(), "X-CSR-Lease": held["lease_id"]},
                         json={"operator": "ana"}).json()
        assert renewed["lease_id"] == held["lease_id"]
        taken = c.post("/api/auth/lease", headers=srv.auth(), json={"operator": "ana", "takeover": True}).json()
        assert taken["lease_id"] != held["lease_id"]
        r = c.post("/api/commands/hold", headers={**srv.auth(), "X-CSR-Lease": held["lease_id"]})
        assert r.status_code == 403
    deadline = time.monotonic() + 2.0
    while "taken over by 'ana' from 'ana'" not in srv.log() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "control lease taken over by 'ana' from 'ana'" in srv.log()


@pytest.mark.parametrize("name", [" ", "ana ", " ana", "", "a\tb"])
def test_operator_names_with_outer_blanks_are_refused(srv, name):
    r = httpx.post(srv.url + "/api/auth/lease", headers=srv.auth(), json={"operator": name, "takeover": True})
    assert r.status_code == 422, r.text


# ----------------------------------------------------------------------------- hosts
def test_a_foreign_host_name_is_refused_on_rest_and_websockets(srv):
    with srv.client() as c:
        r = c.get("/api/state", headers={"host": "evil.example:%d" % srv.port})
        assert r.status_code == 421 and "evil.example" in r.json()["detail"], r.text
        assert c.get("/api/state", headers={"host": "localhost:%d" % srv.port}).status_code == 200
        assert c.get("/api/state", headers={"host": "127.0.0.1"}).status_code == 200
    ws = f"ws://127.0.0.1:{srv.port}/api/telemetry"
    # a page of a rebinding name: its own name in Host, its own origin
    rebound = socket.create_connection(("127.0.0.1", srv.port))
    with pytest.raises(Exception, match="403"):
        connect(f"ws://evil.example:{srv.port}/api/telemetry", sock=rebound,
                origin=f"http://evil.example:{srv.port}").close()
    for origin in (f"http://127.0.0.1:{srv.port}.evil.example", "http://evil.example"):
        with pytest.raises(Exception, match="403"):
            connect(ws, origin=origin).close()
    with connect(ws, origin=f"http://127.0.0.1:{srv.port}") as sock:
        assert json.loads(sock.recv(timeout=5))["tick"] > 0


# ----------------------------------------------------------------------------- strict types
@pytest.mark.parametrize("body", [
    {"angles": [[0, 0], [0, 0], ["0.01", 0], [0, 0], [0, 0], [0, 0]]},
    {"angles_deg": [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]], "table": "0"},
    {"angles": [[0, 0], [0, 0], [True, 0], [0, 0], [0, 0], [0, 0]]},
], ids=["numeric string", "string table", "boolean"])
def test_command_bodies_are_strictly_typed(srv, op, body):
    with srv.client() as c:
        _come_to_rest(c, op)
        before = snapshot(c)["desired_angles"]
        r = c.post("/api/commands/joint-target", headers=op, json=body)
        assert r.status_code == 422, r.text
        time.sleep(0.1)
        assert snapshot(c)["desired_angles"] == before


# ----------------------------------------------------------------------------- files
def test_data_files_are_private(tmp_path):
    data_dir = tmp_path / "var"
    data_dir.mkdir()
    token = data_dir / "token"
    token.write_text("")
    token.chmod(0o644)                                 # an empty token file someone left readable
    server = ServerProcess(data_dir)
    try:
        for path in (token, data_dir / "jobs.sqlite"):
            assert path.stat().st_mode & 0o777 == 0o600, (path, oct(path.stat().st_mode))
    finally:
        server.stop()


# ----------------------------------------------------------------------------- gains
@pytest.mark.parametrize("gains,named", [({"k_pa": 1e6}, "k_pa"), ({"k_ia": 5}, "k_ia"), ({"e1_clamp": 1}, "e1_clamp"),
                                         ({"k_ia": 0.99, "rho": 0.2}, "k_ia + rho")])
def test_out_of_bound_gains_are_refused_and_nothing_changes(srv, op, gains, named):
    with srv.client() as c:
        wait_running(c, op)
        before = c.get("/api/gains").json()
        assert before["bounds"]["k_pa"]["max"] >= 1.5 and before["bounds"]["k_ia"]["max"] == 1.0
        r = c.put("/api/gains", headers=op, json={"gains": gains})
        assert r.status_code == 422, r.text
        assert named in r.text and len(r.content) < 3000, r.text
        time.sleep(0.3)
        assert c.get("/api/gains").json()["gains"] == before["gains"]
        assert snapshot(c)["state"] == "running"
        r = c.put("/api/gains", headers=op, json={"gains": {"k_pp": 0.03}})       # inside, beyond a measured limit
        assert r.status_code == 200 and any("k_pp" in w or "K_PP" in w for w in r.json()["warnings"]), r.text
        c.put("/api/gains", headers=op, json={"preset": "tuned"})
