"""The bare machine's stalls: how often, and how long, a real-time thread on each CPU is not run.

The soak (``benchmarks/soak_service.py``) counts the loop's protective stops over minutes; its
rare stale-sensor stops come from stalls of ~20 ms of the real-time processes. This probe is the
baseline beside it: one process per CPU, pinned, at ``SCHED_FIFO`` priority (above the loop's),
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
import multiprocessing as mp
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


def watch(cpu: int, seconds: float, priority: int, threshold: float, out) -> None:
    """One CPU's probe, in a process of its own (threads of one process would share the
    interpreter lock, so that one CPU's stall would look like both's). Sends (policy, lateness (n,) s,
    stalls [(start, end) monotonic s]) to ``out``."""
    os.sched_setaffinity(0, [cpu])
    policy = "normal"
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            policy = f"FIFO {priority}"
        except PermissionError:
            pass
    late = np.empty(int(seconds / PERIOD) + 10)
    stalls = []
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
            stalls.append((next_t, now))
            os.write(1, f"{time.strftime('%H:%M:%S')} CPU {cpu}: woken {lateness * 1e3:.1f} ms late\n".encode())
            next_t = now
        next_t += PERIOD
    out.send((policy, late[:n], stalls))
    out.close()


def overlaps(stalls: dict) -> list[tuple[float, float, float]]:
    """Stalls of CPU 0 that overlap one of CPU 1: (CPU 0's length, CPU 1's length, end of CPU 1's minus
    end of CPU 0's), s. Both ending together is the whole machine stopped; one ending ms after the
    other is one CPU left stopped while the other runs."""
    cpus = sorted(stalls)
    if len(cpus) < 2:
        return []
    a, b = stalls[cpus[0]], stalls[cpus[1]]
    return [(e0 - s0, e1 - s1, e1 - e0) for s0, e0 in a for s1, e1 in b if s0 < e1 and s1 < e0]


def alone(mine: list, theirs: list) -> int:
    """How many of the stalls ``mine`` ([(start, end)] s) overlap none of ``theirs``."""
    return sum(not any(s0 < e1 and s1 < e0 for s1, e1 in theirs) for s0, e0 in mine)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--priority", type=int, default=90, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument("--threshold-ms", type=float, default=5.0, help="lateness that counts as a stall")
    args = ap.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    steal0 = steal_jiffies()
    probes = []
    for c in cpus:
        recv, send = mp.Pipe(duplex=False)
        proc = mp.Process(target=watch, args=(c, args.seconds, args.priority, args.threshold_ms / 1e3, send))
        proc.start()
        probes.append((c, proc, recv))
    late, stalls = {}, {}
    for c, proc, recv in probes:
        policy, x, s = recv.recv()
        late[c], stalls[c] = (policy, x), s
        proc.join()
    steal = [b - a for a, b in zip(steal0, steal_jiffies())]
    tick = os.sysconf("SC_CLK_TCK")
    print(f"\nbare stalls over {args.seconds:g} s (a wake-up every {PERIOD * 1e3:g} ms per CPU, a process per CPU)")
    print(f"{'CPU':>4} {'policy':>8} {'wake-ups':>9} {'p99 ms':>7} {'max ms':>7} {'>5 ms':>6} {'>10 ms':>6} "
          f"{'>20 ms':>6} {'steal s':>8}")
    for c in cpus:
        policy, x = late[c]
        counts = [int((x > t).sum()) for t in (0.005, 0.010, 0.020)]
        print(f"{c:>4} {policy:>8} {x.size:>9} {np.quantile(x, 0.99) * 1e3:>7.2f} {x.max() * 1e3:>7.1f} "
              f"{counts[0]:>6} {counts[1]:>6} {counts[2]:>6} {steal[c] / tick if c < len(steal) else float('nan'):>8.2f}")
    both = overlaps(stalls)
    if len(cpus) >= 2:
        a, b = stalls[cpus[0]], stalls[cpus[1]]
        print(f"stalls of both CPUs at once: {len(both)}; of one alone: CPU {cpus[0]} {alone(a, b)}, "
              f"CPU {cpus[1]} {alone(b, a)}")
        for l0, l1, d in both:
            print(f"  both: CPU {cpus[0]} {l0 * 1e3:.1f} ms, CPU {cpus[1]} {l1 * 1e3:.1f} ms, "
                  f"CPU {cpus[1]} resumed {d * 1e3:+.1f} ms after CPU {cpus[0]}")


if __name__ == "__main__":
    main()
