"""The real-time settings' report: the kernel's preemption model, read as other machines show it."""

from drivers.realtime import kernel_preemption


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
