"""The tick's whole-arm clearance fast path agrees with the library's sampled clearance."""

from __future__ import annotations

import numpy as np

from reactive_dmp.control._fast import capsule_sphere_clearance, sphere_params
from reactive_dmp.obstacles import Sphere
from reactive_dmp.robot import min_clearance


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
