"""The wire: every message the service streams, defined once (pydantic), exported as JSON Schema.

- :class:`Snapshot`: a telemetry frame on ``/api/telemetry`` (the loop's snapshot as
  :func:`backend.telemetry.snapshot_message` encodes it), the ``snapshot`` of ``GET /api/state``
  and each message of a recording's ``/csr/snapshot`` channel;
- :class:`TelemetryRate`: the one message a telemetry client sends (a new frame rate);
- :class:`Event`: a message of a recording's ``/csr/events`` channel.

Frames are SI (rad, m, N, s); a non-finite number travels as ``null``. The models refuse fields
they do not declare, so the exported schema (``additionalProperties: false``) names every field
a frame can carry: the OpenAPI document has them under ``components/schemas`` (see
:func:`add_to_openapi`), and ``frontend/wire.js``, the console's view of them, is generated from
here (``python -m backend.wire --js frontend/wire.js``; a test keeps it current).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class WireModel(BaseModel):
    """A streamed message: undeclared fields are refused (the schema is the whole message)."""

    model_config = ConfigDict(extra="forbid")


CableVector = list[float | None]       # 18 entries, C1 first
PoseRows = list[list[float | None]]    # 6 rows [alpha_i, beta_i] rad, or 7 points [x, y, z] m


class Trip(WireModel):
    code: str = Field(description="machine-readable reason, e.g. 'estop', 'cable.slack'")
    message: str = Field(description="for operators")
    time: float | None = Field(None, description="loop time of the trip, s")


class LoopStats(WireModel):
    period: float = Field(description="nominal period, s")
    period_p50: float = Field(description="median measured period, s")
    period_p99: float
    period_max: float
    jitter_p99: float = Field(description="p99 of |period - nominal|, s")
    compute_p50: float = Field(description="median time spent in a tick, s")
    compute_p99: float
    overruns: int = Field(description="ticks that started more than a period late")
    ticks: int
    reference_delay: float = Field(0.0, description="s the moves and trajectories lag the loop clock by: "
                                          "stalls of the loop delay them instead of stepping them")
    sensor_holds: int = Field(0, description="ticks the loop held its last command on a sensor frame too old "
                              "to act on (a device or bus stalled for a moment), since it started")


class Snapshot(WireModel):
    """The control loop's state after one tick (SI units), as a telemetry frame."""

    tick: int
    time: float = Field(description="driver time of the tick, s")
    wall_time: float | None = Field(None, description="wall clock when the tick was published, s since the epoch")
    sent_time: float | None = Field(None, description="telemetry frames only: wall clock when the service "
                                    "encoded the frame, s since the epoch")
    tension_classes: list[str] | None = Field(None, description="per cable: slack, nominal, high (from 0.8 "
                                              "T_max) or overload (the console's colours)")
    joint_centres_desired: PoseRows | None = Field(
        None, description="O_m1..O_m7 of the commanded pose (the tip last), 7 x [x, y, z] m, world frame "
                          "(the sliding table included)")
    joint_centres_measured: PoseRows | None = Field(
        None, description="O_m1..O_m7 of the measured pose, 7 x [x, y, z] m, world frame")
    state: str = Field(description="idle, running, protective_stop, estop, stopped")
    mode: str = Field(description="control mode: open, single, dual")
    desired_angles: PoseRows = Field(description="reference angles, 6 x [alpha, beta], rad")
    measured_angles: PoseRows = Field(description="sensor angles, 6 x [alpha, beta], rad")
    desired_tensions: CableVector = Field(min_length=18, max_length=18,
                                          description="driving tensions T_T from the inverse dynamics, N")
    measured_tensions: CableVector = Field(min_length=18, max_length=18,
                                           description="force transducer readings T_F, N")
    theory_lengths: CableVector = Field(min_length=18, max_length=18, description="cable theory lengths L_T, m")
    measured_distances: CableVector = Field(min_length=18, max_length=18,
                                            description="cable lengths from the measured angles D_F, m")
    motor_command: CableVector = Field(min_length=18, max_length=18,
                                       description="motor displacements L_s commanded, m")
    motor_positions: CableVector = Field(min_length=18, max_length=18,
                                         description="motor displacements measured by the encoders, m")
    table_desired: float | None = Field(description="sliding-table reference, m")
    table_measured: float | None = Field(description="sliding-table position, m")
    reference_done: bool = Field(description="the current move or trajectory has ended")
    reference_id: int = Field(0, description="id the command that started the current reference returned")
    trips: list[Trip] = Field(description="why the loop stopped (empty while running)")
    faults: list[Trip] = Field(description="active driver faults")
    stats: LoopStats
    tension_problems: list[str] = Field(description="tensions the inverse dynamics could not meet")
    reference_time: float = Field(0.0, description="the clock the moves and trajectories run on, s: the loop "
                                                   "time less the stalls of the loop")
    tensioning: bool = Field(False, description="the cables are being tensioned up (start-up, after a reset): "
                                                "moves wait, teleoperation is refused")


class TelemetryRate(WireModel):
    """What a telemetry client may send: the frame rate it wants (at most the telemetry rate)."""

    rate: float = Field(gt=0.0, le=1000.0, allow_inf_nan=False, description="frames per second")


class Event(WireModel):
    """Something that happened during a recording (a job, a trip, a command), for the timeline."""

    kind: str = Field(description="e.g. 'job.started', 'trip', 'command'")
    message: str
    job: str | None = Field(None, description="id of the job it belongs to")
    wall_time: float = Field(description="s since the epoch")


#: every streamed message, by the name the schema documents give it
WIRE_MODELS: dict[str, type[WireModel]] = {"Snapshot": Snapshot, "TelemetryRate": TelemetryRate, "Event": Event}


def json_schema(model: type[WireModel]) -> dict[str, Any]:
    """One message's JSON Schema (draft 2020-12), self-contained (its ``$defs`` inside)."""
    return model.model_json_schema()


def add_to_openapi(document: dict[str, Any]) -> dict[str, Any]:
    """The OpenAPI ``document`` with the wire models under ``components/schemas`` (those the HTTP
    routes already use, e.g. ``Snapshot`` in ``StateResponse``, are the same models) and a pointer
    to them from ``info``."""
    schemas = document.setdefault("components", {}).setdefault("schemas", {})
    for name, model in WIRE_MODELS.items():
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        for def_name, definition in schema.pop("$defs", {}).items():
            schemas.setdefault(def_name, definition)
        schemas[name] = schema
    document.setdefault("info", {})["x-websocket-messages"] = {
        "/api/telemetry": {"server": "#/components/schemas/Snapshot",
                           "client": "#/components/schemas/TelemetryRate"},
        "recordings": {"/csr/snapshot": "#/components/schemas/Snapshot",
                       "/csr/events": "#/components/schemas/Event"}}
    return document


# ------------------------------------------------------------------ the console's view (frontend/wire.js)
_JS_TYPES = {"integer": "number", "number": "number", "string": "string", "boolean": "boolean", "null": "null"}


def _js_type(schema: dict[str, Any]) -> str:
    if "$ref" in schema:
        return schema["$ref"].rsplit("/", 1)[-1]
    if "anyOf" in schema:
        return "(" + "|".join(_js_type(s) for s in schema["anyOf"]) + ")"
    if schema.get("type") == "array":
        return _js_type(schema.get("items", {})) + "[]"
    return _JS_TYPES.get(schema.get("type"), "*")


def javascript_module() -> str:
    """``frontend/wire.js``: JSDoc types of the telemetry frame, and the field names of every
    object in it (``FIELDS``, ``REQUIRED``, ``NESTED``), which the console checks frames against."""
    schema = Snapshot.model_json_schema()
    objects = {**schema.get("$defs", {}), "Snapshot": {k: v for k, v in schema.items() if k != "$defs"}}
    lines = ["// Generated by `python -m backend.wire --js frontend/wire.js` from backend/wire.py: do not edit.",
             "// The telemetry frame's fields (SI: rad, m, N, s; a non-finite number arrives as null).", ""]
    for name, obj in objects.items():
        lines.append("/**")
        lines.append(f" * @typedef {{Object}} {name}")
        for field, spec in obj["properties"].items():
            optional = field not in obj.get("required", [])
            label = f"[{field}]" if optional else field
            text = " ".join(spec.get("description", "").split())
            lines.append(f" * @property {{{_js_type(spec)}}} {label}{(' ' + text) if text else ''}".rstrip())
        lines.append(" */")
        lines.append("")
    def table(rows: dict[str, list[str]]) -> str:
        return "{\n" + "".join(f"  {name}: {json.dumps(names)},\n" for name, names in rows.items()) + "}"

    lines.append("/** The fields each object of a frame may have. */")
    lines.append("export const FIELDS = " + table({n: list(o["properties"]) for n, o in objects.items()}) + ";")
    lines.append("")
    lines.append("/** The fields each object of a frame always has. */")
    lines.append("export const REQUIRED = " + table({n: list(o.get("required", [])) for n, o in objects.items()})
                 + ";")
    nested = {field: (spec.get("$ref") or spec.get("items", {}).get("$ref", "")).rsplit("/", 1)[-1]
              for field, spec in objects["Snapshot"]["properties"].items()
              if "$ref" in spec or "$ref" in spec.get("items", {})}
    lines.append("")
    lines.append("/** Snapshot fields that hold another object of FIELDS (or a list of them). */")
    lines.append("export const NESTED = " + json.dumps(nested) + ";")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m backend.wire", description=__doc__.splitlines()[0])
    parser.add_argument("--js", type=Path, help="write the console's frontend/wire.js here")
    parser.add_argument("--schema", action="store_true", help="print the JSON Schema of every message")
    args = parser.parse_args(argv)
    if args.js is not None:
        args.js.write_text(javascript_module())
    if args.schema or args.js is None:
        print(json.dumps({name: json_schema(model) for name, model in WIRE_MODELS.items()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
