"""Default placements: the paper's start and goal (and a margin around them) are comfortably reachable."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pinocchio as pin
import pytest

from reactive_dmp.robot import DLSIK, PAPER_GOAL, PAPER_START, IKConfig, RobotModel

DT = 1.0 / 300.0


@functools.cache
def _robot(name: str) -> RobotModel:
    return RobotModel.wam() if name == "wam" else RobotModel.panda()


@pytest.mark.parametrize("name", ["wam", "panda"])
def test_home_is_at_the_start(name: str) -> None:
    robot = _robot(name)
    assert np.linalg.norm(robot.ee_position(robot.home) - PAPER_START) < 1e-3
    margin = np.minimum(robot.home - robot.q_lower, robot.q_upper - robot.home)
    assert margin.min() > 0.15


@pytest.mark.parametrize("name", ["wam", "panda"])
@pytest.mark.parametrize("target", [PAPER_START, PAPER_GOAL], ids=["start", "goal"])
def test_start_and_goal_reachable(name: str, target: np.ndarray) -> None:
    robot = _robot(name)
    res = DLSIK(robot).solve(target, robot.home)
    assert res.converged and res.position_error < 1e-4
    sigma = np.linalg.svd(robot.jacobian(res.q, position_only=True), compute_uv=False)
    assert sigma.min() > 0.1  # m/rad: far from a singularity
    margin = np.minimum(res.q - robot.q_lower, robot.q_upper - res.q)
    assert margin.min() > 0.1


@pytest.mark.parametrize("name", ["wam", "panda"])
def test_region_around_the_segment_reachable_with_held_orientation(name: str) -> None:
    robot = _robot(name)
    solver = DLSIK(robot)
    offsets = np.array(list(itertools.product([-0.15, 0.0, 0.15], repeat=3)))
    for s in np.linspace(0.0, 1.0, 4):
        for off in offsets:
            target = PAPER_START + s * (PAPER_GOAL - PAPER_START) + off
            res = solver.solve(target, robot.home, tol=1e-3)
            assert res.converged, (s, off, res.position_error)
            assert np.linalg.svd(robot.jacobian(res.q, position_only=True), compute_uv=False).min() > 0.08


@pytest.mark.parametrize("name", ["wam", "panda"])
def test_tracks_the_paper_movement_at_300hz(name: str) -> None:
    """A 2 s minimum-jerk move start -> goal, one ik_step per 300 Hz tick, with orientation held."""
    robot = _robot(name)
    solver = DLSIK(robot, IKConfig())
    q = robot.home.copy()
    n = 600
    worst = worst_rot = 0.0
    for k in range(1, n + 1):
        s = k / n
        target = PAPER_START + (10 * s**3 - 15 * s**4 + 6 * s**5) * (PAPER_GOAL - PAPER_START)
        q_new = solver.step(q, target, DT)
        assert robot.within_limits(q_new, tol=0.0)
        assert np.all(np.abs(q_new - q) <= robot.v_max * DT * (1 + 1e-9))
        q = q_new
        pos, rot = robot.forward_kinematics(q)
        worst = max(worst, np.linalg.norm(pos - target))
        worst_rot = max(worst_rot, np.linalg.norm(pin.log3(rot @ solver.home_rotation.T)))
    assert worst < 1e-3
    assert worst_rot < 0.02
    assert np.linalg.norm(robot.ee_position(q) - PAPER_GOAL) < 1e-4
