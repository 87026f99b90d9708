"""Plausibility checks for demonstrations at the boundary (uploads, teleop, generated data).

:func:`validate_demonstration` raises :class:`DemonstrationError` (a ``ValueError``) whose message names
the file, the field and the reason; it returns a list of warnings for suspicious but usable data.
:func:`check_against_baseline` flags demos whose start or goal is far from the baseline's.

Thresholds (SI units, world frame): fewer than 20 samples, speed above 3 m/s or acceleration above
50 m/s^2 (both after light smoothing, so marker noise at a high capture rate is not taken for
motion), path shorter than 5 cm, coordinates above 10 m (cm or mm), or a demo over a minute long
that never reaches 1 cm/s (time stamps in milliseconds or nanoseconds) are refused, and so are
given velocities (accelerations) whose time integral strays from the positions (velocities) by
more than 5 cm + 25 % of the path length (0.05 m/s + 25 % of the peak speed): another unit, another
frame, gravity left in.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import savgol_filter

from .types import Demonstration, DemonstrationError, finite_difference

__all__ = [
    "BASELINE_TOLERANCE_M",
    "DemonstrationError",
    "MAX_ABS_POSITION_M",
    "MAX_ACCELERATION",
    "MAX_SPEED",
    "MIN_PATH_LENGTH",
    "MIN_SAMPLES",
    "check_against_baseline",
    "MIN_PEAK_SPEED",
    "smoothed_acceleration",
    "smoothed_velocity",
    "validate_arrays",
    "validate_demonstration",
]

MIN_SAMPLES = 20
MAX_SPEED = 3.0  # m/s
MAX_ACCELERATION = 50.0  # m/s^2, after light smoothing
MIN_PATH_LENGTH = 0.05  # m
MAX_ABS_POSITION_M = 10.0  # m; larger coordinates are taken as centimetres or millimetres

#: m/s; a demo longer than a minute whose hand never gets this fast has its time stamps in another
#: unit than seconds (a 0.5 m, 1.5 s reach stamped in ms peaks at 0.6 mm/s over "1500 s"); a slow,
#: careful 10 cm reach over 20 s is a demonstration
MIN_PEAK_SPEED = 0.01
_MIN_UNIT_SUSPECT_S = 60.0
#: m; a single reach longer than this is not an arm's: the positions are in cm or mm
_MAX_PLAUSIBLE_PATH_M = 3.0
#: m; a demo's start or goal farther than this from the baseline's is flagged (the issue's 10 cm)
BASELINE_TOLERANCE_M = 0.1
_SMOOTH_WINDOW_S = 0.05  # s, Savitzky-Golay window for the speed and acceleration checks
#: how far the time integral of given velocities (accelerations) may stray from the positions
#: (velocities): this plus a quarter of the path length (peak speed). Filtered or sensor rates drift a
#: little; rates in another unit, frame or order do not match at all, and would be trained on as given.
_RATE_DRIFT_M = 0.05
_RATE_DRIFT_M_S = 0.05
_RATE_DRIFT_SHARE = 0.25


def _units_guess(biggest: float) -> str:
    """What coordinates up to ``biggest`` (> 10) are likely in: beyond 1000 they would be more than 10 m
    even in centimetres; below, a workspace in cm (up to 10 m) and one in mm (up to 1 m) both fit."""
    return "units look like millimetres" if biggest > 100 * MAX_ABS_POSITION_M else \
        "units look like centimetres or millimetres"


def _first_bad(mask: NDArray[np.bool_]) -> int:
    return int(np.flatnonzero(mask.reshape(mask.shape[0], -1).any(axis=1))[0])


def _uniform_grid(t: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """The uniform time grid at the median step from ``t[0]`` to ``t[-1]``, and that step (s)."""
    dt = float(np.median(np.diff(t)))
    return t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1), dt


def _smoothed_derivative(t: ArrayLike, positions: ArrayLike, order: int) -> NDArray[np.float64]:
    """The ``order``-th derivative (N', 3) after light smoothing, on a uniform grid at the median step.

    The positions (N, 3) are linearly resampled to that grid and differentiated with a Savitzky-Golay
    filter (cubic, about 50 ms window), which removes marker-noise spikes but keeps real movement.
    """
    tt = np.asarray(t, dtype=float)
    p = np.asarray(positions, dtype=float)
    grid, dt = _uniform_grid(tt)
    n = len(grid)
    uniform = np.column_stack([np.interp(grid, tt, p[:, k]) for k in range(3)])
    window = max(5, int(round(_SMOOTH_WINDOW_S / dt)) | 1)
    if window > n:
        window = n if n % 2 else n - 1
    if window < 5:
        return np.gradient(uniform, dt, axis=0) if order == 1 else np.zeros((n, 3))
    return savgol_filter(uniform, window, 3, deriv=order, delta=dt, axis=0)


def smoothed_velocity(t: ArrayLike, positions: ArrayLike) -> NDArray[np.float64]:
    """Velocity (N', 3) m/s after light smoothing (see :func:`smoothed_acceleration`)."""
    return _smoothed_derivative(t, positions, 1)


def smoothed_acceleration(t: ArrayLike, positions: ArrayLike) -> NDArray[np.float64]:
    """Acceleration (N', 3) m/s^2 after light smoothing, for plausibility checks.

    The positions (N, 3) are linearly resampled to a uniform grid at the median time step and
    differentiated twice with a Savitzky-Golay filter (cubic, about 50 ms window), which removes
    marker-noise spikes but keeps real movement accelerations. Returns the samples on that grid.
    """
    return _smoothed_derivative(t, positions, 2)


def validate_arrays(t: ArrayLike, positions: ArrayLike, *, name: str | None = None,
                    min_samples: int = MIN_SAMPLES, max_speed: float = MAX_SPEED,
                    max_acceleration: float = MAX_ACCELERATION,
                    min_path_length: float = MIN_PATH_LENGTH) -> list[str]:
    """Check time stamps (N,) s and positions (N, 3) world m; raise DemonstrationError or return warnings."""
    tt = np.asarray(t, dtype=float)
    p = np.asarray(positions, dtype=float)
    if tt.ndim != 1:
        raise DemonstrationError(f"must have shape (N,), got {tt.shape}", name=name, field="t")
    if p.ndim != 2 or p.shape[1] != 3:
        raise DemonstrationError(f"must have shape (N, 3), got {p.shape}", name=name, field="positions")
    if p.shape[0] != tt.shape[0]:
        raise DemonstrationError(f"has {p.shape[0]} samples but t has {tt.shape[0]}", name=name,
                                 field="positions")
    for field_name, arr in (("t", tt), ("positions", p)):
        if np.isnan(arr).any():
            raise DemonstrationError(f"contains NaN at sample {_first_bad(np.isnan(arr))}", name=name,
                                     field=field_name)
        if np.isinf(arr).any():
            raise DemonstrationError(f"contains Inf at sample {_first_bad(np.isinf(arr))}", name=name,
                                     field=field_name)
    n = tt.shape[0]
    if n < min_samples:
        raise DemonstrationError(f"has {n} samples, fewer than the {min_samples} required", name=name,
                                 field="t")
    dt = np.diff(tt)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        raise DemonstrationError(
            f"time is not strictly increasing at sample {k + 1} (t={tt[k + 1]:.6g} s after {tt[k]:.6g} s)",
            name=name, field="t")
    biggest = float(np.max(np.abs(p)))
    if biggest > MAX_ABS_POSITION_M:
        raise DemonstrationError(
            f"coordinates up to {biggest:.4g} exceed {MAX_ABS_POSITION_M:g} m: {_units_guess(biggest)}; "
            "give positions in metres", name=name, field="positions")
    # smoothed first: raw differences of 0.5 mm marker noise at 1 kHz read as metres per second (and
    # add a metre of path length to a still hand)
    grid_dt = float(np.median(dt))
    speed = np.linalg.norm(smoothed_velocity(tt, p), axis=1)
    peak = float(np.max(speed))
    length = float(np.sum(speed[1:] + speed[:-1]) * 0.5 * grid_dt)
    if peak > max_speed:
        k = int(np.argmax(speed))
        hint = ""
        if length > _MAX_PLAUSIBLE_PATH_M:
            hint = (f"; a path of {length:.3g} m is no arm's reach: units look like centimetres or millimetres, "
                    "give positions in metres")
        raise DemonstrationError(
            f"speed {peak:.3g} m/s at t={tt[0] + k * grid_dt:.4g} s exceeds {max_speed:g} m/s (absurd speed){hint}",
            name=name, field="positions")
    acc = smoothed_acceleration(tt, p)
    acc_norm = np.linalg.norm(acc, axis=1)
    if acc_norm.size and float(np.max(acc_norm)) > max_acceleration:
        raise DemonstrationError(
            f"acceleration {float(np.max(acc_norm)):.3g} m/s^2 (after light smoothing) exceeds "
            f"{max_acceleration:g} m/s^2 (absurd acceleration)", name=name, field="positions")
    if length < min_path_length:
        raise DemonstrationError(
            f"path length {length * 100:.3g} cm is shorter than {min_path_length * 100:g} cm (path too short)",
            name=name, field="positions")
    if peak < MIN_PEAK_SPEED and tt[-1] - tt[0] > _MIN_UNIT_SUSPECT_S:
        raise DemonstrationError(
            f"the movement never reaches {MIN_PEAK_SPEED * 100:g} cm/s (peak {peak:.3g} m/s over "
            f"{tt[-1] - tt[0]:.4g} s): time stamps look like milliseconds or another unit than seconds; "
            "give t in seconds", name=name, field="t")
    warnings: list[str] = []
    rel = np.abs(dt - np.median(dt)) / np.median(dt)
    if float(np.max(rel)) > 0.5:
        warnings.append(f"{name or 'demo'}: t: sampling is irregular (steps from {dt.min():.3g} to "
                        f"{dt.max():.3g} s); preprocess to resample")
    return warnings


def validate_demonstration(demo: Demonstration, *, name: str | None = None,
                           min_samples: int = MIN_SAMPLES, max_speed: float = MAX_SPEED,
                           max_acceleration: float = MAX_ACCELERATION,
                           min_path_length: float = MIN_PATH_LENGTH) -> list[str]:
    """Validate a demonstration; raise :class:`DemonstrationError` or return a list of warnings.

    Refused: NaN/Inf (t, positions, velocities, accelerations, obstacle points), non-increasing time,
    fewer than ``min_samples`` samples, speed above ``max_speed`` m/s, lightly smoothed acceleration
    above ``max_acceleration`` m/s^2, path shorter than ``min_path_length`` m, coordinates that look
    like millimetres, an obstacle without points, velocities (accelerations) whose time integral
    strays from the positions (velocities) by more than a filter's drift. Warned: irregular sampling,
    a path that enters an obstacle.
    """
    label = name or demo.name or None
    warnings = validate_arrays(demo.t, demo.positions, name=label, min_samples=min_samples,
                               max_speed=max_speed, max_acceleration=max_acceleration,
                               min_path_length=min_path_length)
    for field_name in ("velocities", "accelerations"):
        arr = getattr(demo, field_name)
        if arr is not None and not np.all(np.isfinite(arr)):
            raise DemonstrationError(f"contains NaN or Inf at sample {_first_bad(~np.isfinite(arr))}",
                                     name=label, field=field_name)
    _check_rates(demo, label)
    for i, obs in enumerate(demo.obstacles):
        try:
            pts = obs.points()
        except ValueError as exc:
            raise DemonstrationError(str(exc), name=label, field=f"obstacles[{i}]") from exc
        if pts.ndim != 2 or pts.shape[0] == 0:
            raise DemonstrationError("obstacle has no points", name=label, field=f"obstacles[{i}]")
        if not np.all(np.isfinite(pts)):
            raise DemonstrationError("obstacle points contain NaN or Inf", name=label, field=f"obstacles[{i}]")
        biggest = float(np.max(np.abs(pts)))
        if biggest > MAX_ABS_POSITION_M:
            raise DemonstrationError(f"obstacle coordinates up to {biggest:.4g} exceed {MAX_ABS_POSITION_M:g} m: "
                                     f"{_units_guess(biggest)}", name=label, field=f"obstacles[{i}]")
        distance = obs.signed_distance(demo.positions)
        if np.any(obs.contains(demo.positions, distance)):
            clearance = float(np.min(distance))
            how = (f"signed distance {clearance * 100:.2g} cm" if clearance <= 0 else
                   "inside what its points enclose or through their sampled surface")
            warnings.append(f"{label or 'demo'}: obstacles[{i}]: the path enters the obstacle ({how})")
    return warnings


def _check_rates(demo: Demonstration, label: str | None) -> None:
    """Refuse velocities whose time integral strays from the positions, or accelerations whose
    integral strays from the velocities (given, else the lightly smoothed derivative of the
    positions), beyond drift. The allowances scale with the lightly smoothed path (its length, its
    peak speed), which marker noise does not inflate."""
    t, p = np.asarray(demo.t, dtype=float), np.asarray(demo.positions, dtype=float)
    v = None if demo.velocities is None else np.asarray(demo.velocities, dtype=float)
    a = None if demo.accelerations is None else np.asarray(demo.accelerations, dtype=float)
    if len(t) < 5:
        return
    # Rates that are the finite difference of what they integrate to (computed when a file gives none,
    # or so written) agree with it by construction. Their integral need not add back up on uneven time
    # stamps (dropped frames, jitter), so they are not compared: only rates from elsewhere are.
    v_ok = v is not None and v.shape == p.shape and not _is_derivative(v, p, t)
    a_ok = (a is not None and a.shape == p.shape and v is not None and v.shape == p.shape
            and not _is_derivative(a, v, t))
    if not (v_ok or a_ok):
        return
    grid, grid_step = _uniform_grid(t)  # the grid smoothed_velocity samples on
    smooth_v = smoothed_velocity(t, p)
    speed = np.linalg.norm(smooth_v, axis=1)
    checks = []  # (field, rate, what it integrates to, allowed stray, how the allowance reads, units)
    if v_ok:
        length = float(np.sum(speed) * grid_step)
        checks.append(("velocities", v, p, _RATE_DRIFT_M + _RATE_DRIFT_SHARE * length, "positions",
                       f"{_RATE_DRIFT_M * 100:g} cm + {_RATE_DRIFT_SHARE:.0%} of the path's {length:.3g} m length",
                       "m", "m/s"))
    if a_ok:
        peak = float(np.max(speed))
        rate = v if v_ok else np.column_stack([np.interp(t, grid, smooth_v[:, k]) for k in range(3)])
        checks.append(("accelerations", a, rate, _RATE_DRIFT_M_S + _RATE_DRIFT_SHARE * peak, "velocities",
                       f"{_RATE_DRIFT_M_S:g} m/s + {_RATE_DRIFT_SHARE:.0%} of the {peak:.3g} m/s peak speed",
                       "m/s", "m/s^2"))
    for field_name, given, target, allowed, against, allowance, unit, rate_unit in checks:
        stray = _integral_stray(t, given, target)
        if stray > allowed:
            raise DemonstrationError(
                f"disagree with the {against}: their time integral strays {stray:.3g} {unit} from them (more than "
                f"{allowance}); give them in {rate_unit}, in the positions' frame, or leave them out to have them "
                "computed", name=label, field=field_name)


def _is_derivative(rate: NDArray[np.float64], values: NDArray[np.float64], t: NDArray[np.float64]) -> bool:
    """Whether ``rate`` is :func:`finite_difference` of ``values`` (to the precision a text file keeps)."""
    expected = finite_difference(values, t)
    scale = float(np.max(np.abs(expected), initial=0.0))
    return bool(np.allclose(rate, expected, rtol=1e-6, atol=1e-9 * max(scale, 1.0)))


def _integral_stray(t: NDArray[np.float64], rate: NDArray[np.float64], values: NDArray[np.float64]) -> float:
    """The farthest the running time integral of ``rate`` (N, 3) gets from ``values`` up to a
    constant, after a moving average over the smoothing window: differentiated marker noise
    integrates back to noise of the same size, not to drift, and the constant is taken from the
    averaged start rather than from the first sample alone (a noisy first velocity is no drift)."""
    steps = 0.5 * (rate[1:] + rate[:-1]) * np.diff(t)[:, None]
    integral = np.vstack([np.zeros((1, rate.shape[1])), np.cumsum(steps, axis=0)])
    residual = integral - values
    width = int(np.clip(round(_SMOOTH_WINDOW_S / float(np.median(np.diff(t)))), 1, len(t)))
    kernel = np.ones(width) / width
    smooth = np.column_stack([np.convolve(residual[:, k], kernel, mode="valid") for k in range(residual.shape[1])])
    return float(np.max(np.linalg.norm(smooth - smooth[0], axis=1)))


def check_against_baseline(demo: Demonstration, start: ArrayLike, goal: ArrayLike, *,
                           tol: float = BASELINE_TOLERANCE_M,
                           strict: bool = False, name: str | None = None) -> list[str]:
    """Compare a demo's first/last position with the baseline's start/goal (world, m).

    Returns one warning per endpoint farther than ``tol`` m from the baseline's; with ``strict`` raises
    :class:`DemonstrationError` instead. Such demos should not be used silently with the baseline DMP.
    """
    label = name or demo.name or None
    msgs: list[str] = []
    for field_name, ref, got in (("start", start, demo.positions[0]), ("goal", goal, demo.positions[-1])):
        d = float(np.linalg.norm(np.asarray(got, dtype=float) - np.asarray(ref, dtype=float)))
        if d > tol:
            msg = (f"{field_name} {np.round(got, 4).tolist()} is {d * 100:.3g} cm from the baseline "
                   f"{field_name} {np.round(np.asarray(ref, dtype=float), 4).tolist()} (more than {tol * 100:g} cm)")
            if strict:
                raise DemonstrationError(msg, name=label, field=field_name)
            msgs.append(f"{label or 'demo'}: {field_name}: {msg}")
    return msgs
