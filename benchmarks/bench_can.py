"""Benchmark of the CAN driver over the emulated bus, and the bus-load arithmetic of the real one.

Run: ``.venv/bin/python -m benchmarks.bench_can`` (about half a minute).

1. One sense/command exchange over the emulated bus (lockstep): ``read`` + ``write`` +
   ``advance(period)``, i.e. the 19 target RPDOs, one SYNC per channel, the plant stepped one
   period, every TPDO (28) sent back and decoded. Beside it the same exchange with the
   simulator alone (no bus), so the difference is what CANopen on python-can costs per cycle,
   and a whole control tick (the dual loop) over CAN.
2. The real-time mode: the control loop in its own thread at 200 Hz and 500 Hz over the
   emulated bus for a few seconds: measured loop period, overruns, sensor age.
3. The bus-load table of ``drivers/can/busload.py`` for the configured robot.
"""

from __future__ import annotations

import logging
import sys
import time

import numpy as np

from backend.control.loop import ControlLoop, LoopConfig
from benchmarks._timing import per_call, row, summary_us
from drivers.base import MotorCommand
from drivers.can import busload, make_driver
from drivers.sim import SimDriver
from model.params import RobotParams


def exchange_benchmark(repeat: int = 1500) -> None:
    drv = make_driver(None, emulate=True, lockstep=True)
    drv.connect("bench")
    drv.enable()
    period = drv.config.bus.sync_period
    frame = drv.read()
    cmd = MotorCommand(frame.motor_positions, frame.table_position)

    def exchange():
        drv.read()
        drv.write(cmd)
        drv.advance(period)

    can_samples = per_call(exchange, repeat=repeat, warmup=100)
    sim = SimDriver.from_preset("prototype", seed=0)
    sim.connect("bench")
    sim.enable()

    def direct():
        sim.read()
        sim.write(cmd)
        sim.advance(period)

    sim_samples = per_call(direct, repeat=repeat, warmup=100)
    stats = drv.bus_statistics()
    frames = sum(s["tx"] + s["rx"] for s in stats.values())
    print(f"exchange at {1 / period:g} Hz over {len(stats)} emulated channels (lockstep), {repeat} cycles:")
    print(row("read + write + advance over CAN", can_samples))
    print(row("read + write + advance, simulator alone", sim_samples))
    med_can, p99_can = summary_us(can_samples)
    med_sim, _ = summary_us(sim_samples)
    print(f"  -> the bus costs {med_can - med_sim:.0f} us per cycle (median); {frames / 1e3:.0f}k frames so far; "
          f"{'fits' if p99_can < period * 1e6 else 'does NOT fit'} in one {period * 1e3:g} ms period at p99")
    loop = ControlLoop(drv, RobotParams(), LoopConfig(mode="dual", rate_hz=1 / period))
    loop.activate()

    def tick():
        loop.tick()
        drv.advance(period)

    print(row("control tick (dual loop) + exchange over CAN", per_call(tick, repeat=500, warmup=20)))
    loop.stop()
    drv.close()
    sim.close()


def realtime_benchmark(rate_hz: float, seconds: float = 3.0) -> None:
    drv = make_driver(None, emulate=True, lockstep=False, rate_hz=rate_hz)
    try:
        drv.connect("bench")
        loop = ControlLoop(drv, RobotParams(), LoopConfig(mode="dual", rate_hz=rate_hz))
        loop.start()
    except Exception as exc:  # noqa: BLE001 - an overloaded machine: say so and go on
        print(f"  {rate_hz:6.0f} Hz: could not start ({type(exc).__name__}: {str(exc)[:120]})")
        drv.close()
        return
    ages = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(0.05)
        ages.append(float(np.max(drv.read().motor_positions_age)))
    snap = loop.snapshot
    loop.stop()
    st = snap.stats
    trips = sorted({t.code for t in snap.trips})
    print(f"  {rate_hz:6.0f} Hz: loop period p50 {st.period_p50 * 1e3:5.2f} ms, p99 {st.period_p99 * 1e3:5.2f} ms, "
          f"overruns {st.overruns}/{st.ticks}, compute p50 {st.compute_p50 * 1e3:.2f} ms; sensor age p50 "
          f"{np.median(ages) * 1e3:.1f} ms, max {np.max(ages) * 1e3:.1f} ms; state {snap.state.value}"
          + (f" ({', '.join(trips)})" if trips else ""))
    drv.close()


def main() -> None:
    logging.disable(logging.WARNING)         # the real-time runs may report late frames; we print them
    sys.setswitchinterval(0.0005)            # as `csr serve` does
    exchange_benchmark()
    print()
    print("real time over the emulated bus (the loop thread, the SYNC thread and every device in one "
          "Python process):")
    for rate in (200.0, 500.0):
        realtime_benchmark(rate)
    print()
    print(busload.report(busload.load_config()))


if __name__ == "__main__":
    main()
