"""Records in shared memory that one process writes and others read without locks (a seqlock ring).

:class:`SharedRecords` is a header and ``slots`` fixed-size records of a numpy structured
``payload`` dtype. Record ``n`` (1-based, ``head`` counts them) lives in slot ``(n - 1) % slots``.
With a few slots it is a "latest value" cell (a sensor frame, a motor command); with thousands,
a ring that readers follow with cursors of their own (the control loop's snapshots).

Seqlock: the writer stores ``seq_begin = n``, the payload, ``seq_end = n``, then ``head = n``. A
reader of record ``n`` loads ``seq_end``, copies the payload, loads ``seq_begin``: both ``n``
means the copy is whole; anything else means the writer has moved on to a newer record in that
slot (the reader was lapped). Readers never block the writer and the writer never waits. A
"latest value" cell needs two slots at least: then the newest record is never the one being
written, even while the writer is preempted half-way. The
argument relies on stores and on loads each staying in program order, which x86-64 guarantees
(total store order); on a weakly ordered CPU the copy would need fences.

The header has room for a few named 8-byte words (``words``) that either side may set: a
heartbeat, a request counter, a process id.
"""

from __future__ import annotations

import threading
from multiprocessing import resource_tracker, shared_memory

import numpy as np

MAGIC = 0x43535232                  # "CSR2"
_ATTACH_LOCK = threading.Lock()


def _header_dtype(words: tuple[str, ...]) -> np.dtype:
    return np.dtype([("magic", "<u4"), ("slots", "<u4"), ("head", "<u8"), ("itemsize", "<u8")]
                    + [(w, "<f8") for w in words])


class SharedRecords:
    """See the module docstring. ``SharedRecords.create(payload, slots, words)`` in the process
    that owns the memory (it :meth:`unlink` s it at the end), ``SharedRecords.attach(name, payload,
    words)`` elsewhere; :meth:`close` everywhere."""

    def __init__(self, shm: shared_memory.SharedMemory, payload: np.dtype, words: tuple[str, ...], owner: bool):
        self.shm = shm
        self.owner = owner
        self.payload = np.dtype(payload)
        header = _header_dtype(words)
        self.header = np.ndarray((), header, buffer=shm.buf, offset=0)
        if int(self.header["magic"]) != MAGIC or int(self.header["itemsize"]) != self.payload.itemsize:
            raise ValueError(f"shared memory {shm.name!r} does not hold records of this layout")
        self.size = int(self.header["slots"])
        slot = np.dtype([("seq_begin", "<u8"), ("payload", self.payload), ("seq_end", "<u8")])
        self.slots = np.ndarray((self.size,), slot, buffer=shm.buf, offset=header.itemsize)
        # the same memory as bytes: copying a record is one memcpy (numpy copies a structured
        # record field by field, ~20 us for a 5 kB one)
        raw = np.ndarray((self.size, slot.itemsize), np.uint8, buffer=shm.buf, offset=header.itemsize)
        self._payload_bytes = raw[:, 8:8 + self.payload.itemsize]
        self._seq_begin = self.slots["seq_begin"]
        self._seq_end = self.slots["seq_end"]

    @property
    def name(self) -> str:
        return self.shm.name

    @classmethod
    def create(cls, payload: np.dtype, slots: int = 1, words: tuple[str, ...] = ()) -> "SharedRecords":
        payload = np.dtype(payload)
        header = _header_dtype(words)
        slot_size = payload.itemsize + 16
        shm = shared_memory.SharedMemory(create=True, size=header.itemsize + slots * slot_size)
        h = np.ndarray((), header, buffer=shm.buf, offset=0)
        h[...] = 0
        h["slots"], h["itemsize"], h["magic"] = slots, payload.itemsize, MAGIC
        del h
        return cls(shm, payload, words, owner=True)

    @classmethod
    def attach(cls, name: str, payload: np.dtype, words: tuple[str, ...] = ()) -> "SharedRecords":
        # The creator unlinks it (or, if the creator is killed, the resource tracker it shares
        # with its children does). An attaching process must not register it: Python 3.11
        # registers every attachment, and a process with a tracker of its own would unlink the
        # memory when it exits, under the creator's feet.
        with _ATTACH_LOCK:
            register = resource_tracker.register
            resource_tracker.register = lambda name, rtype: None
            try:
                shm = shared_memory.SharedMemory(name=name)
            finally:
                resource_tracker.register = register
        try:
            return cls(shm, payload, words, owner=False)
        except ValueError:
            shm.close()
            raise

    def close(self) -> None:
        # the views must go before the buffer can close
        self.header = self.slots = self._payload_bytes = self._seq_begin = self._seq_end = None
        try:
            self.shm.close()
        except BufferError:
            pass

    def unlink(self) -> None:
        try:
            self.shm.unlink()
        except FileNotFoundError:
            pass

    # ------------------------------------------------------------------ words
    def get(self, word: str) -> float:
        return float(self.header[word])

    def set(self, word: str, value: float) -> None:
        self.header[word] = value

    # ------------------------------------------------------------------ records
    @property
    def head(self) -> int:
        """Records written so far; the newest is record ``head``."""
        return int(self.header["head"])

    def write(self, record: np.ndarray) -> int:
        """Append ``record`` (a 0-d array of the payload dtype); returns its number."""
        n = int(self.header["head"]) + 1
        k = (n - 1) % self.size
        self._seq_begin[k] = n
        self._payload_bytes[k] = np.asarray(record, dtype=self.payload).reshape(1).view(np.uint8)
        self._seq_end[k] = n
        self.header["head"] = n
        return n

    def copy(self, n: int) -> np.ndarray | None:
        """Record ``n``'s payload, or None if it has been (or is being) overwritten."""
        if n < 1:
            return None
        k = (n - 1) % self.size
        if int(self._seq_end[k]) != n:
            return None
        payload = np.frombuffer(self._payload_bytes[k].tobytes(), self.payload)[0]   # one memcpy
        if int(self._seq_begin[k]) != n:
            return None
        return payload

    def latest(self) -> tuple[int, np.ndarray] | None:
        """(number, payload) of the newest whole record; None before the first one.

        Record ``head`` is never the one being written (the writer fills ``head + 1``), so with
        two slots or more a reader always finds a whole record, even while the writer is
        preempted in the middle of one; a record lapped during the copy is retried one older."""
        n = self.head
        for back in range(max(self.size - 1, 1)):
            if n - back < 1:
                return None
            payload = self.copy(n - back)
            if payload is not None:
                return n - back, payload
            n = max(n, self.head)
        return None

    def read_since(self, cursor: int, limit: int | None = None) -> tuple[list[np.ndarray], int, int]:
        """Records after ``cursor``, oldest first (at most ``limit``): (payloads, new cursor, records
        lost because the writer overwrote them before this reader got to them)."""
        head = self.head
        first, lost = cursor + 1, 0
        if head - cursor > self.size - 1:          # lapped: the oldest slot may be being rewritten
            first = head - self.size + 2
            lost = first - cursor - 1
        last = head if limit is None else min(head, first + limit - 1)
        out = []
        for n in range(first, last + 1):
            payload = self.copy(n)
            if payload is None:
                lost += 1
            else:
                out.append(payload)
        return out, max(last, cursor), lost

    def column(self, field: str, first: int, last: int) -> np.ndarray:
        """One field of records ``first..last`` as a copy, unchecked (a slot being rewritten may
        show its new value): for statistics over many records, not for data that must be whole."""
        first = max(first, last - self.size + 2, 1)
        if last < first:
            return np.zeros(0, self.payload[field])
        idx = (np.arange(first, last + 1) - 1) % self.size
        return self.slots["payload"][field][idx].copy()
