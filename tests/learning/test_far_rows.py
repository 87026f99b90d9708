"""Rows for obstacles far from the path (``far_obstacle_rows``): "no detour there" as C_t = 0 targets."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
from reactive_dmp.learning import (
    FAR_MAX_DISTANCE,
    FAR_MIN_DISTANCE,
    baseline_primitive,
    far_obstacle_rows,
    training_data,
)


@pytest.fixture(scope="module")
def setup():
    primitive = baseline_primitive(generate_baseline(seed=0, n_demos=5))
    demos = generate_setting("cylinder", 0, seed=0, n_demos=3)
    return primitive, training_data(primitive, demos)


def test_far_rows_are_unrolled_states_beside_a_far_obstacle_labelled_zero(setup):
    primitive, data = setup
    x, y = far_obstacle_rows(primitive, data, scenes=12, seed=3, stride=5)
    assert x.shape[1] == data.features.shape[1] and len(x) == len(y) > 12 * 20
    assert np.all(y == 0.0)
    # the nearest obstacle point (features 4, 7, 10 are its x, y, z offsets from the state): at least
    # the minimum distance from the start-goal segment, less the baseline path's own bow (a few cm)
    nearest = np.linalg.norm(x[:, [3, 6, 9]], axis=1)
    assert nearest.min() > FAR_MIN_DISTANCE - 0.05
    assert nearest.max() < FAR_MAX_DISTANCE + 1.5 * np.linalg.norm(primitive.goal - primitive.start)
    # the states are the uncoupled unroll's: velocity features as the demonstrations', obstacle all around
    assert np.ptp(x[:, 1]) > 0.5 and np.ptp(x[:, 2]) > 0.5
    again, _ = far_obstacle_rows(primitive, data, scenes=12, seed=3, stride=5)
    np.testing.assert_array_equal(x, again)
    other, _ = far_obstacle_rows(primitive, data, scenes=12, seed=4, stride=5)
    assert other.shape != x.shape or not np.array_equal(other, x)


def test_no_scenes_no_rows_and_bad_distances_are_refused(setup):
    primitive, data = setup
    x, y = far_obstacle_rows(primitive, data, scenes=0)
    assert x.shape == (0, data.features.shape[1]) and y.shape == (0, 3)
    with pytest.raises(ValueError, match="min_distance"):
        far_obstacle_rows(primitive, data, scenes=2, min_distance=0.5, max_distance=0.2)
