"""The recordings' channels: their topics and schemas.

``/csr/snapshot`` and ``/csr/events`` carry :mod:`backend.wire`'s messages (JSON, their JSON
schemas: :func:`channel_schemas`). Beside them, the channels of Foxglove's conventions
(:mod:`backend.recording.foxglove_messages` builds their messages): the URDF on
``/robot_description``, the transform trees on ``/tf``, the cables and the scene as
``foxglove.SceneUpdate``, and the angles and tensions as numbers for the Plot panel.
:func:`recording_channels` lists them all with their encodings.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from backend.wire import Event, Snapshot as SnapshotMessage, json_schema

SNAPSHOT_TOPIC = "/csr/snapshot"
EVENT_TOPIC = "/csr/events"
ROBOT_DESCRIPTION_TOPIC = "/robot_description"      # std_msgs/String, JSON: the URDF, once per file
TF_TOPIC = "/tf"                                    # foxglove.FrameTransforms, protobuf
CABLES_TOPIC = "/csr/cables"                        # foxglove.SceneUpdate, protobuf
SCENE_TOPIC = "/csr/scene"                          # foxglove.SceneUpdate, protobuf: tip path, obstacles
ANGLES_TOPIC = "/csr/angles"                        # csr.Angles, JSON: degrees and mm
TENSIONS_TOPIC = "/csr/tensions"                    # csr.Tensions, JSON: N


def channel_schemas() -> dict[str, tuple[str, dict]]:
    """topic -> (schema name, JSON schema) of the snapshot and event channels."""
    return {SNAPSHOT_TOPIC: ("csr.Snapshot", json_schema(SnapshotMessage)),
            EVENT_TOPIC: ("csr.Event", json_schema(Event))}


@dataclass(frozen=True)
class ChannelSpec:
    """One channel: its topic, its schema (name, encoding ``jsonschema`` or ``protobuf``, the
    schema's bytes: a JSON schema, or a protobuf ``FileDescriptorSet``) and its message encoding
    (``json`` or ``protobuf``)."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


def _json_channel(topic: str, name: str, schema: dict) -> ChannelSpec:
    return ChannelSpec(topic, name, "jsonschema", json.dumps(schema).encode(), "json")


def recording_channels(foxglove: bool = True) -> tuple[ChannelSpec, ...]:
    """The channels of a recording: the snapshot and the events, and (``foxglove``) those of
    Foxglove's conventions. The protobuf schemas are foxglove-sdk's own."""
    out = [_json_channel(topic, name, schema) for topic, (name, schema) in channel_schemas().items()]
    if not foxglove:
        return tuple(out)
    from foxglove.messages import FrameTransforms, SceneUpdate

    from backend.recording.foxglove_messages import angles_schema, robot_description_schema, tensions_schema

    def proto(topic: str, message) -> ChannelSpec:
        schema = message.get_schema()
        return ChannelSpec(topic, schema.name, schema.encoding, bytes(schema.data), "protobuf")

    out += [_json_channel(ROBOT_DESCRIPTION_TOPIC, "std_msgs/String", robot_description_schema()),
            proto(TF_TOPIC, FrameTransforms), proto(CABLES_TOPIC, SceneUpdate), proto(SCENE_TOPIC, SceneUpdate),
            _json_channel(ANGLES_TOPIC, "csr.Angles", angles_schema()),
            _json_channel(TENSIONS_TOPIC, "csr.Tensions", tensions_schema())]
    return tuple(out)
