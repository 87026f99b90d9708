"""The reference preprocessing: 1.5 cm trim, 300 Hz resampling, Butterworth, derivatives."""

from __future__ import annotations

import numpy as np
import pytest

from reactive_dmp.demos import Demonstration, DemonstrationError, preprocess, preprocess_arrays
from reactive_dmp.demos.preprocess import butterworth_smooth, resample_uniform, trim_still_ends


def _raw(rate: float = 120.0) -> tuple[np.ndarray, np.ndarray]:
    """0.5 s still, a 1.5 s min-jerk reach of 0.5 m along x, 0.5 s still."""
    t = np.arange(int(2.5 * rate) + 1) / rate
    s = np.clip((t - 0.5) / 1.5, 0, 1)
    x = 0.5 * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return t, np.column_stack([x, np.full_like(x, 2.0), np.full_like(x, 0.9)])


def test_trim_drops_the_still_ends_with_the_1p5_cm_rule() -> None:
    t, p = _raw()
    tt, pp = trim_still_ends(t, p)
    d0 = np.linalg.norm(p - p[0], axis=1)
    i0 = int(np.argmax(d0 >= 0.015))
    assert tt[0] == t[i0]  # the crossing sample is kept
    assert np.linalg.norm(pp[0] - p[0]) >= 0.015 and np.linalg.norm(p[i0 - 1] - p[0]) < 0.015
    assert np.linalg.norm(pp[-1] - p[-1]) >= 0.015
    assert tt[0] > 0.5 and tt[-1] < 2.0


def test_trim_refuses_a_demo_that_never_moves() -> None:
    t = np.linspace(0, 1, 50)
    with pytest.raises(DemonstrationError, match="never moves"):
        trim_still_ends(t, np.zeros((50, 3)))


def test_preprocessing_trims_and_resamples_to_300_hz() -> None:
    t, p = _raw()
    tt, pp, v, a = preprocess_arrays(t, p)
    assert tt[0] == 0.0
    assert np.allclose(np.diff(tt), 1 / 300, atol=1e-12)
    t_trim, _ = trim_still_ends(t, p)
    assert tt[-1] == pytest.approx(t_trim[-1] - t_trim[0], abs=1 / 300)
    assert pp.shape == v.shape == a.shape == (tt.size, 3)
    assert np.allclose(v, np.gradient(pp, tt, axis=0))
    assert np.allclose(a, np.gradient(v, tt, axis=0))
    # the movement survives filtering (peak speed of the min-jerk reach ~0.625 m/s)
    assert 0.5 < np.max(np.linalg.norm(v, axis=1)) < 0.7


def test_each_step_can_be_switched_off() -> None:
    t, p = _raw()
    tt, pp, _, _ = preprocess_arrays(t, p, trim=False, resample=False, smooth=False, zero_time=False)
    assert np.array_equal(tt, t) and np.array_equal(pp, p)
    tt, _, _, _ = preprocess_arrays(t, p, trim=False, smooth=False)
    assert tt.size == int(2.5 * 300) + 1
    _, _, v, a = preprocess_arrays(t, p, derivatives=False)
    assert not v.any() and not a.any()


def test_butterworth_is_zero_phase_and_removes_noise() -> None:
    t, p = resample_uniform(*_raw(), 300.0)
    noisy = p + np.random.default_rng(0).normal(0, 0.0005, p.shape)
    smooth = butterworth_smooth(noisy)
    clean = butterworth_smooth(p)
    assert smooth.shape == p.shape
    assert np.std(smooth - clean) < 0.2 * np.std(noisy - p)
    # zero phase: the smoothed reach crosses its midpoint at the same time
    mid = 0.25
    assert abs(t[np.argmax(clean[:, 0] > mid)] - t[np.argmax(p[:, 0] > mid)]) < 0.01
    # Wn = 0.01 at 300 Hz (1.5 Hz) keeps the reach within a few mm
    assert np.max(np.abs(clean - p)) < 0.01


def test_preprocess_keeps_the_demo_fields() -> None:
    t, p = _raw()
    d = Demonstration(t, p, setting="7", source="teleop", name="x")
    out = preprocess(d)
    assert (out.setting, out.source, out.name) == ("7", "teleop", "x")
    assert out.n_samples < d.n_samples * 300 / 120
