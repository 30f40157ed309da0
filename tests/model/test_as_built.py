"""The model on an as-built robot: per-disc hole circles, clockings and offsets
(``RobotParams.disc_geometry``) in the cable kinematics, the inverse dynamics and the exports,
against the literal geometry, finite differences, Pinocchio and MuJoCo."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from pydantic import ValidationError

from model import dynamics as dyn
from model import export
from model import kinematics as kin
from model.params import DiscGeometry, RobotParams
from tests.conftest import random_angles


def as_built(params: RobotParams, seed: int = 3) -> RobotParams:
    """``params`` with seeded disc errors of the prototype's sizes (0.1 mm offsets, 0.45 mm
    circle radii, 0.01 rad clockings, and each hole 0.2 mm and 0.01 rad off)."""
    rng = np.random.default_rng(seed)
    d, r = params.disc_offset, params.hole_circle_radius
    geometry = DiscGeometry(offsets=(d + rng.normal(0, 1e-4, (6, 2))).tolist(),
                            radii=(r + rng.normal(0, 4.5e-4, (6, 2))).tolist(),
                            clockings=rng.normal(0, 0.01, (6, 2)).tolist(),
                            hole_radius_errors=rng.normal(0, 2e-4, (6, 2, 18)).tolist(),
                            hole_angle_errors=rng.normal(0, 0.01, (6, 2, 18)).tolist())
    return params.model_copy(update={"disc_geometry": geometry})


@pytest.fixture(scope="module")
def built(params) -> RobotParams:
    return as_built(params)


def literal_segments(angles: np.ndarray, p: RobotParams) -> np.ndarray:
    """s_ij (6, 18) from the link frames and the hole sites in each link's frame (export)."""
    pose = kin.pose_from_angles(angles, p)
    origins = np.vstack([np.zeros(3), pose.joint_centers[:-1]])     # Link_i's frame origin: O_mi (Link_0: 0)
    p_sites, d_sites = export.hole_site_positions(p)
    out = np.empty((6, 18))
    for i in range(6):                                               # joint i + 1: Link_i -> Link_(i+1)
        dist = origins[i] + d_sites[i] @ pose.link_frames[i].T
        prox = origins[i + 1] + p_sites[i + 1] @ pose.link_frames[i + 1].T
        out[i] = np.linalg.norm(prox - dist, axis=1)
    return out


def test_the_nominal_geometry_spelled_out_is_the_default(params, rng):
    spelled = params.model_copy(update={"disc_geometry": DiscGeometry.nominal(params)})
    for a in random_angles(rng, params, n=10):
        np.testing.assert_allclose(kin.segment_lengths(a, spelled), kin.segment_lengths(a, params), atol=1e-15)
    assert np.allclose(export.hole_site_positions(spelled)[1], export.hole_site_positions(params)[1])


def test_hole_distances_on_the_as_built_discs_are_the_literal_ones(built, params, rng):
    for a in random_angles(rng, built, n=20):
        s = kin.segment_lengths(a, built)
        np.testing.assert_allclose(s, literal_segments(a, built), atol=1e-13)
        assert np.abs(s - kin.segment_lengths(a, params)).max() > 1e-5     # the errors change them


def test_the_pose_s_holes_are_the_as_built_ones(built, rng):
    """pose_from_angles (eqs 4-6, literal) places the as-built holes: their distances across each
    joint are the kernels' hole distances."""
    for a in random_angles(rng, built, n=10):
        pose = kin.pose_from_angles(a, built)
        s = np.linalg.norm(pose.holes_p[1:] - pose.holes_d, axis=-1)          # (6, 18)
        np.testing.assert_allclose(s, kin.segment_lengths(a, built), atol=1e-13)


def test_the_cable_jacobian_and_the_inverse_hold_on_the_as_built_discs(built, rng):
    for a in random_angles(rng, built, n=8):
        jac = kin.cable_jacobian(a, built)
        h = 1e-7
        for k in range(12):
            step = np.zeros(12)
            step[k] = h
            fd = (kin.cable_lengths(a + step.reshape(6, 2), built) - kin.cable_lengths(a - step.reshape(6, 2), built))
            np.testing.assert_allclose(jac[:, k], fd / (2 * h), atol=1e-8)
        back = kin.angles_from_cable_lengths(kin.cable_lengths(a, built), built, guess=np.zeros((6, 2)))
        np.testing.assert_allclose(back, a, atol=1e-10)


def test_virtual_work_holds_on_the_as_built_discs(built, rng):
    """Frictionless tensions of the inverse dynamics reproduce Pinocchio's joint torques through
    the as-built cable Jacobian: -J^T T = tau."""
    model = pin.buildModelFromXML(export.to_urdf(built))
    data = model.createData()
    for _ in range(10):
        q = random_angles(rng, built)
        qd, qdd = rng.uniform(-1.5, 1.5, (6, 2)), rng.uniform(-5, 5, (6, 2))
        tau = pin.rnea(model, data, q.ravel(), qd.ravel(), qdd.ravel())
        res = dyn.inverse_dynamics(q, qd, qdd, built, friction=False)
        lhs = -kin.cable_jacobian(q, built).T @ res.tensions
        assert np.abs(lhs - tau).max() <= 1e-9 * np.abs(tau).max()


def test_mujoco_tendons_of_the_as_built_export_are_the_model_s_cable_lengths(built, rng):
    m = mujoco.MjModel.from_xml_string(export.to_mjcf(built, segments=True))
    d = mujoco.MjData(m)
    offsets = export.cable_length_offsets(built)
    for a in random_angles(rng, built, n=10):
        d.qpos[:] = np.concatenate([[0.1], a.ravel()])
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.ten_length[:18], kin.cable_lengths(a, built) + offsets, atol=1e-12)


def test_the_disc_geometry_round_trips_through_toml_and_bad_shapes_are_named(built, params, tmp_path):
    path = tmp_path / "robot.toml"
    built.to_toml(path)
    again = RobotParams.from_toml(path)
    assert again == built and again.disc_geometry == built.disc_geometry
    assert "disc_geometry" not in params.to_toml()                   # the nominal robot writes none
    data = built.model_dump(mode="json")
    data["disc_geometry"]["radii"] = data["disc_geometry"]["radii"][:5]
    with pytest.raises(ValidationError, match=r"disc_geometry.radii: expected 6"):
        RobotParams.model_validate(data)
    data = built.model_dump(mode="json")
    data["disc_geometry"]["offsets"][2] = (0.012, -0.001)
    with pytest.raises(ValidationError, match=r"disc_geometry.offsets\[2\]\[1\] \(joint 3, P side\)"):
        RobotParams.model_validate(data)
    data = built.model_dump(mode="json")
    data["disc_geometry"]["hole_angle_errors"] = data["disc_geometry"]["hole_angle_errors"][:3]
    with pytest.raises(ValidationError, match=r"disc_geometry.hole_angle_errors: expected 6 x 2 x 18"):
        RobotParams.model_validate(data)
    data = built.model_dump(mode="json")
    data["disc_geometry"]["radii"][4] = (0.0238, 0.019)
    with pytest.raises(ValidationError, match=r"disc_geometry.radii\[4\]\[0\].*do not fit"):
        RobotParams.model_validate(data)


def test_the_calibration_record_round_trips_and_a_bad_one_is_named(built, tmp_path):
    from model.params import CalibrationRecord

    record = CalibrationRecord(source="recording job-1.mcap", created="2026-12-18T08:00:00+00:00", poses=150,
                               residual_rms_nominal=4.5e-4, residual_rms=1.1e-5, cable_residual_rms=[1e-5] * 18,
                               identified=300, weakly_determined=40, not_identified=12)
    path = tmp_path / "calibrated.toml"
    built.model_copy(update={"calibration_record": record}).to_toml(path)
    assert RobotParams.from_toml(path).calibration_record == record
    data = RobotParams.from_toml(path).model_dump(mode="json")
    data["calibration_record"]["cable_residual_rms"] = [1e-5] * 17
    with pytest.raises(ValidationError, match=r"calibration_record.cable_residual_rms: expected 18 values"):
        RobotParams.model_validate(data)
    path.write_text(path.read_text().replace("poses = 150", "poses = 0"))
    with pytest.raises(ValueError, match=r"(?s)calibrated.toml.*calibration_record.poses"):
        RobotParams.from_toml(path)


def test_cable_and_sensor_calibrations_round_trip_and_enter_the_commands(params, tmp_path):
    from model.cables import cable_stiffnesses, preload
    from model.control import open_loop_command
    from model.params import CableCalibration, SensorCalibration

    rng = np.random.default_rng(5)
    ea = params.cable_axial_stiffness * (1 + rng.normal(0, 0.03, 18))
    zeros = rng.normal(0, 2.5e-5, 18)
    cal = params.model_copy(update={
        "cable_calibration": CableCalibration(axial_stiffness=ea.tolist(), zero_offsets=zeros.tolist()),
        "sensor_calibration": SensorCalibration(angle_offsets=rng.normal(0, 5e-4, (6, 2)).tolist(),
                                                force_gains=rng.normal(0, 0.01, 18).tolist())})
    path = tmp_path / "calibrated.toml"
    cal.to_toml(path)
    assert RobotParams.from_toml(path) == cal
    # EA per cable in the stiffness and the pretension stretch; the zeros hauled in
    np.testing.assert_allclose(cable_stiffnesses(cal) / cable_stiffnesses(params), ea / params.cable_axial_stiffness)
    t = np.full(18, 20.0)
    np.testing.assert_allclose(preload(t, cal) * ea, preload(t, params) * params.cable_axial_stiffness)
    lengths = np.linspace(0.0, 0.01, 18)
    np.testing.assert_allclose(open_loop_command(lengths, t, cal), lengths - preload(t, cal) - zeros, atol=1e-15)
    # the sensor model inverts
    s = cal.sensor_calibration
    q = rng.uniform(-0.5, 0.5, (6, 2))
    read = q * (1 + np.asarray(s.angle_scales)) + np.asarray(s.angle_offsets)
    np.testing.assert_allclose(s.true_angles(read), q, atol=1e-15)
    # bad shapes are named
    data = cal.model_dump(mode="json")
    data["cable_calibration"]["zero_offsets"] = data["cable_calibration"]["zero_offsets"][:17]
    with pytest.raises(ValidationError, match=r"cable_calibration.zero_offsets: expected 18"):
        RobotParams.model_validate(data)
    data = cal.model_dump(mode="json")
    data["sensor_calibration"]["angle_scales"] = [[0.0, 0.0]] * 5
    with pytest.raises(ValidationError, match=r"sensor_calibration.angle_scales: expected 6"):
        RobotParams.model_validate(data)
    data = cal.model_dump(mode="json")
    data["sensor_calibration"]["force_gains"][3] = -0.9
    with pytest.raises(ValidationError, match=r"not a calibration error"):
        RobotParams.model_validate(data)
