"""A recording's MCAP file, complete on disk at every checkpoint: :class:`CheckpointWriter` (the
format) and :class:`McapFile` (one recording's channels and metadata on it).

**Crash safety.** :class:`CheckpointWriter` keeps in memory only what arrived since its last
checkpoint. A checkpoint comes every ``recording_flush_s`` (0.5 s) and whenever the open chunk
holds :data:`CHUNK_SIZE` bytes. It closes the chunk (LZ4). Then one positioned write
(``os.pwritev``), starting where the data section ends, puts on disk the records added since
the last checkpoint (schemas, channels, metadata, attachments), the chunk and its message
indexes, and then a new tail: DataEnd, the summary (schemas, channels, chunk indexes,
statistics, attachment and metadata indexes), the summary offsets, the footer and the magic.
The next checkpoint writes over that tail, starting at the same offset. Each tail is at least
as long as the one before, so the file only grows and is never truncated (checked on every
write). Between two checkpoints the file on disk is therefore a complete, indexed MCAP file as
of the last one. The tail grows with the recording (a chunk index of ~80 bytes plus 10 per
channel in the chunk: ~140 bytes a chunk with the Foxglove channels, ~1 MB an hour) and is
written again at every checkpoint.

- *The server process dies* (SIGKILL, OOM killer, segfault, ``os._exit``): whatever the
  process wrote is in the kernel's page cache, and the file reads as it was at the last
  checkpoint, with ``mcap.reader.make_reader(open(path, "rb"))``: header, metadata,
  attachments, summary with statistics and indexes, and every message up to the last
  checkpoint. At most the last ``recording_flush_s`` of messages is lost. :func:`is_complete`
  is true, and :func:`repair` at the next start leaves the file alone. One exception: when a
  fatal signal arrives during a buffered write that spans several pages, Linux may stop the
  write at a page boundary (it checks for the signal between pages). A kill that lands inside
  the checkpoint's own write syscall (~0.1 ms every 0.5 s; longer while the kernel throttles
  writers for writeback) leaves a torn tail. ``is_complete(path, verify=True)`` sees that (the
  summary CRC fails, or the magic is missing), and :func:`repair` rewrites the file at the next
  start.
- *Power loss or kernel crash*: nothing is fsynced while recording, so the kernel writes pages
  back on its own schedule (``vm.dirty_expire_centisecs``, 30 s by default) and in no
  particular order. The last ~30 s or more can be lost, and the file can be left torn: an old
  tail, a half-written chunk, zeros. At the next start ``is_complete(path, verify=True)``
  checks the footer, the summary CRC, the DataEnd record and the last chunk's CRC. :func:`repair` then rewrites a failing file from the records that read in order,
  with chunk CRCs checked, up to the first damaged one. Damage to an earlier chunk under an
  intact summary and last chunk goes unnoticed until that chunk is read (its CRC fails there).
  Closing a recording does not fsync it either; only a repaired file is fsynced, before it
  replaces the original.
"""

from __future__ import annotations

import os
import time
import zlib
from pathlib import Path
from typing import Callable, Mapping, Sequence

import lz4.frame
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header,
                          McapRecord, Message, MessageIndex, Metadata, MetadataIndex, Schema, Statistics,
                          SummaryOffset)

from backend.recording.channels import ChannelSpec, recording_channels

MAGIC = b"\x89MCAP0\r\n"
CHUNK_SIZE = 512 * 1024        # uncompressed bytes; 0.5 s of a recording at 100 Hz is ~400 kB (~150 kB of snapshots)


def _record(record: McapRecord) -> bytes:
    """A record's bytes, as mcap's own serialisation (``McapRecord.write``) makes them."""
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


_DATA_END = _record(DataEnd(data_section_crc=0))          # 0: no data section CRC (mcap's default too)
_FOOTER_SIZE = len(_record(Footer(summary_start=0, summary_offset_start=0, summary_crc=0)))


class _RecordingFile:
    """The file under a recording: written only by positioned writes, created mode 0o600."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
        try:
            os.fchmod(self._fd, 0o600)          # O_CREAT's mode does not apply to a file that existed
        except BaseException:
            self.close()
            raise

    def write_at(self, buffers: list, offset: int) -> None:
        """Write ``buffers`` back to back from ``offset``, in one ``pwritev`` system call.

        The kernel writes less only on a full disk or a fatal signal (which ends the process
        anyway); the rest is then written by further calls."""
        total = sum(len(b) for b in buffers)
        done = os.pwritev(self._fd, buffers, offset)
        if done < total:
            rest = memoryview(b"".join(buffers))[done:]
            while rest:
                n = os.pwrite(self._fd, rest, offset + done)
                done += n
                rest = rest[n:]

    def sync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _widened(span: tuple[int, int], t: int, first: bool) -> tuple[int, int]:
    """(start, end) stretched to include ``t`` (just ``(t, t)`` for the first message)."""
    return (t, t) if first else (min(span[0], t), max(span[1], t))


class CheckpointWriter:
    """An MCAP writer whose file is, after every :meth:`checkpoint`, a complete MCAP file.

    Between checkpoints it holds in memory the open chunk and the records added since the last
    one. A checkpoint writes them, with a fresh tail (DataEnd, summary, summary offsets, footer,
    magic), in one positioned write at the end of the data section, over the previous tail (see
    the module docstring). It also comes by itself when the open chunk reaches ``chunk_size``.

    Records are serialised by mcap's own ``mcap.records`` classes and ``RecordBuilder`` (their
    public ``write`` methods; written against mcap 1.6.0; no private part of mcap's ``Writer`` is
    used, and the tests read every layout back with mcap's readers). The layout is that of mcap's
    ``Writer`` (chunked, one chunk per checkpoint, LZ4, message indexes after each chunk, a
    summary with schemas, channels, chunk indexes, statistics, attachment and metadata indexes,
    and summary offsets), except that schemas, channels, metadata and attachments stand in the
    data section outside chunks, in the order they were added, before the chunk of the same
    checkpoint, and that the statistics follow the chunk indexes in the summary (see :meth:`_tail`).
    Not thread-safe.
    """

    def __init__(self, file: _RecordingFile, *, chunk_size: int = CHUNK_SIZE, compress: bool = True,
                 profile: str = "", library: str = "csr-console"):
        self._file = file
        self.chunk_size = chunk_size
        self._compression = "lz4" if compress else ""
        self._pending = RecordBuilder()             # data section records not yet on disk
        self._pending.write(MAGIC)
        Header(profile=profile, library=library).write(self._pending)
        self._data_end = 0                          # where the data section ends on disk (the tail starts)
        self._file_size = 0
        self._failed = False
        self._finished = False
        self._chunk = RecordBuilder()               # the open chunk's records
        self._chunk_messages = 0
        self._chunk_start_time = self._chunk_end_time = 0
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        # the summary groups, each record serialised once when it is added
        self._schemas = bytearray()
        self._channels = bytearray()
        self._chunk_indexes = bytearray()
        self._attachment_indexes = bytearray()
        self._metadata_indexes = bytearray()
        self._prefix_crc: int | None = 0            # CRC32 of schemas + channels + chunk indexes, kept as
        #                                             chunk indexes are added (None: to recompute)
        self._channel_ids: set[int] = set()
        self.statistics = Statistics(attachment_count=0, channel_count=0, channel_message_counts={},
                                     chunk_count=0, message_count=0, message_end_time=0,
                                     message_start_time=0, metadata_count=0, schema_count=0)
        self.checkpoints = 0                        # checkpoints written
        self.durable_messages = 0                   # messages on disk as of the last checkpoint

    # ------------------------------------------------------------------ records
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = self.statistics.schema_count + 1
        record = _record(Schema(id=schema_id, data=data, encoding=encoding, name=name))
        self._pending.write(record)
        self._schemas += record
        self._prefix_crc = None
        self.statistics.schema_count = schema_id
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int = 0,
                         metadata: Mapping[str, str] | None = None) -> int:
        if not 0 <= schema_id <= self.statistics.schema_count:
            raise ValueError(f"unknown schema {schema_id}")
        channel_id = self.statistics.channel_count + 1
        record = _record(Channel(id=channel_id, topic=topic, message_encoding=message_encoding,
                                 metadata=dict(metadata or {}), schema_id=schema_id))
        self._pending.write(record)
        self._channels += record
        self._prefix_crc = None
        self._channel_ids.add(channel_id)
        self.statistics.channel_count = channel_id
        return channel_id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int | None = None,
                    sequence: int = 0) -> None:
        """Add a message to the open chunk (a checkpoint follows if that fills it)."""
        if channel_id not in self._channel_ids:
            raise ValueError(f"unknown channel {channel_id}")
        entries = self._chunk_index.get(channel_id)
        if entries is None:
            entries = self._chunk_index[channel_id] = []
        entries.append((log_time, self._chunk.count))
        Message(channel_id=channel_id, log_time=log_time, data=data,
                publish_time=log_time if publish_time is None else publish_time,
                sequence=sequence & 0xFFFFFFFF).write(self._chunk)
        self._chunk_start_time, self._chunk_end_time = _widened(
            (self._chunk_start_time, self._chunk_end_time), log_time, first=self._chunk_messages == 0)
        self._chunk_messages += 1
        stats = self.statistics
        stats.message_start_time, stats.message_end_time = _widened(
            (stats.message_start_time, stats.message_end_time), log_time, first=stats.message_count == 0)
        stats.message_count += 1
        stats.channel_message_counts[channel_id] = stats.channel_message_counts.get(channel_id, 0) + 1
        if self._chunk.count >= self.chunk_size:
            self.checkpoint()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (on disk, and indexed in the summary, from the next checkpoint)."""
        offset = self._data_end + self._pending.count
        record = _record(Metadata(name=name, metadata=dict(data)))
        self._pending.write(record)
        self._metadata_indexes += _record(MetadataIndex(offset=offset, length=len(record), name=name))
        self.statistics.metadata_count += 1

    def add_attachment(self, name: str, media_type: str, data: bytes, *, log_time: int = 0,
                       create_time: int = 0) -> None:
        """Add an attachment (a file: on disk, and indexed in the summary, from the next checkpoint)."""
        offset = self._data_end + self._pending.count
        record = _record(Attachment(create_time=create_time, log_time=log_time, name=name,
                                    media_type=media_type, data=data))
        self._pending.write(record)
        self._attachment_indexes += _record(AttachmentIndex(
            offset=offset, length=len(record), log_time=log_time, create_time=create_time,
            data_size=len(data), name=name, media_type=media_type))
        self.statistics.attachment_count += 1

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self) -> bool:
        """Put everything added so far on disk as a complete MCAP file; False if nothing was new."""
        if self._failed:
            raise RuntimeError("an earlier write of this recording failed")
        if self._finished:
            raise RuntimeError("the recording is finished")
        try:
            body = [self._pending.end()]
            if self._chunk_messages:
                body += self._close_chunk(self._data_end + len(body[0]))
            length = sum(len(b) for b in body)
            if length == 0:
                return False
            data_end = self._data_end + length
            tail = self._tail(data_end)
            end = data_end + sum(len(b) for b in tail)
            if end < self._file_size:   # cannot happen: every summary group only grows
                raise AssertionError(f"the new tail ends at {end}, before the file's end {self._file_size}: "
                                     f"the file would need truncating")
            self._file.write_at(body + tail, self._data_end)
        except BaseException:
            self._failed = True     # what was taken from memory is gone: write nothing more
            raise
        self._data_end = data_end
        self._file_size = end
        self.checkpoints += 1
        self.durable_messages = self.statistics.message_count
        return True

    flush = checkpoint           # the name mcap's Writer gives it

    def finish(self) -> None:
        """The last checkpoint; the file is then final (nothing more can be added)."""
        if not self._finished and not self._failed:
            self.checkpoint()
            self._finished = True

    def _close_chunk(self, position: int) -> list[bytes]:
        """The open chunk's record and its message index records, for ``position`` in the file."""
        raw = self._chunk.end()
        data = lz4.frame.compress(raw) if self._compression == "lz4" else raw
        chunk = _record(Chunk(compression=self._compression, data=data,
                              message_start_time=self._chunk_start_time, message_end_time=self._chunk_end_time,
                              uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw)))
        indexes = RecordBuilder()
        offsets = {}
        for channel_id, entries in self._chunk_index.items():
            offsets[channel_id] = position + len(chunk) + indexes.count
            MessageIndex(channel_id=channel_id, records=entries).write(indexes)
        index_records = indexes.end()
        chunk_index = _record(ChunkIndex(
            message_start_time=self._chunk_start_time, message_end_time=self._chunk_end_time,
            chunk_start_offset=position, chunk_length=len(chunk), message_index_offsets=offsets,
            message_index_length=len(index_records), compression=self._compression,
            compressed_size=len(data), uncompressed_size=len(raw)))
        self._chunk_indexes += chunk_index
        if self._prefix_crc is not None:
            self._prefix_crc = zlib.crc32(chunk_index, self._prefix_crc)
        self.statistics.chunk_count += 1
        self._chunk_index = {}
        self._chunk_messages = 0
        return [chunk, index_records]

    def _tail(self, data_end: int) -> list:
        """DataEnd, the summary, the summary offsets, the footer and the magic, for a data
        section ending at ``data_end``.

        The summary's groups: schemas, channels, chunk indexes, then statistics, attachment and
        metadata indexes (summary offsets point at each; readers take them in any order). The
        chunk indexes, the one group that grows all along (~100 bytes a chunk), come before the
        statistics, which change at every checkpoint. So the CRC of everything up to them is
        carried from checkpoint to checkpoint, not recomputed over the whole summary."""
        summary_start = data_end + len(_DATA_END)
        if self._prefix_crc is None:
            self._prefix_crc = zlib.crc32(self._chunk_indexes, zlib.crc32(self._channels, zlib.crc32(self._schemas)))
        crc = self._prefix_crc
        parts = [_DATA_END]
        offsets = RecordBuilder()
        position = summary_start
        for opcode, group in ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                              (Opcode.CHUNK_INDEX, self._chunk_indexes),
                              (Opcode.STATISTICS, _record(self.statistics)),
                              (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                              (Opcode.METADATA_INDEX, self._metadata_indexes)):
            if group:
                SummaryOffset(group_opcode=opcode, group_start=position, group_length=len(group)).write(offsets)
                parts.append(group)
                position += len(group)
                if opcode not in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.CHUNK_INDEX):
                    crc = zlib.crc32(group, crc)
        parts.append(offsets.end())
        crc = zlib.crc32(parts[-1], crc)
        footer = Footer(summary_start=summary_start, summary_offset_start=position, summary_crc=0)
        # the CRC covers the summary, the summary offsets and the footer up to the CRC itself
        footer.summary_crc = zlib.crc32(_record(footer)[:-4], crc)
        parts += [_record(footer), MAGIC]
        return parts


class McapFile:
    """One recording being written: its channels and the ``csr`` metadata record, on disk as a
    complete MCAP file from the start. ``channels``: the :class:`~backend.recording.channels.ChannelSpec`
    of each (default: the snapshot and the events); a schema several channels share is written
    once. Checkpoints come when :meth:`flush_if_due` finds ``flush_s`` elapsed, and when a chunk
    fills. Not thread-safe (the :class:`Recorder` serialises calls)."""

    def __init__(self, path: Path, metadata: Mapping[str, object], *, flush_s: float = 0.5,
                 chunk_size: int = CHUNK_SIZE, clock: Callable[[], float] = time.monotonic,
                 channels: Sequence[ChannelSpec] | None = None):
        self.path = Path(path)
        self.flush_s = flush_s
        self._clock = clock
        self._file = _RecordingFile(self.path)
        try:
            self._writer = CheckpointWriter(self._file, chunk_size=chunk_size)
            self._channels: dict[str, int] = {}
            schemas: dict[tuple[str, str, bytes], int] = {}
            for spec in recording_channels(foxglove=False) if channels is None else channels:
                key = (spec.schema_name, spec.schema_encoding, spec.schema_data)
                if key not in schemas:
                    schemas[key] = self._writer.register_schema(name=spec.schema_name, encoding=spec.schema_encoding,
                                                                data=spec.schema_data)
                self._channels[spec.topic] = self._writer.register_channel(
                    topic=spec.topic, message_encoding=spec.message_encoding, schema_id=schemas[key])
            self._writer.add_metadata("csr", {k: str(v) for k, v in metadata.items()})
            self._writer.checkpoint()
        except BaseException:
            self._file.close()
            raise
        self._last_checkpoint = clock()
        self.messages = 0

    @property
    def durable_messages(self) -> int:
        """Messages on disk (as of the last checkpoint): what a killed process would leave."""
        return self._writer.durable_messages

    def write(self, topic: str, log_time_ns: int, data: bytes) -> None:
        checkpoints = self._writer.checkpoints
        self._writer.add_message(self._channels[topic], log_time_ns, data, log_time_ns, sequence=self.messages)
        self.messages += 1
        if self._writer.checkpoints != checkpoints:          # the chunk filled
            self._last_checkpoint = self._clock()

    def add_metadata(self, name: str, data: Mapping[str, object]) -> None:
        """A metadata record (on disk from the next checkpoint)."""
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0) -> None:
        """An attachment, e.g. a file the recording refers to (on disk from the next checkpoint)."""
        self._writer.add_attachment(name, media_type, data, log_time=log_time_ns, create_time=log_time_ns)

    def checkpoint(self) -> None:
        """Everything written so far on disk now, as a complete MCAP file."""
        self._writer.checkpoint()
        self._last_checkpoint = self._clock()

    def flush_if_due(self, every: float | None = None) -> None:
        """A checkpoint if the last one is ``every`` (default ``flush_s``) or more ago."""
        if self._clock() - self._last_checkpoint >= (self.flush_s if every is None else every):
            self.checkpoint()

    def close(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._file.close()
