"""The service benchmark's verdict over several runs (``bench_service --runs N``): each figure's
median over the runs against the targets, recorder drops summed (one lost sample in any run
fails), and how many runs met every target."""

import pytest

from benchmarks.bench_service import misses, summarise

LOAD = "+ 20 WS + 30 REST/s"


def _run(error_p99_ms: float, bare_ms: float, latency_ms: float, dropped: int = 0) -> dict:
    phase = {"error_p99": error_p99_ms * 1e-3, "latency_p99": latency_ms * 1e-3,
             "service_latency_p99": 0.3 * latency_ms * 1e-3, "recorder_dropped": dropped}
    return {"phases": {LOAD: phase}, "baselines": {LOAD: bare_ms * 1e-3},
            "misses": {LOAD: misses(phase, error_p99_ms / bare_ms)}}


def test_the_medians_are_judged_and_each_run_is_counted():
    runs = [_run(0.025, 0.010, 8.0), _run(0.020, 0.010, 12.0), _run(0.200, 0.010, 9.0)]
    phase = summarise(runs)[LOAD]
    assert phase["error_p99"]["median"] == 0.025e-3 and phase["error_p99"]["max"] == 0.2e-3
    assert phase["ratio"] == pytest.approx({"median": 2.5, "min": 2.0, "max": 20.0})
    assert phase["latency_p99"]["median"] == pytest.approx(9e-3)
    assert phase["runs"] == 3 and phase["runs_met"] == 1        # the second's latency, the third's ratio
    assert phase["median_misses"] == []


def test_a_median_over_a_target_and_a_drop_in_any_run_are_misses():
    runs = [_run(0.040, 0.010, 11.0), _run(0.035, 0.010, 12.0, dropped=1), _run(0.020, 0.010, 6.0)]
    phase = summarise(runs)[LOAD]
    assert phase["recorder_dropped"] == 1 and phase["runs_met"] == 1
    assert phase["median_misses"] == ["3.5x the bare loop > 3x", "1 recorder drops", "latency p99 11.0 ms > 10 ms"]
