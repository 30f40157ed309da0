"""The real-time settings' report: the kernel's preemption model, read as other machines show it,
and the CPU wake-up limit (PM QoS)."""

import os
import sys

import pytest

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
