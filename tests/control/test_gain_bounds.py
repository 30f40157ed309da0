"""Bounds on the gains of ControlGains (issue 11, item 7): refused with the gain, the value, the
bound and why; both presets valid; the static-loop bounds checked against the loop itself."""

import json

import numpy as np
import pytest
from pydantic import ValidationError

from model.cables import cable_stiffnesses
from model.control import CableController, ControlMode
from model.gains import (DRIVE_MAX_SPEED, GAIN_BOUNDS, GAIN_PRESETS, MAX_PERIOD_TRAVEL, NOMINAL_CABLE_STIFFNESS,
                         NOMINAL_RATE_HZ, PAPER_GAINS, TUNED_GAINS, ControlGains, gain_bounds_json, gain_warnings,
                         static_loop_limit)
from model.params import N_CABLES

TUNED = TUNED_GAINS.model_dump()


def refused(**gains) -> str:
    with pytest.raises(ValidationError) as exc:
        ControlGains(**gains)
    return str(exc.value)


# ---------------------------------------------------------------------------- the issue's values
@pytest.mark.parametrize("field, value, words", [
    ("k_pa", 1e6, ["k_pa = 1e+06 must be <= 3", "Table 1"]),
    ("k_ia", 5, ["k_ia = 5 must be <= 1", "grows geometrically"]),
    ("e1_clamp", 1, ["e1_clamp = 1 m must be <= 0.0001 m", "one period", "step a cable"]),
])
@pytest.mark.parametrize("base", [{}, TUNED], ids=["alone", "merged-into-tuned"])
def test_the_issue_values_are_refused_naming_the_gain_the_bound_and_why(field, value, words, base):
    with pytest.raises(ValidationError) as exc:
        ControlGains(**{**base, field: value})
    assert exc.value.errors()[0]["loc"] == (field,)
    for w in words:
        assert w in str(exc.value)


def test_both_presets_validate():
    assert set(GAIN_PRESETS) >= {"paper", "tuned"}
    for name, gains in GAIN_PRESETS.items():
        assert ControlGains.model_validate(gains.model_dump()) == gains, name
        for field, b in gain_bounds_json().items():
            v = np.asarray(getattr(gains, field))
            assert np.all(v > b["min"] if b["min_exclusive"] else v >= b["min"]) and np.all(v <= b["max"]), (name, field)


def test_k_ia_plus_rho_above_one_is_refused():
    msg = refused(k_ia=0.5, rho=0.7)
    assert "k_ia + rho = 1.2 > 1: the accumulator S_E of eq 33 grows geometrically even with zero error" in msg
    ControlGains(k_ia=0.99, rho=0.01)                 # the integrator itself (tuned) is the limit
    ControlGains(k_ia=1.0, rho=0.0)
    k_ia = [0.99] * N_CABLES
    k_ia[4] = 1.0
    assert "k_ia + rho = 1.01 > 1 on C5:" in refused(k_ia=k_ia, rho=0.01)


def test_a_per_cable_list_with_one_bad_element_names_that_cable():
    k_pp = [0.008] * N_CABLES
    k_pp[10] = 2.5
    msg = refused(**{**TUNED, "k_pp": k_pp})
    assert "k_pp on C11 = 2.5 must be <= 2" in msg
    assert "C10" not in msg and "C12" not in msg
    k_df = [0.0] * N_CABLES
    k_df[2] = -1e-5
    assert "k_df on C3 = -1e-05 m/N must be >= 0 m/N" in refused(k_df=k_df)
    clamp = [2e-5] * N_CABLES
    clamp[17] = 0.0
    assert "e2_clamp on C18 = 0 m must be > 0 m" in refused(e2_clamp=clamp)


def _context(name: str) -> dict:
    """Tuned gains, adjusted so that ``name``'s own bound, not a combination, is the one that binds."""
    g = dict(TUNED)
    if name in ("k_pp", "k_pf"):
        g["k_pa"] = 0.5                    # K_PA K_PP = 1 and K_PA K_PF EA/l = 1 at their maxima
    if name == "k_ia":
        g["rho"] = 0.0
    if name == "rho":
        g["k_ia"] = 0.0
    return g


@pytest.mark.parametrize("name", list(GAIN_BOUNDS))
def test_a_value_just_inside_each_bound_is_accepted_and_just_outside_refused(name):
    b = GAIN_BOUNDS[name]
    g = _context(name)
    eps = 1e-6 * b.max
    lows = ([b.min + eps], [b.min]) if b.min_exclusive else ([b.min, b.min + eps], [b.min - eps])
    for inside in (*lows[0], b.max - eps, b.max):
        assert getattr(ControlGains(**{**g, name: inside}), name) == inside
        assert getattr(ControlGains(**{**g, name: [inside] * N_CABLES}), name) == (inside,) * N_CABLES
    for outside in (*lows[1], b.max + eps):
        msg = refused(**{**g, name: outside})
        assert msg.count(f"{name} = ") == 1 and b.reason in msg, msg


def test_combinations_beyond_the_static_loop_limit_are_refused():
    limit = float(static_loop_limit(0.99, 0.01))                  # 2 / 1.01 for the integrator
    assert limit == pytest.approx(2 / 1.01)
    ControlGains(**{**TUNED, "k_pp": 0.99 * limit})
    assert "k_pa * k_pp = 1.99 must be < (1 + k_ia + rho)/(1 + rho) = 1.98" in refused(**{**TUNED, "k_pp": 1.99})
    assert "k_pa * k_pp = 2.5" in refused(**{**TUNED, "k_pa": 2.5, "k_pp": 1.0})
    # Table 1's leaky accumulator lowers the limit to (1 + 0.21)/1.01
    paper = PAPER_GAINS.model_dump()
    ControlGains(**{**paper, "k_pp": 1.19})
    assert "= 1.198" in refused(**{**paper, "k_pp": 1.2})
    # the force loop: K_PA K_PF EA/l on the stiffest cables, C1, C7 and C13
    k_max = NOMINAL_CABLE_STIFFNESS.max()
    ControlGains(**{**TUNED, "k_pf": 0.99 * limit / k_max})
    msg = refused(**{**TUNED, "k_pf": 1.01 * limit / k_max})
    assert "k_pa * k_pf * EA/l" in msg and "on C1 must be < " in msg and "(exceeded on C1, C7, C13)" in msg
    # a larger K_PF is fine on a softer cable, per cable
    k_pf = [1e-7] * N_CABLES
    k_pf[5] = 1.01 * limit / k_max                                 # C6 is the softest, long cable
    ControlGains(**{**TUNED, "k_pa": 0.5, "k_pf": k_pf})
    k_pa = [0.5] * N_CABLES
    k_pa[5] = 3.0
    assert "on C6 must be < " in refused(**{**TUNED, "k_pa": k_pa, "k_pf": k_pf})


def test_model_copy_with_an_update_is_validated():
    with pytest.raises(ValidationError, match="k_ia = 5 must be <= 1"):
        TUNED_GAINS.model_copy(update={"k_ia": 5})
    assert TUNED_GAINS.model_copy(update={"k_pp": 0.004}).k_pp == 0.004
    assert TUNED_GAINS.model_copy() == TUNED_GAINS


def test_the_bounds_as_json_for_the_api():
    data = json.loads(json.dumps(gain_bounds_json()))
    assert list(data) == ["k_pf", "k_df", "e1_clamp", "k_pp", "k_dp", "e2_clamp", "k_pa", "k_da", "k_ia", "rho"]
    assert set(data) == set(ControlGains.model_fields) - {"preload", "force_error"}
    for name, b in data.items():
        assert set(b) == {"min", "max", "unit", "reason", "min_exclusive"}, name
        assert b["min"] < b["max"] and b["reason"], name
    assert data["e1_clamp"] == {"min": 0.0, "max": MAX_PERIOD_TRAVEL, "unit": "m", "min_exclusive": True,
                                "reason": GAIN_BOUNDS["e1_clamp"].reason}
    assert data["k_pf"]["unit"] == "m/N" and data["k_pp"]["unit"] == ""


def test_the_robot_dependent_numbers_come_from_the_robot_and_the_drives():
    from backend.control.loop import LoopConfig
    from drivers.sim.config import MotorConfig
    from model.params import RobotParams

    assert DRIVE_MAX_SPEED == MotorConfig().max_speed and NOMINAL_RATE_HZ == LoopConfig().rate_hz
    assert MAX_PERIOD_TRAVEL == pytest.approx(1e-4)                 # 0.1 mm per 2 ms period
    np.testing.assert_allclose(NOMINAL_CABLE_STIFFNESS, cable_stiffnesses(RobotParams()))
    assert NOMINAL_CABLE_STIFFNESS.max() == pytest.approx(8.67e4, rel=1e-3)          # C1: 0.46 m of cable
    assert GAIN_BOUNDS["k_pf"].max == pytest.approx(2 / NOMINAL_CABLE_STIFFNESS.max())


# ---------------------------------------------------------------------------- warnings
def test_gain_warnings_flag_the_pose_gain_beyond_the_measured_dynamic_limit():
    assert gain_warnings(TUNED_GAINS) == []
    w = gain_warnings(TUNED_GAINS.model_copy(update={"k_pp": 0.02}))
    assert len(w) == 1 and "k_pa * k_pp = 0.02" in w[0] and "0.016" in w[0], w
    assert gain_warnings(TUNED_GAINS.model_copy(update={"k_pp": 0.014})) == []
    assert gain_warnings(TUNED_GAINS.model_copy(update={"k_pa": 2.0, "k_pp": 0.01})) != []
    # a leaky accumulator lowers the accumulator's gain at the arm's mode: the same K_PP passes
    assert not any("k_pa * k_pp" in x for x in gain_warnings(TUNED_GAINS.model_copy(update={"k_ia": 0.79,
                                                                                           "k_pp": 0.02})))


def test_gain_warnings_on_the_paper_preset_explain_its_leak():
    w = gain_warnings(PAPER_GAINS)
    assert any("k_ia + rho = 0.21" in x and "leaks" in x for x in w), w
    assert not any("k_pa * k_pp" in x for x in w)


def test_gain_warnings_at_another_rate_name_the_clamp_and_the_faster_integrator():
    assert not any("clamp" in x for x in gain_warnings(TUNED_GAINS, rate_hz=1000.0))     # 0.02 mm < 0.05 mm
    w = gain_warnings(TUNED_GAINS.model_copy(update={"e1_clamp": 8e-5}), rate_hz=1000.0)
    assert any("e1_clamp = 8e-05 m" in x and "5e-05 m" in x for x in w), w
    # the same K_PP per period integrates twice as fast per second at 1 kHz: its limit halves
    slow = TUNED_GAINS.model_copy(update={"k_pp": 0.012})
    assert gain_warnings(slow) == []
    assert any("k_pa * k_pp = 0.012" in x and "1000 Hz" in x for x in gain_warnings(slow, rate_hz=1000.0))


# ---------------------------------------------------------------------------- the physics
def _static_pose_loop(gains: ControlGains, periods: int = 1500, offset: float = 1e-6) -> np.ndarray:
    """The single loop on a static, unit-gain plant: the hole distance follows the motor
    command of the previous period (D_F = L_s' + offset). Returns the pose errors (periods, 18)."""
    from model.params import RobotParams

    ctl = CableController(RobotParams(), gains, ControlMode.SINGLE)
    zero = np.zeros(N_CABLES)
    command, errors = zero.copy(), []
    for _ in range(periods):
        measured = command + offset
        errors.append(-measured)                     # Delta L = L_T - D_F with L_T = 0
        command = ctl.update(zero, measured, zero, zero)
    return np.array(errors)


def _static_force_loop(gains: ControlGains, periods: int = 1500, mismatch: float = 0.1) -> np.ndarray:
    """The dual loop with K_PP = 0 on a static spring plant: each cable is a spring of its own
    stiffness EA/l on a rigid anchor (T_F = T0 + mismatch - EA/l L_s'). Returns T_F - T_T."""
    from model.params import RobotParams

    ctl = CableController(RobotParams(), gains, ControlMode.DUAL)
    zero, desired = np.zeros(N_CABLES), np.full(N_CABLES, 10.0)
    command, errors = zero.copy(), []
    for _ in range(periods):
        measured = desired + mismatch - NOMINAL_CABLE_STIFFNESS * command
        errors.append(measured - desired)
        command = ctl.update(zero, zero, desired, measured)
    return np.array(errors)


def _settles(errors: np.ndarray) -> np.ndarray:
    """Per cable: has the error stopped changing (a stable loop, leaky or integrating)?"""
    steps = np.abs(np.diff(errors, axis=0))
    return steps[-100:].max(axis=0) < 1e-6 * steps[0]


def _grows(errors: np.ndarray) -> np.ndarray:
    """Per cable: does the error swing period by period at an amplitude far above its first step?"""
    steps = np.diff(errors, axis=0)
    alternating = np.all(np.sign(steps[-20:-1]) == -np.sign(steps[-19:]), axis=0)
    return alternating & (np.abs(steps[-100:]).max(axis=0) > 10 * np.abs(steps[0]))


@pytest.mark.parametrize("k_ia, rho, k_da, k_dp", [
    (0.99, 0.01, 0.0, 0.0),          # tuned: an integrator
    (0.2, 0.01, 0.0, 0.0),           # Table 1's leaky accumulator
    (0.0, 0.0, 0.0, 0.0),            # a proportional law
    (0.99, 0.01, 0.3, 0.5),          # with derivative terms: beyond the bound they cannot save it
])
def test_the_pose_bound_is_where_the_loop_diverges_on_a_static_unit_plant(k_ia, rho, k_da, k_dp):
    limit = float(static_loop_limit(k_ia, rho))
    k_pa = 1.5                                       # every gain inside its own range: the product binds
    gains = {**TUNED, "preload": False, "k_pa": k_pa, "k_ia": k_ia, "rho": rho, "k_da": k_da, "k_dp": k_dp,
             "e2_clamp": 1e-4}
    above = {**gains, "k_pp": 1.03 * limit / k_pa}
    with pytest.raises(ValidationError, match=f"k_pa \\* k_pp = {1.03 * limit:.4g} must be < "):
        ControlGains(**above)
    errors = _static_pose_loop(ControlGains.model_construct(**above))      # past validation on purpose
    assert _grows(errors).all()                      # at half the control rate, up to the clamp
    if k_da == k_dp == 0.0:                          # without derivative terms the bound is exact
        below = ControlGains(**{**gains, "k_pp": 0.97 * limit / k_pa})
        assert _settles(_static_pose_loop(below)).all()


def test_the_force_bound_is_where_the_loop_diverges_on_the_stiffest_cable():
    limit = float(static_loop_limit(0.99, 0.01))
    k_max, k_pa = NOMINAL_CABLE_STIFFNESS.max(), 1.5
    gains = {**TUNED, "preload": False, "k_pa": k_pa, "k_pp": 0.0, "force_error": "cable", "e1_clamp": 1e-4}
    below = ControlGains(**{**gains, "k_pf": 0.97 * limit / (k_pa * k_max)})
    assert _settles(_static_force_loop(below)).all()
    above = {**gains, "k_pf": 1.03 * limit / (k_pa * k_max)}
    with pytest.raises(ValidationError, match="exceeded on C1, C7, C13"):
        ControlGains(**above)
    grows = _grows(_static_force_loop(ControlGains.model_construct(**above)))
    stiffest = np.isclose(NOMINAL_CABLE_STIFFNESS, k_max)
    assert grows[stiffest].all() and not grows[~stiffest].any()     # the softer cables still settle
