"""The real-time settings' report: the kernel's preemption model, read as other machines show it,
the CPU wake-up limit (PM QoS, and the idle pollers where the kernel has no cpuidle driver), and
the nice values of the web side and the jobs."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

from drivers.realtime import CPU_LATENCY_QOS, RealtimeReport, kernel_preemption, limit_cpu_wake_latency


def machine(**files):
    paths = {"realtime": "/sys/kernel/realtime", "dynamic": "/sys/kernel/debug/sched/preempt",
             "cmdline": "/proc/cmdline", "config": "/proc/config.gz"}
    texts = {paths[k]: v for k, v in files.items()}
    return texts.get


def test_the_preemption_model_is_read_from_what_the_kernel_shows():
    # a PREEMPT_DYNAMIC kernel booted with its default of none, debugfs locked (this machine's kind)
    assert kernel_preemption(machine(cmdline="console=ttyS0 quiet",
                                     config="CONFIG_PREEMPT_NONE=y\n# CONFIG_PREEMPT is not set\n"))[0] == "none"
    # the same kernel where debugfs can be read: the chosen model is the one in parentheses
    assert kernel_preemption(machine(dynamic="none voluntary (full) lazy",
                                     config="CONFIG_PREEMPT_NONE=y\n"))[0] == "full"
    assert kernel_preemption(machine(cmdline="quiet preempt=full", config="CONFIG_PREEMPT_NONE=y\n"))[0] == "full"
    assert kernel_preemption(machine(realtime="1"))[0] == "rt"
    assert kernel_preemption(machine(config="CONFIG_PREEMPT=y\n"))[0] == "full"
    assert kernel_preemption(machine())[0] == "unknown"


def test_the_report_says_what_a_non_preemptible_kernel_means():
    model, sentence = kernel_preemption(machine(config="CONFIG_PREEMPT_VOLUNTARY=y\n"))
    assert model == "voluntary" and "milliseconds" in sentence and "preempt=full" in sentence
    assert "yields" in kernel_preemption(machine(realtime="1"))[1]


def _current_wake_limit_us() -> int:
    fd = os.open(CPU_LATENCY_QOS, os.O_RDONLY)
    try:
        return int.from_bytes(os.read(fd, 4), sys.byteorder, signed=True)
    finally:
        os.close(fd)


def test_the_cpu_wake_limit_is_written_as_the_kernel_reads_it(tmp_path):
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    report = RealtimeReport()
    fd = limit_cpu_wake_latency(report, 25, device=str(device))
    os.close(fd)
    assert device.read_bytes() == (25).to_bytes(4, sys.byteorder) and report.cpu_wake_latency_us == 25
    assert report.refused == []
    assert limit_cpu_wake_latency(report, None, device=str(device)) is None


def test_a_refused_cpu_wake_limit_is_said_not_fatal(tmp_path):
    report = RealtimeReport()
    assert limit_cpu_wake_latency(report, 0, device=str(tmp_path / "no-such-device")) is None
    assert report.cpu_wake_latency_us is None
    assert len(report.refused) == 1 and "CPU wake-up latency limit refused" in report.refused[0]


@pytest.mark.skipif(not os.access(CPU_LATENCY_QOS, os.W_OK), reason="the PM QoS device needs root")
def test_the_kernel_holds_the_cpu_wake_limit_while_its_descriptor_is_open():
    before = _current_wake_limit_us()
    report = RealtimeReport()
    fd = limit_cpu_wake_latency(report, 0)
    try:
        assert _current_wake_limit_us() == 0
    finally:
        os.close(fd)
    assert _current_wake_limit_us() == before


def test_the_wake_limit_setting_can_be_turned_off_from_the_environment(monkeypatch):
    from backend.config import Settings

    assert Settings().cpu_wake_latency_us == 0
    monkeypatch.setenv("CSR_CPU_WAKE_LATENCY_US", "off")
    assert Settings().cpu_wake_latency_us is None
    monkeypatch.setenv("CSR_CPU_WAKE_LATENCY_US", "20")
    assert Settings().cpu_wake_latency_us == 20
    monkeypatch.setenv("CSR_CPU_WAKE_LATENCY_US", "-1")
    with pytest.raises(ValueError, match="cpu_wake_latency_us"):
        Settings()


def _sleeper() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])


def test_a_nice_value_is_set_absolute_and_a_refusal_says_why():
    """Raising a process's nice value is always allowed; lowering it below the current one needs
    root or CAP_SYS_NICE: refused as an unprivileged user, in a sentence, and the value kept."""
    from drivers.realtime import set_nice

    proc = _sleeper()
    try:
        assert set_nice(7, proc.pid) is None and os.getpriority(os.PRIO_PROCESS, proc.pid) == 7
        assert set_nice(12, proc.pid) is None and os.getpriority(os.PRIO_PROCESS, proc.pid) == 12
        if os.geteuid() == 0:
            assert set_nice(-3, proc.pid) is None and os.getpriority(os.PRIO_PROCESS, proc.pid) == -3
    finally:
        proc.kill()
        proc.wait()
    # as nobody (no CAP_SYS_NICE): its own value lowered from 5 to -5 is refused
    code = ("import os; os.nice(5); from drivers.realtime import set_nice; print(set_nice(-5)); "
            "print(os.getpriority(os.PRIO_PROCESS, 0))")
    runner = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups"] if os.geteuid() == 0 else []
    if runner and not shutil.which("setpriv"):
        pytest.skip("setpriv is not installed")
    out = subprocess.run([*runner, sys.executable, "-c", code], capture_output=True, text=True, timeout=30,
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0, out.stderr
    refused, now = out.stdout.strip().splitlines()
    assert refused.startswith("nice -5 refused (") and "CAP_SYS_NICE" in refused and refused.endswith("nice 5")
    assert now == "5"


def test_the_web_side_nice_setting_can_be_turned_off(monkeypatch):
    from backend.config import Settings

    assert Settings().web_nice == -5 and Settings().job_nice == 10
    monkeypatch.setenv("CSR_WEB_NICE", "off")
    assert Settings().web_nice is None
    monkeypatch.setenv("CSR_WEB_NICE", "-21")
    with pytest.raises(ValueError, match="web_nice"):
        Settings()


def test_the_simulated_device_process_freezes_its_start_up_objects(tmp_path):
    """The device process moves what its start made (imports, the physics model: ~170,000
    objects) to the permanent generation: a full collection there walks only what came after,
    instead of stalling its sensor frames ~30 ms (the loop's stale-sensor trip)."""
    import json
    import time

    from drivers.sim.device import SimDeviceProcess

    report = tmp_path / "device.json"
    device = SimDeviceProcess("prototype", 0, report_path=report).start()
    try:
        time.sleep(1.0)                                  # a second of physics and sensor frames
    finally:
        device.stop()
    out = json.loads(report.read_text())
    assert out["gc_frozen"] > 100_000, out
    assert out["gc_tracked"] < 0.1 * out["gc_frozen"], out


# ----------------------------------------------------------------------------- idle pollers
def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_gone(pids, timeout: float = 10.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while any(_alive(p) for p in pids):
        assert time.monotonic() < deadline, [p for p in pids if _alive(p)]
        time.sleep(0.02)


def _policy_when_set(pid: int, policy: int, timeout: float = 10.0) -> int:
    """The scheduling policy of ``pid`` once it is ``policy`` (a poller sets its own at start)."""
    import time

    deadline = time.monotonic() + timeout
    while os.sched_getscheduler(pid) != policy and time.monotonic() < deadline:
        time.sleep(0.01)
    return os.sched_getscheduler(pid)


def test_idle_pollers_keep_each_cpu_busy_at_idle_priority_and_stop_with_the_hold(tmp_path):
    """Asked for (``poll``), one process per CPU at SCHED_IDLE, pinned to it, keeps it from
    halting beside the PM QoS limit; stopped with the hold. Not asked for, nothing is started."""
    from drivers.realtime import keep_cpus_awake

    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    cpus = sorted(os.sched_getaffinity(0))
    report = RealtimeReport()
    fd, pollers = keep_cpus_awake(report, 0, poll=True, cpus=cpus, device=str(device), driver="none")
    try:
        assert device.read_bytes() == (0).to_bytes(4, sys.byteorder) and report.cpu_wake_latency_us == 0
        assert report.idle_pollers == cpus and report.refused == []        # the pollers do what PM QoS cannot
        assert len(pollers.pids) == len(cpus)
        for cpu, pid in zip(cpus, pollers.pids):
            assert _policy_when_set(pid, os.SCHED_IDLE) == os.SCHED_IDLE
            assert os.sched_getaffinity(pid) == {cpu}
    finally:
        os.close(fd)
        pids = pollers.pids
        pollers.stop()
    _wait_gone(pids)
    for driver, limit in (("intel_idle", 0), ("haltpoll", 0), ("none", None)):
        report = RealtimeReport()
        fd, pollers = keep_cpus_awake(report, limit, cpus=cpus, device=str(device), driver=driver)
        assert pollers is None and report.idle_pollers == [] and report.refused == [], (driver, limit)
        if fd is not None:
            os.close(fd)


def test_without_a_cpuidle_driver_a_wake_limit_is_said_to_have_no_effect(tmp_path):
    """PM QoS acts through the kernel's cpuidle driver: without one (``none``) the limit is still
    written, and the report says it changes nothing and what would."""
    from drivers.realtime import keep_cpus_awake

    device = tmp_path / "cpu_dma_latency"
    for limit in (0, 25):
        device.write_bytes(b"")
        report = RealtimeReport()
        fd, pollers = keep_cpus_awake(report, limit, device=str(device), driver="none")
        os.close(fd)
        assert device.read_bytes() == limit.to_bytes(4, sys.byteorder)
        assert pollers is None and report.idle_pollers == []
        assert len(report.refused) == 1, report.refused
        assert "no cpuidle driver" in report.refused[0] and f"{limit} us" in report.refused[0]
        assert "idle_pollers" in report.refused[0]


def test_idle_pollers_die_with_the_process_that_started_them():
    """A killed loop process leaves no poller running: each has the kernel's death signal."""
    code = ("from drivers.realtime import IdlePollers; import os, sys, time; "
            "p = IdlePollers(sorted(os.sched_getaffinity(0))); print(*p.pids, flush=True); time.sleep(60)")
    owner = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO,
                             env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        pids = [int(p) for p in owner.stdout.readline().split()]
        assert len(pids) == len(os.sched_getaffinity(0))
        assert all(_policy_when_set(pid, os.SCHED_IDLE) == os.SCHED_IDLE for pid in pids)
    finally:
        owner.kill()
        owner.wait()
    _wait_gone(pids)
