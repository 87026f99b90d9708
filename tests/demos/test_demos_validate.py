"""Malformed or implausible demonstrations are refused with a message naming the problem."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from reactive_dmp.demos import (
    AUTHORS_GOAL,
    AUTHORS_START,
    Demonstration,
    DemonstrationError,
    check_against_baseline,
    load_demonstration,
    validate_demonstration,
)
from reactive_dmp.obstacles import Sphere


def _good(n: int = 200, length: float = 0.5, T: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, T, n)
    s = t / T
    x = length * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return t, np.column_stack([x - 0.7, np.full(n, 2.0), np.full(n, 0.94)])


def _csv(t: np.ndarray, p: np.ndarray) -> bytes:
    rows = ["t,x,y,z"] + [",".join(repr(float(v)) for v in row) for row in np.column_stack([t, p])]
    return "\n".join(rows).encode()


def _json(t, p, obstacles=()) -> bytes:
    return json.dumps({"t": np.asarray(t).tolist(), "positions": np.asarray(p).tolist(),
                       "obstacles": list(obstacles)}).encode()


def test_a_good_demo_passes() -> None:
    t, p = _good()
    assert validate_demonstration(Demonstration(t, p)) == []
    assert load_demonstration(_csv(t, p), name="ok.csv").n_samples == 200


def test_nan_is_refused() -> None:
    t, p = _good()
    p[17, 1] = np.nan
    with pytest.raises(DemonstrationError, match=r"bad\.csv: positions: contains NaN at sample 17"):
        load_demonstration(_csv(t, p), name="bad.csv")


def test_inf_is_refused() -> None:
    t, p = _good()
    p[5, 2] = np.inf
    with pytest.raises(DemonstrationError, match="positions: contains Inf"):
        load_demonstration(_csv(t, p), name="bad.csv")
    t[3] = -np.inf
    with pytest.raises(DemonstrationError, match="t: contains Inf"):
        validate_demonstration(Demonstration(t, _good()[1]))


def test_wrong_column_count_is_refused() -> None:
    t, p = _good()
    table = np.column_stack([t, p, np.zeros((len(t), 5))])  # 9 columns
    buf = io.StringIO()
    np.savetxt(buf, table)
    with pytest.raises(DemonstrationError, match=r"9\.txt: columns: line 1 has 9 columns, expected 10"):
        load_demonstration(buf.getvalue().encode(), name="9.txt")
    rows = _csv(t, p).decode().splitlines()
    rows[4] += ",1.0"
    with pytest.raises(DemonstrationError, match="line 5 has 5 columns, expected 4"):
        load_demonstration("\n".join(rows).encode(), name="x.csv")


def test_non_increasing_time_is_refused() -> None:
    t, p = _good()
    t[50] = t[49]
    with pytest.raises(DemonstrationError, match="t: time is not strictly increasing at sample 50"):
        load_demonstration(_json(t, p), name="d.json")


def test_too_few_samples_are_refused() -> None:
    t, p = _good(n=19)
    with pytest.raises(DemonstrationError, match="19 samples, fewer than the 20 required"):
        load_demonstration(_json(t, p), name="d.json")


def test_absurd_speed_is_refused() -> None:
    t, p = _good(n=200, length=0.5, T=0.2)  # peak 4.7 m/s
    with pytest.raises(DemonstrationError, match=r"exceeds 3 m/s \(absurd speed\)"):
        validate_demonstration(Demonstration(t, p, name="fast"))


def test_fast_reach_is_refused_without_a_units_hint() -> None:
    t, p = _good(n=200, length=0.5, T=0.2)  # a real 0.5 m reach, too fast: metres are right
    with pytest.raises(DemonstrationError, match="absurd speed") as err:
        validate_demonstration(Demonstration(t, p))
    assert "centimetres" not in str(err.value) and "millimetres" not in str(err.value)


@pytest.mark.parametrize("noise", [0.0005, 0.001])
def test_marker_noise_at_1khz_is_not_taken_for_speed(noise: float) -> None:
    t, p = _good(n=1501, T=1.5)  # peak 0.63 m/s; raw differences of the noise read several m/s
    p += np.random.default_rng(0).normal(0, noise, p.shape)
    assert validate_demonstration(Demonstration(t, p)) == []


def test_a_still_noisy_hand_is_not_a_path() -> None:
    t = np.linspace(0, 1.5, 1501)
    p = np.array([0.3, 0.1, 0.5]) + np.random.default_rng(1).normal(0, 0.0005, (1501, 3))
    with pytest.raises(DemonstrationError, match=r"\(path too short\)"):
        validate_demonstration(Demonstration(t, p))


def test_a_slow_careful_reach_is_a_demonstration() -> None:
    t, p = _good(n=2001, length=0.1, T=20.0)  # 10 cm over 20 s: peak 9 mm/s
    assert validate_demonstration(Demonstration(t, p)) == []


@pytest.mark.parametrize(("scale", "offset"), [(1e3, 0.0), (1e9, 1.7e18)])  # ms; epoch ns
def test_time_stamps_in_another_unit_are_refused(scale: float, offset: float) -> None:
    t, p = _good()
    with pytest.raises(DemonstrationError, match=r"t: .*time stamps look like milliseconds.*give t in seconds"):
        load_demonstration(_csv(t * scale + offset, p), name="ms.csv")


def test_absurd_acceleration_is_refused() -> None:
    t, p = _good(n=600, T=2.0)
    p[:, 2] += 0.03 * np.sin(2 * np.pi * 8 * t)  # 1.5 m/s, 76 m/s^2
    with pytest.raises(DemonstrationError, match=r"acceleration .* exceeds 50 m/s\^2"):
        validate_demonstration(Demonstration(t, p))


def test_marker_noise_is_not_taken_for_acceleration() -> None:
    t, p = _good(n=450)
    p += np.random.default_rng(0).normal(0, 0.0005, p.shape)
    assert validate_demonstration(Demonstration(t, p)) == []


def test_short_path_is_refused() -> None:
    t, p = _good(length=0.03)
    with pytest.raises(DemonstrationError, match=r"path length 3 cm .* \(path too short\)"):
        validate_demonstration(Demonstration(t, p))


def test_obstacle_without_points_is_refused(tmp_path) -> None:
    t, p = _good()
    with pytest.raises(DemonstrationError, match=r"obstacles\[0\]: obstacle has no points"):
        load_demonstration(_json(t, p, [{"kind": "points", "points": []}]), name="d.json")
    folder = tmp_path / "3"
    (folder / "endeff_trajs").mkdir(parents=True)
    np.savetxt(folder / "endeff_trajs" / "1.txt", np.column_stack([t, p, np.zeros((len(t), 6))]))
    (folder / "obs_markers_global_coord.txt").write_text("")
    from reactive_dmp.demos import read_reference_folder

    expected = "obs_markers_global_coord.txt: obstacle points: obstacle has no points"
    with pytest.raises(DemonstrationError, match=expected):
        read_reference_folder(tmp_path)


def test_millimetres_are_refused() -> None:
    t, p = _good()
    with pytest.raises(DemonstrationError, match="units look like millimetres"):
        load_demonstration(_csv(t, p * 1000.0), name="mm.csv")
    # the same reach in centimetres is not called millimetres: both units fit coordinates of a few hundred
    assert np.abs(p).max() * 100.0 < 1000.0
    with pytest.raises(DemonstrationError, match="units look like centimetres or millimetres"):
        load_demonstration(_csv(t, p * 100.0), name="cm.csv")
    # an obstacle placed in millimetres beside a reach in metres
    from reactive_dmp.obstacles import Sphere

    with pytest.raises(DemonstrationError, match=r"obstacles\[0\].*up to .* exceed 10 m: units look like millimetres"):
        validate_demonstration(Demonstration(t, p, obstacles=[Sphere(p[len(p) // 2] * 1000.0, radius=50.0)]))
    # small coordinates in mm near the origin: caught by the step sizes
    t2, p2 = _good()
    p2 = (p2 - p2[0]) * 1000.0 / 100.0  # a 5 m "reach" in 1.5 s
    with pytest.raises(DemonstrationError, match="units look like centimetres or millimetres"):
        validate_demonstration(Demonstration(t2, p2))


@pytest.mark.parametrize(("header", "message"), [
    ("t,x,y", "lacks required column(s) ['z']"),
    ("time,x,y,q", "unknown column(s) ['q']"),
    ("t,x,x,z", "repeats a column"),
    ("t,x,y,z,xd,yd", "has ['xd', 'yd'] but not all of"),
    ("0.0,1.0,2.0,3.0", "CSV header is missing"),
])
def test_broken_csv_header_is_refused(header: str, message: str) -> None:
    t, p = _good()
    body = _csv(t, p).decode().splitlines()
    body[0] = header
    with pytest.raises(DemonstrationError, match="header") as info:
        load_demonstration("\n".join(body).encode(), name="h.csv")
    assert message in str(info.value)
    assert str(info.value).startswith("h.csv: header: ")


def test_npz_missing_positions_is_refused() -> None:
    buf = io.BytesIO()
    np.savez(buf, t=np.arange(30.0))
    with pytest.raises(DemonstrationError, match="lacks the required array 'positions'"):
        load_demonstration(buf.getvalue(), name="x.npz")


def test_demonstration_error_is_a_value_error() -> None:
    assert issubclass(DemonstrationError, ValueError)
    with pytest.raises(ValueError, match="positions: must have shape"):
        Demonstration(np.arange(5.0), np.zeros((5, 2)))


def test_start_or_goal_far_from_the_baseline_is_flagged() -> None:
    n = 100
    s = np.linspace(0, 1, n)[:, None]
    p = AUTHORS_START + s * (AUTHORS_GOAL - AUTHORS_START)
    d = Demonstration(np.linspace(0, 1.6, n), p, name="ok")
    assert check_against_baseline(d, AUTHORS_START, AUTHORS_GOAL) == []
    moved = Demonstration(d.t, p + s * np.array([0.0, 0.15, 0.0]), name="moved")
    warnings = check_against_baseline(moved, AUTHORS_START, AUTHORS_GOAL)
    assert len(warnings) == 1 and "goal" in warnings[0] and "15 cm" in warnings[0]
    with pytest.raises(DemonstrationError, match="moved: goal: .*more than 10 cm"):
        check_against_baseline(moved, AUTHORS_START, AUTHORS_GOAL, strict=True)


def test_a_path_through_the_obstacle_is_warned() -> None:
    t, p = _good()
    d = Demonstration(t, p, obstacles=[Sphere(position=p[100], radius=0.05)], name="hit")
    warnings = validate_demonstration(d)
    assert any("enters the obstacle" in w for w in warnings)


def test_velocities_or_accelerations_that_disagree_with_the_positions_are_refused() -> None:
    """Given rates are trained on as given (the C_t targets use them), so rates in another unit or
    frame are refused, naming the field; rates from another filter, with their small drift, are not."""
    t, p = _good()
    v, a = np.gradient(p, t, axis=0), np.gradient(np.gradient(p, t, axis=0), t, axis=0)
    assert validate_demonstration(Demonstration(t, p, v, a)) == []
    lagged = np.vstack([v[:3], v[:-3]])  # another filter: 3 samples late
    assert validate_demonstration(Demonstration(t, p, lagged, a)) == []
    cases = ((v * 1000, a, "velocities: disagree with the positions"),  # mm/s
             (v[:, [1, 0, 2]], a, "velocities: disagree with the positions"),  # another frame
             (v, a * 1e6, "accelerations: disagree with the velocities"),
             (v, np.zeros_like(a) + [0.0, 0.0, -9.81], "accelerations: disagree"))  # gravity included
    for vel, acc, why in cases:
        with pytest.raises(DemonstrationError, match=why):
            validate_demonstration(Demonstration(t, p, vel, acc))


@pytest.mark.parametrize("seed", range(5))
def test_noisy_capture_with_its_own_rates_is_accepted_and_wrong_rates_on_a_slow_reach_are_not(seed: int) -> None:
    """Marker noise at 1 kHz makes the first finite-difference velocity metres per second off; the
    rate check compares shapes, not that one sample, and scales with the smoothed path, which the
    noise does not inflate."""
    from scipy.signal import savgol_filter

    t, p = _good(n=1501, T=1.5)
    noisy = p + np.random.default_rng(seed).normal(0, 0.0005, p.shape)
    sg_v = savgol_filter(noisy, 51, 3, deriv=1, delta=t[1], axis=0)
    sg_a = savgol_filter(noisy, 51, 3, deriv=2, delta=t[1], axis=0)
    for vel, acc in ((None, sg_a), (sg_v, np.gradient(np.gradient(noisy, t, axis=0), t, axis=0)),
                     (np.gradient(noisy, t, axis=0), sg_a), (sg_v, sg_a)):
        assert validate_demonstration(Demonstration(t, noisy, vel, acc)) == []
    slow_t, slow_p = _good(n=1501, length=0.3, T=5.0)  # peak 0.11 m/s: wrong accelerations are small too
    v = np.gradient(slow_p, slow_t, axis=0)
    a = np.gradient(v, slow_t, axis=0)
    for wrong in (np.zeros_like(a), -a, a / 9.81):
        with pytest.raises(DemonstrationError, match="accelerations: disagree"):
            validate_demonstration(Demonstration(slow_t, slow_p, v, wrong))
    noisy_slow = slow_p + np.random.default_rng(seed).normal(0, 0.0005, slow_p.shape)
    with pytest.raises(DemonstrationError, match="velocities: disagree"):  # the noise does not widen the allowance
        validate_demonstration(Demonstration(slow_t, noisy_slow, np.zeros_like(v), None))


@pytest.mark.parametrize(("hz", "dropped", "jitter"), [(120, 3, 0.0), (300, 20, 0.0), (1000, 0, 0.01), (300, 0, 0.05)])
def test_a_positions_only_capture_with_uneven_time_stamps_is_accepted(hz: int, dropped: int, jitter: float) -> None:
    """Dropped frames and time-stamp jitter (a share of the sample period) with 0.5 mm marker noise.
    The file gives no rates, so the computed ones are not compared with what they integrate to: on
    uneven stamps the finite differences of noise need not add back up, and had been refused as
    "accelerations disagree with the velocities"."""
    rng = np.random.default_rng(hz + dropped)
    n = int(2.2 * hz)
    t = np.sort(np.arange(n) / hz + rng.normal(0.0, jitter / hz, n))
    t -= t[0]
    keep = np.ones(n, dtype=bool)
    keep[rng.choice(np.arange(10, n - 10), dropped, replace=False)] = False
    t = t[keep]
    s = np.clip((t - 0.4) / 1.4, 0.0, 1.0)
    p = [0.35, -0.3, 0.25] + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [0.2, 0.5, 0.3])
    p = p + rng.normal(0.0, 0.0005, p.shape)
    for data, name in ((_csv(t, p), "capture.csv"), (_json(t, p), "capture.json")):
        demo = load_demonstration(data, name=name)
        assert demo.n_samples == t.size
    # the same rates given next to the positions are theirs by construction, so they pass too
    v = np.gradient(p, t, axis=0)
    warnings = validate_demonstration(Demonstration(t, p, v, np.gradient(v, t, axis=0)))
    assert all("sampling is irregular" in w for w in warnings), warnings  # accepted, with that advice
