"""Identification of an as-built robot (model.calibration) on data simulated from a known
perturbed model: it recovers what the data determine, within the reported uncertainties, and
reports (and leaves at nominal) what they do not."""

import numpy as np
import pytest

from model import calibration as cal
from model.calibration import CalibrationData, identify
from model.params import RobotParams


def truth_vector(rng, per_hole: bool = False) -> np.ndarray:
    """A seeded as-built robot: each parameter one typical error (GROUPS) at random; the hole
    plays positive; the holes' own errors zero unless ``per_hole``."""
    x = rng.normal(0.0, 1.0, len(cal.parameter_names()))
    x[cal.SLICES["hole_plays"]] = np.abs(x[cal.SLICES["hole_plays"]])
    if not per_hole:
        x[cal.SLICES["hole_radii"]] = x[cal.SLICES["hole_angles"]] = 0.0
    return x


def simulate(x_true, params, rng, n=80, motor_noise=1e-6, angle_noise=5e-6):
    """Static poses within +-0.4 rad, tensions 8-40 N; the readings of the perturbed robot, each
    averaged at rest (the angle sensors' 5e-5 rad noise over 0.5 s of 2 ms samples: 5e-6 rad)."""
    q = rng.uniform(-0.4, 0.4, (n, 6, 2))
    tensions = rng.uniform(8.0, 40.0, (n, 18))
    sizes = cal._sizes()
    model = cal._Model(CalibrationData(q, tensions, np.zeros((n, 18))), params)
    v = model.nominal + x_true * sizes
    a_off, a_scale = v[cal.SLICES["angle_offsets"]].reshape(6, 2), v[cal.SLICES["angle_scales"]].reshape(6, 2)
    sensed = q * (1 + a_scale) + a_off + rng.normal(0, angle_noise, q.shape)
    # the motors of the true robot at the true angles: the model's prediction from the exact sensing
    exact = cal._Model(CalibrationData(q * (1 + a_scale) + a_off, tensions, np.zeros((n, 18))), params)
    motors = exact.predict(x_true) + rng.normal(0, motor_noise, (n, 18))
    return CalibrationData(sensed, tensions, motors)


@pytest.fixture(scope="module")
def case():
    """A robot perturbed in every parameter by its typical error, identified from 80 poses."""
    rng = np.random.default_rng(11)
    params = RobotParams()
    x_true = truth_vector(rng)
    x_true[cal.SLICES["disc_offsets"]] = 0.0   # static data cannot determine them (reported below)
    data = simulate(x_true, params, rng)
    return params, x_true, data, identify(data, params)


def test_it_recovers_what_the_data_determine_within_the_uncertainties(case):
    params, x_true, data, result = case
    true_values = cal._Model(data, params).nominal + x_true * cal._sizes()
    found = [k for k, e in enumerate(result.estimates) if e.identified]
    assert len(found) >= 84, [e.name for e in result.not_identified if "per_hole" not in e.not_identified]
    plays = [k for k, n in enumerate(cal.parameter_names()) if n.startswith("hole_plays")]
    assert set(plays) <= set(found)
    z = np.array([(result.estimates[k].value - true_values[k]) / result.estimates[k].std for k in found])
    assert np.abs(z).max() < 4.5 and 0.4 < np.sqrt(np.mean(z ** 2)) < 1.8, np.round(z, 1)
    # the identified ones are known far better than before: most to a tenth of their typical error
    rel = np.array([result.estimates[k].std for k in found]) / cal._sizes()[found]
    assert np.median(rel) < 0.15
    # the residual falls from the as-built errors' size to the noise's
    assert result.residual_rms_nominal > 20 * result.residual_rms and result.residual_rms < 3e-6
    assert result.rank == 90 and 10 < result.condition < 1e5           # the 102 less the 12 disc offsets


def test_what_it_cannot_separate_is_reported_and_left_at_nominal(case):
    params, _, _, result = case
    missing = {e.name: e for e in result.not_identified}
    offsets = [n for n in cal.parameter_names() if n.startswith("disc_offsets")]
    assert set(offsets) <= set(missing)
    for e in missing.values():
        assert e.value == e.nominal and e.std is None and "left at nominal" in e.not_identified
    assert "fits the same data exactly" in missing[offsets[0]].not_identified
    assert np.all(np.asarray(result.params.disc_geometry.offsets) == params.disc_offset)


def test_a_second_set_of_disc_offsets_fits_the_same_data_exactly(params):
    """Why the offsets are not identified: from noiseless data of a robot with disc offset
    errors, a free fit reaches zero residual at other offsets."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(11)
    x_true = truth_vector(rng)
    data = simulate(x_true, params, rng, motor_noise=0.0, angle_noise=0.0)
    model = cal._Model(data, params)
    fit = least_squares(lambda x: (model.predict(x) - data.motors).ravel(), np.zeros(len(x_true)), method="trf",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    assert np.sqrt(np.mean(fit.fun ** 2)) < 1e-12                  # an exact fit...
    offsets = cal.SLICES["disc_offsets"]
    assert np.abs(fit.x[offsets] - x_true[offsets]).max() > 0.5      # ... at other disc offsets


def test_the_calibrated_model_predicts_poses_it_never_saw(case):
    params, x_true, _, result = case
    fresh = simulate(x_true, params, np.random.default_rng(99), n=30)
    err_nominal = np.abs(open_loop_motors(fresh, params) - fresh.motors).max()
    err_calibrated = np.abs(open_loop_motors(fresh, result.params) - fresh.motors).max()
    assert err_calibrated < 1e-5 and err_calibrated < err_nominal / 10, (err_nominal, err_calibrated)


def open_loop_motors(data: CalibrationData, p: RobotParams) -> np.ndarray:
    """The open-loop motor positions (n, 18) m the model ``p`` commands for the data's sensed
    angles and tensions (the sensors' readings corrected by ``p``'s sensor calibration), as
    the control loop computes them: L_T = C_s(A) - C_s(0), C_s(0) its ``cable_zero_lengths``."""
    from model.control import open_loop_command
    from model.kinematics import cable_path_lengths, cable_zero_lengths

    q = p.sensor_calibration.true_angles(data.angles) if p.sensor_calibration else data.angles
    zero = cable_zero_lengths(p)
    return np.array([open_loop_command(cable_path_lengths(qk, p) - zero, t, p) for qk, t in zip(q, data.forces)])


def test_the_weakly_determined_keep_the_combination_the_data_fix():
    """per_hole from 80 poses: some parameters (20) are fixed only in combination. Their MAP values
    are kept, so the model predicts unseen poses to a few um; setting them to nominal after the
    fit (as an earlier rule did) left 61 um here, the nominal model 1.2 mm."""
    params = RobotParams()
    rng = np.random.default_rng(21)
    x_true = truth_vector(rng, per_hole=True)
    x_true[cal.SLICES["disc_offsets"]] = 0.0
    result = identify(simulate(x_true, params, rng, n=80), params, per_hole=True)
    assert len(result.weakly_determined) >= 10
    assert all(e.std is not None and e.value != e.nominal for e in result.weakly_determined)
    fresh = simulate(x_true, params, np.random.default_rng(99), n=40)
    err_nominal = np.abs(open_loop_motors(fresh, params) - fresh.motors).max()
    err_calibrated = np.abs(open_loop_motors(fresh, result.params) - fresh.motors).max()
    assert err_nominal > 1e-3 and err_calibrated < 15e-6, (err_nominal, err_calibrated)


def test_each_hole_s_own_position_is_recovered_within_its_uncertainty(params):
    """per_hole: the 252 hole positions a cable runs through join the fit; what it identifies
    is within its reported uncertainty, the empty holes are reported as such."""
    rng = np.random.default_rng(21)
    x_true = truth_vector(rng, per_hole=True)
    x_true[cal.SLICES["disc_offsets"]] = 0.0
    data = simulate(x_true, params, rng, n=80)
    result = identify(data, params, per_hole=True)
    true_values = cal._Model(data, params).nominal + x_true * cal._sizes()
    fitted = [k for k, e in enumerate(result.estimates) if e.not_identified is None]
    found = [k for k in fitted if result.estimates[k].identified]
    holes = [k for k in found if cal.parameter_names()[k].startswith(("hole_radii", "hole_angles"))]
    assert len(holes) >= 150 and len(found) >= 300
    # every fitted value, the weakly determined too, is within its reported uncertainty
    z = np.array([(result.estimates[k].value - true_values[k]) / result.estimates[k].std for k in fitted])
    assert np.abs(z).max() < 4.5 and 0.6 < np.sqrt(np.mean(z ** 2)) < 1.5
    empty = [e for e in result.not_identified if e.not_identified.startswith("no cable runs")]
    assert len(empty) == 2 * 2 * (6 * 18 - 63)                  # 45 empty holes on each side, radius and angle
    assert result.residual_rms < 0.2 * result.residual_rms_nominal


def test_bad_data_are_refused_naming_the_array():
    with pytest.raises(ValueError, match="angles must have shape"):
        CalibrationData(np.zeros((10, 6)), np.zeros((10, 18)), np.zeros((10, 18)))
    with pytest.raises(ValueError, match="too few"):
        CalibrationData(np.zeros((3, 6, 2)), np.zeros((3, 18)), np.zeros((3, 18)))
    bad = np.zeros((10, 18))
    bad[2, 4] = np.nan
    with pytest.raises(ValueError, match="forces has a non-finite"):
        CalibrationData(np.zeros((10, 6, 2)), bad, np.zeros((10, 18)))


def test_the_analytic_jacobian_is_the_model_s_derivative(params):
    """_Model.jacobian against central differences of predict, every parameter of a perturbed
    robot (the per-hole ones and the disc offsets included)."""
    rng = np.random.default_rng(3)
    x = truth_vector(rng, per_hole=True)
    model = cal._Model(simulate(x, params, rng, n=12), params)
    which = np.arange(len(x))
    analytic = model.jacobian(x, which)
    numeric = np.empty_like(analytic)
    for k in which:
        step = np.zeros_like(x)
        step[k] = 1e-6
        numeric[:, k] = ((model.predict(x + step) - model.predict(x - step)) / 2e-6).ravel()
    scale = np.abs(numeric).max(axis=0) + 1e-12
    assert np.all(np.abs(analytic - numeric).max(axis=0) <= 1e-4 * scale)
