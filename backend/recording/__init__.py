"""Recordings: the loop's telemetry written to MCAP files that Foxglove and PlotJuggler read.

Every job and every stretch of motion outside jobs gets its own file in
``data_dir/recordings``: ``job-<id>-<time>.mcap`` or ``motion-<time>.mcap``, created readable by
its owner only (mode 0o600). Channels are JSON with JSON-schema schemas (Foxglove's ``json`` /
``jsonschema`` encodings), the messages of :mod:`backend.wire`:

- ``/csr/snapshot`` (schema ``csr.Snapshot``): the loop's snapshot, at ``recording_rate_hz``;
- ``/csr/events`` (schema ``csr.Event``): job starts and ends, state changes, trips.

A metadata record ``csr`` holds the recording's kind, job and operator.

The package: :mod:`~backend.recording.channels` (topics, schemas),
:mod:`~backend.recording.mcap_file` (the file, complete on disk at every checkpoint, and what a
crash leaves), :mod:`~backend.recording.integrity` (check, read, repair),
:mod:`~backend.recording.recorder` (the recorder thread) and
:mod:`~backend.recording.foxglove_live` (the same channels live on a Foxglove WebSocket server).
"""

from backend.recording.channels import EVENT_TOPIC, SNAPSHOT_TOPIC, channel_schemas
from backend.recording.foxglove_live import FoxgloveLive
from backend.recording.integrity import is_complete, read_messages, repair
from backend.recording.mcap_file import CHUNK_SIZE, CheckpointWriter, McapFile
from backend.recording.recorder import Recorder

__all__ = ["CHUNK_SIZE", "EVENT_TOPIC", "SNAPSHOT_TOPIC", "CheckpointWriter", "FoxgloveLive", "McapFile", "Recorder",
           "channel_schemas", "is_complete", "read_messages", "repair"]
