"""How the coupling terms of several obstacles make one (``PostProcessing.combine_obstacles``): their sum
(the default), or per axis the strongest push each way, so obstacles that touch do not add up their
detours."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from reactive_dmp.artifacts import ModelArtifact
from reactive_dmp.obstacles import Sphere
from reactive_dmp.planning import DMPController, rollout
from reactive_dmp.postprocess import PostProcessing
from tests.conftest import PROJECT_ROOT


def test_strongest_keeps_the_largest_push_each_way_and_sum_adds() -> None:
    a = np.array([[3.0, -1.0, 2.0]])
    b = np.array([[5.0, -4.0, -1.0]])
    strongest = PostProcessing(combine_obstacles="strongest")
    np.testing.assert_array_equal(strongest.combine([a, b]), [[5.0, -4.0, 1.0]])  # z: +2 and -1 still balance
    np.testing.assert_array_equal(PostProcessing().combine([a, b]), [[8.0, -5.0, 1.0]])  # the default: the sum
    np.testing.assert_array_equal(strongest.combine([a]), a)
    np.testing.assert_array_equal(strongest.combine([a, a, a]), a)  # copies add nothing
    bad = replace(strongest, finite_only=False).combine([a, np.array([[np.nan, 0.0, 0.0]])])
    assert np.isnan(bad[0, 0]) and bad[0, 1] == -1.0  # a NaN is not hidden (the loop stops on it)
    with pytest.raises(ValueError, match="combine_obstacles must be one of"):
        PostProcessing(combine_obstacles="max")


class _CentroidPush:
    """A stand-in model: its term is the obstacle's centroid (local frame), so each obstacle's is known."""

    name = "centroid"

    def coupling_term(self, p, v, obstacle_points, duration):  # noqa: ANN001, ANN201
        pts = np.asarray(obstacle_points, dtype=float)
        c = pts.mean(axis=-2)
        return np.broadcast_to(c, np.asarray(p).shape).copy()


@pytest.mark.parametrize("rule", ["strongest", "sum"])
def test_the_controller_and_the_batched_unroll_combine_alike(authors_primitive, rule: str) -> None:
    """A model the compiled kernel cannot run takes the controller's per-obstacle path; its first term must
    be the rule applied to each obstacle's own term, and the same as the batched unroll's."""
    post = PostProcessing(zero_x=False, fade_past_obstacle=False, drop_beyond_goal=False, far_gate=False,
                          combine_obstacles=rule)
    mid = (authors_primitive.start + authors_primitive.goal) / 2
    obstacles = [Sphere(mid + [0.0, 0.1, -0.05], radius=0.05), Sphere(mid + [0.05, 0.3, 0.08], radius=0.05)]
    ctl = DMPController(authors_primitive, model=_CentroidPush(), post=post)
    ctl.set_obstacles(obstacles)
    each = []
    for ob in obstacles:
        one = DMPController(authors_primitive, model=_CentroidPush(), post=post)
        one.set_obstacles([ob])
        each.append(one.coupling()[None])
    np.testing.assert_allclose(ctl.coupling(), post.combine(each)[0], atol=1e-12)
    batched = rollout(authors_primitive, obstacle_points=obstacles, model=_CentroidPush(), post=post,
                      backend="numpy")
    np.testing.assert_allclose(batched.coupling[0, 0], ctl.coupling(), atol=1e-12)


def _plan(art: ModelArtifact, obstacles: list[Sphere], post: PostProcessing, backend: str):  # noqa: ANN202
    from server.plan_worker import service_primitive

    prim = service_primitive(art)
    ro = rollout(prim, obstacle_points=obstacles, model=art.coupling_model(), post=post, backend=backend)
    pos = ro.positions[0]
    clearance = min(float((np.linalg.norm(pos - o.position, axis=1) - o.radius).min()) for o in obstacles)
    return pos, clearance, float(np.linalg.norm(pos[-1] - prim.goal))


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_with_the_strongest_push_touching_spheres_are_avoided_like_one(backend: str) -> None:
    """Three spheres in a chain along the shipped model's path, each touching the next, 6 cm above it:
    summed (the default), their pushes end the plan 15.6 cm from the goal; the strongest push clears them
    all (5.4 cm) and ends 0.6 cm away. Both without the return pull, which would bring the summed plan
    back as well (checked last)."""
    from reactive_dmp import _fused

    if backend == "compiled" and not _fused.enabled():
        pytest.skip("numba is not installed or its JIT is disabled")
    art = ModelArtifact.load(PROJECT_ROOT / "models" / "default.json")
    mid = (np.asarray(art.primitive.start) + np.asarray(art.primitive.goal)) / 2
    chain = [Sphere(mid + [dx, 0.0, 0.06], radius=0.05) for dx in (-0.09, 0.0, 0.09)]
    strongest = PostProcessing(combine_obstacles="strongest", return_past_obstacle=False)
    _, summed_clear, summed_goal = _plan(art, chain, PostProcessing(return_past_obstacle=False), backend)
    pos, clear, goal = _plan(art, chain, strongest, backend)
    assert clear > 0.0 and summed_clear > 0.0
    assert goal < 0.05 < summed_goal, (goal, summed_goal)
    # a copy of an obstacle changes nothing under the strongest push
    copied, _, _ = _plan(art, [*chain, chain[1]], strongest, backend)
    np.testing.assert_array_equal(copied, pos)
    # the default post-processing's return pull brings the summed plan back once past the chain
    _, returned_clear, returned_goal = _plan(art, chain, PostProcessing(), backend)
    assert returned_clear > 0.0 and returned_goal < 0.02 < summed_goal, (returned_goal, summed_goal)
