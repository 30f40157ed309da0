"""The loop's snapshots in shared memory: a seqlock ring one writer fills and any reader follows.

The loop process writes one record per tick (:meth:`SnapshotRing.write`); the server's readers
(telemetry, recorder, 3D scene, REST) read it without locks and without blocking the writer:

- **Layout.** :class:`drivers.shm.SharedRecords` (a seqlock ring: whole records or none)
  of fixed-size records. A record holds every number of a
  :class:`~backend.control.snapshot.Snapshot` in fixed fields, the simulator's truth pose when
  there is one, and its trips, faults and tension problems as a short JSON text.
- **Cursors.** Each reader keeps its own cursor (the last record it read): :meth:`read_since`
  returns every record after it, in order, and how many were overwritten before it got to
  them. With 8 s of records, a reader has to stall for seconds to lose any.

A small *control block* beside the ring carries what the server tells the loop without a
message: the server's heartbeat (monotonic time, s) and the e-stop request counter.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields

import numpy as np

from backend.control.snapshot import LoopState, LoopStats, Snapshot, frozen
from drivers.shm import SharedRecords

EXTRA_BYTES = 1536                  # JSON of trips, faults and tension problems per record
STATES = list(LoopState)
MODES = ["open", "single", "dual"]
STAT_FIELDS = tuple(f.name for f in fields(LoopStats))
COUNTS = frozenset(f.name for f in fields(LoopStats) if f.type == "int")      # the integer ones

PAYLOAD = np.dtype([
    ("tick", "<i8"), ("time", "<f8"), ("wall_time", "<f8"), ("reference_time", "<f8"),
    ("table_desired", "<f8"), ("table_measured", "<f8"), ("reference_id", "<i8"),
    ("state", "u1"), ("mode", "u1"), ("reference_done", "u1"), ("tensioning", "u1"), ("has_truth", "u1"),
    ("desired_angles", "<f8", (6, 2)), ("measured_angles", "<f8", (6, 2)),
    ("desired_tensions", "<f8", 18), ("measured_tensions", "<f8", 18),
    ("theory_lengths", "<f8", 18), ("measured_distances", "<f8", 18),
    ("motor_command", "<f8", 18), ("motor_positions", "<f8", 18),
    ("stats", "<f8", len(STAT_FIELDS)),
    ("truth_angles", "<f8", (6, 2)), ("truth_table", "<f8"),
    ("extra_len", "<u4"), ("extra", "u1", EXTRA_BYTES),
])
CONTROL_WORDS = ("server_heartbeat", "estop_requests", "loop_pid")
#: Snapshot fields a record holds as they are: numbers, flags, and (read back frozen) arrays
NUMBERS = ("tick", "time", "reference_time", "table_desired", "table_measured", "reference_id")
FLAGS = ("reference_done", "tensioning")
ARRAYS = ("desired_angles", "measured_angles", "desired_tensions", "measured_tensions", "theory_lengths",
          "measured_distances", "motor_command", "motor_positions")
COPIED = NUMBERS + FLAGS + ARRAYS


@dataclass(frozen=True)
class RingTrip:
    """A trip or a fault as it crossed the ring: what operators and programs read of it."""

    code: str
    message: str
    time: float | None = None


@dataclass(frozen=True)
class Truth:
    """The simulator's true pose at a tick (the 3D scene's truth layer)."""

    angles: np.ndarray          # (6, 2) rad
    table_position: float       # m


TICK = np.dtype([("tick", "<i8"), ("wall_time", "<f8"), ("compute", "<f8")])     # wall_time: the tick's start
TICK_SLOTS = 1 << 16                 # a minute of tick times at 1 kHz


class SnapshotRing:
    """See the module docstring. ``SnapshotRing.create(slots)`` in the server, then
    ``SnapshotRing.attach(name)`` in the loop process; :meth:`close` in both, :meth:`unlink` once.

    Beside the snapshots, a longer ring of every tick's (number, wall time, compute time): the
    loop's timing over the last minute."""

    def __init__(self, records: SharedRecords, ticks: SharedRecords):
        self.records = records
        self.ticks = ticks
        self.size = records.size
        self._record = np.zeros((), PAYLOAD)             # the writer's scratch records
        self._tick = np.zeros((), TICK)
        self._extra_key: tuple | None = None
        self._extra: bytes = b"[[],[],[]]"

    @property
    def name(self) -> str:
        """What :meth:`attach` takes."""
        return f"{self.records.name},{self.ticks.name}"

    @classmethod
    def create(cls, slots: int = 4096) -> "SnapshotRing":
        return cls(SharedRecords.create(PAYLOAD, slots, CONTROL_WORDS), SharedRecords.create(TICK, TICK_SLOTS))

    @classmethod
    def attach(cls, name: str) -> "SnapshotRing":
        records, ticks = name.split(",")
        return cls(SharedRecords.attach(records, PAYLOAD, CONTROL_WORDS), SharedRecords.attach(ticks, TICK))

    def close(self) -> None:
        self._record = self._tick = None
        self.records.close()
        self.ticks.close()

    def unlink(self) -> None:
        self.records.unlink()
        self.ticks.unlink()

    # ------------------------------------------------------------------ control block
    @property
    def head(self) -> int:
        """Records written so far (the newest is record ``head``)."""
        return self.records.head

    def beat(self, now: float | None = None) -> None:
        """The server's heartbeat (monotonic s)."""
        self.records.set("server_heartbeat", time.monotonic() if now is None else now)

    @property
    def server_heartbeat(self) -> float:
        return self.records.get("server_heartbeat")

    def request_estop(self) -> None:
        """Ask the loop for an e-stop: it looks at every tick, whatever its command channel does."""
        self.records.set("estop_requests", self.records.get("estop_requests") + 1)

    @property
    def estop_requests(self) -> int:
        return int(self.records.get("estop_requests"))

    # ------------------------------------------------------------------ writer (the loop process)
    def write(self, snap: Snapshot, wall_time: float, truth: Truth | None = None, compute: float = 0.0,
              started: float | None = None) -> int:
        """Append ``snap`` as the next record, published at ``wall_time`` (s since the epoch),
        and its tick's start (``started``, default ``wall_time``) and compute time (s); returns
        its number."""
        t = self._tick
        t["tick"], t["wall_time"], t["compute"] = snap.tick, wall_time if started is None else started, compute
        self.ticks.write(t)
        r = self._record
        for name in COPIED:
            r[name] = getattr(snap, name)
        r["wall_time"] = wall_time
        r["state"] = STATES.index(snap.state)
        r["mode"] = MODES.index(snap.mode)
        st = snap.stats
        r["stats"] = [getattr(st, name) for name in STAT_FIELDS]
        if truth is not None:
            r["has_truth"] = 1
            r["truth_angles"] = truth.angles
            r["truth_table"] = truth.table_position
        else:
            r["has_truth"] = 0
        extra = self._extra_for(snap)
        r["extra_len"] = len(extra)
        r["extra"][:len(extra)] = np.frombuffer(extra, np.uint8)
        return self.records.write(r)

    def _extra_for(self, snap: Snapshot) -> bytes:
        """The JSON of the trips, faults and tension problems (encoded again only when they change)."""
        key = (snap.trips, snap.faults, snap.tension_problems)
        if key != self._extra_key:
            def trips(items):
                return [[t.code, t.message, getattr(t, "time", None)] for t in items]
            text = json.dumps([trips(snap.trips), trips(snap.faults), [str(p) for p in snap.tension_problems]])
            data = text.encode()
            while len(data) > EXTRA_BYTES:                       # keep the newest, say what was cut
                items = json.loads(text)
                biggest = max(range(3), key=lambda k: len(json.dumps(items[k])))
                items[biggest] = items[biggest][1:] if len(items[biggest]) > 1 else \
                    [[items[biggest][0][0], str(items[biggest][0][1])[:200], None]] if biggest < 2 else ["..."]
                text = json.dumps(items)
                data = text.encode()
            self._extra_key, self._extra = key, data
        return self._extra

    # ------------------------------------------------------------------ readers (the server)
    def latest(self) -> tuple[int, np.ndarray] | None:
        """(number, payload) of the newest whole record, or None before the first one."""
        return self.records.latest()

    def read_since(self, cursor: int, limit: int | None = None) -> tuple[list[np.ndarray], int, int]:
        """Records after ``cursor`` (oldest first, at most ``limit``): (payloads, new cursor,
        records lost because the writer overwrote them before this reader got to them)."""
        return self.records.read_since(cursor, limit)

    def tick_times(self, count: int) -> np.ndarray:
        """The last ``count`` ticks' (tick, wall_time, compute) records, oldest first."""
        head = self.ticks.head
        first = max(1, head - min(count, TICK_SLOTS - 2) + 1)
        if head < first:
            return np.zeros(0, TICK)
        idx = (np.arange(first, head + 1) - 1) % TICK_SLOTS
        return self.ticks.slots["payload"][idx].copy()


def snapshot_of(payload: np.ndarray) -> tuple[Snapshot, float, Truth | None]:
    """A record's (snapshot, wall time of its publication, truth pose or None)."""
    p = payload
    trips, faults, problems = json.loads(bytes(p["extra"][:int(p["extra_len"])]).decode())
    stats = LoopStats(**{name: (int(v) if name in COUNTS else float(v))
                         for name, v in zip(STAT_FIELDS, p["stats"].tolist())})
    fields = {name: p[name].item() for name in NUMBERS}                # int or float, as stored
    fields.update({name: bool(p[name]) for name in FLAGS})
    fields.update({name: frozen(p[name]) for name in ARRAYS})
    snap = Snapshot(state=STATES[int(p["state"])], mode=MODES[int(p["mode"])], stats=stats,
                    trips=tuple(RingTrip(*t) for t in trips), faults=tuple(RingTrip(*t) for t in faults),
                    tension_problems=tuple(problems), **fields)
    truth = Truth(frozen(p["truth_angles"]), float(p["truth_table"])) if p["has_truth"] else None
    return snap, float(p["wall_time"]), truth
