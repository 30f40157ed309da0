"""Time profiles of motion: the minimum-jerk (quintic) blend that every move of the project uses.

- :func:`min_jerk` is the rest-to-rest blend s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on τ ∈ [0, 1] with its first
  two derivatives (per unit τ); :data:`PEAK_RATE` and :data:`PEAK_ACCEL` are the peaks of |s'| and
  |s''|, from which :func:`min_jerk_duration` gives the shortest move within rate and
  acceleration limits.
- :func:`quintic_to_rest` is the general quintic from a moving state (p₀, v₀, a₀) to rest at p₁,
  which teleoperation uses to re-target a reference that is already moving.

The joint-space planner (:mod:`model.planning`), the loop's setpoint moves and tension-up ramp
(:mod:`backend.control`) and teleoperation (:mod:`backend.teleop`) all take their profile from here.
"""

from __future__ import annotations

import math

import numpy as np

PEAK_RATE = 15.0 / 8.0                    # max |s'(τ)|, at τ = 1/2
PEAK_ACCEL = 10.0 / math.sqrt(3.0)        # max |s''(τ)|, at τ = 1/2 ∓ √3/6


def min_jerk(tau):
    """s, s', s'' of the minimum-jerk blend at ``tau`` (a float or an array), clipped to [0, 1];
    derivatives per unit ``tau`` (divide by the duration, and its square, for per second)."""
    if isinstance(tau, (int, float)):            # every tick of the loop: plain floats, no numpy
        tau = min(max(float(tau), 0.0), 1.0)
    else:
        tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
    ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return s, ds, dds


def min_jerk_duration(distance, max_rate, max_accel) -> float:
    """Shortest duration (s) of a minimum-jerk move over ``distance`` (per axis, absolute) within
    ``max_rate`` and ``max_accel`` (per axis or one for all; same units per s and per s²)."""
    distance = np.abs(np.asarray(distance, dtype=float))
    if distance.size == 0:
        return 0.0
    return float(max(np.max(PEAK_RATE * distance / max_rate),
                     np.max(np.sqrt(PEAK_ACCEL * distance / max_accel))))


def quintic_to_rest(p0, v0, a0, p1, duration: float) -> np.ndarray:
    """Coefficients (6, ...) of the quintic p(τ) = Σ cₖ τᵏ on τ ∈ [0, 1] that starts at position
    ``p0``, rate ``v0`` (per s) and acceleration ``a0`` (per s²) and ends at rest at ``p1`` after
    ``duration`` s. With v0 = a0 = 0 it is ``p0 + (p1 - p0) s(τ)`` of :func:`min_jerk`."""
    T = float(duration)
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    V0, A0, h = np.asarray(v0, float) * T, np.asarray(a0, float) * T * T, p1 - p0
    return np.stack([p0, V0, A0 / 2, 10 * h - 6 * V0 - 1.5 * A0, -15 * h + 8 * V0 + 1.5 * A0,
                     6 * h - 3 * V0 - 0.5 * A0])
