"""Control laws of section 5 as pure functions: eqs 29-34, clamps, bumpless switching."""

import numpy as np
import pytest
from pydantic import ValidationError

from model import dynamics, kinematics
from model.cables import cable_free_lengths
from model.control import CableController, ControlMode, open_loop_command
from model.gains import PAPER_GAINS, TUNED_GAINS, ControlGains


def test_open_loop_is_theory_length_minus_the_elastic_preload(params):
    a = np.zeros((6, 2))
    a[5, 0] = np.radians(20)
    theory = kinematics.cable_lengths(a, params) - kinematics.cable_zero_lengths(params)
    tensions = dynamics.static_tensions(a, params).tensions
    cmd = open_loop_command(theory, tensions, params)
    stretch = tensions * cable_free_lengths(params) / params.cable_axial_stiffness
    np.testing.assert_allclose(cmd, theory - stretch)
    ctl = CableController(params, TUNED_GAINS, ControlMode.OPEN)
    np.testing.assert_allclose(ctl.update(theory, theory + 1e-3, tensions, tensions + 5), cmd)


def test_pose_loop_follows_eq_30_with_its_clamp(params):
    gains = ControlGains(k_pp=0.04, k_dp=0.5, e2_clamp=2e-5, k_pa=1.0, k_da=0.0, k_ia=0.0, rho=0.0, preload=False)
    ctl = CableController(params, gains, ControlMode.SINGLE)
    theory = np.zeros(18)
    d1 = np.full(18, -1e-4)          # measured shorter than desired: pay out
    d1[3] = 1e-2                     # a large error: clamped
    out1 = ctl.update(theory, d1, np.zeros(18), np.zeros(18))
    e2 = np.clip(0.04 * (theory - d1), -2e-5, 2e-5)
    np.testing.assert_allclose(out1, e2)
    assert out1[3] == pytest.approx(-2e-5) and out1[0] == pytest.approx(4e-6)
    d2 = np.full(18, -0.5e-4)
    out2 = ctl.update(theory, d2, np.zeros(18), np.zeros(18))
    dl, dl_prev = theory - d2, theory - d1
    np.testing.assert_allclose(out2, np.clip(0.04 * dl + 0.5 * (dl - dl_prev), -2e-5, 2e-5))


def test_force_loop_acts_only_in_dual_mode(params):
    gains = ControlGains(k_pf=1e-6, k_df=0.0, e1_clamp=1e-4, k_pp=0.0, k_dp=0.0, k_pa=1.0, k_da=0.0,
                         k_ia=0.0, rho=0.0, preload=False)
    measured = np.full(18, 12.0)
    desired = np.full(18, 10.0)
    single = CableController(params, gains, ControlMode.SINGLE).update(np.zeros(18), np.zeros(18), desired, measured)
    dual = CableController(params, gains, ControlMode.DUAL).update(np.zeros(18), np.zeros(18), desired, measured)
    np.testing.assert_allclose(single, 0.0)
    np.testing.assert_allclose(dual, 2e-6)            # too much tension: pay out (eq 29)


def test_weighted_pid_recursion_of_eqs_32_33(params):
    gains = ControlGains(k_pf=0.0, k_df=0.0, k_pp=1.0, k_dp=0.0, e2_clamp=1e-4, k_pa=0.8, k_da=0.3, k_ia=0.2,
                         rho=0.01, preload=False)
    ctl = CableController(params, gains, ControlMode.SINGLE)
    rng = np.random.default_rng(3)
    s_prev, es_prev = np.zeros(18), np.zeros(18)
    for _ in range(5):
        err = rng.normal(0, 1e-5, 18)
        out = ctl.update(err, np.zeros(18), np.zeros(18), np.zeros(18))
        e_s = err
        expected = 0.8 * e_s + 0.3 * (e_s - es_prev) + 0.2 * s_prev
        np.testing.assert_allclose(out - err, expected, atol=1e-18)     # L_s = L_T + E (eq 34)
        s_prev, es_prev = expected + 0.01 * s_prev, e_s


def test_tuned_gains_integrate_and_paper_gains_leak(params):
    """A constant pose error: the tuned law integrates it, Table 1's saturates near K_PA e/(1-K_IA-rho)."""
    theory = np.zeros(18)
    measured = np.full(18, -1e-3)            # 1 mm short
    out = {}
    for name, gains in (("paper", PAPER_GAINS), ("tuned", TUNED_GAINS)):
        ctl = CableController(params, gains.model_copy(update={"preload": False}), ControlMode.SINGLE)
        for _ in range(500):
            cmd = ctl.update(theory, measured, np.zeros(18), np.zeros(18))
        out[name] = cmd[0]
    assert out["paper"] < 5e-5                 # bounded: a few hundredths of a mm
    expected = 500 * min(TUNED_GAINS.k_pp * 1e-3, TUNED_GAINS.e2_clamp)
    assert out["tuned"] > 0.95 * expected      # keeps accumulating: 500 periods x K_PP x 1 mm


def test_mode_switch_is_bumpless(params):
    a = np.zeros((6, 2))
    a[3, 1] = 0.2
    theory = kinematics.cable_lengths(a, params) - kinematics.cable_zero_lengths(params)
    tensions = dynamics.static_tensions(a, params).tensions
    ctl = CableController(params, TUNED_GAINS, ControlMode.OPEN)
    current = ctl.update(theory, theory, tensions, tensions) + 3e-4     # motors somewhere else
    for mode in (ControlMode.DUAL, ControlMode.SINGLE, ControlMode.OPEN, ControlMode.DUAL):
        ctl.set_mode(mode, current, theory, tensions)
        nxt = ctl.update(theory, theory, tensions, tensions)
        assert np.abs(nxt - current).max() < 2.5e-5, mode    # at most one clamped step
        current = nxt


@pytest.mark.parametrize("field, value, message", [
    ("k_pp", [0.1] * 17, "give one value or 18"),
    ("rho", -0.5, "must be >= 0"),
    ("k_pf", float("nan"), "must be finite"),
])
def test_gains_are_validated(field, value, message):
    with pytest.raises(ValidationError, match=message):
        ControlGains(**{field: value})


def test_gains_per_cable(params):
    gains = ControlGains(k_pa=[1.0] * 9 + [0.5] * 9)
    assert gains.arrays()["k_pa"][12] == 0.5
