"""URDF and MJCF export: independent oracles (Pinocchio, MuJoCo) agree with the kinematics."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from backend.cli import main
from model import export
from model import kinematics as kin
from tests.conftest import random_angles


def test_urdf_in_pinocchio_gives_the_same_tip_and_joints(rng, params):
    model = pin.buildModelFromXML(export.to_urdf(params))
    data = model.createData()
    assert [model.names[i] for i in range(1, model.njoints)] == list(export.JOINT_NAMES)
    tip = model.getFrameId("tip")
    for a in random_angles(rng, params, n=20):
        pin.forwardKinematics(model, data, a.ravel())
        pin.updateFramePlacements(model, data)
        pose = kin.pose_from_angles(a, params)
        np.testing.assert_allclose(data.oMf[tip].translation, pose.tip, atol=1e-12)
        for i in range(1, 7):
            alpha, beta = model.getJointId(f"alpha_{i}"), model.getJointId(f"beta_{i}")
            np.testing.assert_allclose(data.oMi[alpha].translation, pose.joint_centers[i - 1], atol=1e-12)
            np.testing.assert_allclose(data.oMi[alpha].rotation, pose.ring_frames[i - 1], atol=1e-12)
            np.testing.assert_allclose(data.oMi[beta].rotation, pose.link_frames[i], atol=1e-12)


def test_urdf_masses_and_limits(params):
    model = pin.buildModelFromXML(export.to_urdf(params))
    total = sum(b.mass for b in params.links[1:]) + sum(b.mass for b in params.rings)
    assert sum(model.inertias[i].mass for i in range(1, model.njoints)) == pytest.approx(total)
    np.testing.assert_allclose(model.upperPositionLimit, params.joint_limit_array()[..., 1].ravel())


def test_mjcf_tendon_lengths_are_cable_lengths_plus_constant_offsets(rng, params):
    m = mujoco.MjModel.from_xml_string(export.to_mjcf(params, segments=True))
    d = mujoco.MjData(m)
    assert m.ntendon == 18 + 63
    names = [m.joint(i).name for i in range(m.njnt)]
    assert names == ["table"] + list(export.JOINT_NAMES)
    offsets = export.cable_length_offsets(params)
    for a in random_angles(rng, params, n=20):
        d.qpos[:] = np.concatenate([[0.1], a.ravel()])
        mujoco.mj_forward(m, d)
        c = kin.cable_lengths(a, params)
        np.testing.assert_allclose(d.ten_length[:18], c + offsets, atol=1e-12)
        s = kin.segment_lengths(a, params)
        seg = {m.tendon(k).name: d.ten_length[k] for k in range(18, m.ntendon)}
        assert seg["seg_3_9"] == pytest.approx(s[2, 8], abs=1e-12)
        np.testing.assert_allclose(d.site("tip").xpos, kin.pose_from_angles(a, params).tip + [0.1, 0, 0],
                                   atol=1e-12)


def test_mjcf_masses_match_params(params):
    m = mujoco.MjModel.from_xml_string(export.to_mjcf(params, table=False))
    for i in range(1, 7):
        assert m.body(f"link_{i}").mass[0] == pytest.approx(params.links[i].mass)
        assert m.body(f"ring_{i}").mass[0] == pytest.approx(params.rings[i - 1].mass)
        np.testing.assert_allclose(m.body(f"link_{i}").ipos, params.links[i].com)


def test_cli_prints_both_descriptions(capsys):
    assert main(["export", "urdf"]) == 0
    assert capsys.readouterr().out.startswith('<?xml version="1.0"?>\n<robot name="csr">')
    assert main(["export", "mjcf"]) == 0
    assert "<spatial name=\"cable_18\"" in capsys.readouterr().out
