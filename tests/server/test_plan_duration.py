"""/plan's duration range and the DMP's explicit Euler bound agree (reactive_dmp.dmp.min_duration)."""

from __future__ import annotations

import pytest

from reactive_dmp.dmp import DMPConfig, min_duration
from server.services.plan import MIN_DURATION_S, parse_scene

SCENE = {"start": [-0.7, 2.0, 0.94], "goal": [-0.06, 2.04, 0.94]}


def test_the_default_range_lies_above_the_stability_bound() -> None:
    assert min_duration(DMPConfig()) < MIN_DURATION_S  # 0.042 s at 300 Hz: every accepted duration unrolls
    assert parse_scene({**SCENE, "duration": MIN_DURATION_S}, 1.6).duration == MIN_DURATION_S


def test_a_coarser_primitive_raises_the_minimum() -> None:
    shortest = max(MIN_DURATION_S, min_duration(DMPConfig(dt=0.02)))  # 0.25 s
    with pytest.raises(ValueError, match=r"scene\.duration must lie in \[0\.25, 20\.0\] s, got 0\.1"):
        parse_scene({**SCENE, "duration": 0.1}, 1.6, "scene", shortest)


def test_requests_batched_together_are_cut_to_what_one_rollout_holds() -> None:
    """Two valid requests of 256 scenes x 20 s with a 1 kHz model are 10.2 million samples together,
    over a rollout's limit: the planner runs them as several rollouts instead of failing both."""
    from types import SimpleNamespace

    from reactive_dmp.planning import MAX_ROLLOUT_SAMPLES
    from server.services.plan import _within_rollout_limit

    art = SimpleNamespace(primitive=SimpleNamespace(config=SimpleNamespace(dt=0.001)))
    items = [SimpleNamespace(scene=SimpleNamespace(duration=20.0 if i % 2 else 1.0), artifact=art)
             for i in range(512)]
    batches = _within_rollout_limit(items)
    assert [it for b in batches for it in b] == items  # every item once, in order
    assert len(batches) == 2
    for b in batches:
        assert len(b) * max(round(it.scene.duration / 0.001) + 1 for it in b) <= MAX_ROLLOUT_SAMPLES
    short = [SimpleNamespace(scene=SimpleNamespace(duration=1.6), artifact=art) for _ in range(300)]
    assert _within_rollout_limit(short) == [short]
