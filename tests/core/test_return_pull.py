"""The post-processing's return pull (``PostProcessing.return_past_obstacle``, not the paper's): past every
obstacle, the DMP's spring back to its uncoupled path, made faster across the reach."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp import _fused
from reactive_dmp.dmp import min_duration
from reactive_dmp.experiments.unseen import SPHERE_RADIUS, unseen_sphere_centers
from reactive_dmp.obstacles import Sphere, reference_sphere_points
from reactive_dmp.planning import DMPController, rollout
from reactive_dmp.postprocess import PostProcessing

PULL, NO_PULL = PostProcessing(), PostProcessing.paper()


class PlainCoupling:
    """The authors' net behind an interface the compiled kernel does not know: the numpy path."""

    name = "plain"

    def __init__(self, net) -> None:  # noqa: ANN001
        self.net = net

    def coupling_term(self, p, v, obstacle_points, duration):  # noqa: ANN001, ANN201
        return self.net.coupling_term(p, v, obstacle_points, duration)


def test_the_weight_comes_in_past_the_last_counted_obstacle() -> None:
    post = PostProcessing(return_ramp=0.04)
    p_x = np.array([0.1, 0.3, 0.31, 0.32, 0.34, 0.5])
    near, far = np.full(6, 0.2), np.full(6, 0.3)  # two obstacles' largest x
    w = post.return_weight(p_x, [near, far], [near - 0.1, far - 0.1], np.full(6, 0.6))
    np.testing.assert_allclose(w, [0.0, 0.0, 0.15625, 0.5, 1.0, 1.0])  # smoothstep of (p_x - 0.3) / 0.04
    # an obstacle beyond the goal is dropped by the post-processing, so it does not hold the pull back ...
    beyond = np.full(6, 0.9)
    np.testing.assert_allclose(post.return_weight(p_x, [near, far, beyond], [near - 0.1, far - 0.1, beyond - 0.1],
                                                  np.full(6, 0.6)), w)
    # ... unless the drop is off
    kept = PostProcessing(return_ramp=0.04, drop_beyond_goal=False)
    assert np.all(kept.return_weight(p_x, [near, beyond], [near - 0.1, beyond - 0.1], np.full(6, 0.6)) == 0.0)
    assert np.all(post.return_weight(p_x, [], [], np.full(6, 0.6)) == 0.0)
    assert np.all(NO_PULL.return_weight(p_x, [near], [near - 0.1], np.full(6, 0.6)) == 0.0)


@pytest.mark.parametrize(("field", "value"), [("return_speedup", 0.5), ("return_speedup", 25.0),
                                              ("return_speedup", float("nan")), ("return_speedup", "4"),
                                              ("return_speedup", True), ("return_ramp", 0.0), ("return_ramp", -0.1),
                                              ("return_ramp", float("inf")), ("return_past_obstacle", "yes")])
def test_bad_settings_are_refused_by_name(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        PostProcessing(**{field: value})


def test_the_pull_is_zero_without_a_deviation_and_keeps_the_x_axis_free() -> None:
    tau_r, soon = np.array([0.3, 0.3]), np.array([0.2, 0.2])
    pull = PULL.return_pull(np.ones(2), np.zeros((2, 3)), np.zeros((2, 3)), tau_r, soon, 25.0, 6.25, 1 / 300)
    np.testing.assert_array_equal(pull, np.zeros((2, 3)))
    pull = PULL.return_pull(np.ones(1), np.array([[0.1, 0.05, -0.02]]), np.zeros((1, 3)), tau_r[:1], soon[:1], 25.0,
                            6.25, 1 / 300)
    assert pull[0, 0] == 0.0 and pull[0, 1] < 0.0 < pull[0, 2]  # towards the uncoupled path, across the reach


def test_the_pull_is_as_fast_as_the_time_left_needs() -> None:
    """With time to spare the DMP's own spring is left as it is; the less time is left, the stiffer the
    return, up to ``return_speedup``."""
    from reactive_dmp.postprocess import RETURN_SETTLE

    tau_r, e = np.array([0.3]), np.array([[0.0, 0.1, 0.0]])

    def pull(time_left: float, post: PostProcessing = PULL) -> float:
        return float(post.return_pull(np.ones(1), e, np.zeros((1, 3)), tau_r, np.array([time_left]), 25.0, 6.25,
                                      1 / 300)[0, 1])

    rate = 0.5 * 0.3 * 25.0
    assert pull(RETURN_SETTLE / rate) == 0.0 and pull(2.0) == 0.0  # s = 1 there
    s = 2.0  # RETURN_SETTLE / (rate * time_left) = 2
    assert pull(RETURN_SETTLE / (2 * rate)) == pytest.approx(-(s * s - 1) * 25.0 * 6.25 * 0.1)
    assert pull(0.3) < pull(0.5) < 0.0
    capped = -(8.0 ** 2 - 1) * 25.0 * 6.25 * 0.1
    assert pull(1e-6) == pytest.approx(capped) and pull(0.0) == pytest.approx(capped)
    assert pull(1e-6, PostProcessing(return_speedup=2.0)) == pytest.approx(-3 * 25.0 * 6.25 * 0.1)


def test_a_plan_is_the_papers_until_it_passes_the_obstacle_and_ends_at_the_goal(authors_primitive,
                                                                                  authors_network) -> None:
    """The unseen sphere the authors' net ends farthest from: 13 cm off with the paper's post-processing; the
    pull changes nothing before the sphere's last point along the reach and brings the plan to the goal."""
    prim = authors_primitive
    centers = unseen_sphere_centers(prim.start, prim.goal)
    pts = np.stack([reference_sphere_points(c, SPHERE_RADIUS) for c in centers])
    starts = np.broadcast_to(prim.start, (63, 3))
    paper = rollout(prim, starts, obstacle_points=[pts], model=authors_network, post=NO_PULL)
    k = int(np.argmax(np.linalg.norm(paper.final_positions() - prim.goal, axis=1)))
    assert np.linalg.norm(paper.final_positions()[k] - prim.goal) > 0.1
    for backend in ("numpy", "compiled") if _fused.enabled() else ("numpy",):
        pulled = rollout(prim, starts[k:k + 1], obstacle_points=[pts[k:k + 1]], model=authors_network, post=PULL,
                         backend=backend)
        x_max = ((pts[k] - paper.origins[k]) @ paper.rotations[k])[:, 0].max()
        before = paper.positions_local[k, :, 0] <= x_max
        assert before.sum() > 100
        np.testing.assert_allclose(pulled.positions[0, before], paper.positions[k, before], atol=1e-12)
        assert np.linalg.norm(pulled.final_positions()[0] - prim.goal) < 0.02
        sphere = Sphere(centers[k], radius=SPHERE_RADIUS)
        assert sphere.signed_distance(pulled.positions[0]).min() > 0.0


def test_the_controller_pulls_as_the_rollout_does_for_any_model(authors_primitive, authors_network) -> None:
    """The 300 Hz controller (its compiled step for the net, its numpy term for any other model) against
    the batch unroll, with the pull on."""
    prim = authors_primitive
    pts = reference_sphere_points(unseen_sphere_centers(prim.start, prim.goal)[59], SPHERE_RADIUS)
    reference = rollout(prim, obstacle_points=[pts], model=authors_network, post=PULL, backend="numpy")
    n = int(reference.n_steps[0])
    for model in (authors_network, PlainCoupling(authors_network)):
        ctl = DMPController(prim, model=model, post=PULL)
        ctl.set_obstacles([pts])
        path = np.array([ctl.step().position for _ in range(n)])
        np.testing.assert_allclose(path, reference.positions[0, :n], atol=1e-9)
    assert np.linalg.norm(reference.final_positions()[0] - prim.goal) < 0.02


def test_the_fastest_pull_stays_stable_at_the_shortest_duration(authors_primitive, authors_network) -> None:
    """At the shortest duration explicit Euler allows, a 20-fold speed-up would be unstable: it is capped."""
    prim = authors_primitive
    post = PostProcessing(return_speedup=20.0, return_ramp=0.01)
    mid = (prim.start + prim.goal) / 2
    pts = Sphere(mid + [0.0, 0.0, 0.02], radius=0.05).points()
    t = 1.02 * min_duration(prim.config)
    for backend in ("numpy", "compiled") if _fused.enabled() else ("numpy",):
        ro = rollout(prim, durations=[t], obstacle_points=[pts], model=authors_network, post=post, backend=backend)
        assert np.all(np.isfinite(ro.positions)) and np.abs(ro.positions - prim.start).max() < 5.0
