"""Kinematics by link eigenvectors (eqs 1-17): round trips, oracles, slack cases, bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from model import kinematics as kin
from model.params import JOINT_CABLES
from tests.conftest import random_angles


def frames_by_eqs_16_17(angles):
    """The paper's literal construction of link and ring eigenvectors, one joint at a time."""
    u = [np.eye(3)]
    rings = []
    for alpha, beta in angles:
        ux, uy, uz = u[-1].T
        v_y = uy
        v_z = np.cos(alpha) * uz + np.sin(alpha) * ux
        v_x = np.cross(v_y, v_z)
        n_z = v_z
        n_x = np.cos(beta) * v_x + np.sin(beta) * v_y
        n_y = np.cross(n_z, n_x)
        rings.append(np.stack([v_x, v_y, v_z], axis=1))
        u.append(np.stack([n_x, n_y, n_z], axis=1))
    return np.array(u), np.array(rings)


def test_frames_follow_eqs_16_17(rng, params):
    a = random_angles(rng, params)
    pose = kin.pose_from_angles(a, params)
    links, rings = frames_by_eqs_16_17(a)
    np.testing.assert_allclose(pose.link_frames, links, atol=1e-14)
    np.testing.assert_allclose(pose.ring_frames, rings, atol=1e-14)


def test_joint_centres_and_discs_follow_eqs_6_and_13(rng, params):
    a = random_angles(rng, params)
    pose = kin.pose_from_angles(a, params)
    lengths = params.link_length_array()
    o = np.zeros(3) + [lengths[0], 0, 0]
    for i in range(6):
        np.testing.assert_allclose(pose.joint_centers[i], o, atol=1e-15)
        u_prev, u_i = pose.link_frames[i, :, 0], pose.link_frames[i + 1, :, 0]
        np.testing.assert_allclose(pose.disc_a[i], o - params.disc_offset * u_prev, atol=1e-15)
        np.testing.assert_allclose(pose.disc_b[i + 1], o + params.disc_offset * u_i, atol=1e-15)
        o = o + lengths[i + 1] * u_i
    np.testing.assert_allclose(pose.tip, o, atol=1e-15)


def test_angles_pose_angles_round_trip(rng, params):
    a = random_angles(rng, params, n=200)
    back = kin.angles_from_pose(kin.pose_from_angles(a, params))
    assert np.abs(back - a).max() <= 1e-9


def test_frames_from_link_directions_is_eq_2(rng, params):
    a = random_angles(rng, params, n=20)
    pose = kin.pose_from_angles(a, params)
    frames = kin.frames_from_link_directions(pose.link_frames[:, 1:, :, 0])
    np.testing.assert_allclose(frames, pose.link_frames, atol=1e-12)


def test_straight_arm_gives_two_d_everywhere(params):
    s = kin.segment_lengths(np.zeros((6, 2)), params)
    np.testing.assert_allclose(s, 2 * params.disc_offset, atol=1e-15)
    np.testing.assert_allclose(kin.cable_lengths(np.zeros((6, 2)), params), kin.cable_zero_lengths(params),
                               atol=1e-15)


def test_segment_lengths_equal_global_hole_distances_of_eqs_4_5(rng, params):
    a = random_angles(rng, params, n=50)
    pose = kin.pose_from_angles(a, params)
    literal = np.linalg.norm(pose.holes_p[:, 1:] - pose.holes_d, axis=-1)   # eq 4 with eq 5
    np.testing.assert_allclose(kin.segment_lengths(a, params), literal, atol=1e-14)
    # eq 5's recursion D_ij = P_(i-1)j + O_ai - O_b(i-1)
    d_rec = pose.holes_p[:, :-1] + (pose.disc_a - pose.disc_b[:, :-1])[:, :, None, :]
    np.testing.assert_allclose(pose.holes_d, d_rec, atol=1e-15)


def test_cable_lengths_sum_the_segments_of_eq_7(rng, params):
    a = random_angles(rng, params)
    s = kin.segment_lengths(a, params)
    c = kin.cable_lengths(a, params)
    for j in range(18):
        t = j % 6 + 1
        assert c[j] == pytest.approx(s[:t, j].sum(), abs=1e-15)


def test_angles_cable_lengths_angles_round_trip(rng, params):
    for a in random_angles(rng, params, n=100):
        back = kin.angles_from_cable_lengths(kin.cable_lengths(a, params), params)
        assert np.abs(back - a).max() <= 1e-9


def test_batched_inverse_matches_single(rng, params):
    a = random_angles(rng, params, n=4).reshape(2, 2, 6, 2)
    back = kin.angles_from_cable_lengths(kin.cable_lengths(a, params), params)
    assert back.shape == (2, 2, 6, 2)
    assert np.abs(back - a).max() <= 1e-9


def test_cable_jacobian_agrees_with_finite_differences(rng, params):
    for a in random_angles(rng, params, n=10):
        jac = kin.cable_jacobian(a, params)
        q = a.reshape(12)
        num = np.empty((18, 12))
        h = 1e-6
        for m in range(12):
            dq = np.zeros(12)
            dq[m] = h
            num[:, m] = (kin.cable_lengths((q + dq).reshape(6, 2), params)
                         - kin.cable_lengths((q - dq).reshape(6, 2), params)) / (2 * h)
        np.testing.assert_allclose(jac, num, atol=1e-9)
        # structure: cable j only depends on the joints it passes
        for j in range(18):
            assert np.all(jac[j, 2 * (j % 6 + 1):] == 0.0)


def test_one_named_slack_cable_is_solved_from_the_other_two_and_flagged(rng, params):
    a = random_angles(rng, params)
    c = kin.cable_lengths(a, params)
    c[JOINT_CABLES[3, 1]] += 0.002          # cable of joint 4 paid out: slack
    sol = kin.solve_cable_lengths(c, params, slack=[JOINT_CABLES[3, 1]])
    assert sol.slack == (int(JOINT_CABLES[3, 1]),)
    assert np.abs(sol.angles[:4] - a[:4]).max() <= 1e-9
    # joints beyond are still solved exactly (the slack cable ends on Link_4)
    assert np.abs(sol.angles - a).max() <= 1e-9


def test_unnamed_slack_cable_is_found_from_the_guess(rng, params):
    a = random_angles(rng, params)
    c = kin.cable_lengths(a, params)
    slack = int(JOINT_CABLES[2, 2])
    c[slack] += 0.003
    with pytest.raises(kin.NoSolutionError, match="joint 3") as err:
        kin.solve_cable_lengths(c, params)
    assert err.value.joint == 3 and err.value.residual > 1e-4
    sol = kin.solve_cable_lengths(c, params, guess=a + 0.01)
    assert sol.slack == (slack,)
    assert np.abs(sol.angles - a).max() <= 1e-9


def test_two_slack_cables_in_a_joint_have_no_solution(rng, params):
    a = random_angles(rng, params)
    c = kin.cable_lengths(a, params)
    with pytest.raises(kin.NoSolutionError, match="joint 2: cables C2, C8 are slack"):
        kin.solve_cable_lengths(c, params, slack=[1, 7])


def test_impossible_lengths_raise_naming_joint_and_residual(params):
    c = kin.cable_lengths(np.zeros((6, 2)), params)
    c[0] -= 0.004                           # shorter than any reachable hole distance pattern
    c[6] -= 0.004
    c[12] -= 0.004
    with pytest.raises(kin.NoSolutionError, match=r"joint 1: .*residual") as err:
        kin.angles_from_cable_lengths(c, params, guess=np.zeros((6, 2)))
    assert err.value.joint == 1


@pytest.mark.parametrize("bad, message", [
    (np.zeros((6, 3)), r"shape \(\.\.\., 6, 2\)"),
    (np.zeros(12), r"shape \(\.\.\., 6, 2\)"),
    (np.full((6, 2), np.nan), "non-finite value at alpha_1"),
])
def test_bad_angles_raise_clear_errors(params, bad, message):
    for fn in (kin.pose_from_angles, kin.cable_lengths, kin.segment_lengths, kin.cable_jacobian):
        with pytest.raises(kin.KinematicsError, match=message):
            fn(bad, params)


def test_bad_lengths_raise_clear_errors(params):
    with pytest.raises(kin.KinematicsError, match=r"shape \(18,\)"):
        kin.angles_from_cable_lengths(np.zeros(17), params)
    c = kin.cable_zero_lengths(params)
    c[4] = np.inf
    with pytest.raises(kin.KinematicsError, match="C5"):
        kin.angles_from_cable_lengths(c, params)
    with pytest.raises(kin.KinematicsError, match="0..17"):
        kin.solve_cable_lengths(kin.cable_zero_lengths(params), params, slack=[18])


def test_limit_check_names_the_joint(params):
    a = np.zeros((6, 2))
    a[4, 1] = 0.7
    with pytest.raises(kin.KinematicsError, match=r"beta_5 = 0.7 rad \(40.107 deg\) is outside"):
        kin.check_within_limits(a, params)
    kin.check_within_limits(np.zeros((6, 2)), params)


@settings(max_examples=40, deadline=None)
@given(arrays(float, st.tuples(st.integers(1, 3), st.integers(1, 3), st.just(6), st.just(2)),
              elements=st.floats(-0.5, 0.5)))
def test_batch_dimensions_are_carried_and_match_one_by_one(params, a):
    c = kin.cable_lengths(a, params)
    assert c.shape == a.shape[:-2] + (18,)
    flat = a.reshape(-1, 6, 2)
    np.testing.assert_allclose(c.reshape(-1, 18), [kin.cable_lengths(x, params) for x in flat], atol=0)
    pose = kin.pose_from_angles(a, params)
    assert pose.holes_p.shape == a.shape[:-2] + (7, 18, 3)
    assert kin.cable_jacobian(a, params).shape == a.shape[:-2] + (18, 12)


def test_one_pose_joint_centres_by_the_kernel_equal_the_batch_ones(params, rng):
    """world_joint_centres of one pose (the compiled kernel) against the batch NumPy path,
    on random poses, read-only and non-contiguous arrays among them."""
    angles = rng.uniform(-0.6, 0.6, size=(40, 6, 2))
    tables = rng.uniform(0.0, 0.6, size=40)
    batch = kin.world_joint_centres(angles, tables, params)
    for k in range(40):
        one = angles[k].copy()
        if k % 3 == 0:
            one.setflags(write=False)
        assert np.abs(kin.world_joint_centres(one, tables[k], params) - batch[k]).max() < 1e-14
    strided = np.asfortranarray(angles[7])
    assert np.abs(kin.world_joint_centres(strided, float(tables[7]), params) - batch[7]).max() < 1e-14
    assert np.allclose(kin.world_joint_centres(np.zeros((6, 2)), 0.1, params)[-1],
                       [0.1 + params.link_length_array().sum(), 0.0, 0.0])
