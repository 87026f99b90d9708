"""The plan-time clearance check (planning.checked_rollout): a plan that comes too close to an obstacle
is unrolled again with the coupling term scaled up; the others are kept as they are."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.coupling import NeuralCoupling, ScaledCoupling, scaled_coupling
from reactive_dmp.experiments.unseen import SPHERE_RADIUS, unseen_sphere_centers
from reactive_dmp.metrics import virtual_sphere
from reactive_dmp.obstacles import reference_sphere_points
from reactive_dmp.planning import PlanCheck, checked_rollout, rollout


def _min_dn(ro, clouds):
    """Smallest d_n of each scene's valid samples to each cloud's virtual sphere, over the clouds."""
    out = np.full(ro.positions.shape[0], np.inf)
    for cloud in clouds:
        for s in range(ro.positions.shape[0]):
            c, r = virtual_sphere(cloud[s])
            d = (np.linalg.norm(ro.positions[s, : ro.n_steps[s]] - c, axis=1) - r) / r
            out[s] = min(out[s], d.min())
    return out


@pytest.fixture(scope="module")
def spheres(authors_primitive):
    centers = unseen_sphere_centers(authors_primitive.start, authors_primitive.goal)
    return np.stack([reference_sphere_points(c, SPHERE_RADIUS) for c in centers])


def test_only_the_plans_that_come_too_close_are_scaled(authors_primitive, authors_network, spheres):
    check = PlanCheck(margin=0.3)
    plain = rollout(authors_primitive, obstacle_points=[spheres], model=authors_network,
                    starts=np.broadcast_to(authors_primitive.start, (63, 3)))
    out = checked_rollout(authors_primitive, obstacle_points=[spheres], model=authors_network,
                          starts=np.broadcast_to(authors_primitive.start, (63, 3)), check=check)
    d_plain = _min_dn(plain, [spheres])
    close = d_plain <= check.margin
    assert close.any() and not close.all()  # the authors' net comes within the margin of some spheres
    # the plans that kept their distance are the plain ones, unchanged
    assert np.all(out.gains[~close] == 1.0)
    np.testing.assert_array_equal(out.rollout.positions[~close], plain.positions[~close])
    # the others were unrolled again with a larger gain and are clearer for it
    assert np.all(out.gains[close] > 1.0)
    assert np.all(out.min_distance[close] > d_plain[close])
    np.testing.assert_allclose(out.min_distance, _min_dn(out.rollout, [spheres]))
    np.testing.assert_array_equal(out.passed, out.min_distance > check.margin)
    # each rechecked plan is the first gain in the ladder that passes
    for s in np.flatnonzero(close & out.passed):
        for g in check.gains[1:check.gains.index(out.gains[s])]:
            lower = rollout(authors_primitive, obstacle_points=[spheres[s]], model=authors_network.scaled(g))
            assert _min_dn(lower, [spheres[s][None]])[0] <= check.margin


def test_without_a_passing_gain_the_clearest_plan_is_kept(authors_primitive, authors_network):
    # a sphere around the start: every plan starts inside it
    cloud = reference_sphere_points(authors_primitive.start, 0.05)
    check = PlanCheck(gains=(1.0, 2.0, 4.0), margin=0.3)
    out = checked_rollout(authors_primitive, obstacle_points=[cloud], model=authors_network, check=check)
    assert not out.passed[0]
    each = [_min_dn(rollout(authors_primitive, obstacle_points=[cloud], model=authors_network.scaled(g)),
                    [cloud[None]])[0] for g in check.gains]
    assert max(each) <= check.margin
    assert out.gains[0] == check.gains[int(np.argmax(each))]
    assert out.min_distance[0] == pytest.approx(max(each))


def test_the_nearest_of_several_obstacles_decides(authors_primitive, authors_network, spheres):
    far = spheres[0] + np.array([0.0, 0.0, 1.0])  # a metre above the first sphere
    near = spheres[31]  # on the straight path, mid-way
    out = checked_rollout(authors_primitive, obstacle_points=[far, near], model=authors_network)
    alone = checked_rollout(authors_primitive, obstacle_points=[near], model=authors_network)
    assert out.min_distance[0] == pytest.approx(_min_dn(out.rollout, [far[None], near[None]])[0])
    assert out.min_distance[0] < _min_dn(out.rollout, [far[None]])[0]
    assert out.passed[0] == alone.passed[0]


def test_a_scaled_model_is_the_model_times_its_gain(authors_network):
    rng = np.random.default_rng(0)
    p, v = rng.normal(0, 0.1, (5, 3)), rng.normal(0, 0.3, (5, 3))
    cloud = rng.normal(0.3, 0.05, (20, 3))
    base = authors_network.coupling_term(p, v, cloud, 1.6)
    doubled = scaled_coupling(authors_network, 2.0)
    assert isinstance(doubled, NeuralCoupling)  # still a network: the compiled unroll applies
    np.testing.assert_allclose(doubled.coupling_term(p, v, cloud, 1.6), 2.0 * base, rtol=1e-12, atol=1e-12)

    class Constant:
        def coupling_term(self, p, v, obstacle_points, duration):  # noqa: ANN001, ANN201
            return np.ones_like(p)

    other = scaled_coupling(Constant(), 0.5)
    assert isinstance(other, ScaledCoupling)
    np.testing.assert_array_equal(other.coupling_term(p, v, cloud, 1.6), np.full((5, 3), 0.5))
    assert scaled_coupling(authors_network, 1.0) is authors_network
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="coupling gain must be positive"):
            scaled_coupling(authors_network, bad)


@pytest.mark.parametrize("kw, match", [({"gains": ()}, "gains"), ({"gains": (1.0, -2.0)}, "gains"),
                                       ({"gains": (1.0, float("nan"))}, "gains"), ({"margin": float("inf")}, "margin")])
def test_bad_plan_checks_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        PlanCheck(**kw)


def test_an_obstacle_without_a_virtual_sphere_is_left_out_of_the_check(authors_primitive, authors_network, spheres):
    point = np.repeat(spheres[31][:1], 4, axis=0)  # four identical points: no virtual sphere
    out = checked_rollout(authors_primitive, obstacle_points=[point], model=authors_network)
    assert out.min_distance[0] == np.inf and out.passed[0] and out.gains[0] == 1.0
    both = checked_rollout(authors_primitive, obstacle_points=[point, spheres[31]], model=authors_network)
    alone = checked_rollout(authors_primitive, obstacle_points=[spheres[31]], model=authors_network)
    assert both.min_distance[0] == pytest.approx(_min_dn(both.rollout, [spheres[31][None]])[0])
    assert both.gains[0] == alone.gains[0]


def test_a_rechecked_scene_shorter_than_the_batch_is_padded_as_rollout_pads(authors_primitive, authors_network,
                                                                           spheres):
    # scene 0 comes too close (sphere 18, the default duration), scene 1 is a far sphere and twice as long
    clouds = np.stack([spheres[17], spheres[17] + np.array([0.0, 0.0, 0.5])])
    durations = np.array([authors_primitive.duration, 2.0 * authors_primitive.duration])
    starts = np.broadcast_to(authors_primitive.start, (2, 3))
    out = checked_rollout(authors_primitive, starts, durations=durations, obstacle_points=[clouds],
                          model=authors_network)
    assert out.gains[0] > 1.0 and out.gains[1] == 1.0
    alone = rollout(authors_primitive, durations=durations[0], obstacle_points=[clouds[0]],
                    model=authors_network.scaled(out.gains[0]))
    n = int(alone.n_steps[0])
    assert out.rollout.n_steps[0] == n < out.rollout.positions.shape[1]
    for f in ("positions", "velocities", "accelerations", "coupling", "positions_local"):
        got, want = getattr(out.rollout, f)[0], getattr(alone, f)[0]
        np.testing.assert_allclose(got[:n], want[:n], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got[n:], np.repeat(want[n - 1:n], got.shape[0] - n, axis=0))
    np.testing.assert_allclose(out.rollout.final_positions()[0], alone.final_positions()[0], atol=1e-12)


def test_without_coupling_the_check_only_measures(authors_primitive, spheres, monkeypatch):
    import reactive_dmp.planning as planning

    calls = []
    real = planning.rollout
    monkeypatch.setattr(planning, "rollout", lambda *a, **k: calls.append(1) or real(*a, **k))
    out = checked_rollout(authors_primitive, obstacle_points=[spheres[31]], model=None)
    assert len(calls) == 1  # no gain can change an uncoupled unroll
    assert not out.passed[0] and out.gains[0] == 1.0  # the straight path runs through the sphere
    assert out.min_distance[0] < 0


def test_obstacles_given_as_an_iterator_are_checked_like_a_list(authors_primitive, authors_network, spheres):
    """rollout reads obstacle_points once; the check reads them again for the clearance, and a
    generator read twice is empty the second time, which passed every plan unchecked."""
    as_list = checked_rollout(authors_primitive, obstacle_points=[spheres[25]], model=authors_network)
    as_iter = checked_rollout(authors_primitive, obstacle_points=iter([spheres[25]]), model=authors_network)
    assert np.isfinite(as_list.min_distance).all()
    np.testing.assert_array_equal(as_iter.min_distance, as_list.min_distance)
    np.testing.assert_array_equal(as_iter.rollout.positions, as_list.rollout.positions)


def test_a_rollout_too_long_to_hold_is_refused_before_it_allocates(authors_primitive):
    from reactive_dmp.planning import MAX_ROLLOUT_SAMPLES

    with pytest.raises(ValueError, match=f"a rollout holds at most {MAX_ROLLOUT_SAMPLES}"):
        rollout(authors_primitive, durations=1e6)
    with pytest.raises(ValueError, match="split the batch"):
        rollout(authors_primitive, starts=np.broadcast_to(authors_primitive.start, (30_000, 3)))
