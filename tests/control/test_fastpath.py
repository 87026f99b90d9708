"""The tick's single-state fast paths agree with the library functions they mirror."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.control._fast import (
    FastDMP,
    FastMLP,
    LocalObstacle,
    capsule_sphere_clearance,
    features_one,
    sphere_params,
)
from reactive_dmp.features import obstacle_features
from reactive_dmp.obstacles import Sphere, reference_sphere_points
from reactive_dmp.planning import DMPController
from reactive_dmp.robot import min_clearance


def test_fast_dmp_matches_the_controller(authors_primitive, authors_network):
    pts = reference_sphere_points((authors_primitive.start + authors_primitive.goal) / 2, 0.05)
    ref = DMPController(authors_primitive, model=authors_network)
    ref.set_obstacles([pts])
    fast = FastDMP(DMPController(authors_primitive))
    rng = np.random.default_rng(0)
    for k in range(500):
        ct = ref.coupling()
        dt = 1 / 300 * (1.0 if k < 250 else rng.uniform(0.2, 1.0))
        ref.dt = dt
        out = ref.step(ct)
        fast.step(ct.tolist(), dt)
        np.testing.assert_allclose(fast.to_world(fast.y), out.position, atol=1e-10)
        np.testing.assert_allclose(fast.to_world(fast.yd, True), out.velocity, atol=1e-9)
    assert fast.time == pytest.approx(ref.time)


def test_fast_features_and_mlp_match(authors_network):
    rng = np.random.default_rng(1)
    mlp = FastMLP(authors_network.params)
    out = np.empty(17)
    for n_pts in (1, 2, 35):
        pts = rng.normal(size=(n_pts, 3)) * 0.1
        obs = LocalObstacle(pts)
        for _ in range(20):
            p, v = rng.normal(size=3) * 0.1, rng.normal(size=3)
            want = obstacle_features(p[None], v[None], pts, 1.6)[0]
            got = features_one(out, p.tolist(), v.tolist(), obs, 1.6)
            np.testing.assert_allclose(got, want, atol=1e-12)
            np.testing.assert_allclose(mlp(got.copy()), authors_network.predict(want[None])[0], atol=1e-9)
    zero = features_one(out, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], LocalObstacle(np.ones((3, 3))), 1.6)
    assert zero[16] == -1.0


def test_capsule_sphere_clearance_matches_sampled_clearance(wam):
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = wam.random_configuration(rng)
        spheres = [Sphere(position=rng.uniform([-1, 1, 0.5], [0, 2.5, 1.5]), radius=0.05) for _ in range(2)]
        a, b = wam.capsule_segments(q)
        exact, k = capsule_sphere_clearance(a, b, wam.capsule_radii, *sphere_params(spheres))
        sampled, link = min_clearance(wam, q, spheres, spacing=0.002)
        assert exact <= sampled + 1e-12 and sampled - exact < 1e-3
        if sampled - exact < 1e-4:
            assert wam.capsule_names[k] == link
    assert sphere_params([]) is not None and sphere_params([object()]) is None
