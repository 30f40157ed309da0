"""The bare machine's stalls: how often, and how long, a real-time thread on each CPU is not run.

The soak (``benchmarks/soak_service.py``) counts the loop's protective stops over minutes; its
rare stale-sensor stops come from stalls of ~20 ms of the real-time processes. This probe is the
baseline beside it: one thread per CPU, pinned, at ``SCHED_FIFO`` priority (above the loop's),
waking every millisecond and doing nothing else. A wake-up later than ``--threshold`` is a stall
of that CPU that no process on it could have avoided (the hypervisor running another guest, an
interrupt storm, the kernel). Also printed: the CPUs' steal time over the run (/proc/stat), the
time a virtual machine's CPUs were runnable but the host ran something else.

    .venv/bin/python -m benchmarks.bare_stalls --seconds 600            # beside a soak, or CI

Prints every stall (wall-clock time, CPU, ms) and, at the end, per CPU: wake-ups, lateness p99,
max, stalls over 5 / 10 / 20 ms. Needs root (or CAP_SYS_NICE) for the priority; without it the
figures are those of a normal thread and say so.
"""

from __future__ import annotations

import argparse
import os
import threading
import time

import numpy as np

PERIOD = 0.001                   # s between two wake-ups


def steal_jiffies() -> list[int]:
    """Steal time (jiffies, normally 1/100 s) of each CPU from /proc/stat."""
    out = []
    with open("/proc/stat") as f:
        for line in f:
            name, *fields = line.split()
            if name.startswith("cpu") and name != "cpu":
                out.append(int(fields[7]))
    return out


def watch(cpu: int, seconds: float, priority: int, threshold: float, stalls: list, late_out: dict) -> None:
    """One CPU's probe: lateness (s) of every wake-up into ``late_out[cpu]``, stalls into ``stalls``."""
    os.sched_setaffinity(0, [cpu])
    policy = "normal"
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            policy = f"FIFO {priority}"
        except PermissionError:
            pass
    late = np.empty(int(seconds / PERIOD) + 10)
    n = 0
    end = time.monotonic() + seconds
    next_t = time.monotonic() + PERIOD
    while next_t < end and n < late.size:
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic()
        lateness = now - next_t
        late[n] = lateness
        n += 1
        if lateness > threshold:
            stalls.append((time.strftime("%H:%M:%S"), cpu, lateness))
            print(f"{time.strftime('%H:%M:%S')} CPU {cpu}: woken {lateness * 1e3:.1f} ms late", flush=True)
            next_t = now
        next_t += PERIOD
    late_out[cpu] = (policy, late[:n])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--priority", type=int, default=90, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument("--threshold-ms", type=float, default=5.0, help="lateness that counts as a stall")
    args = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    stalls: list = []
    late: dict = {}
    steal0 = steal_jiffies()
    threads = [threading.Thread(target=watch, args=(c, args.seconds, args.priority, args.threshold_ms / 1e3,
                                                     stalls, late)) for c in cpus]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    steal = [b - a for a, b in zip(steal0, steal_jiffies())]
    tick = os.sysconf("SC_CLK_TCK")
    print(f"\nbare stalls over {args.seconds:g} s (a wake-up every {PERIOD * 1e3:g} ms per CPU)")
    print(f"{'CPU':>4} {'policy':>8} {'wake-ups':>9} {'p99 ms':>7} {'max ms':>7} {'>5 ms':>6} {'>10 ms':>6} "
          f"{'>20 ms':>6} {'steal s':>8}")
    for c in cpus:
        policy, x = late[c]
        counts = [int((x > t).sum()) for t in (0.005, 0.010, 0.020)]
        print(f"{c:>4} {policy:>8} {x.size:>9} {np.quantile(x, 0.99) * 1e3:>7.2f} {x.max() * 1e3:>7.1f} "
              f"{counts[0]:>6} {counts[1]:>6} {counts[2]:>6} {steal[c] / tick if c < len(steal) else float('nan'):>8.2f}")


if __name__ == "__main__":
    main()
