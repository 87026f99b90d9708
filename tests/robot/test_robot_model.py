"""RobotModel: construction, base placement, validation, capsules, the Panda."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.robot import CapsuleSpec, RobotModel, dh_forward_kinematics, yaw_transform
from reactive_dmp.robot.wam import WAM_URDF_PATH, generate_wam_urdf


def test_from_urdf_path_and_string_agree() -> None:
    a = RobotModel.from_urdf(WAM_URDF_PATH, "wam_ee")
    b = RobotModel.from_urdf(generate_wam_urdf(), "wam_ee")
    q = np.linspace(-0.5, 0.5, 7)
    np.testing.assert_allclose(a.ee_pose(q), b.ee_pose(q), atol=1e-12)
    assert a.joint_names == tuple(f"wam_j{i}" for i in range(1, 8))
    # default capsules follow the joint chain
    assert len(a.capsules) == 7
    assert a.capsule_names[0] == "wam_j1->wam_j2"


def test_base_transform_moves_everything() -> None:
    base = yaw_transform(0.3, -0.2, 0.5, 1.1)
    placed = RobotModel.from_urdf(WAM_URDF_PATH, "wam_ee", base_transform=base)
    origin = RobotModel.from_urdf(WAM_URDF_PATH, "wam_ee")
    q = np.array([0.3, 0.5, -0.2, 1.4, 0.1, -0.3, 0.7])
    np.testing.assert_allclose(placed.ee_pose(q), base @ origin.ee_pose(q), atol=1e-12)
    np.testing.assert_allclose(placed.frame_pose(q, "wam_footprint"), base, atol=1e-12)
    a0, b0 = origin.capsule_segments(q)
    a1, b1 = placed.capsule_segments(q)
    np.testing.assert_allclose(a1, a0 @ base[:3, :3].T + base[:3, 3], atol=1e-12)
    np.testing.assert_allclose(b1, b0 @ base[:3, :3].T + base[:3, 3], atol=1e-12)
    np.testing.assert_allclose(placed.jacobian(q)[:3], base[:3, :3] @ origin.jacobian(q)[:3], atol=1e-12)


def test_ee_pose_wxyz_matches_rotation() -> None:
    from reactive_dmp.frames import quat_wxyz_to_matrix

    robot = RobotModel.wam()
    pos, wxyz = robot.ee_pose_wxyz(robot.home)
    ref_pos, ref_rot = robot.forward_kinematics(robot.home)
    np.testing.assert_allclose(pos, ref_pos)
    np.testing.assert_allclose(quat_wxyz_to_matrix(wxyz), ref_rot, atol=1e-12)


def test_copy_is_independent() -> None:
    robot = RobotModel.wam()
    twin = robot.copy()
    q = robot.home + 0.1
    np.testing.assert_allclose(twin.ee_pose(q), robot.ee_pose(q), atol=1e-12)
    np.testing.assert_allclose(twin.base_transform, robot.base_transform)
    assert twin.model is not robot.model and twin.data is not robot.data


def test_validation_errors() -> None:
    with pytest.raises(ValueError, match="ee_frame"):
        RobotModel.from_urdf(WAM_URDF_PATH, "no_such_frame")
    with pytest.raises(ValueError, match="home"):
        RobotModel.from_urdf(WAM_URDF_PATH, "wam_ee", home=np.full(7, 5.0))
    with pytest.raises(ValueError, match="base_transform"):
        RobotModel.from_urdf(WAM_URDF_PATH, "wam_ee", base_transform=np.ones((4, 4)))
    with pytest.raises(ValueError, match="frame"):
        RobotModel.from_urdf(
            WAM_URDF_PATH, "wam_ee", capsules=[CapsuleSpec("x", "nope", (0, 0, 0), "wam_ee", (0, 0, 0), 0.1)]
        )
    robot = RobotModel.wam()
    with pytest.raises(ValueError, match="shape"):
        robot.forward_kinematics(np.zeros(6))


def test_wam_capsules_follow_dh_frames() -> None:
    robot = RobotModel.wam()
    q = robot.home
    a, b = robot.capsule_segments(q)
    names = robot.capsule_names
    assert a.shape == b.shape == (len(names), 3)
    assert robot.capsule_radii.shape == (len(names),)
    # the wrist capsule ends at the flange, the upper arm starts 0.05 m out of the shoulder
    np.testing.assert_allclose(b[names.index("wrist")], robot.ee_position(q), atol=1e-12)
    shoulder = robot.frame_pose(q, "wam_base")[:3, 3]
    upper = names.index("upper_arm")
    assert np.linalg.norm(a[upper] - shoulder) == pytest.approx(0.05)
    assert np.linalg.norm(b[upper] - shoulder) == pytest.approx(0.55)
    # the forearm ends 0.02 m before the wrist centre (DH frame 5 = 0.3 m along z4 from frame 4)
    base = robot.base_transform
    wrist = (base @ _dh_partial(q, 5))[:3, 3]
    assert np.linalg.norm(b[names.index("forearm")] - wrist) == pytest.approx(0.02)


def _dh_partial(q: np.ndarray, n: int) -> np.ndarray:
    from reactive_dmp.robot.wam import WAM_A, WAM_ALPHA, WAM_BASE_HEIGHT, WAM_D, _dh_matrix

    t = np.eye(4)
    t[2, 3] = WAM_BASE_HEIGHT
    for i in range(n):
        t = t @ _dh_matrix(q[i], WAM_D[i], WAM_A[i], WAM_ALPHA[i])
    return t


def test_dh_partial_helper_matches_full_chain() -> None:
    q = np.linspace(-1, 1, 7)
    np.testing.assert_allclose(_dh_partial(q, 7), dh_forward_kinematics(q), atol=1e-12)


def test_panda_loads_with_seven_dof() -> None:
    robot = RobotModel.panda()
    assert robot.nq == robot.nv == 7
    assert robot.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert robot.ee_frame == "panda_hand_tcp"
    assert robot.within_limits(robot.home)
    assert robot.v_max.shape == (7,) and np.all(robot.v_max > 0)
    a, b = robot.capsule_segments(robot.home)
    assert a.shape == (len(robot.capsules), 3)
    np.testing.assert_allclose(
        b[robot.capsule_names.index("fingers")], robot.ee_position(robot.home), atol=1e-12
    )
    # the base frame is where the placement says
    np.testing.assert_allclose(robot.frame_pose(robot.home, "panda_link0"), robot.base_transform, atol=1e-12)


@pytest.mark.parametrize("name", ["wam", "panda"])
def test_reach_bounds_every_end_effector_position(name: str) -> None:
    base = yaw_transform(0.7, 0.4, -1.0, 0.2)
    robot = getattr(RobotModel, name)(base_transform=base)
    centre, radius = robot.reach()
    rng = np.random.default_rng(1)
    distances = [np.linalg.norm(robot.ee_pose(rng.uniform(robot.q_lower, robot.q_upper))[:3, 3] - centre)
                 for _ in range(2000)]
    assert max(distances) <= radius
    assert max(distances) > 0.8 * radius  # a bound, but not a loose one
    # the centre moves with the base
    centre_at_origin, radius_at_origin = getattr(RobotModel, name)(base_transform=np.eye(4)).reach()
    np.testing.assert_allclose(centre, base[:3, :3] @ centre_at_origin + base[:3, 3], atol=1e-12)
    assert radius == pytest.approx(radius_at_origin)
