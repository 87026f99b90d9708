"""The rule by which a retrained model replaces the active one (policy if_better)."""

from __future__ import annotations


def test_a_model_whose_plans_miss_the_goal_never_beats_one_whose_plans_reach_it() -> None:
    """``if_better`` ranks by the unseen benchmark: a net that steers far from everything clears every
    sphere (no hits, a large closest approach) but ends metres from the goal, and must not win."""
    from reactive_dmp.learning import GOAL_MISS_SHARE, beats, misses_goal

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
