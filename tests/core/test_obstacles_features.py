"""Obstacles, the 17 features and the post-processing steps."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.features import FEATURE_NAMES, obstacle_features
from reactive_dmp.obstacles import Box, Cylinder, PointCloud, Sphere, obstacle_from_dict, reference_sphere_points
from reactive_dmp.postprocess import PostProcessing


def test_reference_sphere_cloud():
    pts = reference_sphere_points([1.0, 2.0, 3.0], 0.05)
    assert pts.shape == (35, 3)
    np.testing.assert_allclose(pts[-1], [1, 2, 3])
    np.testing.assert_allclose(np.linalg.norm(pts[:-1] - [1, 2, 3], axis=1), 0.05)
    np.testing.assert_allclose(pts[32], [1, 2, 3.05])
    np.testing.assert_allclose(pts[33], [1, 2, 2.95])


def test_signed_distances_of_each_shape():
    s = Sphere(position=np.zeros(3), radius=0.1)
    assert s.signed_distance([0.3, 0, 0]) == pytest.approx(0.2)
    assert s.signed_distance([0, 0, 0]) == pytest.approx(-0.1)
    b = Box(position=np.zeros(3), size=np.array([0.2, 0.4, 0.6]))
    assert b.signed_distance([0.3, 0, 0]) == pytest.approx(0.2)
    assert b.signed_distance([0.2, 0.3, 0]) == pytest.approx(np.hypot(0.1, 0.1))
    assert b.signed_distance([0, 0, 0]) == pytest.approx(-0.1)
    # rotated 90 degrees about z: the long y side now lies along x
    rb = Box(position=np.zeros(3), size=np.array([0.2, 0.4, 0.6]),
             wxyz=np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    assert rb.signed_distance([0.3, 0, 0]) == pytest.approx(0.1)
    c = Cylinder(position=np.zeros(3), radius=0.05, height=0.2)
    assert c.signed_distance([0.15, 0, 0]) == pytest.approx(0.1)
    assert c.signed_distance([0, 0, 0.2]) == pytest.approx(0.1)
    assert c.signed_distance([0, 0, 0]) == pytest.approx(-0.05)
    for ob in (s, b, rb, c):
        d = ob.signed_distance(ob.points())
        assert np.all(d <= 1e-9), ob.kind  # feature points lie on or in the shape
        np.testing.assert_allclose(ob.points().mean(axis=0), ob.position, atol=1e-9)
    pc = PointCloud(np.array([[0.0, 0, 0], [1, 0, 0]]))
    assert pc.signed_distance([0.4, 0, 0]) == pytest.approx(0.4)


def test_obstacle_dict_round_trip_and_moves():
    for ob in (Sphere(position=np.ones(3), radius=0.06), Box(position=np.ones(3), size=np.array([0.1, 0.2, 0.3])),
               Cylinder(position=np.ones(3)), PointCloud(np.eye(3))):
        again = obstacle_from_dict(ob.to_dict())
        np.testing.assert_allclose(again.points(), ob.points())
        moved = ob.moved(position=np.array([0.0, 0.0, 2.0]))
        np.testing.assert_allclose(moved.points().mean(axis=0), [0, 0, 2], atol=1e-9)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"kind": "torus"}, "kind"),
        ({"kind": "sphere"}, "position"),
        ({"kind": "sphere", "position": [0, 0, 0], "radius": -1}, "radius"),
        ({"kind": "box", "position": [0, 0, 0], "size": [0.1, 0.1]}, "size"),
        ({"kind": "points", "points": []}, "shape|no points"),
        ({"kind": "sphere", "position": [0, np.nan, 0], "radius": 0.05}, "finite"),
        ({"kind": "sphere", "position": [0, 0, 0]}, "needs 'radius'"),  # no silent 5 cm default
        ({"kind": "sphere", "position": [0, 0, 0], "radius": None}, "needs 'radius'"),
        ({"kind": "cube", "position": [0, 0, 0]}, "needs 'size'"),
        ({"kind": "cylinder", "position": [0, 0, 0], "radius": 0.02}, "needs 'height'"),
        # quoted numbers and booleans are no numbers (float() and numpy take them)
        ({"kind": "sphere", "position": ["0.5", 0, 0.5], "radius": 0.05}, "position must hold numbers only"),
        ({"kind": "sphere", "position": [0.5, True, 0.5], "radius": 0.05}, "position must hold numbers only"),
        ({"kind": "sphere", "position": [0.5, 0, 0.5], "radius": "0.05"}, "radius must hold numbers only"),
        ({"kind": "points", "points": [[0, 0, 0], [0, "1", 0]]}, "points must hold numbers only"),
    ],
)
def test_bad_obstacles_are_refused(data, message):
    with pytest.raises(ValueError, match=message):
        obstacle_from_dict(data)


def test_features_by_hand():
    p = np.array([[0.0, 0.0, 0.0]])
    v = np.array([[0.2, 0.0, 0.0]])
    o = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0], [4.0, 4.0, 4.0]])
    f = obstacle_features(p, v, o, duration=1.0)[0]
    assert len(FEATURE_NAMES) == f.size == 17
    np.testing.assert_allclose(f[0:3], o.mean(axis=0))
    np.testing.assert_allclose(f[3:12], [1, 0, 0, 0, 2, 0, 0, 0, 3])  # [p1x p2x p3x p1y ...]
    np.testing.assert_allclose(f[12:15], [0.4, 0, 0])  # (T / 0.5) v
    assert f[15] == pytest.approx(np.linalg.norm(o.mean(axis=0)))
    assert f[16] == pytest.approx(1.0)
    still = obstacle_features(p, np.zeros((1, 3)), o, 1.0)[0]
    assert still[16] == -1.0


def test_features_are_batched_row_by_row():
    rng = np.random.default_rng(0)
    p, v = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    o = rng.normal(size=(50, 35, 3))
    dur = rng.uniform(1, 2, 50)
    batch = obstacle_features(p, v, o, dur)
    for i in range(0, 50, 7):
        np.testing.assert_allclose(batch[i], obstacle_features(p[i : i + 1], v[i : i + 1], o[i], dur[i])[0])


def test_features_refuse_bad_shapes():
    with pytest.raises(ValueError, match="empty"):
        obstacle_features(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 0, 3)), 1.0)
    with pytest.raises(ValueError, match="p must"):
        obstacle_features(np.zeros(3), np.zeros(3), np.zeros((2, 3)), 1.0)


def test_post_processing_steps_are_independent():
    obs = np.array([[0.4, 0.0, 0.0], [0.5, 0.1, 0.0]])
    goal = np.array([1.0, 0, 0])
    raw = np.array([[1.0, 2.0, 3.0]])
    before = np.array([[0.2, 0.0, 0.0]])
    past = np.array([[0.8, 0.0, 0.0]])
    none = PostProcessing.off()
    np.testing.assert_array_equal(none.apply(raw.copy(), before, obs, goal), raw)
    zx = PostProcessing(zero_x=True, fade_past_obstacle=False, drop_beyond_goal=False)
    np.testing.assert_array_equal(zx.apply(raw.copy(), before, obs, goal), [[0, 2, 3]])
    fade = PostProcessing(zero_x=False, fade_past_obstacle=True, drop_beyond_goal=False)
    np.testing.assert_array_equal(fade.apply(raw.copy(), before, obs, goal), raw)
    np.testing.assert_allclose(fade.apply(raw.copy(), past, obs, goal), raw * np.exp(-10 * 0.3**2))
    drop = PostProcessing(zero_x=False, fade_past_obstacle=False, drop_beyond_goal=True)
    np.testing.assert_array_equal(drop.apply(raw.copy(), before, obs + [1.0, 0, 0], goal), [[0, 0, 0]])
    np.testing.assert_array_equal(drop.apply(raw.copy(), before, obs, goal), raw)
    guard = PostProcessing(zero_x=False, fade_past_obstacle=False, drop_beyond_goal=False, finite_only=True)
    np.testing.assert_array_equal(guard.apply(np.array([[np.nan, np.inf, 1.0]]), before, obs, goal), [[0, 0, 1]])


def test_nearest_points_match_a_stable_sort_even_with_ties():
    from reactive_dmp.features import _nearest_indices

    rng = np.random.default_rng(5)
    d = rng.uniform(size=(200, 35))
    d[:50, :8] = 0.01  # 8-way ties among the nearest (a point on a sphere's axis sees a whole ring)
    d[50:80, 3] = d[50:80, 7] = 0.0  # tie between the 3rd/4th smallest
    np.testing.assert_array_equal(_nearest_indices(d), np.argsort(d, axis=1, kind="stable")[:, :3])


def test_a_point_cloud_contains_what_its_points_sample() -> None:
    """The nearest-point distance never goes below zero, so ``contains`` says where a path went
    through: inside the points' hull, or through a sampled sheet closer than the points' spacing."""
    markers = reference_sphere_points(np.zeros(3), 0.06)
    shell = PointCloud(markers[np.linalg.norm(markers, axis=1) > 0.05])  # the surface, without the centre
    through = np.column_stack([np.linspace(-0.2, 0.2, 101), np.zeros(101), np.zeros(101)])
    assert shell.signed_distance(through[50]) == pytest.approx(0.06)  # the centre: 6 cm from every marker
    assert shell.contains(through)[50] and shell.contains(through).sum() < 101
    assert not shell.contains(through + [0.0, 0.0, 0.07]).any()  # passes 1 cm above the shell
    grid = np.linspace(-0.1, 0.1, 41)  # a flat 20 x 20 cm sheet of markers 5 mm apart, no volume
    sheet = PointCloud(np.stack(np.meshgrid(grid, [0.0], grid), -1).reshape(-1, 3))
    assert sheet.surface_gap() == pytest.approx(0.005)
    across = np.column_stack([np.full(301, 0.0123), np.linspace(-0.3, 0.3, 301), np.full(301, 0.0377)])  # 2 mm steps
    assert sheet.contains(across).any() and not sheet.contains(across + [0.0, 0.0, 0.2]).any()
    frames = PointCloud(np.vstack([sheet.cloud, sheet.cloud, sheet.cloud + [2e-4, 0.0, 1e-4]]))  # 3 frames stacked
    assert frames.surface_gap() == pytest.approx(0.005, rel=0.05) and frames.contains(across).any()
    assert not PointCloud(np.zeros((1, 3))).contains(np.array([1e-3, 0, 0]))
    ref = np.min(np.linalg.norm(across[:, None] - sheet.cloud, axis=-1), axis=-1)
    np.testing.assert_allclose(sheet.signed_distance(across), ref, rtol=0, atol=1e-15)


def _box_surface(lo, hi, step: float) -> np.ndarray:  # noqa: ANN001
    axes = [np.arange(lo[k], hi[k] + 1e-9, step) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return grid[np.any(np.isclose(grid, lo) | np.isclose(grid, hi), axis=1)]


def test_a_closed_scan_of_a_concave_object_keeps_its_notch_out() -> None:
    """A dense scan that closes off a volume is inside where it encloses, not where its convex hull
    reaches: a path through the notch of an L-shaped block is no hit, one through its arm is."""
    from reactive_dmp.obstacles import _inside_facets

    lo, arm_x, arm_y = np.zeros(3), np.array([0.3, 0.1, 0.1]), np.array([0.1, 0.3, 0.1])

    def strictly_inside(p, hi):  # noqa: ANN001, ANN202
        return np.all((p > lo + 1e-9) & (p < hi - 1e-9), axis=1)

    a, b = _box_surface(lo, arm_x, 0.01), _box_surface(lo, arm_y, 0.01)
    scan = PointCloud(np.unique(np.round(np.vstack([a[~strictly_inside(a, arm_y)], b[~strictly_inside(b, arm_x)]]),
                                         9), axis=0))  # the L's outer surface, 1 cm apart
    notch = np.array([[0.2, 0.2, 0.05]])
    assert _inside_facets(notch, scan._facets())[0]  # the hull would call it a hit
    assert not scan.contains(notch)[0]
    line = np.linspace(-0.1, 0.4, 251)
    through_notch = np.column_stack([np.full(251, 0.2), np.full(251, 0.2), line])  # down into the notch
    through_arm = np.column_stack([line, np.full(251, 0.05), np.full(251, 0.05)])
    assert not scan.contains(through_notch).any()
    inside = scan.contains(through_arm)
    assert inside.any() and not inside[(line < -0.02) | (line > 0.32)].any()
    assert np.all(inside[(line > 0.005) & (line < 0.295)])  # all the way through the arm, not just its walls
    shallow = np.array([[0.2, 0.05, 0.1 - d] for d in (0.005, 0.015, 0.025, 0.035)])  # just under its top face
    assert scan.contains(shallow).all()
    # a dense scan of a sphere: inside within, clear 1.5 cm outside
    u = np.random.default_rng(0).normal(size=(2000, 3))
    ball = PointCloud(0.1 * u / np.linalg.norm(u, axis=1)[:, None])
    np.testing.assert_array_equal(ball.contains(np.array([[0.0, 0, 0], [0.09, 0, 0], [0.115, 0, 0]])),
                                  [True, True, False])
    # a bin (a box without its lid) closes off nothing: its hull stands for it, as for sparse markers
    bin_pts = _box_surface(lo, np.array([0.2, 0.2, 0.2]), 0.01)
    open_bin = PointCloud(bin_pts[bin_pts[:, 2] < 0.2 - 1e-9])
    assert open_bin._volume() is None and open_bin.contains(np.array([[0.1, 0.1, 0.15]]))[0]


def test_an_obstacle_quaternion_is_normalised_as_it_always_was():
    """q / |q| bit for bit (a rescaling first moved a turned cube's points by an ulp, and the chaotic
    training with them: the report's models no longer came out of its demonstrations); only a
    quaternion whose norm overflows is scaled down first."""
    q = np.array([0.9, 0.1, -0.3, 0.2])
    box = Box(position=[0.1, 0.2, 0.3], size=[0.1, 0.1, 0.1], wxyz=q)
    np.testing.assert_array_equal(box.wxyz, q / np.linalg.norm(q))
    huge = Box(position=[0.1, 0.2, 0.3], size=[0.1, 0.1, 0.1], wxyz=[1e200, 0.0, 0.0, 1e200])
    np.testing.assert_allclose(huge.wxyz, [2**-0.5, 0.0, 0.0, 2**-0.5], rtol=1e-15)
