"""The simulated Vicon tracker: sample-and-hold, latency, noise, thread safety."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from reactive_dmp.control import ObstacleTracker
from reactive_dmp.obstacles import Sphere


def _sphere(x: float = 0.0) -> Sphere:
    return Sphere(position=np.array([x, 0.0, 0.0]), radius=0.05)


def test_sample_and_hold_at_25_hz():
    tr = ObstacleTracker(25.0, obstacles={"s": _sphere()})
    dt = 1 / 300
    seqs, ages = [], []
    for k in range(300):  # 1 s
        now = k * dt
        tr.move("s", position=[now, 0.0, 0.0])  # moves continuously
        est = tr.sample(now)
        seqs.append(est.seq)
        ages.append(est.age)
        held = est.obstacles[0].center[0]
        assert held == pytest.approx(est.stamp, abs=1e-12)  # captured at the sample instant
    assert seqs[-1] == 25  # 25 frames in one second (t = 0, 0.04, ..., 0.96)
    assert max(ages) < 0.04 + 1e-9 and min(ages) >= 0.0


def test_latency_delays_the_frames_and_counts_in_the_age():
    tr = ObstacleTracker(25.0, latency_s=0.1, obstacles={"s": _sphere()})
    assert tr.sample(0.0).seq == 0
    assert tr.sample(0.099).seq == 0
    est = tr.sample(0.1)
    assert est.seq == 1 and est.stamp == 0.0 and est.age == pytest.approx(0.1)
    obstacles, age = tr.estimate(0.15)
    assert len(obstacles) == 1 and 0.1 <= age < 0.14 + 1e-9


def test_noise_is_seeded_and_has_the_given_spread():
    def draws(seed: int) -> np.ndarray:
        tr = ObstacleTracker(25.0, noise_std_m=0.01, seed=seed, obstacles={"s": _sphere()})
        return np.array([tr.sample(k / 25).obstacles[0].center for k in range(400)])

    a, b = draws(1), draws(1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, draws(2))
    assert np.std(a, axis=0) == pytest.approx([0.01] * 3, rel=0.15)


def test_add_move_remove_and_stop():
    tr = ObstacleTracker(25.0)
    tr.add("a", _sphere(0.0))
    tr.add("b", _sphere(1.0))
    tr.move("a", position=[0.5, 0.0, 0.0])
    tr.remove("b")
    with pytest.raises(KeyError):
        tr.move("missing", position=[0, 0, 0])
    est = tr.sample(0.0)
    assert est.ids == ("a",) and est.obstacles[0].center[0] == 0.5
    tr.stop()
    assert tr.sample(0.5).age == pytest.approx(0.5)  # no new frames: the estimate ages
    tr.start()
    assert tr.sample(0.52).age < 0.04


def test_concurrent_changes_and_samples():
    tr = ObstacleTracker(25.0, obstacles={"s": _sphere()})
    stop = threading.Event()
    errors: list[BaseException] = []

    def mover() -> None:
        try:
            i = 0
            while not stop.is_set():
                tr.move("s", position=[i * 1e-3, 0.0, 0.0])
                tr.add(f"o{i % 3}", _sphere(i))
                tr.remove(f"o{(i + 1) % 3}")
                i += 1
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=mover) for _ in range(2)]
    for t in threads:
        t.start()
    last = 0
    for k in range(2000):
        est = tr.sample(k / 300)
        assert est.seq >= last and len(est.ids) == len(est.obstacles)
        last = est.seq
    stop.set()
    for t in threads:
        t.join()
    assert not errors


def test_a_new_clock_needs_restart_clock_and_then_sees_the_current_scene():
    tr = ObstacleTracker(25.0, obstacles={"s": _sphere()})
    assert tr.sample(30.0).ids == ("s",)
    tr.remove("s")
    tr.add("t", _sphere(1.0))
    # a clock that starts again at 0 would otherwise hold the old frame with a negative age
    with pytest.raises(ValueError, match="backwards"):
        tr.sample(0.0)
    seq = tr.sample(30.0).seq
    tr.restart_clock()
    est = tr.sample(0.0)
    assert est.ids == ("t",) and est.age == 0.0 and est.seq == seq + 1  # captured on the new clock
    assert tr.sample(0.5).age < 0.04  # and it keeps capturing
