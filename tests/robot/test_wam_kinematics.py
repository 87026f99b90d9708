"""The WAM model: pinocchio FK against the DH formula, the shipped URDF, limits, Jacobian."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from reactive_dmp.robot import RobotModel, dh_forward_kinematics, generate_wam_urdf, load_wam, yaw_transform
from reactive_dmp.robot.wam import (
    WAM_BASE_HEIGHT,
    WAM_EE_FRAME,
    WAM_JOINT_NAMES,
    WAM_Q_LOWER,
    WAM_Q_UPPER,
    WAM_URDF_PATH,
    WAM_V_MAX,
)


def test_shipped_urdf_equals_generator() -> None:
    assert WAM_URDF_PATH.read_text(encoding="utf-8") == generate_wam_urdf()


def test_urdf_structure() -> None:
    root = ET.fromstring(generate_wam_urdf())
    revolute = [j for j in root.iter("joint") if j.get("type") == "revolute"]
    assert [j.get("name") for j in revolute] == list(WAM_JOINT_NAMES)
    for i, j in enumerate(revolute):
        assert j.find("axis").get("xyz") == "0 0 1"
        lim = j.find("limit")
        assert float(lim.get("lower")) == WAM_Q_LOWER[i]
        assert float(lim.get("upper")) == WAM_Q_UPPER[i]
        assert float(lim.get("velocity")) == WAM_V_MAX[i]
    assert not list(root.iter("mesh"))
    shaped = [link.get("name") for link in root.iter("link") if link.find("visual") is not None]
    assert len(shaped) == 8  # footprint + 7 moving links
    for link in root.iter("link"):
        assert (link.find("visual") is None) == (link.find("collision") is None)


def test_pinocchio_model_limits() -> None:
    model, data = load_wam()
    assert model.nq == model.nv == 7
    assert tuple(model.names[1:]) == WAM_JOINT_NAMES
    np.testing.assert_array_equal(model.lowerPositionLimit, WAM_Q_LOWER)
    np.testing.assert_array_equal(model.upperPositionLimit, WAM_Q_UPPER)
    np.testing.assert_array_equal(model.velocityLimit, WAM_V_MAX)
    assert isinstance(data, pin.Data)


def test_zero_configuration_is_upright() -> None:
    pose = dh_forward_kinematics(np.zeros(7))
    np.testing.assert_allclose(pose[:3, 3], [0.0, 0.0, WAM_BASE_HEIGHT + 0.55 + 0.3 + 0.06], atol=1e-12)
    np.testing.assert_allclose(pose[:3, :3], np.eye(3), atol=1e-12)


@pytest.mark.parametrize("placed", [False, True])
def test_pinocchio_fk_equals_dh(placed: bool) -> None:
    base = yaw_transform(-0.39, 1.52, 0.7, 0.9) if placed else None
    robot = RobotModel.wam(base_transform=base) if placed else RobotModel.wam(base_transform=np.eye(4))
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.uniform(WAM_Q_LOWER, WAM_Q_UPPER)
        np.testing.assert_allclose(robot.ee_pose(q), dh_forward_kinematics(q, base), atol=1e-9, rtol=0)
        pos, rot = robot.forward_kinematics(q)
        np.testing.assert_allclose(pos, dh_forward_kinematics(q, base)[:3, 3], atol=1e-9, rtol=0)
        assert robot.ee_frame == WAM_EE_FRAME
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)


def test_jacobian_matches_finite_differences() -> None:
    robot = RobotModel.wam()
    rng = np.random.default_rng(3)
    eps = 1e-6
    for _ in range(5):
        q = rng.uniform(robot.q_lower + 0.1, robot.q_upper - 0.1)
        jac = robot.jacobian(q)
        assert jac.shape == (6, 7)
        np.testing.assert_array_equal(robot.jacobian(q, position_only=True), jac[:3])
        p0, r0 = robot.forward_kinematics(q)
        for k in range(7):
            dq = np.zeros(7)
            dq[k] = eps
            p1, r1 = robot.forward_kinematics(q + dq)
            np.testing.assert_allclose((p1 - p0) / eps, jac[:3, k], atol=1e-5)
            np.testing.assert_allclose(pin.log3(r1 @ r0.T) / eps, jac[3:, k], atol=1e-5)
