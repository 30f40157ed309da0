"""Inverse dynamics (section 4) against Pinocchio's RNEA on the exported URDF."""

import numpy as np
import pinocchio as pin
import pytest

from model import dynamics as dyn
from model import kinematics as kin
from model.export import to_urdf
from model.params import JOINT_CABLES, RobotParams
from tests.conftest import random_angles


@pytest.fixture(scope="module")
def pin_model(params):
    model = pin.buildModelFromXML(to_urdf(params))
    return model, model.createData()


def random_state(rng, params):
    return (random_angles(rng, params), rng.uniform(-1.5, 1.5, (6, 2)), rng.uniform(-5, 5, (6, 2)))


def test_joint_forces_equal_rnea(rng, params, pin_model):
    model, data = pin_model
    for _ in range(20):
        q, qd, qdd = random_state(rng, params)
        tau = pin.rnea(model, data, q.ravel(), qd.ravel(), qdd.ravel())
        res = dyn.inverse_dynamics(q, qd, qdd, params)
        np.testing.assert_allclose(res.joint_forces, tau, rtol=0, atol=1e-12 * np.abs(tau).max())


def test_frictionless_tensions_satisfy_virtual_work(rng, params, pin_model):
    """-J^T T = tau_RNEA(q, qd, qdd) to 1e-9 relative, J = dC_s/dq."""
    model, data = pin_model
    for _ in range(20):
        q, qd, qdd = random_state(rng, params)
        tau = pin.rnea(model, data, q.ravel(), qd.ravel(), qdd.ravel())
        res = dyn.inverse_dynamics(q, qd, qdd, params, friction=False)
        lhs = -kin.cable_jacobian(q, params).T @ res.tensions
        assert np.abs(lhs - tau).max() <= 1e-9 * np.abs(tau).max()
        # without friction a cable has one tension along its whole length
        for j in range(18):
            t = j % 6 + 1
            np.testing.assert_allclose(res.segment_tensions[:t, j], res.tensions[j], rtol=1e-12)


def test_tip_wrench_enters_through_the_tip_jacobian(rng, params, pin_model):
    model, data = pin_model
    q, qd, qdd = random_state(rng, params)
    wrench = np.array([1.5, -2.0, 3.0, 0.05, -0.02, 0.1])
    tau0 = pin.rnea(model, data, q.ravel(), qd.ravel(), qdd.ravel())
    pin.computeJointJacobians(model, data, q.ravel())
    pin.updateFramePlacements(model, data)
    jac = pin.getFrameJacobian(model, data, model.getFrameId("tip"), pin.LOCAL_WORLD_ALIGNED)
    expected = tau0 - jac.T @ wrench       # the environment's wrench helps or resists the joints
    res = dyn.inverse_dynamics(q, qd, qdd, params, tip_wrench=wrench, friction=False)
    np.testing.assert_allclose(res.joint_forces, expected, atol=1e-12)
    lhs = -kin.cable_jacobian(q, params).T @ res.tensions
    np.testing.assert_allclose(lhs, expected, atol=1e-9 * np.abs(expected).max())


def test_pretension_rule_smallest_driving_tension_is_t_pre(rng, params):
    for _ in range(20):
        res = dyn.inverse_dynamics(*random_state(rng, params), params)
        for i in range(6):
            assert res.anchor_tensions[JOINT_CABLES[i]].min() == pytest.approx(params.pretension, abs=1e-9)


def test_capstan_friction_raises_tension_towards_the_base_when_hauling(params):
    """Hauling in: each pass through a link multiplies the tension by exp(mu theta) >= 1."""
    q = np.zeros((6, 2))
    q[3:, 0] = 0.35
    zeros = np.zeros((6, 2))
    haul = dyn.inverse_dynamics(q, zeros, zeros, params, cable_velocities=np.full(18, 0.01))
    pay = dyn.inverse_dynamics(q, zeros, zeros, params, cable_velocities=np.full(18, -0.01))
    still = dyn.inverse_dynamics(q, zeros, zeros, params, friction=False)
    j = 5   # C6: ends on Link_6, passes all six joints
    assert np.all(np.diff(haul.segment_tensions[:, j]) <= 1e-12)      # larger towards the base
    assert np.all(np.diff(pay.segment_tensions[:, j]) >= -1e-12)
    assert haul.tensions[j] > still.tensions[j] > pay.tensions[j]
    # the ratio across one pass is exp(mu * (turning at P_k + turning at D_(k+1))), eqs 18-20
    pose = kin.pose_from_angles(q, params)
    k = 4                                   # pass through Link_4, between gaps 4 and 5
    def unit(v):
        return v / np.linalg.norm(v)
    seg4 = unit(pose.holes_p[4, j] - pose.holes_d[3, j])
    seg5 = unit(pose.holes_p[5, j] - pose.holes_d[4, j])
    link = pose.link_frames[4, :, 0]
    theta = np.arccos(seg4 @ link) + np.arccos(link @ seg5)
    ratio = haul.segment_tensions[k - 1, j] / haul.segment_tensions[k, j]
    assert ratio == pytest.approx(np.exp(params.friction_coefficient * theta * np.tanh(0.01 / 1e-4)), rel=1e-9)


def test_sliding_direction_from_joint_rates(params):
    """Bending joint 6 shortens C6's gap there: the cable slides towards the anchor."""
    q = np.zeros((6, 2))
    q[5, 0] = 0.2
    qd = np.zeros((6, 2))
    res_static = dyn.inverse_dynamics(q, qd, qd, params)
    qd[5, 0] = 0.5
    res_moving = dyn.inverse_dynamics(q, qd, np.zeros((6, 2)), params)
    s, ds = kin.segment_derivatives(q, params)
    j = int(np.argmax(np.abs(ds[5, [5, 11, 17], 0]))) * 6 + 5
    # at rest there is no sliding, hence no friction: one tension along the cable
    np.testing.assert_allclose(res_static.segment_tensions[:6, j], res_static.tensions[j], rtol=1e-12)
    assert not np.allclose(res_moving.segment_tensions[:6, j], res_moving.segment_tensions[5, j], rtol=1e-6)


def test_reactions_transmit_no_moment_about_the_free_axes(rng, params):
    for _ in range(10):
        q, qd, qdd = random_state(rng, params)
        res = dyn.inverse_dynamics(q, qd, qdd, params)
        pose = kin.pose_from_angles(q, params)
        pitch_axes, yaw_axes = pose.link_frames[:-1, :, 1], pose.ring_frames[:, :, 2]
        scale = np.abs(res.reaction_moments).max()
        assert np.abs(np.einsum("ik,ik->i", res.reaction_moments[:, 0], pitch_axes)).max() < 1e-12 * scale
        assert np.abs(np.einsum("ik,ik->i", res.reaction_moments[:, 1], yaw_axes)).max() < 1e-12 * scale


def test_static_straight_arm_reaction_carries_the_weight(params):
    res = dyn.static_tensions(np.zeros((6, 2)), params)
    weight = 9.81 * sum(b.mass for b in params.links[1:]) + 9.81 * sum(b.mass for b in params.rings)
    # the cut at joint 1 carries the weight of the arm and the cables' axial pull on it
    vertical = res.reaction_forces[0, 0, 2]
    cable_axial = res.segment_tensions[0].sum()
    assert vertical == pytest.approx(weight, rel=1e-6)
    assert res.reaction_forces[0, 0, 0] == pytest.approx(cable_axial, rel=1e-9)


def test_overload_and_unholdable_are_reported_not_clipped(params):
    low = RobotParams.model_validate({**params.model_dump(), "max_tension": 20.0})
    res = dyn.static_tensions(np.zeros((6, 2)), low)
    assert not res.feasible
    assert res.overloaded.any()
    assert res.tensions.max() > 20.0          # reported as computed, not clipped
    assert any("above T_max = 20 N" in p for p in res.problems)
    with pytest.raises(dyn.TensionLimitError, match="above T_max"):
        dyn.static_tensions(np.zeros((6, 2)), low, strict=True)


@pytest.mark.parametrize("kwargs, message", [
    (dict(rates=np.zeros((6, 3))), r"rates must have shape \(6, 2\)"),
    (dict(accels=np.full((6, 2), np.nan)), "accels contains a non-finite"),
    (dict(tip_wrench=np.zeros(3)), r"tip_wrench must have shape \(6,\)"),
    (dict(cable_velocities=np.zeros(17)), r"cable_velocities must have shape \(18,\)"),
])
def test_bad_input_raises_clear_errors(params, kwargs, message):
    args = dict(angles=np.zeros((6, 2)), rates=np.zeros((6, 2)), accels=np.zeros((6, 2)))
    args.update({k: v for k, v in kwargs.items() if k in args})
    extra = {k: v for k, v in kwargs.items() if k not in args}
    with pytest.raises(ValueError, match=message):
        dyn.inverse_dynamics(args["angles"], args["rates"], args["accels"], params, **extra)


def test_a_declared_payload_changes_the_tensions_as_pinocchio_says(rng, params):
    """Static: a 0.1 kg payload 2 cm beyond the tip, with its own inertia, merged into Link_6 by
    hand for Pinocchio; the inverse dynamics with the declared payload gives RNEA's generalised
    forces, and frictionless tensions that satisfy virtual work; it raises the tensions."""
    from model.params import BodyInertia, Payload

    payload = Payload(mass=0.1, com=(params.link_lengths[-1] + 0.02, 0.0, 0.0),
                      inertia=((2e-5, 0, 0), (0, 3e-5, 0), (0, 0, 3e-5)))
    loaded = params.model_copy(update={"payload": payload})
    link = params.links[-1]
    m = link.mass + payload.mass
    c = (link.mass * link.com_array + payload.mass * np.asarray(payload.com)) / m
    r1, r2 = link.com_array - c, np.asarray(payload.com) - c
    inertia = (link.inertia_array + link.mass * (r1 @ r1 * np.eye(3) - np.outer(r1, r1))
               + np.asarray(payload.inertia) + payload.mass * (r2 @ r2 * np.eye(3) - np.outer(r2, r2)))
    merged = params.model_copy(update={"links": params.links[:-1] + (
        BodyInertia(mass=m, com=tuple(c), inertia=tuple(map(tuple, inertia))),)})
    model = pin.buildModelFromXML(to_urdf(merged))
    data = model.createData()
    still = np.zeros((6, 2))
    for q in random_angles(rng, params, n=10):
        tau = pin.rnea(model, data, q.ravel(), still.ravel(), still.ravel())
        res = dyn.inverse_dynamics(q, still, still, loaded, friction=False)
        np.testing.assert_allclose(res.joint_forces, tau, atol=1e-12 * np.abs(tau).max())
        lhs = -kin.cable_jacobian(q, loaded).T @ res.tensions
        assert np.abs(lhs - tau).max() <= 1e-9 * np.abs(tau).max()
        bare = dyn.inverse_dynamics(q, still, still, params, friction=False)
        assert np.abs(res.joint_forces - bare.joint_forces).max() > 1e-3      # it carries the load
    assert loaded.describe() == "nominal, payload 0.1 kg"
