"""A recording's checkpoint write caught, to tear it where a SIGKILL may (mcap_file's docstring)."""

from __future__ import annotations

PAGE = 4096          # bytes: Linux may stop a buffered write at a page boundary when a fatal signal comes


def caught_checkpoint(rec) -> tuple[bytes, int]:
    """``rec.checkpoint()`` and ``rec.close()`` of a :class:`~backend.recording.McapFile`, its one
    positioned write of the checkpoint caught: (its bytes, its file offset)."""
    writes = []
    real_write_at = rec._file.write_at
    rec._file.write_at = lambda buffers, offset: (writes.append((b"".join(buffers), offset)),
                                                 real_write_at(buffers, offset))
    rec.checkpoint()
    rec.close()
    ((data, offset),) = writes
    return data, offset


def page_cuts(data: bytes, offset: int) -> range:
    """The file offsets inside that write where a kill may have stopped it."""
    return range((offset // PAGE + 1) * PAGE, offset + len(data), PAGE)
