"""Feature/target alignment of the training data (REFERENCE §1, §3, §4): the one-step shift.

A demonstration that *is* a closed-loop unroll of a known coupling model must give training rows whose
targets equal that model's (post-processed) output on the row's features. That holds only with the
features of sample i-1 paired with the target of sample i; the same sample or a shift of 2 breaks it.
"""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos.synthetic import generate_baseline, make_obstacle
from reactive_dmp.demos.types import Demonstration
from reactive_dmp.dmp import coupling_term_targets
from reactive_dmp.features import obstacle_features
from reactive_dmp.learning import as_trajectory, baseline_primitive, training_data
from reactive_dmp.planning import rollout
from reactive_dmp.postprocess import PostProcessing


class VelocityCoupling:
    """C_t = M @ ((T/0.5) v) + the obstacle offset weighted by speed: zero at rest (so the demo's g0 is
    exact), smooth, and depends on both the position and the velocity features."""

    M = np.array([[0.0, 0.0, 0.0], [3.0, -20.0, 5.0], [8.0, 4.0, -15.0]])

    def coupling_term(self, p, v, obstacle_points, duration):  # noqa: ANN001
        f = obstacle_features(np.asarray(p), np.asarray(v), getattr(obstacle_points, "points", obstacle_points),
                              duration)
        return self.from_features(f)

    def from_features(self, f):  # noqa: ANN001
        speed = np.linalg.norm(f[:, 12:15], axis=1, keepdims=True)
        return f[:, 12:15] @ self.M.T + 40.0 * speed * f[:, 0:3]


@pytest.fixture(scope="module")
def unrolled_demo():
    prim = baseline_primitive(generate_baseline(seed=0, n_demos=3))
    ob = make_obstacle("sphere", prim.frame.points_to_world(np.array([0.33, 0.0, 0.0])))
    T = 1.5
    ro = rollout(prim, obstacle_points=[ob.points()], model=VelocityCoupling(), durations=T,
                 post=PostProcessing.off())
    n = int(ro.n_steps[0])
    t = np.arange(n) * prim.config.dt
    demo = Demonstration(t, ro.positions[0, :n], ro.velocities[0, :n], ro.accelerations[0, :n], obstacles=[ob],
                         setting="s", source="synthetic", name="unrolled")
    return prim, demo, ro


def test_targets_reproduce_the_applied_coupling(unrolled_demo):
    prim, demo, ro = unrolled_demo
    ct, _ = coupling_term_targets(prim, as_trajectory(demo))
    applied = ro.coupling[0, : ct.shape[0]]
    scale = np.abs(applied).max()
    assert scale > 1.0
    assert np.abs(ct - applied).max() < 1e-6 * scale


def test_one_step_shift(unrolled_demo):
    prim, demo, _ = unrolled_demo
    data = training_data(prim, [demo])
    model = VelocityCoupling()
    scale = np.abs(data.targets).max()
    err = np.abs(model.from_features(data.features) - data.targets).max() / scale
    assert err < 1e-6  # features of sample i-1 -> target of sample i

    # The same pairing built with other shifts is wrong by orders of magnitude.
    ct, (y, yd, _) = coupling_term_targets(prim, as_trajectory(demo), frame=prim.frame)
    pts = prim.frame.points_to_local(demo.obstacles[0].points())
    for shift in (0, 2):
        f = obstacle_features(y[: y.shape[0] - shift], yd[: y.shape[0] - shift], pts, demo.duration)
        wrong = np.abs(model.from_features(f) - ct[shift:]).max() / scale
        assert wrong > 1e3 * max(err, 1e-12), shift
    # and training_data's rows are exactly the shift-1 pairing
    np.testing.assert_allclose(data.features, obstacle_features(y[:-1], yd[:-1], pts, demo.duration))
    np.testing.assert_allclose(data.targets, ct[1:])
