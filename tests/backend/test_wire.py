"""The wire schema (backend/wire.py): real frames of a running service validate against the JSON
Schema its OpenAPI document exports, the schema refuses what it does not define, and the
console's frontend/wire.js is generated from it."""

from __future__ import annotations

import json
import time

import jsonschema_rs
import pytest

from backend.config import REPO_ROOT
from backend.wire import WIRE_MODELS, javascript_module, json_schema
from serverproc import receive_for, telemetry


def _validator(openapi: dict, name: str):
    """A validator of ``#/components/schemas/<name>`` of an OpenAPI document."""
    return jsonschema_rs.validator_for({"$ref": f"#/components/schemas/{name}", "components": openapi["components"]})


def test_live_frames_and_the_state_validate_against_the_exported_schema(server, op):
    with server.client() as c:
        openapi = c.get("/openapi.json").json()
        assert openapi["info"]["x-websocket-messages"]["/api/telemetry"]["server"] == "#/components/schemas/Snapshot"
        # a moving robot: frames with a reference under way, and then one that has ended
        assert c.post("/api/commands/joint-target", headers=op, json={"angles_deg": [[2.0, -2.0]] * 6}).status_code == 200
        with telemetry(server) as ws:
            frames = receive_for(ws, 1.0)
        state = c.get("/api/state").json()
    validator = _validator(openapi, "Snapshot")
    assert len(frames) > 20
    for frame in frames:
        errors = [e.message for e in validator.iter_errors(frame)]
        assert not errors, errors[:3]
    # the frames carry the optional parts the console relies on
    assert all(f["sent_time"] is not None and f["tension_classes"] and f["joint_centres_measured"] for f in frames)
    assert validator.is_valid(state["snapshot"]) and state["snapshot"]["tick"] >= frames[0]["tick"]
    # the schema is strict: a field it does not define, a missing one or a wrong type fails it
    frame = frames[-1]
    assert not validator.is_valid({**frame, "tip": [0.0, 0.0, 0.7]})
    assert not validator.is_valid({k: v for k, v in frame.items() if k != "measured_tensions"})
    assert not validator.is_valid({**frame, "measured_tensions": frame["measured_tensions"][:17]})
    assert not validator.is_valid({**frame, "stats": {**frame["stats"], "jitter": 0.0}})


def test_the_client_message_is_the_schema_s_and_anything_else_is_ignored(server):
    with telemetry(server) as ws:
        for text in ("not json", '{"rate": "fast"}', '{"rate": 0}', '{"rate": 5, "extra": 1}', "[1, 2]"):
            ws.send(text)                       # none of them is a rate: the stream goes on at the default
        ws.send('{"rate": 5}')
        time.sleep(0.5)                          # the frames queued before the rate took effect
        while True:
            try:
                ws.recv(timeout=0.05)
            except TimeoutError:
                break
        count, end = 0, time.monotonic() + 2.0
        while time.monotonic() < end:
            try:
                ws.recv(timeout=max(0.01, end - time.monotonic()))
                count += 1
            except TimeoutError:
                break
    assert 6 <= count <= 14, count               # 5 Hz for 2 s


@pytest.mark.parametrize("name", sorted(WIRE_MODELS))
def test_every_message_schema_is_closed(name):
    schema = json_schema(WIRE_MODELS[name])
    assert schema["additionalProperties"] is False
    for definition in schema.get("$defs", {}).values():
        assert definition["additionalProperties"] is False


def test_the_console_s_wire_module_is_generated_from_the_schema():
    path = REPO_ROOT / "frontend" / "wire.js"
    assert path.read_text() == javascript_module(), (
        "frontend/wire.js is stale: run `python -m backend.wire --js frontend/wire.js`")
    fields = WIRE_MODELS["Snapshot"].model_fields
    assert f'Snapshot: {json.dumps(list(fields))}' in path.read_text()


def test_telemetry_is_not_deflated_unless_the_settings_ask(server):
    """A client offers per-message deflate (browsers do); the service declines it by default
    (``ws_compression``): deflating every frame once per client cost more latency than the
    bytes it saved on a LAN."""
    with telemetry(server) as ws:
        offered = ws.request.headers.get("Sec-WebSocket-Extensions") or ""
        assert "permessage-deflate" in offered
        assert ws.response.headers.get("Sec-WebSocket-Extensions") is None
        assert json.loads(ws.recv(timeout=5))["tick"] > 0
