"""Recordings: the loop's telemetry written to MCAP files that Foxglove and PlotJuggler read.

Every job and every stretch of motion outside jobs gets its own file in
``data_dir/recordings``: ``job-<id>-<time>.mcap`` or ``motion-<time>.mcap``, created readable by
its owner only (mode 0o600). Its channels:

- ``/csr/snapshot`` (schema ``csr.Snapshot``, JSON): the loop's snapshot, at ``recording_rate_hz``;
- ``/csr/events`` (schema ``csr.Event``, JSON): job starts and ends, state changes, trips;

and, beside them, those of Foxglove's conventions (:mod:`~backend.recording.foxglove_messages`):

- ``/robot_description`` (``std_msgs/String``, JSON ``{"data": <URDF>}``): the robot model, once per file;
- ``/tf`` (``foxglove.FrameTransforms``, protobuf): the measured pose's transforms from ``world``
  through every URDF joint, and the commanded pose's with its frames prefixed ``desired/``, with
  every snapshot;
- ``/csr/cables`` (``foxglove.SceneUpdate``, protobuf): the 18 cables through their holes,
  coloured by tension class, at 25 Hz;
- ``/csr/scene`` (``foxglove.SceneUpdate``, protobuf): the tip path and obstacles of the job that
  runs one, when they change and at the start of every file;
- ``/csr/angles`` (``csr.Angles``, JSON) and ``/csr/tensions`` (``csr.Tensions``, JSON): the angles
  in degrees, the table in mm, the tensions in N, by name, for the Plot panel.

A metadata record ``csr`` holds the recording's kind, job and operator; ``robot_model`` the
controller's robot model. ``docs/foxglove-layout.json`` is a Foxglove layout for them.

The package: :mod:`~backend.recording.channels` (topics, schemas),
:mod:`~backend.recording.foxglove_messages` (the messages of Foxglove's conventions),
:mod:`~backend.recording.mcap_file` (the file, complete on disk at every checkpoint, and what a
crash leaves), :mod:`~backend.recording.integrity` (check, read, repair),
:mod:`~backend.recording.recorder` (the recorder thread),
:mod:`~backend.recording.foxglove_live` (the same channels live on a Foxglove WebSocket server) and
:mod:`~backend.recording.replay` (a file's index and its snapshots a window at a time, by seeking).
"""

from backend.recording.channels import (ANGLES_TOPIC, CABLES_TOPIC, EVENT_TOPIC, ROBOT_DESCRIPTION_TOPIC, SCENE_TOPIC,
                                        SNAPSHOT_TOPIC, TENSIONS_TOPIC, TF_TOPIC, ChannelSpec, channel_schemas,
                                        recording_channels)
from backend.recording.foxglove_live import FoxgloveLive
from backend.recording.integrity import is_complete, read_messages, repair
from backend.recording.mcap_file import CHUNK_SIZE, CheckpointWriter, McapFile
from backend.recording.recorder import Recorder
from backend.recording.replay import ReplayError, ReplayIndex

__all__ = ["ANGLES_TOPIC", "CABLES_TOPIC", "CHUNK_SIZE", "EVENT_TOPIC", "ROBOT_DESCRIPTION_TOPIC", "SCENE_TOPIC",
           "SNAPSHOT_TOPIC", "TENSIONS_TOPIC", "TF_TOPIC", "ChannelSpec", "CheckpointWriter", "FoxgloveLive",
           "McapFile", "Recorder", "ReplayError", "ReplayIndex", "channel_schemas", "is_complete", "read_messages",
           "recording_channels", "repair"]
