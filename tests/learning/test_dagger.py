"""Closed-loop data aggregation (DAgger rounds), fade-aware targets and the trainer's warm start.

The paper's procedure fits the net to demonstrated states only; in closed loop the DMP starts at rest
where the trimmed demonstrations are already moving, and the net meets states it never saw. These
tests check the pieces that fix that, on small data so they run in seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
from reactive_dmp.learning import (
    auto_row_stride,
    baseline_primitive,
    closed_loop_check,
    closed_loop_rows,
    fade_compensated,
    pull_back,
    train_from_demonstrations,
    training_data,
)
from reactive_dmp.planning import rollout
from reactive_dmp.postprocess import PostProcessing
from reactive_dmp.training import train_coupling_network


@pytest.fixture(scope="module")
def primitive():
    return baseline_primitive(generate_baseline(seed=0, n_demos=5))


@pytest.fixture(scope="module")
def cube_above():
    demos = generate_setting("cube", 2, seed=0, n_demos=6)  # template 2: above the path, the cube intersects it
    assert demos[0].meta["category"] == "above"
    return demos


def test_closed_loop_rows_follow_the_unroll_and_carry_the_mean_demo_labels(primitive, cube_above):
    data = training_data(primitive, cube_above)
    x, y = closed_loop_rows(primitive, cube_above, data, None, stride=1, unrolls=1)
    # One unroll (the median duration) without coupling: its states, and the mean C_t at each phase.
    dur = float(np.median([d.duration for d in cube_above]))
    ro = rollout(primitive, durations=[dur], obstacle_points=[cube_above[0].obstacles[0].points()])
    n = int(ro.n_steps[0])
    assert x.shape == (n - 1, 17) and y.shape == (n - 1, 3)
    # Features 1-3 are o_c - p for the unroll's states (shifted one step), not the demonstrations'.
    o_c = primitive.frame.points_to_local(cube_above[0].obstacles[0].points()).mean(axis=0)
    np.testing.assert_allclose(x[:, :3], o_c - ro.positions_local[0, : n - 1], atol=1e-9)
    # The label at the last phase is the mean of the demonstrations' last targets.
    last = [data.targets[np.flatnonzero(data.demo_index == k)[-1]] for k in range(len(cube_above))]
    np.testing.assert_allclose(y[-1], np.mean(last, axis=0), atol=1e-9)
    # Mid-movement the mean label pushes over the cube (local +z), as every demonstration does.
    assert y[(n - 1) // 4, 2] > 0.0


def test_closed_loop_stiffness_pulls_the_labels_towards_the_mean_demonstrated_state(primitive, cube_above):
    data = training_data(primitive, cube_above)
    x1, y1 = closed_loop_rows(primitive, cube_above, data, None, stride=1, unrolls=1)
    x2, y2 = closed_loop_rows(primitive, cube_above, data, None, stride=1, unrolls=1, stiffness=2.0)
    np.testing.assert_array_equal(x2, x1)  # the same states; only the labels change
    np.testing.assert_array_equal(y2[:, 0], y1[:, 0])  # not along the path (C_t,x is zeroed at unroll)
    # the uncoupled unroll runs through the cube that every demonstration passes over: where it is
    # far below them the added label pushes it up, and by pull_back of its error to their mean state
    n = y1.shape[0] + 1
    phase = np.arange(1, n) / (n - 1)
    dur = float(np.median([d.duration for d in cube_above]))
    mean_p, mean_v = np.zeros((n - 1, 3)), np.zeros((n - 1, 3))
    for k, d in enumerate(cube_above):
        r = np.flatnonzero(data.demo_index == k)
        at = np.arange(1, r.size + 1) / r.size
        share = 1.0 / len(cube_above)
        mean_p += np.stack([np.interp(phase, at, data.p[r, j]) for j in range(3)], axis=1) * share
        mean_v += np.stack([np.interp(phase, at, data.v[r, j]) for j in range(3)], axis=1) * d.duration / dur * share
    # the unroll's states, from its features: o_c - p (1-3) and (T / 0.5) v (13-15)
    o_c = primitive.frame.points_to_local(cube_above[0].obstacles[0].points()).mean(axis=0)
    p, v = o_c - x1[:, :3], x1[:, 12:15] / (dur / 0.5)
    np.testing.assert_allclose(y2 - y1, pull_back(primitive.config, p - mean_p, v - mean_v, 0.5 / dur, 2.0), atol=1e-9)
    below = (mean_p[:, 2] - p[:, 2]) > 0.05
    assert below.sum() > 20 and np.all((y2 - y1)[below, 2] > 0)


def test_closed_loop_rows_with_a_stride_and_several_unrolls(primitive, cube_above):
    data = training_data(primitive, cube_above)
    x1, _ = closed_loop_rows(primitive, cube_above, data, None, stride=1, unrolls=3)
    x4, y4 = closed_loop_rows(primitive, cube_above, data, None, stride=4, unrolls=3)
    assert x4.shape[0] == y4.shape[0]
    assert x1.shape[0] / 4 - 3 <= x4.shape[0] <= x1.shape[0] / 4 + 3


def test_fade_compensated_targets_survive_the_fade():
    post = PostProcessing()
    rng = np.random.default_rng(0)
    targets = rng.standard_normal((50, 3))
    p_x = np.linspace(-0.2, 0.4, 50)
    o_max = 0.1
    raw = fade_compensated(targets, p_x, o_max, post)
    faded = raw * post.fade(p_x, o_max)[:, None]
    kept = post.fade(p_x, o_max) >= 0.1  # where the fade is not below the floor, the unroll gets C_t back
    np.testing.assert_allclose(faded[kept], targets[kept], rtol=1e-12)
    np.testing.assert_array_equal(raw[p_x <= o_max], targets[p_x <= o_max])  # before the obstacle: unchanged
    assert np.all(np.abs(raw) >= np.abs(targets) - 1e-15)
    assert np.all(np.abs(raw) <= 10.0 * np.abs(targets) + 1e-12)  # capped at 1 / MIN_FADE
    off = PostProcessing(fade_past_obstacle=False)
    np.testing.assert_array_equal(fade_compensated(targets, p_x, o_max, off), targets)


def test_post_processing_fade_matches_apply():
    post = PostProcessing(zero_x=False, drop_beyond_goal=False)
    rng = np.random.default_rng(1)
    ct = rng.standard_normal((20, 3))
    p = np.column_stack([np.linspace(0.0, 0.6, 20), np.zeros(20), np.zeros(20)])
    pts = np.array([[0.2, 0.0, 0.0], [0.25, 0.01, 0.0]])
    out = post.apply(ct.copy(), p, pts, np.array([0.7, 0.0, 0.0]))
    np.testing.assert_allclose(out, ct * post.fade(p[:, 0], 0.25)[:, None], rtol=1e-12)


@pytest.fixture(scope="module")
def cube_below():
    demos = generate_setting("cube", 3, seed=0, n_demos=6)  # template 3: below the path, touching it
    assert demos[0].meta["category"] == "below"
    return demos


def test_dagger_rounds_fix_the_paper_nets_closed_loop_failure(primitive, cube_below):
    """The paper's procedure alone (no rounds) leaves the net failing the closed-loop check for most
    seeds; rounds of closed-loop data make it clear the cube and reach the goal for every seed, with
    the NMSE still small."""
    # the rounds alone: the unroll tuning, which would rescue the paper's nets too, is off
    kw = {"max_epochs": 200, "restarts": 1, "num_threads": 1, "candidates": 1, "unroll_tuning": False}
    befores, afters, arts = [], [], []
    for seed in (0, 1, 2):
        paper = train_from_demonstrations([], cube_below, seed=seed, primitive=primitive, closed_loop_rounds=0,
                                          fade_aware=False, **kw)
        ours = train_from_demonstrations([], cube_below, seed=seed, primitive=primitive, closed_loop_rounds=3, **kw)
        # the nets themselves: without the return pull, which would bring their plans to the goal
        befores.append(closed_loop_check(primitive, cube_below, paper.coupling_model(), post=PostProcessing.paper()))
        afters.append(closed_loop_check(primitive, cube_below, ours.coupling_model(), post=PostProcessing.paper()))
        arts.append(ours)
    assert sum(not b["passed"] for b in befores) >= 2, befores
    for after in afters:
        assert after["passed"], after
        # shortfall: how far from passing, 0 for a pass, summed over settings otherwise
        assert after["shortfall"] == 0.0
        assert after["clearance_min"] > 0.01 and after["goal_max"] <= 0.02
    before = next(b for b in befores if not b["passed"])
    assert before["shortfall"] > 0.0
    worst = before["per_setting"][next(iter(before["per_setting"]))]
    assert before["shortfall"] == pytest.approx(sum(v["shortfall"] for v in before["per_setting"].values()))
    assert worst["shortfall"] >= max(0.0, worst["goal"] - 0.02) + max(0.0, 0.005 - worst["clearance"]) - 1e-12
    rounds = [[c["round"] for c in art.training["closed_loop_candidates"]] for art in arts]
    assert all(r == list(range(len(r))) for r in rounds)
    assert any(r[-1] >= 1 for r in rounds), rounds  # some seed needed a round to pass
    for art in arts:
        assert max(art.metrics["nmse_test"][1:]) < 0.2, art.metrics
        # The reported NMSE is that of the faded output against C_t on demonstrated rows only.
        assert "nmse_trainer" in art.metrics and art.training["fade_aware"] is True


def test_rounds_keep_one_held_out_test_set(primitive, cube_above):
    art = train_from_demonstrations([], cube_above, seed=0, primitive=primitive, closed_loop_rounds=2,
                                    select="first", max_epochs=20, restarts=1, num_threads=1)
    data = training_data(primitive, cube_above)
    n_rows = art.training["data"]["n_samples"]
    assert art.training["data"]["row_stride"] == auto_row_stride(data.n) == 3
    assert art.training["result"]["n_test"] == round(0.2 * n_rows)  # demonstrated rows only


def test_auto_row_stride():
    assert auto_row_stride(7_000) == 3
    assert auto_row_stride(288_000) == 12
    assert auto_row_stride(1) == 3


def test_trainer_warm_start_and_fixed_test_rows():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (400, 17))
    y = np.tanh(x[:, :3] * 0.5 + 0.2 * x[:, 3:6])
    first = train_coupling_network(x, y, seed=0, restarts=1, max_epochs=30)
    test = np.arange(0, 400, 5)
    warm = train_coupling_network(x, y, seed=0, restarts=1, max_epochs=1, initial=first.params, test_index=test)
    np.testing.assert_array_equal(warm.test_index, test)
    assert warm.train_index.size == 320 and np.intersect1d(warm.train_index, test).size == 0
    # Warm start keeps the scalings and starts from the given weights: one epoch is no worse than them.
    start_mse = np.mean((first.params.forward(x) - y) ** 2)
    assert np.mean((warm.params.forward(x) - y) ** 2) <= start_mse * 1.05
    np.testing.assert_array_equal(warm.params.x_gain, first.params.x_gain)
    with pytest.raises(ValueError, match="does not match"):
        train_coupling_network(x, y, hidden=(8,), initial=first.params)
    with pytest.raises(ValueError, match="test_index"):
        train_coupling_network(x, y, test_index=[400])


def test_closed_loop_rows_jitter_adds_unrolls_with_the_obstacle_moved(primitive, cube_above):
    data = training_data(primitive, cube_above)
    x0, y0 = closed_loop_rows(primitive, cube_above, data, None, unrolls=1)
    xj, yj = closed_loop_rows(primitive, cube_above, data, None, unrolls=1, jitter=0.02)
    n = x0.shape[0]
    assert xj.shape[0] == 5 * n  # the median-duration unroll, then 4 with the obstacle moved
    np.testing.assert_allclose(xj[:n], x0)
    # Without coupling the unroll is the same; the centroid features see the obstacle moved by 2 cm.
    np.testing.assert_allclose(xj[n:2 * n, 1] - x0[:, 1], 0.02, atol=1e-9)  # +y
    np.testing.assert_allclose(xj[3 * n:4 * n, 2] - x0[:, 2], 0.02, atol=1e-9)  # +z
    for k in range(5):  # the labels are the unmoved setting's
        np.testing.assert_allclose(yj[k * n:(k + 1) * n], y0)


def _scripted_checks(monkeypatch, n_failed_per_call):
    """Replace the closed-loop check with one that reports the given failure counts, call by call (the
    training and the closed-loop rows stay real): the selection logic is what is under test."""
    import reactive_dmp.learning as learning

    calls = iter(n_failed_per_call)

    def check(*args, **kwargs):
        n = next(calls)
        return {"passed": n == 0, "n_failed": n, "shortfall": 0.01 * n, "clearance_min": 0.01, "d_n_min": 0.2,
                "goal_max": 0.01 + 0.01 * n, "per_setting": {}}

    monkeypatch.setattr(learning, "closed_loop_check", check)


@pytest.fixture(scope="module")
def four_cube_settings():
    return [d for k in range(4) for d in generate_setting("cube", k, seed=0, n_demos=3)]


def test_candidates_are_raced_after_round_one(primitive, four_cube_settings, monkeypatch):
    demos = four_cube_settings
    # the scripted checks are the rounds' (the unroll tuning would check again)
    kw = {"max_epochs": 5, "restarts": 1, "num_threads": 1, "candidates": 3, "closed_loop_rounds": 2,
          "unroll_tuning": False}

    def runs(art):
        return [(c["seed"], c["round"]) for c in art.training["closed_loop_candidates"]]

    # failed settings (of 4) per check: after round 1 seed 0 fails 3, seed 1000 fails 4, seed 2000 fails
    # 2 (it leads, though it was last after round 0); only seed 2000 runs round 2
    _scripted_checks(monkeypatch, [4, 3, 4, 4, 4, 2, 1])
    fractions = []
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive,
                                    progress=lambda f, info: fractions.append(f), **kw)
    assert runs(art) == [(0, 0), (0, 1), (1000, 0), (1000, 1), (2000, 0), (2000, 1), (2000, 2)]
    assert [c.get("raced_out", False) for c in art.training["closed_loop_candidates"]] == [
        False, True, False, True, False, False, False]
    assert art.training["kept_seed"] == 2000 and art.metrics["closed_loop"]["n_failed"] == 1
    assert fractions == sorted(fractions) and fractions[-1] == 1.0  # one bar over all 7 trainings

    # a seed near passing after round 1 (1 of 4 failed: NEAR_PASSING) goes on without waiting
    _scripted_checks(monkeypatch, [4, 1, 0])
    near = train_from_demonstrations([], demos, seed=0, primitive=primitive, **kw)
    assert runs(near) == [(0, 0), (0, 1), (0, 2)] and near.metrics["closed_loop"]["passed"]

    _scripted_checks(monkeypatch, [4, 0])  # a pass ends the search
    early = train_from_demonstrations([], demos, seed=0, primitive=primitive, **kw)
    assert runs(early) == [(0, 0), (0, 1)] and early.training["kept_seed"] == 0

    _scripted_checks(monkeypatch, [4, 3, 2, 4, 4, 3, 4, 2, 1])
    every = train_from_demonstrations([], demos, seed=0, primitive=primitive, race=False, **kw)
    assert len(runs(every)) == 9  # without racing each seed runs all its rounds, one after the other
    assert not any("raced_out" in c for c in every.training["closed_loop_candidates"])
    assert every.training["kept_seed"] == 2000
