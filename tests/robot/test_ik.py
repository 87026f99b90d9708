"""Differential IK: accuracy, joint and velocity limits, orientation and posture tasks."""

from __future__ import annotations

import functools

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from reactive_dmp.robot import DLSIK, IKConfig, RobotModel, ik_step, solve

DT = 1.0 / 300.0


@functools.cache
def _robot(name: str) -> RobotModel:
    return RobotModel.wam() if name == "wam" else RobotModel.panda()


def _near_home(robot: RobotModel, seed: int, spread: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return robot.clip(robot.home + rng.uniform(-spread, spread, robot.nq))


def _run_ticks(
    robot: RobotModel, target: np.ndarray, q0: np.ndarray, dt: float, ticks: int, config: IKConfig
) -> np.ndarray:
    """Iterate ``ik_step``, checking the limits on every tick; return the final q."""
    q = q0.copy()
    vstep = robot.v_max * dt
    for _ in range(ticks):
        q_new = ik_step(robot, q, target, dt, config=config)
        assert np.all(q_new >= robot.q_lower) and np.all(q_new <= robot.q_upper)
        assert np.all(np.abs(q_new - q) <= vstep * (1 + 1e-9))
        q = q_new
    return q


@pytest.mark.parametrize("name", ["wam", "panda"])
@pytest.mark.parametrize("hold", [True, False])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1))
@example(seed=39916800)
def test_reaches_random_reachable_targets_within_limits(name: str, hold: bool, seed: int) -> None:
    robot = _robot(name)
    q_goal = _near_home(robot, seed, 0.6)
    target = robot.ee_position(q_goal)
    config = IKConfig(hold_orientation=hold)
    # 6 s at the control loop's 300 Hz. (At 0.02 s pseudo-ticks, the orientation hold's null-space steps
    # are large enough that their second-order effect on the position can park the arm 1.5 mm off
    # against its joint limits: hypothesis found seed 39916800 on the Panda.)
    q = _run_ticks(robot, target, robot.home, 1 / 300, 1800, config)
    assert np.linalg.norm(robot.ee_position(q) - target) < 1e-3


@pytest.mark.parametrize("name", ["wam", "panda"])
def test_solve_reports_convergence(name: str) -> None:
    robot = _robot(name)
    target = robot.ee_position(_near_home(robot, 11, 0.5))
    res = solve(robot, target, robot.home, 400)
    assert res.converged and res.position_error < 1e-4
    assert robot.within_limits(res.q)
    assert np.linalg.norm(robot.ee_position(res.q) - target) == pytest.approx(res.position_error, abs=1e-12)


@pytest.mark.parametrize("name", ["wam", "panda"])
def test_velocity_limits_hold_every_tick_at_300hz(name: str) -> None:
    robot = _robot(name)
    far = robot.ee_position(robot.home) + np.array([0.4, -0.2, 0.2])
    config = IKConfig()
    q = robot.home.copy()
    saturated = 0
    for _ in range(300):
        q_new = ik_step(robot, q, far, DT, config=config)
        rate = np.abs(q_new - q) / DT
        assert np.all(rate <= robot.v_max * (1 + 1e-9))
        saturated += bool(np.isclose(rate / robot.v_max, 1.0).any())
        q = q_new
    assert saturated > 10  # the limit was actually active


def test_unreachable_target_stays_within_limits_and_finite() -> None:
    robot = _robot("wam")
    q = robot.home.copy()
    target = np.array([5.0, 5.0, 5.0])
    for _ in range(2000):
        q = ik_step(robot, q, target, 0.02)
        assert np.all(np.isfinite(q))
        assert robot.within_limits(q, tol=0.0)
    # stretched out towards it
    pos = robot.ee_position(q)
    shoulder = robot.frame_pose(q, "wam_base")[:3, 3]
    assert np.linalg.norm(pos - shoulder) > 0.85


def test_pushing_into_a_joint_limit_keeps_tracking() -> None:
    """Start at the j4 limit; the target needs j4 to go further, the others must take over."""
    robot = _robot("wam")
    q0 = robot.home.copy()
    q0[3] = robot.q_upper[3]
    target = robot.ee_position(q0) + np.array([0.0, 0.0, -0.05])
    q = _run_ticks(robot, target, q0, 0.02, 300, IKConfig(hold_orientation=False))
    assert np.linalg.norm(robot.ee_position(q) - target) < 1e-3


def test_input_outside_limits_is_clipped() -> None:
    robot = _robot("wam")
    q = robot.home.copy()
    q[0] = 10.0
    q_new = ik_step(robot, q, robot.ee_position(robot.home), DT)
    assert robot.within_limits(q_new, tol=0.0)


def test_hold_orientation_keeps_home_rotation_while_tracking_the_paper_segment() -> None:
    from reactive_dmp.robot import PAPER_GOAL, PAPER_START

    robot = _robot("wam")
    solver = DLSIK(robot)
    q = robot.home.copy()
    n = 900  # 3 s at 300 Hz, minimum-jerk profile
    worst_p = worst_r = 0.0
    for k in range(1, n + 1):
        s = k / n
        blend = 10 * s**3 - 15 * s**4 + 6 * s**5
        target = PAPER_START + blend * (PAPER_GOAL - PAPER_START)
        q = solver.step(q, target, DT)
        pos, rot = robot.forward_kinematics(q)
        worst_p = max(worst_p, np.linalg.norm(pos - target))
        worst_r = max(worst_r, np.linalg.norm(pin.log3(rot @ solver.home_rotation.T)))
    assert worst_p < 1e-3
    assert worst_r < 0.02


def test_target_rotation_task() -> None:
    robot = _robot("wam")
    q_goal = _near_home(robot, 5, 0.3)
    pos, rot = robot.forward_kinematics(q_goal)
    res = solve(robot, pos, robot.home, 600, target_rot=rot)
    assert res.converged
    _, rot_reached = robot.forward_kinematics(res.q)
    assert np.linalg.norm(pin.log3(rot_reached @ rot.T)) < 1e-3


def test_posture_returns_to_home_in_null_space() -> None:
    robot = _robot("wam")
    solver = DLSIK(robot, IKConfig(hold_orientation=False, posture_rate=5.0))
    target = robot.ee_position(robot.home)
    q = robot.home.copy()
    q[2] += 0.3  # the WAM's j3 is (nearly) a self-motion of the elbow with j1 / j2 compensating
    q = solver.solve(target, q, 5, tol=0.0).q  # settle the position
    start_gap = np.linalg.norm(q - robot.home)
    for _ in range(2000):
        q = solver.step(q, target, 0.01)
    assert np.linalg.norm(robot.ee_position(q) - target) < 1e-4
    assert np.linalg.norm(q - robot.home) < 0.2 * start_gap


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="damping"):
        IKConfig(damping=0.0)
    with pytest.raises(ValueError, match="dt"):
        ik_step(_robot("wam"), _robot("wam").home, np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="target"):
        solve(_robot("wam"), np.zeros(2))


@pytest.mark.parametrize("name", ["wam", "panda"])
def test_compiled_chain_and_pinocchio_paths_take_the_same_steps(name: str) -> None:
    """DLSIK runs the whole tick compiled when the chain allows it (every joint 1-DoF), else pinocchio's
    kinematics plus the same solve: both give the same steps, with and without the orientation task."""
    robot = _robot(name)
    rng = np.random.default_rng(7)
    for config in (IKConfig(), IKConfig(hold_orientation=False)):
        fast, ref = DLSIK(robot, config), DLSIK(robot, config)
        assert fast._tables is not None
        ref._tables = None
        for i in range(200):
            q = rng.uniform(robot.q_lower - 0.1, robot.q_upper + 0.1)
            target = robot.ee_position(q) + rng.normal(size=3) * rng.choice([1e-3, 1e-2, 0.1])
            rot = None if i % 3 else robot.forward_kinematics(rng.uniform(robot.q_lower, robot.q_upper))[1]
            dt = rng.choice([1 / 300, 1 / 1000])
            np.testing.assert_allclose(fast.step(q, target, dt, rot), ref.step(q, target, dt, rot), atol=1e-9)
