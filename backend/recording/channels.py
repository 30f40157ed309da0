"""The recordings' channels: their topics and their JSON schemas (:mod:`backend.wire`'s messages)."""

from __future__ import annotations

from backend.wire import Event, Snapshot as SnapshotMessage, json_schema

SNAPSHOT_TOPIC = "/csr/snapshot"
EVENT_TOPIC = "/csr/events"


def channel_schemas() -> dict[str, tuple[str, dict]]:
    """topic -> (schema name, JSON schema) of every channel."""
    return {SNAPSHOT_TOPIC: ("csr.Snapshot", json_schema(SnapshotMessage)),
            EVENT_TOPIC: ("csr.Event", json_schema(Event))}
