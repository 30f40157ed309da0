"""The one minimum-jerk profile: its peaks, its durations, and the quintic from a moving state."""

import numpy as np
import pytest

from model.profiles import PEAK_ACCEL, PEAK_RATE, min_jerk, min_jerk_duration, quintic_to_rest


def test_the_blend_rests_at_both_ends_and_its_peaks_are_the_stated_ones():
    tau = np.linspace(0.0, 1.0, 200_001)
    s, ds, dds = min_jerk(tau)
    assert (s[0], s[-1], ds[0], ds[-1], dds[0], dds[-1]) == pytest.approx((0, 1, 0, 0, 0, 0), abs=1e-12)
    assert np.abs(ds).max() == pytest.approx(PEAK_RATE, rel=1e-9)
    assert np.abs(dds).max() == pytest.approx(PEAK_ACCEL, rel=1e-6)
    assert np.allclose(np.gradient(s, tau), ds, atol=1e-4)
    assert min_jerk(-0.5) == (0.0, 0.0, 0.0) and min_jerk(1.5)[0] == 1.0        # held outside [0, 1]
    assert isinstance(min_jerk(0.3)[0], float)                                    # the loop's scalar path


def test_the_shortest_duration_meets_the_tighter_limit_exactly():
    d = np.array([0.2, -0.5])
    t = min_jerk_duration(d, max_rate=1.0, max_accel=100.0)                        # rate-limited
    assert t == pytest.approx(PEAK_RATE * 0.5)
    t = min_jerk_duration(d, max_rate=100.0, max_accel=1.0)                        # acceleration-limited
    assert PEAK_ACCEL * 0.5 / t ** 2 == pytest.approx(1.0)
    assert min_jerk_duration([], 1.0, 1.0) == 0.0


def test_the_quintic_to_rest_starts_in_the_given_state_and_ends_at_rest():
    rng = np.random.default_rng(3)
    p0, v0, a0, p1 = (rng.normal(size=(6, 2)) for _ in range(4))
    T = 0.7
    c = quintic_to_rest(p0, v0, a0, p1, T)
    at = lambda tau, order: sum(c[i] * np.prod([i - j for j in range(order)]) * tau ** max(i - order, 0)
                                for i in range(order, 6))
    assert np.allclose(at(0.0, 0), p0) and np.allclose(at(0.0, 1) / T, v0) and np.allclose(at(0.0, 2) / T ** 2, a0)
    assert np.allclose(at(1.0, 0), p1) and np.allclose(at(1.0, 1), 0) and np.allclose(at(1.0, 2), 0)
    # from rest it is the blend
    c = quintic_to_rest(p0, 0 * v0, 0 * a0, p1, T)
    for tau in (0.1, 0.5, 0.9):
        assert np.allclose(at(tau, 0), p0 + (p1 - p0) * min_jerk(tau)[0])
