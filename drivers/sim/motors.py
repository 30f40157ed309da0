"""Cable drives and sliding-table drive of the plant (compiled with numba).

A cable drive (the "Drivers" block of Figure 9) is a geared motor with a spool: stiff and not
back-drivable below its current limit, so its cable displacement ``x`` is a kinematic state
moved by a cascaded loop::

    v_cmd = clamp(kp (x_set - x), +-v_max)          position loop
    dv/dt = (v_cmd - v) / tau                        velocity loop (first-order lag)

The closed position loop is second order with natural frequency ``w_n = sqrt(kp / tau)`` and
damping ratio ``1 / (2 sqrt(kp tau))``; the config gives the bandwidth ``w_n / 2 pi`` (Hz) and
the ratio. Current limit: a geared motor's speed drops as its load approaches the torque at
its current limit, so the haul-in speed is limited to ``v_max (f_max - T) / (0.1 f_max)``
(zero at ``T >= f_max``; paying out is never limited). There the drive stalls without chatter
and counts the time it is held back (``T >= 0.95 f_max`` while it wants to haul in), from which
the driver raises MOTOR_STALL. The gearbox is not back-drivable: a load above the limit does
not pull the cable out. Hard stops at the ends of the travel. Drives off: brake holds (v = 0).

The table is a MuJoCo slide joint driven by a saturated PD servo towards a setpoint that
ramps to the target at the table's maximum speed; with the drives off it holds where it is.
"""

from __future__ import annotations

import math

from numba import njit


def position_loop_gains(bandwidth_hz: float, damping_ratio: float) -> tuple[float, float]:
    """(kp in 1/s, tau in s) of the cascaded loop for a closed-loop w_n and damping ratio."""
    wn = 2.0 * math.pi * bandwidth_hz
    tau = 1.0 / (2.0 * damping_ratio * wn)
    return wn * wn * tau, tau


@njit(cache=True, nogil=True)
def motor_update(x, v, x_set, stall, t_motor, on, dt, kp, lag, v_max, f_max, lo, hi):
    """Advance the 18 drives by one step; ``lag`` = 1 - exp(-dt / tau)."""
    for j in range(x.shape[0]):
        if not on:
            v[j] = 0.0
            stall[j] = 0.0
            continue
        v_cmd = kp * (x_set[j] - x[j])
        # current limit: the haul-in speed the motor can reach falls to zero at f_max
        haul = v_max * (f_max - t_motor[j]) / (0.1 * f_max)
        if haul > v_max:
            haul = v_max
        elif haul < 0.0:
            haul = 0.0
        if v_cmd > v_max:
            v_cmd = v_max
        elif v_cmd < -haul:
            v_cmd = -haul
        v[j] += (v_cmd - v[j]) * lag
        if v[j] < -haul:
            v[j] = -haul
        if t_motor[j] >= 0.95 * f_max and x_set[j] < x[j] - 2e-5:   # held back from hauling in
            stall[j] += dt
        else:
            stall[j] = 0.0
        x[j] += v[j] * dt
        if x[j] < lo:
            x[j] = lo
            v[j] = 0.0
        elif x[j] > hi:
            x[j] = hi
            v[j] = 0.0


@njit(cache=True, nogil=True)
def table_force(x, v, setpoint, target, on, dt, v_max, k, c, f_max, ramp):
    """Servo force on the slide joint; moves ``ramp[0]`` (the setpoint) towards ``target``."""
    if on:
        step = target - setpoint
        lim = v_max * dt
        if step > lim:
            step = lim
        elif step < -lim:
            step = -lim
        ramp[0] = setpoint + step
    f = k * (ramp[0] - x) - c * v
    if f > f_max:
        f = f_max
    elif f < -f_max:
        f = -f_max
    return f
