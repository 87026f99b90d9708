"""The reference preprocessing of a raw motion-capture reach (REFERENCE §9, data/SOURCE.md).

Steps, each switchable by a keyword flag of :func:`preprocess_arrays` / :func:`preprocess`:

1. ``trim``: drop the still ends. Leading samples are dropped until the position has moved
   ``trim_threshold`` (1.5 cm) from the first sample; the first sample at or beyond it is kept.
   The same from the end, against the last sample.
2. ``resample``: cubic interpolation (scipy) onto a uniform grid at ``rate_hz`` (300 Hz, the control
   rate), t = 0, 1/rate, ... from the first kept sample.
3. ``smooth``: zero-phase Butterworth low-pass (``scipy.signal.butter`` order 2, ``Wn`` = 0.01 of
   Nyquist, ``filtfilt``) after padding both ends with the end values to 1.85x the length; the
   padding is cut off again.
4. ``derivatives``: velocities and accelerations by ``numpy.gradient`` of the (filtered) positions.

Positions are (N, 3) in the world frame, m; times (N,) in s.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline
from scipy.signal import butter, filtfilt

from .types import Demonstration, DemonstrationError, finite_difference

__all__ = [
    "CONTROL_RATE_HZ",
    "FILTER_ORDER",
    "FILTER_PAD_FACTOR",
    "FILTER_WN",
    "TRIM_THRESHOLD_M",
    "butterworth_smooth",
    "preprocess",
    "preprocess_arrays",
    "resample_uniform",
    "trim_still_ends",
]

CONTROL_RATE_HZ = 300.0
TRIM_THRESHOLD_M = 0.015
FILTER_ORDER = 2
FILTER_WN = 0.01
FILTER_PAD_FACTOR = 1.85

Arrays = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


def trim_still_ends(t: ArrayLike, positions: ArrayLike, threshold: float = TRIM_THRESHOLD_M, *,
                    name: str | None = None, detect_window: int = 1
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Drop the still start and end (the 1.5 cm rule).

    Args:
        t: (N,) s.
        positions: (N, 3) m, world frame.
        threshold: displacement (m) from the first (last) sample that marks the start (end) of motion.
        detect_window: samples of a moving average the displacement is measured on (1 = the raw
            samples, the reference rule). A threshold of a few mm needs a window of several samples,
            or marker noise alone crosses it while the hand is still.

    Returns:
        (t, positions) of the kept samples i0..i1 inclusive, where i0 is the first sample at least
        ``threshold`` from the first sample and i1 the last sample at least ``threshold`` from the last.
    """
    tt = np.asarray(t, dtype=float)
    p = np.asarray(positions, dtype=float)
    w = int(detect_window)
    if w < 1:
        raise ValueError(f"detect_window must be at least 1, got {w}")
    if w > 1 and len(p) > w:
        kernel = np.ones(w) / w
        smooth = np.column_stack([np.convolve(p[:, k], kernel, mode="same") for k in range(3)])
        half = w // 2
        smooth[:half], smooth[-half:] = p[:w].mean(axis=0), p[-w:].mean(axis=0)  # no zero-padding edges
    else:
        smooth = p
    moved_from_start = np.linalg.norm(smooth - smooth[0], axis=1) >= threshold
    moved_from_end = np.linalg.norm(smooth - smooth[-1], axis=1) >= threshold
    if not moved_from_start.any() or not moved_from_end.any():
        raise DemonstrationError(f"never moves {threshold * 100:g} cm from its end points: nothing to trim to",
                                 name=name, field="positions")
    i0 = int(np.argmax(moved_from_start))
    i1 = int(len(p) - 1 - np.argmax(moved_from_end[::-1]))
    if i1 - i0 < 3:
        raise DemonstrationError("fewer than 4 samples remain after trimming the still ends", name=name,
                                 field="positions")
    return tt[i0:i1 + 1].copy(), p[i0:i1 + 1].copy()


def resample_uniform(t: ArrayLike, positions: ArrayLike, rate_hz: float = CONTROL_RATE_HZ
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cubic-spline resampling of (N,) times and (N, 3) positions onto t0 + k / rate_hz.

    Returns (M,) times (starting at t[0]) and (M, 3) positions, M = floor((t[-1]-t[0]) * rate) + 1.
    """
    tt = np.asarray(t, dtype=float)
    p = np.asarray(positions, dtype=float)
    n = int(np.floor((tt[-1] - tt[0]) * rate_hz + 1e-9)) + 1
    grid = tt[0] + np.arange(n) / rate_hz
    return grid, CubicSpline(tt, p, axis=0)(grid)


def butterworth_smooth(positions: ArrayLike, *, order: int = FILTER_ORDER, wn: float = FILTER_WN,
                       pad_factor: float = FILTER_PAD_FACTOR) -> NDArray[np.float64]:
    """Zero-phase Butterworth low-pass of (N, D) samples (``filtfilt``), ends padded to ``pad_factor`` x N.

    The signal is extended at both ends by repeating its first and last sample (half of the extra
    length on each side), filtered forward and backward, and cut back to its N samples.
    """
    p = np.asarray(positions, dtype=float)
    n = p.shape[0]
    extra = max(0, int(round(pad_factor * n)) - n)
    front, back = extra // 2, extra - extra // 2
    padded = np.concatenate([np.repeat(p[:1], front, axis=0), p, np.repeat(p[-1:], back, axis=0)])
    b, a = butter(order, wn)
    padlen = min(3 * max(len(a), len(b)), padded.shape[0] - 1)
    return filtfilt(b, a, padded, axis=0, padlen=padlen)[front:front + n]


def preprocess_arrays(t: ArrayLike, positions: ArrayLike, *, trim: bool = True,
                      trim_threshold: float = TRIM_THRESHOLD_M, trim_window: int = 1, resample: bool = True,
                      rate_hz: float = CONTROL_RATE_HZ, smooth: bool = True, order: int = FILTER_ORDER,
                      wn: float = FILTER_WN, pad_factor: float = FILTER_PAD_FACTOR,
                      derivatives: bool = True, zero_time: bool = True, name: str | None = None) -> Arrays:
    """Run the reference preprocessing on raw samples.

    Args:
        t: (N,) s, strictly increasing.
        positions: (N, 3) world frame, m.
        trim, resample, smooth, derivatives: switch the steps (see the module docstring).
        zero_time: shift the time so that the first kept sample is at t = 0.

    Returns:
        t (M,) s, positions (M, 3) m, velocities (M, 3) m/s, accelerations (M, 3) m/s^2; without
        ``derivatives`` the velocities and accelerations are zeros.
    """
    tt = np.asarray(t, dtype=float)
    p = np.asarray(positions, dtype=float)
    if trim:
        tt, p = trim_still_ends(tt, p, trim_threshold, name=name, detect_window=trim_window)
    if resample:
        tt, p = resample_uniform(tt, p, rate_hz)
    if smooth:
        p = butterworth_smooth(p, order=order, wn=wn, pad_factor=pad_factor)
    if zero_time:
        tt = tt - tt[0]
    if derivatives:
        v = finite_difference(p, tt)
        a = finite_difference(v, tt)
    else:
        v = np.zeros_like(p)
        a = np.zeros_like(p)
    return tt, p, v, a


def preprocess(demo: Demonstration, **flags: Any) -> Demonstration:
    """A new :class:`Demonstration` preprocessed by :func:`preprocess_arrays` (same obstacles, setting,
    source, name; ``meta["preprocessed"]`` records the flags)."""
    t, p, v, a = preprocess_arrays(demo.t, demo.positions, name=demo.name or None, **flags)
    meta = {**demo.meta, "preprocessed": {k: val for k, val in flags.items()} or "reference"}
    return Demonstration(t, p, v, a, obstacles=list(demo.obstacles), setting=demo.setting,
                         source=demo.source, name=demo.name, meta=meta)
