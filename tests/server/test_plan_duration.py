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
