"""Input-noise augmentation (learning.augment_states): consistent features, and targets that pull a
perturbed state back to the demonstration ``stiffness`` times faster than the DMP's own spring-damper."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos.synthetic import generate_baseline, generate_setting
from reactive_dmp.features import obstacle_features
from reactive_dmp.learning import augment_states, baseline_primitive, training_data


@pytest.fixture(scope="module")
def setup():
    prim = baseline_primitive(generate_baseline(seed=0, n_demos=3))
    demos = generate_setting("cube", 0, seed=0, n_demos=2)
    return prim, demos, training_data(prim, demos)


def _noise(data, seed, pos_std, vel_std):
    rng = np.random.default_rng([seed, 17])
    return rng.standard_normal(data.p.shape) * pos_std, rng.standard_normal(data.v.shape) * vel_std


def test_stiffness_one_keeps_the_targets(setup):
    prim, demos, data = setup
    x, y = augment_states(prim, demos, data, copies=1, position_std=0.01, velocity_std=0.05, seed=2)
    np.testing.assert_array_equal(y, data.targets)
    dp, dv = _noise(data, 2, 0.01, 0.05)
    k = int(data.demo_index[0])
    rows = data.demo_index == k
    np.testing.assert_allclose(x[rows], obstacle_features(data.p[rows] + dp[rows], data.v[rows] + dv[rows],
                                                          data.clouds[k], data.duration[rows]))


def test_stiffness_pulls_back_across_the_path(setup):
    prim, demos, data = setup
    cfg = prim.config
    k = 2.0
    _, y = augment_states(prim, demos, data, copies=1, position_std=0.01, velocity_std=0.05, seed=2, stiffness=k)
    dp, dv = _noise(data, 2, 0.01, 0.05)
    tau_r = 0.5 / data.duration[:, None]
    expected = data.targets[:, 1:] - (cfg.alpha_z * cfg.beta_z * (k * k - 1) * dp[:, 1:]
                                      + cfg.alpha_z * (k - 1) * dv[:, 1:] / tau_r)
    np.testing.assert_allclose(y[:, 1:], expected)
    np.testing.assert_array_equal(y[:, 0], data.targets[:, 0])  # along the path: C_t,x is zeroed at unroll
    # the labelled acceleration error is critically damped with k times the DMP's own gains:
    # (C - C_t) - alpha_z*beta_z*dp - alpha_z*dv/tau_r = -k^2*alpha_z*beta_z*dp - k*alpha_z*dv/tau_r
    acc_err = (y[:, 1:] - data.targets[:, 1:]) - cfg.alpha_z * cfg.beta_z * dp[:, 1:] - cfg.alpha_z * dv[:, 1:] / tau_r
    np.testing.assert_allclose(acc_err, -k * k * cfg.alpha_z * cfg.beta_z * dp[:, 1:]
                               - k * cfg.alpha_z * dv[:, 1:] / tau_r)


def test_size_jitter_scales_each_rows_obstacle_about_its_centroid(setup):
    prim, demos, data = setup
    x0, _ = augment_states(prim, demos, data, copies=1, position_std=0.0, velocity_std=0.0, seed=2)
    x1, y1 = augment_states(prim, demos, data, copies=1, position_std=0.0, velocity_std=0.0, seed=2,
                            size_jitter=0.2)
    np.testing.assert_array_equal(y1, data.targets)
    np.testing.assert_allclose(x0, data.features)
    np.testing.assert_allclose(x1[:, 0:3], data.features[:, 0:3], atol=1e-12)  # the centroid stays
    np.testing.assert_allclose(x1[:, 12:15], data.features[:, 12:15])  # so does the velocity
    assert not np.allclose(x1[:, 3:12], data.features[:, 3:12])  # the nearest points move
