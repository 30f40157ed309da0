"""Speed of the simulated robot: simulated time per wall time, and the cost of read + write.

    .venv/bin/python -m benchmarks.bench_sim [--preset prototype] [--repeats 7]

Prints, at the default physics step of the preset (1 ms):

- the ratio of simulated to wall time of batch ``advance`` (target >= 20x real time), median
  and spread over repeats;
- the same ratio for a control loop in lockstep (read + write + advance(period)) at 1 ms and
  5 ms periods;
- the median and 99th percentile of one ``read()`` + ``write()`` cycle, in microseconds.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from drivers.base import MotorCommand
from drivers.sim import SimDriver
from drivers.sim.calibrate import open_loop_command


def _moving_driver(preset: str) -> SimDriver:
    drv = SimDriver.from_preset(preset, seed=0)
    drv.connect("bench")
    drv.enable()
    params = drv.config.robot
    target = np.radians([[0, 0], [0, 0], [10, -10], [10, 10], [-10, 10], [-10, -10]])
    drv.write(MotorCommand(open_loop_command(target, params), 0.3))   # keep the arm and table moving
    return drv


def batch_ratio(drv: SimDriver, duration: float, repeats: int) -> list[float]:
    drv.advance(0.05)                                        # warm (compile) outside the timing
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        drv.advance(duration)
        out.append(duration / (time.perf_counter() - t0))
    return out


def lockstep_ratio(drv: SimDriver, period: float, duration: float, repeats: int) -> list[float]:
    cmd = MotorCommand(drv.read().motor_positions, 0.3)
    out = []
    n = int(round(duration / period))
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            drv.read()
            drv.write(cmd)
            drv.advance(period)
        out.append(duration / (time.perf_counter() - t0))
    return out


def read_write_cost(drv: SimDriver, n: int) -> np.ndarray:
    cmd = MotorCommand(drv.read().motor_positions, 0.3)
    times = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter()
        drv.read()
        drv.write(cmd)
        times[k] = time.perf_counter() - t0
        if k % 50 == 0:
            drv.advance(0.001)
    return times


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="prototype")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--duration", type=float, default=2.0, help="simulated s per repeat")
    args = parser.parse_args(argv)
    drv = _moving_driver(args.preset)
    try:
        dt = drv.dt
        ratios = batch_ratio(drv, args.duration, args.repeats)
        print(f"preset {args.preset}, physics step {dt * 1e3:g} ms, {args.repeats} repeats of {args.duration:g} s")
        print(f"batch advance:            sim/wall = {statistics.median(ratios):6.1f}x real time "
              f"(min {min(ratios):.1f}, max {max(ratios):.1f}); {1e6 / statistics.median(ratios) * dt:.1f} us/step")
        for period in (0.001, 0.005):
            r = lockstep_ratio(drv, period, min(args.duration, 1.0), max(3, args.repeats // 2))
            print(f"lockstep loop, {period * 1e3:g} ms:    sim/wall = {statistics.median(r):6.1f}x real time")
        cost = read_write_cost(drv, 5000) * 1e6
        print(f"read() + write():         median {np.median(cost):.1f} us, p99 {np.percentile(cost, 99):.1f} us")
    finally:
        drv.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
