"""Recordings after the fact: is a file whole (:func:`is_complete`), its messages in file order
(:func:`read_messages`, also from a torn file), and :func:`repair` of a torn one (the cases are
in :mod:`backend.recording.mcap_file`)."""

from __future__ import annotations

import io
import json
import os
import time
import zlib
from pathlib import Path
from typing import Iterator

from mcap.records import (Attachment, Channel, Chunk, ChunkIndex, DataEnd, Footer, McapRecord, Message, Metadata,
                          Schema)
from mcap.stream_reader import StreamReader, breakup_chunk

from backend.recording.mcap_file import _DATA_END, _FOOTER_SIZE, MAGIC, CheckpointWriter, _RecordingFile


def is_complete(path: Path, *, verify: bool = False) -> bool:
    """True when the file is a whole MCAP file, readable by seeking readers: a recording closed
    properly, or one whose server was killed between two checkpoints.

    Without ``verify`` (the recordings listing, every few seconds) only the footer and magic at
    the end are read. With ``verify`` (the check at start-up, a repair follows if it fails) the
    summary's CRC must match, the record before the summary must be DataEnd, and the last chunk
    must read back with its CRC. Those are the parts a kill inside a checkpoint's write, or a
    power loss, tears.
    """
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            footer_at = size - _FOOTER_SIZE - len(MAGIC)
            if footer_at < 2 * len(MAGIC):
                return False
            f.seek(footer_at)
            tail = f.read()
            if tail[-len(MAGIC):] != MAGIC:
                return False
            footer = next(StreamReader(io.BytesIO(tail), skip_magic=True).records)
            if not isinstance(footer, Footer):
                return False
            if footer.summary_start == 0:
                return True                                   # no summary: nothing more to check
            if not len(MAGIC) + len(_DATA_END) <= footer.summary_start <= footer_at:
                return False
            if not verify:
                return True
            f.seek(footer.summary_start)
            summary = f.read(footer_at - footer.summary_start)
            if footer.summary_crc and zlib.crc32(tail[:_FOOTER_SIZE - 4], zlib.crc32(summary)) != footer.summary_crc:
                return False
            f.seek(footer.summary_start - len(_DATA_END))
            if not isinstance(next(StreamReader(io.BytesIO(f.read(len(_DATA_END))), skip_magic=True).records), DataEnd):
                return False
            chunks = [r for r in StreamReader(io.BytesIO(summary + tail), skip_magic=True).records
                      if isinstance(r, ChunkIndex)]
            if not chunks:
                return True
            last = max(chunks, key=lambda c: c.chunk_start_offset)
            f.seek(last.chunk_start_offset)
            raw = f.read(last.chunk_length)
            chunk = next(StreamReader(io.BytesIO(raw), skip_magic=True, emit_chunks=True,
                                      record_size_limit=len(raw)).records)
            if not isinstance(chunk, Chunk) or len(raw) != last.chunk_length:
                return False
            breakup_chunk(chunk, validate_crc=True)
            return True
    except Exception:  # noqa: BLE001 - OSError, McapError, CRC, struct, lz4 errors...: not a whole file
        return False


def data_records(f, size: int, *, emit_chunks: bool = False) -> Iterator[McapRecord]:
    """The records of the data section of the open recording ``f`` (``size`` bytes) in file
    order, up to its DataEnd or to the first record that does not read (a torn end). Chunks are
    opened, their CRCs checked, unless ``emit_chunks``: then they come as ``Chunk`` records."""
    f.seek(0)
    records = StreamReader(f, skip_magic=False, validate_crcs=not emit_chunks, emit_chunks=emit_chunks,
                           record_size_limit=size).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except Exception:  # noqa: BLE001 - McapError, CRC, struct, lz4 errors...: a torn tail ends the file
            return
        if isinstance(record, (DataEnd, Footer)):
            return
        yield record


def _data_records(path: Path) -> Iterator[McapRecord]:
    """:func:`data_records` of the recording at ``path``, chunks opened."""
    with open(path, "rb") as f:
        yield from data_records(f, os.fstat(f.fileno()).st_size)


def read_messages(path: Path) -> Iterator[tuple[str, int, dict]]:
    """Every readable message of a recording as (topic, log_time ns, decoded JSON), in file order.

    Reads the data section in order, so also a file torn by a power loss (up to its last whole
    chunk). Messages of channels not in JSON are skipped.
    """
    channels: dict[int, Channel] = {}
    for record in _data_records(path):
        if isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is not None and channel.message_encoding != "json":
                continue
            try:
                data = json.loads(record.data)
            except ValueError:
                continue
            yield ("?" if channel is None else channel.topic), record.log_time, data


def repair(path: Path) -> int:
    """Rewrite a torn recording as a complete one from the records of its data section that read
    (schemas, channels, messages, metadata, attachments, as they were), plus a metadata record
    ``csr.repair``; returns its message count. The new file is fsynced before it replaces the old."""
    path = Path(path)
    tmp = path.with_suffix(".repairing")
    file = _RecordingFile(tmp)
    try:
        writer = CheckpointWriter(file)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        count = 0
        for record in _data_records(path):
            if isinstance(record, Schema):
                if record.id not in schemas:
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if record.id not in channels:
                    channels[record.id] = writer.register_channel(record.topic, record.message_encoding,
                                                                  schemas.get(record.schema_id, 0), record.metadata)
            elif isinstance(record, Message):
                if record.channel_id in channels:
                    writer.add_message(channels[record.channel_id], record.log_time, record.data,
                                       record.publish_time, record.sequence)
                    count += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, record.metadata)
            elif isinstance(record, Attachment):
                writer.add_attachment(record.name, record.media_type, record.data, log_time=record.log_time,
                                      create_time=record.create_time)
        writer.add_metadata("csr.repair", {"repaired_from": path.name, "messages": str(count),
                                           "wall_time": str(time.time())})
        writer.finish()
        file.sync()
    except BaseException:
        file.close()
        tmp.unlink(missing_ok=True)
        raise
    file.close()
    os.replace(tmp, path)
    return count
