"""Which demonstrations a training run uses: the baseline and the single-obstacle avoidance demos.

One rule for every way in (the REST training job, ``reactive-dmp train``): obstacle-free demos form
the baseline; an avoidance demo is used only when it has exactly one obstacle, because the coupling
term is learned per obstacle (its targets are one obstacle's term) and a demonstration among several
obstacles has no target to learn from. Those are counted, not used.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import NamedTuple

from .types import Demonstration

__all__ = ["SHAPES", "TRAINABLE_SHAPES", "TrainingDemos", "matching_shapes", "obstacle_shapes", "select_training_demos"]

#: The shape labels a demonstration can have (:attr:`Demonstration.shape`).
SHAPES = ("none", "sphere", "cube", "box", "cylinder", "points", "mixed")
#: The shapes a training can select: one obstacle each ("mixed" demos, among several, never train).
TRAINABLE_SHAPES = tuple(s for s in SHAPES if s not in ("none", "mixed"))


def matching_shapes(shape: str) -> list[str]:
    """The shape labels a filter or check for ``shape`` accepts: a cube is a box too (a Box with equal
    sides is labelled "cube"), so "box" takes both; every other label only itself."""
    return ["box", "cube"] if shape == "box" else [shape]


def obstacle_shapes(shapes: Sequence[str] | None) -> list[str]:
    """The obstacle shapes a ``shapes`` filter means (None: every one; never "none"; "box" with "cube")."""
    return list(dict.fromkeys(m for s in (shapes or SHAPES) if s != "none" for m in matching_shapes(s)))


class TrainingDemos(NamedTuple):
    """The demonstrations a training run uses (:func:`select_training_demos`)."""

    baseline: list[Demonstration]
    demos: list[Demonstration]
    n_multi_obstacle: int  # matched the filter but have several obstacles, so are left out of ``demos``


def select_training_demos(demos: Iterable[Demonstration], *, shapes: Sequence[str] | None = None,
                          settings: Sequence[str] | None = None,
                          baseline_settings: Sequence[str] | None = None) -> TrainingDemos:
    """Split ``demos`` into the baseline and the avoidance demos a training run uses, in their order.

    Args:
        demos: any demonstrations (e.g. a whole dataset).
        shapes: avoidance demos' shapes to keep (:func:`obstacle_shapes`; default every one).
        settings: avoidance demos' settings to keep (default every one).
        baseline_settings: obstacle-free demos' settings to keep (default every one).

    Avoidance demos that match the filters but have several obstacles are counted in
    ``n_multi_obstacle`` and left out.
    """
    wanted_shapes = set(obstacle_shapes(shapes))
    wanted_settings = None if not settings else set(settings)
    wanted_baseline = None if not baseline_settings else set(baseline_settings)
    baseline: list[Demonstration] = []
    avoid: list[Demonstration] = []
    n_multi = 0
    for d in demos:
        if not d.obstacles:
            if wanted_baseline is None or d.setting in wanted_baseline:
                baseline.append(d)
            continue
        if d.shape not in wanted_shapes or (wanted_settings is not None and d.setting not in wanted_settings):
            continue
        if len(d.obstacles) != 1:
            n_multi += 1
            continue
        avoid.append(d)
    return TrainingDemos(baseline, avoid, n_multi)
