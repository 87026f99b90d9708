"""Local frames, world <-> local maps, quaternion conventions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from reactive_dmp.frames import (
    LocalFrame,
    local_axes,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)
from tests.conftest import AUTHORS_PRIMITIVE_DIR

coords = st.floats(-2.0, 2.0, allow_nan=False)
point = st.tuples(coords, coords, coords).map(np.array)


def test_reference_rule_reproduces_the_authors_transform(authors_primitive):
    expected = np.loadtxt(AUTHORS_PRIMITIVE_DIR / "T_local_to_global_H")
    np.testing.assert_allclose(authors_primitive.frame.local_to_world, expected, atol=1e-12)
    expected_inv = np.loadtxt(AUTHORS_PRIMITIVE_DIR / "T_global_to_local_H")
    np.testing.assert_allclose(authors_primitive.frame.world_to_local, expected_inv, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(point, point, st.lists(point, min_size=1, max_size=5), st.sampled_from(["reference", "paper"]))
def test_round_trips_are_exact(start, goal, pts, rule):
    if np.linalg.norm(goal - start) < 1e-3:
        return
    x = (goal - start) / np.linalg.norm(goal - start)
    if rule == "paper" and abs(x[2]) > 0.999:
        return
    f = LocalFrame.from_start_goal(start, goal, rule)
    p = np.array(pts)
    np.testing.assert_allclose(f.points_to_world(f.points_to_local(p)), p, atol=1e-12)
    np.testing.assert_allclose(f.vectors_to_world(f.vectors_to_local(p)), p, atol=1e-12)
    np.testing.assert_allclose(f.local_to_world @ f.world_to_local, np.eye(4), atol=1e-12)
    pose = np.eye(4)
    pose[:3, 3] = p[0]
    np.testing.assert_allclose(f.pose_to_world(f.pose_to_local(pose)), pose, atol=1e-12)
    r = f.rotation
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(f.points_to_local(goal)[1:], 0.0, atol=1e-12)
    assert f.points_to_local(goal)[0] > 0


def _largest_jump(angles):
    axes = np.stack([local_axes(np.zeros(3), np.array([np.sin(a), 0.0, np.cos(a)]), "reference") for a in angles])
    return np.abs(np.diff(axes, axis=0)).max()


def test_reference_blend_is_continuous_through_vertical():
    """Turn start -> goal from level through straight up to level again: the axes never jump.

    Continuity shows as the largest change between neighbouring directions shrinking with the spacing.
    """
    coarse = _largest_jump(np.linspace(-np.pi / 2, np.pi / 2, 2001))
    fine = _largest_jump(np.linspace(-np.pi / 2, np.pi / 2, 20001))
    assert fine < 0.2 * coarse
    # through vertical itself the frame turns smoothly
    near = _largest_jump(np.linspace(-0.05, 0.05, 1001))
    assert near < 1e-3
    with pytest.raises(ValueError, match="vertical"):
        local_axes(np.zeros(3), np.array([0.0, 0.0, 1.0]), "paper")


def test_paper_rule_points_z_up():
    r = local_axes(np.zeros(3), np.array([1.0, 1.0, 0.2]), "paper")
    assert r[:, 2] @ np.array([0, 0, 1.0]) > 0.98
    assert abs(r[:, 2] @ r[:, 0]) < 1e-12


@pytest.mark.parametrize("bad", [[0, 0], [np.nan, 0, 0], [np.inf, 1, 1]])
def test_bad_points_are_refused(bad):
    with pytest.raises(ValueError, match="start"):
        LocalFrame.from_start_goal(bad, [1, 0, 0])


def test_start_equal_goal_is_refused():
    with pytest.raises(ValueError, match="coincide"):
        LocalFrame.from_start_goal([1, 2, 3], [1, 2, 3])


@settings(max_examples=100, deadline=None)
@given(st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4))
def test_quaternion_conventions(q):
    q = np.array(q)
    if np.linalg.norm(q) < 1e-3:
        return
    q = q / np.linalg.norm(q)
    q = q if q[0] >= 0 else -q
    np.testing.assert_allclose(xyzw_to_wxyz(wxyz_to_xyzw(q)), q)
    m = quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-12)
    back = matrix_to_quat_wxyz(m)
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9


def test_quaternion_agrees_with_pinocchio():
    import pinocchio as pin

    q = np.array([0.7, 0.1, -0.5, 0.3])
    q /= np.linalg.norm(q)
    x, y, z, w = wxyz_to_xyzw(q)
    np.testing.assert_allclose(pin.Quaternion(w, x, y, z).toRotationMatrix(), quat_wxyz_to_matrix(q), atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(point, point), min_size=1, max_size=6), st.sampled_from(["reference", "paper", "identity"]))
def test_batched_frames_equal_one_at_a_time(pairs, rule):
    from reactive_dmp.frames import batch_local_frames

    pairs = [(a, b) for a, b in pairs if np.linalg.norm(b - a) > 1e-3
             and (rule != "paper" or abs((b - a)[2]) < 0.999 * np.linalg.norm(b - a))]
    if not pairs:
        return
    starts, goals = np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])
    rot, org = batch_local_frames(starts, goals, rule)
    for k, (a, b) in enumerate(pairs):
        f = LocalFrame.from_start_goal(a, b, rule)
        np.testing.assert_allclose(rot[k], f.rotation, atol=1e-12)
        np.testing.assert_allclose(org[k], f.origin, atol=0)
    with pytest.raises(ValueError, match="coincide"):
        batch_local_frames(np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 0, 0]]), "reference")
