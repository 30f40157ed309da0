"""Benchmark of the control loop: one dual-loop tick, and the real-time loop's jitter.

Run: ``.venv/bin/python -m benchmarks.bench_control``.

1. One full dual-loop tick (sense -> estimate -> reference -> inverse dynamics -> control ->
   supervise -> actuate -> publish) on the simulated robot in lockstep; the plant's own
   physics step (``advance``) is outside the timed region. Median and p99 over 5,000 ticks
   of a moving reference.
2. The loop in its own thread at 500 Hz against the real-time simulated robot for 10 s:
   the measured period (p50, p99, max) and the jitter |period - 2 ms| (p99).
"""

from __future__ import annotations

import time

import numpy as np

from backend.control.loop import ControlLoop, LoopConfig
from benchmarks._timing import summary_us
from drivers.sim.driver import SimDriver
from model.params import RobotParams


def tick_cost(ticks: int = 5000) -> np.ndarray:
    driver = SimDriver.from_preset("prototype", seed=0)
    driver.connect(owner="bench")
    loop = ControlLoop(driver, RobotParams(), LoopConfig(mode="dual"))
    loop.activate()
    loop.run_for(1.5)
    goal = np.zeros((6, 2))
    goal[2:, 0] = np.radians(15)
    loop.set_joint_target(goal)
    out = np.empty(ticks)
    clock = time.perf_counter
    for k in range(ticks):
        t0 = clock()
        loop.tick()
        out[k] = clock() - t0
        driver.advance(loop.period)
    loop.stop()
    driver.close()
    return out


def realtime_jitter(seconds: float = 10.0) -> dict:
    driver = SimDriver.from_preset("prototype", seed=0, realtime=True)
    driver.connect(owner="bench")
    loop = ControlLoop(driver, RobotParams(), LoopConfig(mode="dual", stats_window=int(seconds * 500)))
    loop.start()
    time.sleep(seconds)
    stats = loop._compute_stats()
    loop.stop()
    driver.close()
    return stats.__dict__


def main() -> None:
    med, p99 = summary_us(tick_cost())
    print("control benchmark (dual loop, prototype simulator)")
    print(f"one dual-loop tick, sense to command     median {med:8.1f} us   p99 {p99:8.1f} us   "
          f"targets <= 250 us / <= 1000 us: {'met' if med <= 250 and p99 <= 1000 else 'NOT met'}")
    s = realtime_jitter()
    print(f"real-time loop at 500 Hz for 10 s:       period p50 {s['period_p50'] * 1e3:.3f} ms, "
          f"p99 {s['period_p99'] * 1e3:.3f} ms, max {s['period_max'] * 1e3:.3f} ms; "
          f"jitter p99 {s['jitter_p99'] * 1e6:.0f} us; tick compute p50 {s['compute_p50'] * 1e6:.0f} us, "
          f"p99 {s['compute_p99'] * 1e6:.0f} us; overruns {s['overruns']} of {s['ticks']} ticks")


if __name__ == "__main__":
    main()
