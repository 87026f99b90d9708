"""The tick's whole-arm clearance fast path agrees with the library's sampled clearance."""

from __future__ import annotations

import numpy as np

from reactive_dmp.control._fast import ball_params, capsule_sphere_clearance
from reactive_dmp.obstacles import Sphere
from reactive_dmp.robot import min_clearance


def test_capsule_sphere_clearance_matches_sampled_clearance(wam):
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = wam.random_configuration(rng)
        spheres = [Sphere(position=rng.uniform([-1, 1, 0.5], [0, 2.5, 1.5]), radius=0.05) for _ in range(2)]
        a, b = wam.capsule_segments(q)
        exact, k = capsule_sphere_clearance(a, b, wam.capsule_radii, *ball_params(spheres))
        sampled, link = min_clearance(wam, q, spheres, spacing=0.002)
        assert exact <= sampled + 1e-12 and sampled - exact < 1e-3
        if sampled - exact < 1e-4:
            assert wam.capsule_names[k] == link
    assert ball_params([]) is not None and ball_params([object()]) is None


def _compiled_and_fallback(robot):  # noqa: ANN001, ANN202
    """A ``CapsuleKinematics`` on the compiled kinematics and one forced onto its pinocchio fallback."""
    from reactive_dmp.control._fast import CapsuleKinematics

    fallback = CapsuleKinematics(robot)
    fallback._tables = None
    return CapsuleKinematics(robot), fallback


def test_compiled_capsule_segments_match_the_robot_model(wam, panda):
    """``CapsuleKinematics.segments`` (one compiled kinematics pass) against ``RobotModel.capsule_segments``
    and pinocchio's ee placement, and its pinocchio fallback against both."""
    rng = np.random.default_rng(4)
    for robot in (wam, panda):
        kin, fallback = _compiled_and_fallback(robot)
        for _ in range(20):
            q = robot.random_configuration(rng)
            a_ref, b_ref = robot.capsule_segments(q)
            for k in (kin, fallback):
                ee, a, b = k.segments(q)
                np.testing.assert_allclose(a, a_ref, atol=1e-12)
                np.testing.assert_allclose(b, b_ref, atol=1e-12)
                np.testing.assert_allclose(ee, robot.ee_position(q), atol=1e-12)


def test_one_pass_sphere_clearances_match_the_separate_steps(wam, panda):
    """``CapsuleKinematics.sphere_clearances`` (the tick's one compiled call) gives the ee position, the ee
    clearance and the whole-arm clearance (and its capsule) that the separate functions give."""
    rng = np.random.default_rng(5)
    for robot in (wam, panda):
        kin, fallback = _compiled_and_fallback(robot)
        for _ in range(20):
            q = robot.random_configuration(rng)
            spheres = [Sphere(position=rng.uniform([-1, 1, 0.5], [0, 2.5, 1.5]), radius=rng.uniform(0.02, 0.1))
                       for _ in range(int(rng.integers(1, 4)))]
            centres, radii = ball_params(spheres)
            ee_ref = robot.ee_position(q)
            a, b = robot.capsule_segments(q)
            arm_ref, k_ref = capsule_sphere_clearance(a, b, kin.radii, centres, radii)
            ee_clear_ref = min(float(s.signed_distance(ee_ref)) for s in spheres)
            for k in (kin, fallback):
                ee, ee_clear, arm, idx = k.sphere_clearances(q, centres, radii)
                np.testing.assert_allclose(ee, ee_ref, atol=1e-12)
                assert abs(ee_clear - ee_clear_ref) < 1e-9 and abs(arm - arm_ref) < 1e-12 and idx == k_ref


def test_point_clouds_take_the_exact_path_as_zero_radius_balls(wam):
    """A point cloud's distance is that to its nearest point, so its points are balls of radius 0: the
    exact capsule distance to them agrees with the library's sampled clearance, mixed with spheres too."""
    from reactive_dmp.obstacles import Box, PointCloud

    rng = np.random.default_rng(7)
    for _ in range(10):
        q = wam.random_configuration(rng)
        cloud = PointCloud(rng.uniform([-1, 1, 0.5], [0, 2.5, 1.5], size=(500, 3)))
        obstacles = [cloud, Sphere(position=rng.uniform([-1, 1, 0.5], [0, 2.5, 1.5]), radius=0.05)]
        centres, radii = ball_params(obstacles)
        assert centres.shape == (501, 3) and np.count_nonzero(radii) == 1
        a, b = wam.capsule_segments(q)
        exact, k = capsule_sphere_clearance(a, b, wam.capsule_radii, centres, radii)
        sampled, link = min_clearance(wam, q, obstacles, spacing=0.002)
        assert exact <= sampled + 1e-12 and sampled - exact < 1e-3
    assert ball_params([cloud, Box(position=np.zeros(3), size=np.ones(3) * 0.1)]) is None
