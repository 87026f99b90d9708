"""Which demonstrations a training run takes (reactive_dmp.demos.training_set)."""

from __future__ import annotations

import numpy as np

from reactive_dmp.demos.training_set import obstacle_shapes, select_training_demos
from reactive_dmp.demos.types import Demonstration
from reactive_dmp.obstacles import Box, Sphere


def _demo(name: str, obstacles: list) -> Demonstration:
    t = np.linspace(0.0, 1.0, 50)
    positions = np.stack([t * 0.5, np.zeros_like(t), np.zeros_like(t)], axis=1)
    return Demonstration(t, positions, obstacles=obstacles, setting="1" if obstacles else "baseline", name=name)


def test_a_box_filter_takes_cubes_and_a_cube_filter_no_other_box() -> None:
    cube = _demo("cube", [Box(position=np.array([0.2, 0.3, 0.0]), size=np.full(3, 0.05))])
    brick = _demo("brick", [Box(position=np.array([0.2, 0.3, 0.0]), size=np.array([0.05, 0.1, 0.03]))])
    ball = _demo("ball", [Sphere(np.array([0.2, 0.3, 0.0]), radius=0.05)])
    free = _demo("free", [])
    assert (cube.shape, brick.shape, ball.shape, free.shape) == ("cube", "box", "sphere", "none")
    assert obstacle_shapes(["box"]) == ["box", "cube"]
    assert obstacle_shapes(["cube", "box"]) == ["cube", "box"]
    assert "none" not in obstacle_shapes(None) and obstacle_shapes(None).count("cube") == 1
    every = [cube, brick, ball, free]
    assert [d.name for d in select_training_demos(every, shapes=["box"]).demos] == ["cube", "brick"]
    assert [d.name for d in select_training_demos(every, shapes=["cube"]).demos] == ["cube"]
    chosen = select_training_demos(every, shapes=["sphere"])
    assert [d.name for d in chosen.demos] == ["ball"] and [d.name for d in chosen.baseline] == ["free"]
