"""Control gains of eqs 29-34: :class:`ControlGains`, their bounds and the presets.

Gain bounds (docs/control.md, "Gain bounds"): :class:`ControlGains` refuses, per cable, values
outside :data:`GAIN_BOUNDS` and the combinations no loop survives (K_IA + rho > 1; K_PA K_PP or
K_PA K_PF EA/l at or above :func:`static_loop_limit`); :func:`gain_warnings` names the valid
ones beyond the measured dynamic limits; :func:`gain_bounds_json` is the table for the API.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from model.cables import cable_stiffnesses
from model.params import N_CABLES, RobotParams

CableVector = tuple[float, ...]


def _per_cable(value, name: str, *, positive: bool = False, nonneg: bool = True) -> np.ndarray:
    a = np.broadcast_to(np.asarray(value, dtype=float), (N_CABLES,)).copy()
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: every value must be finite")
    if positive and np.any(a <= 0):
        raise ValueError(f"{name}: every value must be positive")
    if nonneg and np.any(a < 0):
        raise ValueError(f"{name}: every value must be >= 0")
    return a


# ---------------------------------------------------------------------------- gain bounds
# docs/control.md, "Gain bounds", has the arguments; ControlGains enforces them, so every path
# (API, config, presets, experiments, tuning) gets them. ``model_construct`` is the only way
# around them (tests use it to show what happens beyond a bound).

#: Top cable speed of the drives, m/s (the simulated drives' ``motors.max_speed``).
DRIVE_MAX_SPEED = 0.05
#: The control rate the bounds assume, Hz (``LoopConfig.rate_hz``'s default).
NOMINAL_RATE_HZ = 500.0
#: A drive's travel in one period at top speed at the nominal rate, m (0.1 mm).
MAX_PERIOD_TRAVEL = DRIVE_MAX_SPEED / NOMINAL_RATE_HZ
#: Cable stiffnesses EA/l (18,) N/m of the nominal robot: the stiffest plant the force loop can see.
NOMINAL_CABLE_STIFFNESS = cable_stiffnesses(RobotParams())
_K_MAX = float(NOMINAL_CABLE_STIFFNESS.max())
_K_MAX_CABLE = int(NOMINAL_CABLE_STIFFNESS.argmax()) + 1

#: K_PA K_PP at which the pose loop went unstable on the least-damped (``ideal``) simulated plant
#: with an integrating accumulator (K_IA + rho = 1) at 500 Hz: a growing oscillation of the whole
#: arm near 9 Hz that ends in a slack trip (0.014 settles, 0.018 swings by 13 N, 0.02 trips).
POSE_DYNAMIC_LIMIT = 0.016
#: Hz, the arm's least-damped mode, at which the pose loop oscillates beyond that limit.
ARM_MODE_HZ = 9.0
#: K_PA K_DP + K_DA K_PP (inside an integrator, a proportional gain on the pose error) at which
#: the pose loop began to swing on the ideal plant (0.2 settles, 0.3 swings 0.04 N, 0.5 4.3 N).
POSE_D_DYNAMIC_LIMIT = 0.3
#: m/N, K_PA K_PF of the joint common-mode force loop from which it swung on the ``prototype``
#: plant (its transducers lag 2 ms): 5e-6 settles, 7e-6 begins to swing, 1e-5 swings by 5.9 N.
#: (The ideal plant, no sensor lag, stands up to the static bound: 2.2e-5 settles.)
FORCE_DYNAMIC_LIMIT = 7.0e-6
#: m/N, K_PA K_PF of the per-cable force loop (``force_error = "cable"``), which also moves the
#: arm: on the ideal plant 5e-7 settles, 1e-6 swings, 2e-6 trips; on the prototype 1e-6 trips.
CABLE_FORCE_DYNAMIC_LIMIT = 5.0e-7
#: m/N, K_PA K_DF + K_DA K_PF beyond which the force loop chattered on the prototype plant:
#: 1e-5 settles, 1e-4 swings by 3.9 N, Table 1's 5e-4 by 2.2 N (the D term on the cable's
#: stiffness amplifies the transducer noise up to the clamp).
FORCE_D_DYNAMIC_LIMIT = 1.0e-5
#: m of cable: the least correction that removes the open-loop errors (tenths of a degree).
OPEN_LOOP_CORRECTION = 1.0e-4


@dataclass(frozen=True)
class GainBound:
    """The allowed range of one gain of :class:`ControlGains` (per cable), with its reason."""

    min: float
    max: float
    unit: str
    reason: str
    min_exclusive: bool = False     # (min, max] instead of [min, max]

    def as_json(self) -> dict:
        return asdict(self)


def _g(v: float) -> str:
    return f"{v:.4g}"


GAIN_BOUNDS: dict[str, GainBound] = {
    "k_pf": GainBound(0.0, 2.0 / _K_MAX, "m/N",
                      f"at K_PA = 1 the force loop diverges even on a static spring plant as stiff as the "
                      f"stiffest cable (C{_K_MAX_CABLE}, EA/l = {_g(_K_MAX)} N/m) once K_PA K_PF EA/l >= 2; "
                      f"the dynamic limit is far lower"),
    "k_df": GainBound(0.0, 1.0e-3, "m/N",
                      "no stability argument applies (on the cable's stiffness the D term amplifies the "
                      "transducer noise, a warning); Table 1's 5e-4 m/N with a margin of 2"),
    "e1_clamp": GainBound(0.0, MAX_PERIOD_TRAVEL, "m",
                          f"at most what a drive travels in one period ({DRIVE_MAX_SPEED} m/s at "
                          f"{NOMINAL_RATE_HZ:g} Hz): a larger clamp bounds nothing and lets one bad force "
                          f"sample step a cable; 0 switches the force loop off", min_exclusive=True),
    "k_pp": GainBound(0.0, 2.0, "",
                      f"at K_PA = 1 the pose loop diverges even on a static unit-gain plant once "
                      f"K_PA K_PP >= 2; the measured dynamic limit is {POSE_DYNAMIC_LIMIT} (a warning)"),
    "k_dp": GainBound(0.0, 1.0, "",
                      "no stability argument applies (inside an integrator it acts as a proportional "
                      "gain on the angle noise); Table 1's 0.5 with a margin of 2"),
    "e2_clamp": GainBound(0.0, MAX_PERIOD_TRAVEL, "m",
                          f"at most what a drive travels in one period ({DRIVE_MAX_SPEED} m/s at "
                          f"{NOMINAL_RATE_HZ:g} Hz): a larger clamp bounds nothing and lets one bad angle "
                          f"sample step a cable; 0 switches the pose loop off", min_exclusive=True),
    "k_pa": GainBound(0.0, 3.0, "",
                      "multiplies every loop gain (K_PA K_PP and K_PA K_PF EA/l are checked too); "
                      "Table 1's 0.5-1.5 with a margin of 2"),
    "k_da": GainBound(0.0, 1.0, "",
                      "no stability argument applies; Table 1's 0.1-0.5 with a margin of 2"),
    "k_ia": GainBound(0.0, 1.0, "",
                      "eq 33: S_E = K_PA e_s + K_DA de_s + (K_IA + rho) S_E' grows geometrically even with "
                      "zero error once K_IA + rho > 1 (the sum is checked too)"),
    "rho": GainBound(0.0, 1.0, "",
                     "eq 33: S_E = K_PA e_s + K_DA de_s + (K_IA + rho) S_E' grows geometrically even with "
                     "zero error once K_IA + rho > 1 (the sum is checked too)"),
}

#: The per-cable fields of ControlGains, in their order.
GAIN_NAMES = tuple(GAIN_BOUNDS)


def gain_bounds_json() -> dict[str, dict]:
    """GAIN_BOUNDS as JSON: {name: {min, max, unit, reason, min_exclusive}}."""
    return {name: b.as_json() for name, b in GAIN_BOUNDS.items()}


def static_loop_limit(k_ia, rho):
    """The per-period loop gain g (K_PA K_PP, or K_PA K_PF EA/l) at which the loop diverges on a
    static plant with one period's delay: ``(1 + K_IA + rho) / (1 + rho)``, elementwise.

    With a = K_IA + rho, eqs 32-33 and the plant give ``z^2 + (g - a) z - g rho = 0``: stable
    exactly for 0 < g < (1 + a) / (1 + rho) without derivative terms (2/(1 + rho) integrating),
    and the derivative terms only add to the loop's gain at z = -1, so beyond it no K_DA, K_DP
    (or K_DF) >= 0 can save it. docs/control.md, "Gain bounds", has the derivation.
    """
    k_ia, rho = np.asarray(k_ia, dtype=float), np.asarray(rho, dtype=float)
    return (1.0 + k_ia + rho) / (1.0 + rho)


def _range(name: str) -> str:
    """'; in (0, 0.0001] m' for a field description."""
    b = GAIN_BOUNDS[name]
    return f"; in {'(' if b.min_exclusive else '['}{_g(b.min)}, {_g(b.max)}]{' ' + b.unit if b.unit else ''}"


def _where(value, bad: np.ndarray, shown: np.ndarray, unit: str) -> str:
    """' = 3 m' for a scalar, ' on C4 = 3 m, C9 = 5 m' for a per-cable tuple (``shown`` (18,))."""
    if not isinstance(value, tuple):
        return f" = {_g(float(shown[0]))}{unit}"
    return " on " + ", ".join(f"C{j + 1} = {_g(float(shown[j]))}{unit}" for j in np.flatnonzero(bad))


def _check_bound(name: str, value) -> None:
    """Raise ValueError naming the gain, the value (and cable), the bound and its reason."""
    b = GAIN_BOUNDS[name]
    a = _per_cable(value, name, nonneg=False)
    unit = f" {b.unit}" if b.unit else ""
    problems = []
    low = a <= b.min if b.min_exclusive else a < b.min
    if low.any():
        op = ">" if b.min_exclusive else ">="
        problems.append(f"{name}{_where(value, low, a, unit)} must be {op} {_g(b.min)}{unit}")
    high = a > b.max
    if high.any():
        problems.append(f"{name}{_where(value, high, a, unit)} must be <= {_g(b.max)}{unit}")
    if problems:
        raise ValueError("; ".join(problems) + f": {b.reason}")


class ControlGains(BaseModel):
    """Gains of the force loop (eq 29), the pose loop (eq 30) and the weighted PID (eqs 31-34).

    Every field is one value for all 18 cables or a list of 18. SI units: K_PF, K_DF in m/N;
    clamps in m; K_PP, K_DP, K_PA, K_DA, K_IA, rho dimensionless.

    Validation enforces :data:`GAIN_BOUNDS` on every value (per cable, naming the cable) and,
    per cable, the combinations no stability margin can survive: K_IA + rho <= 1 (eq 33), and
    K_PA K_PP and K_PA K_PF EA/l below :func:`static_loop_limit`. :meth:`model_copy` with an
    update re-validates. Combinations that are valid but beyond the measured dynamic limits
    are reported, not refused, by :func:`gain_warnings`.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    k_pf: float | CableVector = Field(1.67e-8, description="force loop proportional gain, m/N" + _range("k_pf"))
    k_df: float | CableVector = Field(5.0e-4, description="force loop derivative gain, m/N" + _range("k_df"))
    e1_clamp: float | CableVector = Field(2.0e-5, description="|e1| bound per period, m" + _range("e1_clamp"))
    k_pp: float | CableVector = Field(0.04, description="pose loop proportional gain" + _range("k_pp"))
    k_dp: float | CableVector = Field(0.5, description="pose loop derivative gain" + _range("k_dp"))
    e2_clamp: float | CableVector = Field(2.0e-5, description="|e2| bound per period, m" + _range("e2_clamp"))
    k_pa: float | CableVector = Field(1.0, description="PID proportional gain (0.5-1.5 in Table 1)" + _range("k_pa"))
    k_da: float | CableVector = Field(0.3, description="PID derivative gain (0.1-0.5)" + _range("k_da"))
    k_ia: float | CableVector = Field(0.2, description="PID integral gain (0.1-0.3); k_ia + rho <= 1" + _range("k_ia"))
    rho: float | CableVector = Field(0.01, description="weight of the history in S_E (eq 33)" + _range("rho"))
    preload: bool = Field(True, description="haul in each cable by its expected elastic stretch")
    force_error: Literal["cable", "joint_common"] = Field(
        "cable", description="what the force loop acts on: each cable's own error (eq 29 as written), "
        "or the mean error of the three cables that drive a joint (its common mode)")

    @field_validator("k_pf", "k_df", "e1_clamp", "k_pp", "k_dp", "e2_clamp", "k_pa", "k_da", "k_ia", "rho",
                     mode="before")
    @classmethod
    def _one_or_eighteen(cls, value, info):
        if isinstance(value, (list, tuple, np.ndarray)):
            if len(value) != N_CABLES:
                raise ValueError(f"{info.field_name}: give one value or {N_CABLES}, got {len(value)}")
            try:
                value = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"{info.field_name}: every value must be a number") from None
        try:
            _per_cable(value, info.field_name, nonneg=False)
        except TypeError:
            raise ValueError(f"{info.field_name}: give a number or a list of {N_CABLES}") from None
        _check_bound(info.field_name, value)
        return value

    @model_validator(mode="after")
    def _combinations(self) -> "ControlGains":
        with np.errstate(over="ignore"):
            return self._check_combinations()

    def _check_combinations(self) -> "ControlGains":
        g = self.arrays()

        def where(bad: np.ndarray, *names: str) -> str:
            if not any(isinstance(getattr(self, n), tuple) for n in names) or bad.all():
                return ""
            return " on " + ", ".join(f"C{j + 1}" for j in np.flatnonzero(bad))

        problems = []
        a = g["k_ia"] + g["rho"]
        bad = a > 1.0 + 1e-9
        if bad.any():
            problems.append(f"k_ia + rho = {_g(float(a[bad].max()))} > 1{where(bad, 'k_ia', 'rho')}: the accumulator "
                            f"S_E of eq 33 grows geometrically even with zero error "
                            f"(S_E = K_PA e_s + K_DA de_s + (K_IA + rho) S_E')")
        limit = static_loop_limit(g["k_ia"], g["rho"])
        pose = g["k_pa"] * g["k_pp"]
        bad = pose >= limit
        if bad.any():
            j = int(np.argmax(np.where(bad, pose / limit, -np.inf)))
            problems.append(f"k_pa * k_pp = {_g(pose[j])}{where(bad, 'k_pa', 'k_pp', 'k_ia', 'rho')} must be "
                            f"< (1 + k_ia + rho)/(1 + rho) = {_g(limit[j])}: the pose loop diverges even on a "
                            f"static unit-gain plant (an oscillation at half the control rate)")
        force = g["k_pa"] * g["k_pf"] * NOMINAL_CABLE_STIFFNESS
        bad = force >= limit
        if bad.any():
            j = int(np.argmax(np.where(bad, force / limit, -np.inf)))
            cables = "every cable" if bad.all() else ", ".join(f"C{i + 1}" for i in np.flatnonzero(bad))
            problems.append(f"k_pa * k_pf * EA/l = {_g(g['k_pa'][j])} * {_g(g['k_pf'][j])} m/N * "
                            f"{_g(NOMINAL_CABLE_STIFFNESS[j])} N/m = {_g(force[j])} on C{j + 1} must be < "
                            f"(1 + k_ia + rho)/(1 + rho) = {_g(limit[j])} (exceeded on {cables}): the force "
                            f"loop diverges even on a static spring plant as stiff as the cable alone")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def model_copy(self, *, update=None, deep: bool = False) -> "ControlGains":
        """A copy; with ``update``, validated like a new instance (pydantic's own does not)."""
        if update:
            return type(self).model_validate({**self.model_dump(), **dict(update)})
        return super().model_copy(deep=deep)

    def arrays(self) -> dict[str, np.ndarray]:
        """All gains as (18,) arrays."""
        return {n: _per_cable(getattr(self, n), n, nonneg=False) for n in GAIN_NAMES}


#: Table 1 of the paper, converted to SI (mm -> m); PID element values at the middle of the
#: published ranges.
PAPER_GAINS = ControlGains()

#: Gains for the simulated prototype: the same equations with K_IA = 1 - rho (integral
#: action), a force loop strong enough to hold each joint's common-mode tension, and the
#: derivative terms reduced (inside an integrator a D term on e acts as a proportional
#: term, and on the noisy force signal it would inject the transducer noise).
TUNED_GAINS = ControlGains(k_pf=1.0e-7, k_df=0.0, e1_clamp=2.0e-5, k_pp=0.008, k_dp=0.0, e2_clamp=2.0e-5,
                           k_pa=1.0, k_da=0.0, k_ia=0.99, rho=0.01, force_error="joint_common")

GAIN_PRESETS: dict[str, ControlGains] = {"paper": PAPER_GAINS, "tuned": TUNED_GAINS}


def _accumulator_gain(a, rate_hz: float) -> np.ndarray:
    """|1 / (1 - a e^(-j w T))| at the arm's mode: how much eq 33's accumulator amplifies there."""
    w = 2.0 * np.pi * ARM_MODE_HZ / rate_hz
    return 1.0 / np.abs(1.0 - np.asarray(a, dtype=float) * np.exp(-1j * w))


def pose_dynamic_limit(k_ia, rho, rate_hz: float = NOMINAL_RATE_HZ) -> np.ndarray:
    """The largest K_PA K_PP the pose loop has been seen to stand on the least-damped plant,
    elementwise: :data:`POSE_DYNAMIC_LIMIT` (measured with K_IA + rho = 1 at 500 Hz) scaled by
    the accumulator's gain at the arm's mode relative to that configuration. A leaky
    accumulator amplifies the mode less (measured: K_IA + rho = 0.95 swings at 0.018 and trips
    at 0.022, predicted 0.017; 0.9 settles at 0.02, swings at 0.024, predicted 0.021; 0.8
    settles at 0.03, predicted 0.032), and a faster loop integrates more per second."""
    a = np.asarray(k_ia, dtype=float) + np.asarray(rho, dtype=float)
    return POSE_DYNAMIC_LIMIT * _accumulator_gain(1.0, NOMINAL_RATE_HZ) / _accumulator_gain(a, rate_hz)


def gain_warnings(gains: ControlGains, *, rate_hz: float = NOMINAL_RATE_HZ) -> list[str]:
    """Advisory: the combinations of valid ``gains`` that are beyond what the loop has been seen
    to stand (the measured dynamic limits, docs/control.md), or that defeat their own purpose,
    for a loop at ``rate_hz``. An empty list for the ``tuned`` preset. Nothing is refused."""
    g = gains.arrays()
    a = g["k_ia"] + g["rho"]
    per_cable = {n for n in GAIN_NAMES if isinstance(getattr(gains, n), tuple)}
    out = []

    def on(bad: np.ndarray, *names: str) -> str:
        if not per_cable.intersection(names) or bad.all():
            return ""
        return " on " + ", ".join(f"C{j + 1}" for j in np.flatnonzero(bad))

    def worst(x: np.ndarray, limit: np.ndarray) -> tuple[np.ndarray, int]:
        bad = x > limit * (1.0 + 1e-9)
        return bad, int(np.argmax(np.where(bad, x / limit, -np.inf)))

    pose = g["k_pa"] * g["k_pp"]
    limit = pose_dynamic_limit(g["k_ia"], g["rho"], rate_hz)
    bad, j = worst(pose, limit)
    if bad.any():
        scaled = ("" if abs(a[j] - 1.0) < 1e-9 and rate_hz == NOMINAL_RATE_HZ else
                  f" (its limit here, for k_ia + rho = {_g(a[j])} at {_g(rate_hz)} Hz, scaled by the "
                  f"accumulator's gain at that mode)")
        out.append(f"k_pa * k_pp = {_g(pose[j])}{on(bad, 'k_pa', 'k_pp', 'k_ia', 'rho')} is above "
                   f"{_g(limit[j])}: on the least-damped simulated plant the pose loop went unstable at "
                   f"K_PA K_PP = {POSE_DYNAMIC_LIMIT} with an integrating accumulator (K_IA + rho = 1) at "
                   f"{_g(NOMINAL_RATE_HZ)} Hz, a growing oscillation of the arm near {_g(ARM_MODE_HZ)} Hz that "
                   f"ends in a slack-cable trip{scaled}; the tuned {_g(TUNED_GAINS.k_pp)} keeps a factor of 2")

    # inside an integrator a derivative term is a proportional one; a leaky accumulator turns it
    # back into a derivative at the arm's mode by |1 - e^-jwT| / |1 - a e^-jwT|
    w = 2.0 * np.pi * ARM_MODE_HZ / rate_hz
    d_scale = np.abs(1.0 - np.exp(-1j * w)) * _accumulator_gain(a, rate_hz)
    pose_d = (g["k_pa"] * g["k_dp"] + g["k_da"] * g["k_pp"]) * d_scale
    bad, j = worst(pose_d, np.full(N_CABLES, POSE_D_DYNAMIC_LIMIT))
    if bad.any():
        out.append(f"k_pa * k_dp + k_da * k_pp = {_g(pose_d[j] / d_scale[j])}"
                   f"{on(bad, 'k_pa', 'k_dp', 'k_da', 'k_pp', 'k_ia', 'rho')}"
                   + ("" if abs(a[j] - 1.0) < 1e-9 else f" (as {_g(pose_d[j])} for k_ia + rho = {_g(a[j])})")
                   + f" is above {POSE_D_DYNAMIC_LIMIT}: inside the integrator the derivative terms act as a "
                   f"proportional gain on the measured angles, and on the least-damped simulated plant the "
                   f"pose loop swung from 0.3 on (0.5: by 4 N)")

    force = g["k_pa"] * g["k_pf"]
    if gains.force_error == "cable":
        limit, what = CABLE_FORCE_DYNAMIC_LIMIT, ("the per-cable force loop (force_error = cable) also moves "
                                                  "the arm: on the simulated plants it swung or tripped from "
                                                  "1e-6 m/N on")
    else:
        limit, what = FORCE_DYNAMIC_LIMIT, ("the joint common-mode force loop began to swing there on the prototype "
                                            "simulator, whose transducers lag 2 ms (by 6 N at 1e-5 m/N)")
    bad, j = worst(force, np.full(N_CABLES, limit))
    if bad.any():
        out.append(f"k_pa * k_pf = {_g(force[j])} m/N{on(bad, 'k_pa', 'k_pf')} is above {_g(limit)} m/N "
                   f"(a loop gain K_PA K_PF EA/l of {_g(force[j] * NOMINAL_CABLE_STIFFNESS.max())} per period on "
                   f"the stiffest cable): {what}")

    force_d = g["k_pa"] * g["k_df"] + g["k_da"] * g["k_pf"]
    bad, j = worst(force_d, np.full(N_CABLES, FORCE_D_DYNAMIC_LIMIT))
    if bad.any():
        out.append(f"k_pa * k_df + k_da * k_pf = {_g(force_d[j])} m/N{on(bad, 'k_pa', 'k_df', 'k_da', 'k_pf')} "
                   f"is above {_g(FORCE_D_DYNAMIC_LIMIT)} m/N: on the cable's stiffness the derivative term "
                   f"amplifies the transducer noise up to the clamp; on the prototype simulator the force loop "
                   f"chattered by 2-4 N from 1e-4 m/N on (Table 1's 5e-4)")

    travel = DRIVE_MAX_SPEED / rate_hz
    for name in ("e1_clamp", "e2_clamp"):
        bad, j = worst(g[name], np.full(N_CABLES, travel))
        if bad.any():
            out.append(f"{name} = {_g(g[name][j])} m{on(bad, name)} is more than a drive travels in one "
                       f"period at {_g(rate_hz)} Hz ({_g(travel)} m at {DRIVE_MAX_SPEED} m/s): it bounds "
                       f"nothing, and one bad sample can step a cable")

    step = (g["k_pa"] + 2.0 * g["k_da"]) * (g["e1_clamp"] + g["e2_clamp"])
    bad, j = worst(step, np.full(N_CABLES, travel))
    if bad.any():
        out.append(f"(k_pa + 2 k_da) (e1_clamp + e2_clamp) = {_g(step[j])} m"
                   f"{on(bad, 'k_pa', 'k_da', 'e1_clamp', 'e2_clamp')}: one period's input to the "
                   f"accumulator can exceed what a drive travels in a period ({_g(travel)} m at "
                   f"{_g(rate_hz)} Hz), so the clamps no longer bound the command's step")

    steady = g["k_pa"] * (1.0 - g["rho"]) * (g["e1_clamp"] + g["e2_clamp"]) / np.maximum(1.0 - a, 1e-300)
    bad = (a < 1.0 - 1e-9) & (steady < OPEN_LOOP_CORRECTION)
    if bad.any():
        j = int(np.argmin(np.where(bad, steady, np.inf)))
        out.append(f"k_ia + rho = {_g(a[j])}{on(bad, 'k_ia', 'rho')} < 1: the accumulator of eq 33 leaks, "
                   f"so its steady correction stays below k_pa (1 - rho) (e1_clamp + e2_clamp) / "
                   f"(1 - k_ia - rho) = {_g(steady[j] * 1e3)} mm, less than the ~{_g(OPEN_LOOP_CORRECTION * 1e3)} "
                   f"mm of cable the open-loop errors need: they are reduced, not removed "
                   f"(K_IA = 1 - rho makes it the integrator of section 5.2)")
    return out
