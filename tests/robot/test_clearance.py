"""Whole-arm clearance: capsule sampling, exact cases, and agreement with dense sampling."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.obstacles import Box, Sphere
from reactive_dmp.robot import RobotModel, capsule_samples, link_clearances, min_clearance


@pytest.fixture(scope="module")
def wam() -> RobotModel:
    return RobotModel.wam()


def test_capsule_samples_spacing_and_endpoints() -> None:
    a = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    b = np.array([[0.0, 0.0, 0.105], [1.0, 1.0, 1.0]])
    points, owner = capsule_samples(a, b, spacing=0.01)
    first = points[owner == 0]
    assert len(first) == 12  # ceil(0.105 / 0.01) + 1
    np.testing.assert_allclose(first[0], a[0])
    np.testing.assert_allclose(first[-1], b[0])
    assert np.max(np.linalg.norm(np.diff(first, axis=0), axis=1)) <= 0.01 + 1e-12
    assert np.count_nonzero(owner == 1) == 2  # a degenerate segment (a sphere) keeps both ends
    with pytest.raises(ValueError, match="spacing"):
        capsule_samples(a, b, spacing=0.0)


@pytest.mark.parametrize("gap", [0.2, 0.03, -0.01])
def test_sphere_at_known_distance_from_the_upper_arm(wam: RobotModel, gap: float) -> None:
    q = wam.home
    a, b = wam.capsule_segments(q)
    k = wam.capsule_names.index("upper_arm")
    mid = 0.5 * (a[k] + b[k])  # a sample point (the segment has an odd number of samples)
    axis = (b[k] - a[k]) / np.linalg.norm(b[k] - a[k])
    # perpendicular to the upper arm, away from the forearm
    forearm = wam.capsule_names.index("forearm")
    away = mid - 0.5 * (a[forearm] + b[forearm])
    normal = away - (away @ axis) * axis
    normal /= np.linalg.norm(normal)
    radius = 0.04
    centre = mid + normal * (wam.capsule_radii[k] + gap + radius)
    dist, link = min_clearance(wam, q, [Sphere(position=centre, radius=radius)])
    assert link == "upper_arm"
    assert dist == pytest.approx(gap, abs=1e-9)
    assert wam.min_clearance(q, [Sphere(position=centre, radius=radius)]) == (dist, link)


def test_sphere_beyond_the_ee_is_exact_at_the_endpoint(wam: RobotModel) -> None:
    q = wam.home
    a, b = wam.capsule_segments(q)
    k = wam.capsule_names.index("wrist")
    axis = (b[k] - a[k]) / np.linalg.norm(b[k] - a[k])
    centre = b[k] + axis * (wam.capsule_radii[k] + 0.05 + 0.02)
    dist, link = min_clearance(wam, q, [Sphere(position=centre, radius=0.02)])
    assert link == "wrist"
    assert dist == pytest.approx(0.05, abs=1e-9)


def test_no_obstacles(wam: RobotModel) -> None:
    assert min_clearance(wam, wam.home, []) == (float("inf"), "")
    assert np.all(np.isinf(link_clearances(wam, wam.home, [])))


def test_nearest_of_several_obstacles(wam: RobotModel) -> None:
    ee = wam.ee_position(wam.home)
    near = Sphere(position=ee + np.array([0.0, 0.0, -0.3]), radius=0.05)
    far = Box(position=ee + np.array([0.0, 1.5, 0.0]), size=np.array([0.1, 0.1, 0.1]))
    both = link_clearances(wam, wam.home, [near, far])
    np.testing.assert_allclose(
        both, np.minimum(link_clearances(wam, wam.home, [near]), link_clearances(wam, wam.home, [far]))
    )


@pytest.mark.parametrize("name", ["wam", "panda"])
def test_sampling_error_is_bounded(name: str) -> None:
    """1 cm sampling agrees with 0.5 mm sampling to within the documented bound (0.5 spacing)."""
    robot = RobotModel.wam() if name == "wam" else RobotModel.panda()
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(robot.q_lower, robot.q_upper)
        a, b = robot.capsule_segments(q)
        centre = a[rng.integers(len(a))] + rng.normal(0.0, 0.15, 3)
        obstacles = [
            Sphere(position=centre, radius=0.05),
            Box(position=centre + 0.3, size=np.array([0.2, 0.1, 0.3])),
        ]
        coarse, _ = min_clearance(robot, q, obstacles, spacing=0.01)
        fine, _ = min_clearance(robot, q, obstacles, spacing=0.0005)
        assert fine - 1e-12 <= coarse + 0.00025 + 1e-12  # the fine one has its own 0.25 mm error
        assert coarse <= fine + 0.005 + 1e-12
