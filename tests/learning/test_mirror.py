"""Mirror augmentation (learning.mirrored_rows, train_from_demonstrations(mirror=True)): the mirrored
rows are those of the mirrored states, and a net trained with them treats left and right alike."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
from reactive_dmp.features import obstacle_features
from reactive_dmp.learning import baseline_primitive, mirrored_rows, train_from_demonstrations, training_data

_FLIP = np.array([1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def setup():
    prim = baseline_primitive(generate_baseline(seed=0, n_demos=3))
    demos = generate_setting("sphere", 1, seed=0, n_demos=3)  # beside the path: its detour is sideways
    return prim, demos, training_data(prim, demos)


def test_mirrored_rows_are_the_features_of_the_mirrored_state(setup):
    _, _, data = setup
    xm, ym = mirrored_rows(data.features, data.targets)
    for k, cloud in enumerate(data.clouds):
        rows = data.demo_index == k
        direct = obstacle_features(data.p[rows] * _FLIP, data.v[rows] * _FLIP, cloud * _FLIP, data.duration[rows])
        np.testing.assert_allclose(xm[rows], direct, atol=1e-12)
    np.testing.assert_array_equal(ym, data.targets * _FLIP)
    assert np.abs(data.features[:, 1]).max() > 0.01  # the y features are not trivially zero


def _asymmetry(artifact, data) -> float:
    """How far the net is from C(mirrored state) = mirrored C(state), relative to its output's size."""
    net = artifact.coupling_model()
    xm, _ = mirrored_rows(data.features, data.targets)
    y, y_m = net.predict(data.features), net.predict(xm)
    return float(np.abs(y_m - y * _FLIP)[:, 1:].mean() / np.abs(y[:, 1:]).mean())


def test_a_net_trained_with_mirrored_rows_treats_left_and_right_alike(setup):
    prim, demos, data = setup
    opts = dict(primitive=prim, select="first", closed_loop_rounds=0, seed=0, progress=False, max_epochs=60,
                restarts=1)
    plain = train_from_demonstrations([], demos, **opts)
    mirrored = train_from_demonstrations([], demos, mirror=True, **opts)
    assert mirrored.training["mirror"] is True and plain.training["mirror"] is False
    a_plain, a_mirror = _asymmetry(plain, data), _asymmetry(mirrored, data)
    assert a_mirror < 0.5 * a_plain, (a_mirror, a_plain)
    assert a_mirror < 0.25
