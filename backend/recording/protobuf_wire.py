"""Protobuf's wire format by hand, for the messages the recorder writes many times a second.

The Foxglove SDK's message classes (``foxglove.messages``) build one Python object per point,
colour and transform before encoding: for ``/csr/cables`` (18 line strips, ~170 points) that was
most of the recorder's work per sample, under the server's interpreter lock. What is constant
for a robot (frame names, ids, line widths) is encoded once here, as bytes, and a message is the
concatenation of those with the few fields that change (:mod:`backend.recording.foxglove_messages`).

The encoding is the one the SDK writes (proto3, fields in number order, a scalar equal to its
default left out, ``-0.0`` too, as the SDK's encoder does; submessages always written),
byte for byte: ``tests/backend/test_foxglove_channels.py`` compares both on random and on edge
poses. Only what those messages need is here: varints, doubles, strings, submessages.
"""

from __future__ import annotations

import struct

import numpy as np

VARINT, FIXED64, LENGTH = 0, 1, 2          # wire types
_DOUBLE = struct.Struct("<d")


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


_SMALL = [_varint(n) for n in range(1 << 14)]       # the lengths and keys of these messages: 1 or 2 bytes


def varint(n: int) -> bytes:
    """``n`` (≥ 0) as a base-128 varint."""
    return _SMALL[n] if n < 16384 else _varint(n)


def key(field: int, wire_type: int) -> bytes:
    return varint(field << 3 | wire_type)


_LENGTH_KEYS = [bytes((field << 3 | 2,)) for field in range(16)]     # the one-byte keys of fields 0-15


def submessage(field: int, payload: bytes) -> bytes:
    """A length-delimited field: a submessage (or a string's UTF-8, :func:`string`)."""
    n = len(payload)
    if field < 16 and n < 16384:                          # a message's own fields: the fast way
        return _LENGTH_KEYS[field] + _SMALL[n] + payload
    return key(field, LENGTH) + varint(n) + payload


def string(field: int, text: str) -> bytes:
    """A string field; an empty one is left out, as proto3 does."""
    return submessage(field, text.encode()) if text else b""


def double(field: int, x: float) -> bytes:
    """A double field; 0.0 (and -0.0) left out, as the SDK's encoder does."""
    return key(field, FIXED64) + _DOUBLE.pack(x) if x != 0.0 else b""


def doubles(values) -> bytes:
    """Fields 1, 2, ... of doubles (a ``Vector3``, ``Point3``, ``Quaternion`` or ``Color``'s payload)."""
    out = b""
    for field, x in enumerate(values, 1):
        if x != 0.0:
            out += bytes((field << 3 | FIXED64,)) + _DOUBLE.pack(x)
    return out


def timestamp(stamp_ns: int) -> bytes:
    """A ``google.protobuf.Timestamp``'s payload: seconds (field 1), nanoseconds (field 2)."""
    seconds, nanos = divmod(int(stamp_ns), 1_000_000_000)
    out = key(1, VARINT) + varint(seconds) if seconds else b""
    return out + (key(2, VARINT) + varint(nanos) if nanos else b"")


# A Point3 as a repeated submessage field: key, length, then key + 8 bytes for each of x, y, z:
# 29 bytes, less 9 for each coordinate that is 0 (left out). Built for all points at once.
_POINT = np.dtype([("key", "u1"), ("length", "u1"), ("kx", "u1"), ("x", "<f8"), ("ky", "u1"), ("y", "<f8"),
                   ("kz", "u1"), ("z", "<f8")])
assert _POINT.itemsize == 29


def points(field: int, xyz: np.ndarray) -> tuple[bytes, np.ndarray]:
    """The rows of ``xyz`` (n, 3) m as ``Point3`` submessages in field ``field`` (< 16), one after
    the other, and (n + 1,) the byte offset where each starts (the last: the end)."""
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    rec = np.empty(len(xyz), _POINT)
    written = xyz != 0.0                                            # (n, 3): a coordinate that is 0 is left out
    rec["key"], rec["length"] = field << 3 | LENGTH, 9 * written.sum(axis=1)
    rec["kx"], rec["ky"], rec["kz"] = 1 << 3 | FIXED64, 2 << 3 | FIXED64, 3 << 3 | FIXED64
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    raw = rec.view(np.uint8).reshape(len(xyz), 29)
    if written.all():
        data = raw.tobytes()
    else:
        keep = np.ones((len(xyz), 29), dtype=bool)
        keep[:, 2:] = np.repeat(written, 9, axis=1)
        data = raw[keep].tobytes()
    offsets = np.zeros(len(xyz) + 1, dtype=np.int64)
    np.cumsum(2 + rec["length"].astype(np.int64), out=offsets[1:])
    return data, offsets
