"""Benchmark of replaying a recording (:mod:`backend.recording.replay`): the index and the seeks.

Run: ``.venv/bin/python -m benchmarks.bench_replay [--minutes 10] [--seeks 50] [--snapshots-only]``.

Writes a ``--minutes`` recording at 100 Hz with :class:`~backend.recording.McapFile`, as the
recorder writes one (a checkpoint every 0.5 s; the snapshot, and unless ``--snapshots-only`` the
Foxglove channels beside it: ``/tf``, ``/csr/angles``, ``/csr/tensions`` with every snapshot,
``/csr/cables`` at 25 Hz; a few events), from synthetic snapshots (every joint swinging, noisy
readings: ~0.5 MB a second of recording, a simulated job's is ~0.4 MB/s). Then prints: the file's size and chunks; the index
build, cold (no index cached; the file is in the page cache, having just been written) and
cached; one ``frames()`` call for a 2 s window at 25 Hz at ``--seeks`` random positions (median,
p99; a new position each time, the index cached), the same for 30 s at 100 Hz (the largest
request); and the index of a torn copy (cut half-way through its last chunk, dated an hour
back: not a file being written), read in order. Medians and p99s of repeated calls: the figures
move with whatever else the machine runs.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from backend.control.snapshot import LoopState, LoopStats, Snapshot, frozen
from backend.recording import EVENT_TOPIC, SNAPSHOT_TOPIC, McapFile, replay
from backend.recording.recorder import ROBOT_MODEL_METADATA
from backend.telemetry import snapshot_message
from backend.wire import Event
from model.params import RobotParams

RATE_HZ = 100.0


def synthetic_snapshot(k: int, rng: np.random.Generator) -> Snapshot:
    """Snapshot ``k`` of a 100 Hz motion: each joint swinging within +-20 deg, the table creeping,
    readings with sensor noise, tensions 10-40 N, the loop's stats as a 500 Hz loop has them."""
    t = k / RATE_HZ
    phase = np.arange(12).reshape(6, 2)
    desired = np.radians(20.0) * np.sin(2 * np.pi * 0.05 * t + phase)
    measured = desired + rng.normal(0.0, 2e-4, (6, 2))
    tensions = 25.0 + 15.0 * np.sin(2 * np.pi * 0.1 * t + np.arange(18)) + rng.normal(0.0, 0.05, 18)
    lengths = 2e-3 * np.sin(2 * np.pi * 0.05 * t + np.arange(18))
    return Snapshot(tick=5 * k, time=t, state=LoopState.RUNNING, mode="dual", desired_angles=frozen(desired),
                    measured_angles=frozen(measured), desired_tensions=frozen(tensions + rng.normal(0.0, 0.3, 18)),
                    measured_tensions=frozen(tensions), theory_lengths=frozen(lengths),
                    measured_distances=frozen(lengths + rng.normal(0.0, 1e-6, 18)),
                    motor_command=frozen(lengths * 1.02),
                    motor_positions=frozen(lengths * 1.02 + rng.normal(0.0, 1e-7, 18)),
                    table_desired=1e-4 * t, table_measured=1e-4 * t + rng.normal(0.0, 1e-6),
                    reference_done=False, reference_id=1, reference_time=t,
                    stats=LoopStats(0.002, 0.002, 0.00205, 0.0023, 4e-5, 3e-4, 6e-4, 0, 5 * k))


def write_recording(path: Path, minutes: float, foxglove: bool) -> int:
    """The recording; returns its snapshot count."""
    from backend.recording.channels import (ANGLES_TOPIC, CABLES_TOPIC, ROBOT_DESCRIPTION_TOPIC, TENSIONS_TOPIC,
                                            TF_TOPIC, recording_channels)

    params = RobotParams()
    fox = None
    if foxglove:
        from backend.recording import foxglove_messages as fox
    rng = np.random.default_rng(0)
    rec = McapFile(path, {"kind": "job", "job": "bench"}, clock=lambda: 0.0,
                   channels=recording_channels(foxglove))
    rec.add_metadata(ROBOT_MODEL_METADATA, {"model": params.describe(),
                                            "params": params.model_dump_json(exclude_none=True)})
    t0 = time.time() - minutes * 60.0
    n = int(minutes * 60.0 * RATE_HZ)

    def event(kind: str, wall: float) -> None:
        rec.write(EVENT_TOPIC, int(wall * 1e9), Event(kind=kind, message=kind, job="bench",
                                                      wall_time=wall).model_dump_json().encode())

    if fox is not None:
        rec.write(ROBOT_DESCRIPTION_TOPIC, int(t0 * 1e9), fox.robot_description(params))
    event("job.start", t0)
    for k in range(n):
        wall = t0 + k / RATE_HZ + rng.uniform(0.0, 3e-4)
        stamp = int(wall * 1e9)
        snap = synthetic_snapshot(k, rng)
        rec.write(SNAPSHOT_TOPIC, stamp, json.dumps(snapshot_message(snap, wall), separators=(",", ":")).encode())
        if fox is not None:
            rec.write(TF_TOPIC, stamp, fox.transforms(snap, params, stamp))
            rec.write(ANGLES_TOPIC, stamp, fox.angles(snap))
            rec.write(TENSIONS_TOPIC, stamp, fox.tensions(snap))
            if k % 4 == 0:
                rec.write(CABLES_TOPIC, stamp, fox.cables(snap, params, (0.5, params.max_tension), stamp))
        if k % 6000 == 3000:
            event("state", wall)
        if k % 50 == 49:
            rec.checkpoint()                    # the recorder's every 0.5 s
    event("job.end", t0 + n / RATE_HZ)
    rec.close()
    return n


def _ms(samples) -> str:
    a = np.asarray(samples) * 1e3
    return f"median {np.median(a):8.2f} ms   p99 {np.percentile(a, 99):8.2f} ms   (n={len(a)})"


def _cold_index(path: Path, times: int):
    """(the index of ``path``, the seconds each of ``times`` builds took with the cache emptied)."""
    took = []
    for _ in range(times):
        replay._cache.clear()
        t = time.perf_counter()
        idx = replay.index(path)
        took.append(time.perf_counter() - t)
    return idx, took


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="recording length (default 10)")
    parser.add_argument("--seeks", type=int, default=50, help="random 2 s windows (default 50)")
    parser.add_argument("--snapshots-only", action="store_true", help="no Foxglove channels beside the snapshot")
    parser.add_argument("--keep", metavar="FILE", help="write the recording here and keep it")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.keep) if args.keep else Path(tmp) / "bench.mcap"
        started = time.perf_counter()
        n = write_recording(path, args.minutes, foxglove=not args.snapshots_only)
        written = time.perf_counter() - started
        size = path.stat().st_size
        idx, cold = _cold_index(path, 5)
        cached = []
        for _ in range(200):
            t = time.perf_counter()
            replay.index(path)
            cached.append(time.perf_counter() - t)
        print(f"replay benchmark: {args.minutes:g} min at {RATE_HZ:g} Hz, "
              f"{'snapshots and events only' if args.snapshots_only else 'with the Foxglove channels'}; "
              f"{os.cpu_count()} CPUs")
        print(f"  file                 {size / 1e6:8.1f} MB, {len(idx.chunks)} chunks, {n} snapshots, "
              f"{sum(idx.topics.values())} messages (written in {written:.0f} s)")
        print(f"  index, cold          {_ms(cold)}")
        print(f"  index, cached        {_ms(cached)}")
        replay.frames(path, 1.0, 3.0, 25.0)               # the kinematics kernel loaded, the file opened once
        rng = np.random.default_rng(1)
        seeks, counts = [], []
        for start in rng.uniform(0.0, max(0.0, idx.duration_s - 2.0), args.seeks):
            t = time.perf_counter()
            frames = replay.frames(path, float(start), float(start) + 2.0, 25.0)
            seeks.append(time.perf_counter() - t)
            counts.append(len(frames))
        print(f"  seek, 2 s at 25 Hz   {_ms(seeks)}   {np.median(counts):.0f} frames")
        big = []
        for start in rng.uniform(0.0, max(0.0, idx.duration_s - 30.0), max(5, args.seeks // 5)):
            t = time.perf_counter()
            frames = replay.frames(path, float(start), float(start) + 30.0, 100.0)
            big.append(time.perf_counter() - t)
        print(f"  seek, 30 s at 100 Hz {_ms(big)}   {len(frames)} frames")
        torn = Path(tmp) / "torn.mcap"
        last = idx.chunks[-1]
        with open(path, "rb") as f:
            torn.write_bytes(f.read(last.offset + last.length // 2))
        old = time.time() - 3600.0              # a killed server's file, not one being written now
        os.utime(torn, (old, old))
        torn_idx, sequential = _cold_index(torn, 3)
        assert torn_idx.truncated
        t = time.perf_counter()
        replay.frames(torn, idx.duration_s / 2, idx.duration_s / 2 + 2.0, 25.0)
        torn_seek = time.perf_counter() - t
        print(f"  torn copy: index read in order {_ms(sequential)}; then a 2 s seek {torn_seek * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
