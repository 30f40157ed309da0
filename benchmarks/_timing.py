"""Timing helpers shared by the benchmarks: medians and tails, never single runs."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np


def per_call(fn: Callable[[], object], *, repeat: int = 2000, warmup: int = 50) -> np.ndarray:
    """Wall time of each of ``repeat`` calls of ``fn`` (after ``warmup``), seconds."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    clock = time.perf_counter
    for k in range(repeat):
        t0 = clock()
        fn()
        out[k] = clock() - t0
    return out


def summary_us(samples: np.ndarray) -> tuple[float, float]:
    """(median, p99) in microseconds."""
    return float(np.median(samples) * 1e6), float(np.percentile(samples, 99) * 1e6)


def row(name: str, samples: np.ndarray, reference: np.ndarray | None = None, target_us: float | None = None) -> str:
    med, p99 = summary_us(samples)
    text = f"{name:<44} median {med:10.2f} us   p99 {p99:10.2f} us"
    if reference is not None:
        text += f"   x{med / summary_us(reference)[0]:7.1f} of pin.rnea"
    if target_us is not None:
        text += f"   target <= {target_us:g} us: {'met' if med <= target_us else 'NOT met'}"
    return text
