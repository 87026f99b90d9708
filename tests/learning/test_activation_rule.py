"""The rule by which a retrained model replaces the active one (policy if_better)."""

from __future__ import annotations


def test_a_model_whose_plans_miss_the_goal_never_beats_one_whose_plans_reach_it() -> None:
    """``if_better`` ranks by the unseen benchmark: a net that steers far from everything clears every
    sphere (no hits, a large closest approach) but ends metres from the goal, and must not win."""
    from reactive_dmp.learning import beats, misses_goal
    from reactive_dmp.planning import GOAL_MISS_SHARE

    good = {"hits": 1, "obstacle_distance_min": -0.1, "goal_distance_max": 0.1, "reach_m": 0.66}
    runaway = {"hits": 0, "obstacle_distance_min": 1.2, "goal_distance_max": 60.7, "reach_m": 0.66}
    assert "60.7 m from the goal" in misses_goal(runaway) and misses_goal(good) is None
    assert not beats(runaway, good) and beats(good, runaway)
    assert not beats(runaway, None)  # not even with no active model
    assert beats({**good, "hits": 0}, good) and not beats(good, {**good, "hits": 0})
    assert beats({**good, "obstacle_distance_min": 0.2}, good)
    edge = GOAL_MISS_SHARE * 0.66
    assert misses_goal({**good, "goal_distance_max": edge * 0.99}) is None
    assert misses_goal({**good, "goal_distance_max": edge * 1.01}) is not None
    assert misses_goal({**good, "goal_distance_max": float("nan")}) == "its plans are not finite"
    assert misses_goal({k: v for k, v in runaway.items() if k != "reach_m"}) is None  # an old card: no reach
    tiny = {**good, "reach_m": 0.006, "goal_distance_max": 0.004}  # a lift-and-place: 2 cm floor
    assert misses_goal(tiny) is None and misses_goal({**tiny, "goal_distance_max": 0.025}) is not None


def test_training_refuses_a_primitive_its_own_artifact_could_not_be_loaded_with() -> None:
    """Raw 1 kHz captures with 0.3 mm marker noise give accelerations of hundreds of m/s^2: the fitted
    primitive ends a metre from its goal, and import would refuse the model; training says so first."""
    import numpy as np
    import pytest

    from reactive_dmp.demos import preprocess
    from reactive_dmp.demos.synthetic import generate_baseline
    from reactive_dmp.demos.types import Demonstration
    from reactive_dmp.learning import baseline_primitive

    raw = []
    for i, d in enumerate(generate_baseline(n_demos=3)):
        t = np.arange(0.0, d.t[-1], 0.001)
        p = np.column_stack([np.interp(t, d.t, d.positions[:, k]) for k in range(3)])
        raw.append(Demonstration(t, p + np.random.default_rng(i).normal(0, 0.0003, p.shape)))
    with pytest.raises(ValueError, match="baseline demonstration.* is unusable: .* from the goal.*preprocessing"):
        baseline_primitive(raw)
    assert baseline_primitive([preprocess(d) for d in raw]).amplitude > 0.6  # preprocessed, the same captures fit
