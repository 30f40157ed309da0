"""Benchmark of the recorder: its work per recorded snapshot, and the file size per minute,
without and with the channels of Foxglove's conventions.

Run: ``.venv/bin/python -m benchmarks.bench_recording [--seconds 30]``.

The snapshots are a lockstep run of the simulated prototype robot in dual loop following a
continuous motion of every joint and the table (every 5th tick of the 500 Hz loop: 100 Hz).
Each variant records them into a job recording of its own in a temporary directory, paced as
the recorder thread reads the loop process's ring (the 4 snapshots of every 40 ms at once,
``RING_WAKE_S``), all in the same run (at each sample the variants take it in a
random order, so the machine's load is the same for each): the timed work per sample is
:class:`~backend.recording.Recorder`'s own (the messages built and written, and the checkpoint
when one is due), as in its thread.

- **before**: ``/csr/snapshot`` and ``/csr/events`` only (``Recorder(foxglove_channels=False)``);
- **after**: and ``/robot_description``, ``/tf``, ``/csr/angles``, ``/csr/tensions`` with every
  snapshot, ``/csr/cables`` at 25 Hz (the default), ``/csr/scene`` once (set at the start);
- **after, cables 10 Hz**: the same with ``cables_rate_hz=10``.

Prints the median, p99 and mean of the per-sample work (µs; the mean at 100 Hz as a share of one
core), the checkpoints, the messages per channel and the file size per minute of recording. The
figures are of this machine as it is loaded at the time: quote medians.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from backend.control.loop import ControlLoop, LoopConfig
from backend.recording import Recorder
from backend.recording.recorder import RING_WAKE_S
from benchmarks._timing import summary_us
from drivers.sim.driver import SimDriver
from model.params import RobotParams

RATE_HZ = 100.0


def snapshots(seconds: float, params: RobotParams) -> list:
    """``seconds`` of 100 Hz snapshots of a continuous motion (lockstep, simulated prototype)."""
    driver = SimDriver.from_preset("prototype", seed=0)
    driver.connect(owner="bench")
    loop = ControlLoop(driver, params, LoopConfig(mode="dual"))
    loop.activate()
    loop.run_for(1.5)                                          # tensioned
    t = np.arange(0.0, seconds + 1.0, 0.01)
    phase = np.arange(12).reshape(6, 2) * 0.7
    amplitude = 0.5 * params.joint_limit_array()[..., 1] * np.minimum(1.0, t / 2.0)[:, None, None]
    angles = amplitude * np.sin(2 * np.pi * 0.25 * t[:, None, None] + phase)
    table = 0.05 + 0.04 * np.sin(2 * np.pi * 0.1 * t)
    loop.run_trajectory(t, angles, table)
    every = int(round(loop.config.rate_hz / RATE_HZ))
    out = []
    loop.run_for(seconds, on_tick=lambda s: out.append(s) if s.tick % every == 0 else None)
    loop.stop()
    driver.close()
    return out


VARIANTS = (("before", False, 25.0), ("after", True, 25.0), ("after, cables 10 Hz", True, 10.0))


def record(snaps: list, params: RobotParams, directory: Path) -> dict:
    """Record ``snaps`` with every variant, paced as the recorder thread is: at each sample the variants' recorders
    take it in a random order (the same machine load for all, no variant always warming the caches
    for the next). Per variant: the per-sample work (s), checkpoints, counts, file size."""
    window = (0.5, params.max_tension)
    recorders, names = [], []
    for label, foxglove, cables_hz in VARIANTS:
        rec = Recorder(None, directory / label.replace(" ", "_").replace(",", ""), rate_hz=RATE_HZ,
                       record_motion=False, robot_params=params, foxglove_channels=foxglove,
                       tension_window=lambda: window, cables_rate_hz=cables_hz)
        names.append(rec.begin("bench", {"kind": "bench"}))
        rec.set_scene(np.column_stack([np.linspace(0.6, 0.8, 200), np.zeros(200), np.zeros(200)]),
                      [((0.75, 0.05, 0.0), 0.02)])
        recorders.append(rec)
    work = np.empty((len(VARIANTS), len(snaps)))
    order = np.random.default_rng(0)
    clock = time.perf_counter
    start = time.monotonic()
    wall0 = time.time()
    batch = max(1, int(round(RING_WAKE_S * RATE_HZ)))     # the recorder thread's snapshots per wake-up
    for k, snap in enumerate(snaps):
        if k % batch == 0:
            delay = start + k / RATE_HZ - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        for v in order.permutation(len(VARIANTS)):
            rec = recorders[v]
            t0 = clock()
            rec._record(snap, wall0 + k / RATE_HZ)          # what the recorder thread does per sample
            with rec._lock:
                rec._file.flush_if_due(rec.flush_s)
            work[v, k] = clock() - t0
    out = {}
    for v, ((label, _, _), rec, name) in enumerate(zip(VARIANTS, recorders, names)):
        checkpoints = rec._file._writer.checkpoints
        rec.end("bench", "done")
        path = rec.directory / name
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        counts = Counter({summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()})
        out[label] = {"work": work[v, 50:], "checkpoints": checkpoints, "counts": counts, "size": path.stat().st_size,
                      "seconds": len(snaps) / RATE_HZ, "chunks": summary.statistics.chunk_count}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="recorded seconds per variant")
    args = parser.parse_args()
    params = RobotParams()
    print(f"recording benchmark: {args.seconds:g} s at {RATE_HZ:g} Hz per variant (simulated prototype, dual loop)")
    snaps = snapshots(args.seconds, params)
    with tempfile.TemporaryDirectory() as tmp:
        results = record(snaps, params, Path(tmp))
    for label, r in results.items():
        med, p99 = summary_us(r["work"])
        per_minute = r["size"] / r["seconds"] * 60.0 / 1e6
        mean = float(np.mean(r["work"])) * 1e6
        print(f"{label}:\n        per sample median {med:7.1f} us  p99 {p99:8.1f} us  mean {mean:7.1f} us "
              f"({mean * RATE_HZ / 1e4:.1f} % of a core)   file {per_minute:6.2f} MB/min "
              f"({r['size'] / 1e6:.2f} MB in {r['seconds']:g} s; {r['checkpoints']} checkpoints, "
              f"{r['chunks']} chunks)")
        print("        messages: " + ", ".join(f"{t} {n}" for t, n in sorted(r["counts"].items())))
    before = summary_us(results["before"]["work"])[0]
    for label in ("after", "after, cables 10 Hz"):
        ratio = results[label]["size"] / results["before"]["size"]
        work = summary_us(results[label]["work"])[0] / before
        print(f"{label} / before: work x{work:.2f} (median), file x{ratio:.2f}")


if __name__ == "__main__":
    main()
