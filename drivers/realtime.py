"""Real-time settings of the processes that drive the robot (the loop process, the simulated and
emulated devices): scheduling priority, CPU affinity, locked memory, a limit on how long an idle
CPU takes to wake, the garbage collector (the loop's and the devices'), and a death signal from
the parent. Each is tried; what the OS refuses is reported (:class:`RealtimeReport`), never
fatal: the loop then runs at normal priority and says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import signal
import sys
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
PR_SET_PDEATHSIG = 1
CPU_LATENCY_QOS = "/dev/cpu_dma_latency"   # Linux PM QoS: the longest wake-up an idle CPU may take
CPUIDLE_DRIVER = "/sys/devices/system/cpu/cpuidle/current_driver"   # what PM QoS acts through
PARENT_DEATH_SIGNAL = signal.SIGUSR1     # what the kernel sends a child when its parent dies


@dataclass
class RealtimeReport:
    """What the loop process got: ``policy`` ('fifo', 'rr' or 'other'), ``priority``, ``cpus``,
    ``memory_locked``, ``gc`` ('frozen, automatic collection off' ...), and ``refused``: one
    plain sentence per setting the OS refused."""

    policy: str = "other"
    priority: int = 0
    cpus: list[int] = field(default_factory=list)
    memory_locked: bool = False
    cpu_wake_latency_us: int | None = None    # the PM QoS limit held while the process runs (None: none)
    idle_pollers: list[int] = field(default_factory=list)   # CPUs kept from halting by an idle poller
    gc: str = "automatic"
    parent_death_signal: bool = False
    kernel_model: str = ""           # the kernel's preemption model (kernel_preemption's first value)
    kernel: str = ""                 # and what it means here, in a sentence
    refused: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    def summary(self) -> str:
        head = (f"{self.policy.upper()} priority {self.priority}" if self.policy != "other"
                else "normal priority") + (f" on CPU {','.join(map(str, self.cpus))}" if self.cpus else "")
        return head + ("" if not self.refused else " (" + "; ".join(self.refused) + ")")


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def apply(priority: int | None, policy: str = "fifo", cpus: list[int] | None = None,
          lock_memory: bool = True) -> RealtimeReport:
    """Real-time settings for this process (all its threads started afterwards inherit them).

    priority     1-99 for SCHED_FIFO / SCHED_RR; None or 0: leave the normal scheduler
    cpus         CPUs to pin the process to; None: all
    lock_memory  mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT): what the process has touched
                 stays in memory (no page faults to swap in the loop). On fault, not at once:
                 locking every mapping whole (thread stacks, allocator arenas) would make the
                 process ~700 MB resident, and its death (the kernel tearing that down) slow to see
    """
    report = RealtimeReport()
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            report.cpus = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError) as exc:
            report.refused.append(f"CPU affinity {cpus} refused ({exc})")
    if priority:
        sched = os.SCHED_FIFO if policy == "fifo" else os.SCHED_RR
        try:
            os.sched_setscheduler(0, sched, os.sched_param(priority))
            report.policy, report.priority = policy, priority
        except (PermissionError, OSError) as exc:
            report.refused.append(f"{policy.upper()} priority {priority} refused ({exc.strerror or exc}: "
                                  f"run as root or grant CAP_SYS_NICE); the loop runs at normal priority")
    if lock_memory:
        try:
            if _libc().mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))
            report.memory_locked = True
        except OSError as exc:
            report.refused.append(f"locking memory refused ({exc.strerror or exc}: raise RLIMIT_MEMLOCK)")
    return report


def limit_cpu_wake_latency(report: RealtimeReport, microseconds: int | None,
                           device: str = CPU_LATENCY_QOS) -> int | None:
    """Ask the kernel (PM QoS) to keep every CPU's wake-up from idle under ``microseconds`` for as
    long as this process lives; 0: idle CPUs poll rather than halt. Waking a halted CPU costs
    ~0.1 ms on a virtual machine, and more from a deep C-state on bare metal: a loop that sleeps
    between its ticks pays it at every tick. The request holds while the returned file descriptor
    is open and ends with the process however it ends; None when not asked for, or refused (said
    in ``report.refused``). It costs power, not CPU time: a CPU polls only when nothing else runs."""
    if microseconds is None:
        return None
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as exc:
        report.refused.append(f"CPU wake-up latency limit refused ({exc.strerror or exc} on {device}: run as "
                              f"root); idle CPUs may halt between ticks, and waking them makes ticks late")
        return None
    os.write(fd, int(microseconds).to_bytes(4, sys.byteorder, signed=True))
    report.cpu_wake_latency_us = int(microseconds)
    return fd


IDLE_POLLER = r"""
import ctypes, os, signal, sys
cpu, parent = int(sys.argv[1]), int(sys.argv[2])
ctypes.CDLL(None).prctl(1, int(signal.SIGKILL), 0, 0, 0)     # PR_SET_PDEATHSIG: die with the parent
if os.getppid() != parent:
    sys.exit(0)
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
while True:
    pass
"""


class IdlePollers:
    """One process per CPU at ``SCHED_IDLE`` that runs only when nothing else does, so that the CPU
    never halts: what PM QoS's limit of 0 µs does through a cpuidle driver, for a kernel without
    one (a virtual machine's, often; :func:`cpuidle_driver` says ``none``), whose idle CPUs always
    halt and take ~0.1 ms to wake. Any other process preempts a poller at once and takes all the
    CPU it wants (the idle class has a weight of 3 against a normal process's 1024); the pollers
    die with this process (``PR_SET_PDEATHSIG``) or at :meth:`stop`.

    Off by default (``Settings.idle_pollers``): a virtual machine's host sees CPUs kept busy as
    load and takes them away more often. Measured on a 2-core Firecracker guest (``bare_stalls``,
    90 s, two A/B pairs): p99 lateness 0.03 against 0.06 ms, but stalls of both CPUs at once over
    5 ms 11 and 1 against 0 and 0 (up to 25 ms), steal time 0.22 / 0.10 against 0.07 / 0.05 s."""

    def __init__(self, cpus):
        import subprocess

        self.cpus = sorted(int(c) for c in cpus)
        self._procs = [subprocess.Popen([sys.executable, "-I", "-S", "-c", IDLE_POLLER, str(cpu), str(os.getpid())],
                                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, close_fds=True)
                       for cpu in self.cpus]

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def stop(self) -> None:
        for p in self._procs:
            p.kill()
        for p in self._procs:
            p.wait()
        self._procs = []


def cpuidle_driver(read=None) -> str | None:
    """The kernel's cpuidle driver (``intel_idle``, ``acpi_idle``, ``haltpoll``, ...; ``none``: the
    kernel has none, and its idle CPUs always halt), or None when that cannot be read."""
    return (read or _read_text)(CPUIDLE_DRIVER)


def keep_cpus_awake(report: RealtimeReport, microseconds: int | None, poll: bool = False, cpus=None,
                    device: str = CPU_LATENCY_QOS, driver=None) -> tuple[int | None, IdlePollers | None]:
    """The loop process's hold on its CPUs' idle states: the PM QoS wake-up limit of
    ``microseconds`` (:func:`limit_cpu_wake_latency`; None: none) and, with ``poll``, an
    :class:`IdlePollers` on ``cpus`` (default: this process's). PM QoS acts through the kernel's
    cpuidle driver (``driver``: :func:`cpuidle_driver`'s answer, read when None); a kernel without
    one (``none``) halts its idle CPUs whatever the limit, which ``report.refused`` then says.
    Returns the PM QoS file descriptor (or None) and the pollers (or None);
    ``report.cpu_wake_latency_us`` is the limit written, ``report.idle_pollers`` the CPUs polled."""
    fd = limit_cpu_wake_latency(report, microseconds, device)
    if fd is not None and not poll and (cpuidle_driver() if driver is None else driver) == "none":
        report.refused.append(f"CPU wake-up latency limit of {microseconds} us has no effect: the kernel has no "
                              f"cpuidle driver and its idle CPUs halt (idle_pollers keeps them awake)")
    pollers = None
    if poll:
        pollers = IdlePollers(sorted(os.sched_getaffinity(0)) if cpus is None else cpus)
        report.idle_pollers = pollers.cpus
    return fd, pollers


def _read_text(path: str) -> str | None:
    """A small system file's text (gzip-decompressed for ``.gz``), or None if it cannot be read."""
    try:
        if path.endswith(".gz"):
            import gzip
            with gzip.open(path, "rt") as f:
                return f.read()
        with open(path) as f:
            return f.read().strip()
    except (OSError, EOFError):
        return None


def kernel_preemption(read=_read_text) -> tuple[str, str]:
    """(model, sentence): the running kernel's preemption model ('rt', 'full', 'lazy', 'voluntary',
    'none' or 'unknown') and what it means for a real-time thread. Read from /sys/kernel/realtime
    (PREEMPT_RT), the dynamic model in debugfs (shown as ``none voluntary (full) lazy``) where it
    can be read, else the ``preempt=`` boot option or the build's default (/proc/config.gz).
    ``read(path)`` gives a file's text or None (the tests give other machines')."""
    model = "unknown"
    dynamic = read("/sys/kernel/debug/sched/preempt") or ""
    chosen = [w.strip("()") for w in dynamic.split() if w.startswith("(")]
    boot = [w.split("=", 1)[1] for w in (read("/proc/cmdline") or "").split() if w.startswith("preempt=")]
    config = read("/proc/config.gz") or ""
    if read("/sys/kernel/realtime") == "1":
        model = "rt"
    elif chosen:
        model = chosen[0]
    elif boot:
        model = boot[-1]
    else:
        for name in ("rt", "lazy", "none", "voluntary"):
            if f"CONFIG_PREEMPT_{name.upper()}=y" in config:
                model = name
                break
        else:
            if "CONFIG_PREEMPT=y" in config:
                model = "full"
    if model in ("rt", "full", "lazy"):
        return model, f"kernel preemption {model}: kernel code yields to a real-time thread"
    if model in ("none", "voluntary"):
        return model, (f"kernel preemption {model}: a real-time thread may wait for kernel code (process start "
                       f"and exit, memory reclaim) for milliseconds; a PREEMPT_RT kernel, or booting with "
                       f"preempt=full, removes most of that")
    return model, "kernel preemption model unknown"


def set_nice(value: int, pid: int = 0) -> str | None:
    """Give process ``pid`` (0: this one) the nice value ``value`` (-20..19, absolute; lower is
    served first among the normal scheduler's processes); why not in a sentence, or None. Without
    root or CAP_SYS_NICE a process may raise its value, not lower it."""
    try:
        os.setpriority(os.PRIO_PROCESS, pid, value)
        return None
    except ProcessLookupError:
        return f"nice {value} not set: no process {pid}"
    except OSError as exc:
        try:
            now = f"it runs at nice {os.getpriority(os.PRIO_PROCESS, pid)}"
        except OSError:
            now = "its nice value is unknown"
        return f"nice {value} refused ({exc.strerror or exc}: needs root or CAP_SYS_NICE); {now}"


def apply_or_say(who: str, priority: int, cpus=()) -> RealtimeReport:
    """:func:`apply` for a device process: its priority and CPUs, and, when it is real time, its
    memory locked (a cache drop, which some virtual machines run now and then, would otherwise
    cost it page faults of tens of milliseconds); what the OS refused printed once on stderr."""
    report = apply(priority or None, cpus=list(cpus) or None, lock_memory=bool(priority))
    if report.refused:
        print(f"{who}: " + "; ".join(report.refused), file=sys.stderr, flush=True)
    return report


def freeze_garbage(report: RealtimeReport) -> None:
    """Collect once, move everything to the permanent generation and switch automatic collection
    off: the loop allocates little per tick (arrays that reference counting frees), and a
    full collection of a few hundred thousand objects stalls it ~100 ms. :func:`collect_young`
    runs the cheap youngest-generation collection where the loop has time for it."""
    gc.collect()
    gc.freeze()
    gc.disable()
    report.gc = "frozen after start-up, automatic collection off (the loop collects the youngest generation)"


def freeze_startup_objects() -> None:
    """For a device process: collect once and move every object made so far (the imports, the
    physics model: ~170,000 objects) to the permanent generation, automatic collection left on.
    A full collection then walks only what was made since, instead of taking ~30 ms, long enough
    for the device's sensor frame to come too late and the loop to trip on a stale sensor."""
    gc.collect()
    gc.freeze()


def freeze_new_objects() -> None:
    """What was made since :func:`freeze_garbage` to the permanent generation too, unwalked (no
    collection: real-time threads may run by now)."""
    gc.freeze()


def collect_young() -> None:
    gc.collect(0)


def die_with_parent(report: RealtimeReport, sig: int = PARENT_DEATH_SIGNAL) -> None:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux). It also comes
    when the parent *thread* that started the process ends: handlers check the parent id."""
    try:
        if _libc().prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl")
        report.parent_death_signal = True
    except (OSError, AttributeError) as exc:
        report.refused.append(f"parent death signal not set ({exc})")
