"""Demonstrations whose time stamps jitter (a raw capture, stored as uploaded) train like even ones."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from reactive_dmp.demos.synthetic import generate_baseline
from reactive_dmp.demos.types import Demonstration
from reactive_dmp.dmp import TIME_STEP_TOLERANCE, time_step_spread
from reactive_dmp.learning import as_trajectory, baseline_primitive


def _jittered(demo: Demonstration, rng: np.random.Generator) -> Demonstration:
    """The same motion sampled at stamps up to 30 % of a step off the even grid."""
    step = float(np.mean(np.diff(demo.t)))
    t = demo.t + rng.uniform(-0.3, 0.3, demo.t.size) * step
    t[0], t[-1] = demo.t[0], demo.t[-1]
    return Demonstration(t, CubicSpline(demo.t, demo.positions, axis=0)(t), name=demo.name, setting=demo.setting)


def test_jittered_baseline_demos_fit_the_primitive_the_even_ones_fit():
    even = generate_baseline(0, 3)
    rng = np.random.default_rng(0)
    jittered = [_jittered(d, rng) for d in even]
    assert all(time_step_spread(d.t) > TIME_STEP_TOLERANCE for d in jittered)
    traj = as_trajectory(jittered[0])  # resampled onto an even grid
    assert time_step_spread(traj.t) < 1e-9
    a, b = baseline_primitive(even), baseline_primitive(jittered)
    np.testing.assert_allclose(b.start, a.start, atol=1e-9)
    np.testing.assert_allclose(b.goal, a.goal, atol=2e-3)
    scale = np.abs(a.weights).max()
    assert np.abs(b.weights - a.weights).max() < 0.05 * scale
