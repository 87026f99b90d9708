"""Behaviour of the control loop in simulated time (plus one short real-time run)."""

from __future__ import annotations

import math
import os
import threading
import time

import numpy as np
import pytest

from reactive_dmp.control import ControlLoop, LoopConfig, LoopStatus, ObstacleTracker, scene_obstacles
from reactive_dmp.control.cli import sim_main
from reactive_dmp.obstacles import Box, Sphere
from tests.conftest import AUTHORS_NETWORK_DIR, AUTHORS_PRIMITIVE_DIR


def _loop(robot, primitive, model=None, scene="none", **cfg):
    tracker = ObstacleTracker(obstacles=scene_obstacles(scene, primitive))
    return ControlLoop(robot, primitive, model=model, tracker=tracker, config=LoopConfig(**cfg))


def _assert_within_limits(loop: ControlLoop, h: dict) -> None:
    r = loop.robot
    assert np.all(h["q"] >= r.q_lower - 1e-12) and np.all(h["q"] <= r.q_upper + 1e-12)
    assert np.all(np.abs(h["qd"]) <= r.v_max * (1 + 1e-9))


@pytest.mark.parametrize("setting", [18, 25, 40])
def test_unseen_settings_tracked_without_hitting(wam, authors_primitive, authors_network, setting):
    loop = _loop(wam, authors_primitive, authors_network, f"unseen:{setting}")
    loop.run()
    loop.run_for(3.5)
    s, h = loop.summary(), loop.history()
    assert s["max_tracking_error_m"] < 5e-3
    assert s["ee_hits"] == 0 and s["min_ee_clearance_m"] > 0.0
    assert s["status"] == "finished"
    _assert_within_limits(loop, h)
    # the loop's plan is the paper's coupled unroll: it avoids, the uncoupled one hits setting 25
    if setting == 25:
        bare = _loop(wam, authors_primitive, None, "unseen:25")
        bare.run()
        bare.run_for(3.0)
        assert bare.summary()["ee_hits"] == 1


def test_panda_runs_the_same_loop(panda, authors_primitive, authors_network):
    loop = _loop(panda, authors_primitive, authors_network, "unseen:25")
    loop.run()
    loop.run_for(3.5)
    s = loop.summary()
    assert s["robot"] == "franka_panda" and s["status"] == "finished"
    assert s["max_tracking_error_m"] < 5e-3 and s["ee_hits"] == 0
    assert s["goal_distance_m"] < 0.01
    _assert_within_limits(loop, loop.history())


def _assert_smooth_stop(loop: ControlLoop, h: dict, i_stop: int) -> None:
    speed = np.linalg.norm(h["qd"] / loop.robot.v_max, axis=1)[i_stop - 1:]
    assert speed[0] > 0.05  # it was moving
    assert np.all(np.diff(speed) <= 1e-12)  # decreases monotonically ...
    assert speed[-1] == 0.0  # ... to zero and holds
    acc = np.abs(np.diff(h["qd"][i_stop - 1:], axis=0)) / loop.dt
    assert np.all(acc <= loop.a_max * (1 + 1e-9))  # within the acceleration limits
    assert np.all(np.abs(np.diff(h["q"], axis=0)) <= loop.robot.v_max * loop.dt * (1 + 1e-9))  # no jump
    _assert_within_limits(loop, h)


def test_stale_tracker_stops_the_arm_smoothly(wam, authors_primitive, authors_network):
    loop = _loop(wam, authors_primitive, authors_network, "unseen:25")
    loop.run()
    loop.run_for(0.5)
    loop.tracker.stop()  # Vicon outage
    loop.run_for(1.0)
    snap, h = loop.snapshot(), loop.history()
    assert snap.status is LoopStatus.SAFETY_STOP and "stale" in snap.reason
    i_stop = int(np.argmax(h["status"] == list(LoopStatus).index(LoopStatus.SAFETY_STOP)))
    t_stop = h["time"][i_stop] - 0.5
    assert 0.2 - 0.04 <= t_stop <= 0.2 + 2 * loop.dt  # the held frame's age passes the limit
    _assert_smooth_stop(loop, h, i_stop)
    with pytest.raises(RuntimeError, match="reset"):
        loop.run()
    loop.tracker.start()
    loop.reset(run=True)  # resuming needs a reset
    loop.run_for(0.2)
    assert loop.status is LoopStatus.RUNNING


def test_latency_above_the_limit_is_a_safety_stop(wam, authors_primitive):
    tracker = ObstacleTracker(latency_s=0.25, obstacles=scene_obstacles("unseen:25", authors_primitive))
    loop = ControlLoop(wam, authors_primitive, tracker=tracker)
    loop.run()
    loop.run_for(0.5)
    snap = loop.snapshot()
    assert snap.status is LoopStatus.SAFETY_STOP and "stale" in snap.reason
    _assert_within_limits(loop, loop.history())


class _NaNAfter:
    """A fake coupling model: zeros, then NaN from call ``n`` on."""

    name = "fake"

    def __init__(self, n: int) -> None:
        self.n, self.calls = n, 0

    def coupling_term(self, p, v, obstacle_points, duration):  # noqa: ANN001
        self.calls += 1
        return np.full((np.asarray(p).shape[0], 3), np.nan if self.calls >= self.n else 0.0)


def test_nan_coupling_output_is_a_safety_stop(wam, authors_primitive):
    loop = _loop(wam, authors_primitive, _NaNAfter(120), "unseen:25")
    loop.run()
    loop.run_for(1.0)
    snap, h = loop.snapshot(), loop.history()
    assert snap.status is LoopStatus.SAFETY_STOP and snap.reason == "non-finite coupling output"
    i_stop = int(np.argmax(h["status"] == list(LoopStatus).index(LoopStatus.SAFETY_STOP)))
    assert i_stop == 120  # record 0 is the initial state; tick k calls the model for the k-th time
    _assert_smooth_stop(loop, h, i_stop)
    assert np.all(np.isfinite(h["q"])) and np.all(np.isfinite(h["reference"]))


def test_moving_obstacle_is_followed(wam, authors_primitive, authors_network):
    p = authors_primitive
    far = (p.start + p.goal) / 2 + np.array([0.0, 0.6, 0.5])
    loops = []
    for _ in range(2):
        tracker = ObstacleTracker(obstacles={"ball": Sphere(position=far, radius=0.05)})
        loop = ControlLoop(wam, p, model=authors_network, tracker=tracker)
        loop.run()
        loop.run_for(0.3)
        loops.append(loop)
    moved, still = loops
    on_path = (p.start + p.goal) / 2
    moved.move_obstacle("ball", position=on_path)
    seqs = []
    for _ in range(30):
        for loop in loops:
            loop.step_once()
        seqs.append(moved.snapshot().estimate_seq)
    # the estimate follows at 25 Hz: the held frame changes every 12 ticks at 300 Hz
    changes = np.flatnonzero(np.diff(seqs)) + 1
    assert len(changes) >= 2 and np.all(np.diff(changes) == 12)
    np.testing.assert_allclose(moved.snapshot().obstacles_estimated["ball"].center, on_path)
    for loop in loops:
        loop.run_for(0.3)
    hm, hs = moved.history(), still.history()
    before = slice(0, 90)
    np.testing.assert_allclose(hm["coupling"][before], hs["coupling"][before])
    # the plan reacts: C_t changes once the new frame arrives, and the path bends away
    assert np.abs(hm["coupling"][-150:] - hs["coupling"][-150:]).max() > 5.0
    assert np.abs(hm["reference"][-1] - hs["reference"][-1]).max() > 0.01
    assert moved.summary()["ee_hits"] == 0


def test_a_loop_taking_over_a_tracker_sees_the_obstacles_of_now(wam, authors_primitive, authors_network):
    # the service builds a new loop on the same tracker when the active model changes; the new loop's
    # clock starts at 0 while the tracker last sampled the old loop's later time
    p = authors_primitive
    tracker = ObstacleTracker()
    old = ControlLoop(wam, p, model=authors_network, tracker=tracker)
    old.run_for(2.0)  # idle: time passes, the tracker holds an empty frame
    old.shutdown()
    for key, obstacle in scene_obstacles("unseen:25", p).items():  # the bare plan hits this sphere
        tracker.add(key, obstacle)
    new = ControlLoop(wam, p, model=authors_network, tracker=tracker)
    new.run()
    new.run_for(0.5)
    snap = new.snapshot()
    assert len(snap.obstacles_estimated) == 1 and 0.0 <= snap.estimate_age < 0.04 + 1e-9
    new.run_for(3.0)
    s, h = new.summary(), new.history()
    assert s["status"] == "finished", s
    assert np.abs(h["coupling"]).max() > 5.0  # the coupling term reacts to the sphere ...
    assert s["ee_hits"] == 0 and s["min_ee_clearance_m"] > 0.0  # ... and the arm keeps clear of it


def test_two_loops_sampling_one_tracker_is_a_safety_stop_not_a_dead_loop(wam, authors_primitive):
    tracker = ObstacleTracker()
    old = ControlLoop(wam, authors_primitive, tracker=tracker)
    old.run_for(1.0)
    new = ControlLoop(wam, authors_primitive, tracker=tracker)  # restarts the tracker's clock
    new.run()
    new.step_once()
    old.step_once()  # the old loop, still ticking, samples at its own (later) time
    new.step_once()  # the new loop's clock is behind: refused by the tracker
    snap = new.snapshot()
    assert snap.status is LoopStatus.SAFETY_STOP and "backwards" in snap.reason
    new.step_once()  # and it keeps ticking (braking), no exception
    assert new.snapshot().tick > snap.tick


def test_goal_change_mid_run_converges(wam, authors_primitive):
    loop = _loop(wam, authors_primitive)
    loop.run()
    loop.run_for(0.6)
    new_goal = authors_primitive.goal + np.array([-0.05, 0.08, 0.05])
    loop.set_goal(new_goal)
    loop.run_for(3.0)
    snap = loop.snapshot()
    assert snap.status is LoopStatus.FINISHED
    assert np.linalg.norm(snap.ee_position - new_goal) < 5e-3
    assert snap.movement.max_tracking_error < 5e-3
    _assert_within_limits(loop, loop.history())


def test_pause_resume_reset_from_another_thread(wam, authors_primitive):
    loop = _loop(wam, authors_primitive, spin_s=0.0005)
    loop.start()
    try:
        errors: list[BaseException] = []

        def operator() -> None:
            try:
                loop.run()
                time.sleep(0.3)
                loop.pause()
                time.sleep(0.5)  # the time scale ramps to zero in 0.3 s
                a = loop.snapshot()
                time.sleep(0.1)
                b = loop.snapshot()
                assert a.status is LoopStatus.PAUSED and a.time_scale == 0.0
                np.testing.assert_allclose(a.ee_position, b.ee_position, atol=1e-4)  # holds
                loop.run()
                time.sleep(0.2)
                assert loop.snapshot().dmp_time > b.dmp_time
                loop.reset()
                c = loop.snapshot()
                assert c.status is LoopStatus.STOPPED and c.dmp_time == 0.0
                assert np.linalg.norm(c.ee_position - authors_primitive.start) < 1e-3
            except BaseException as exc:
                errors.append(exc)

        t = threading.Thread(target=operator)
        t.start()
        t.join(5.0)
        assert not t.is_alive() and not errors, errors
        h = loop.history()
        # the pause ramp is smooth: no velocity step beyond the acceleration limits
        assert np.all(np.abs(np.diff(h["qd"][h["status"] != 2], axis=0)) / loop.dt <= 40 * loop.a_max)
    finally:
        loop.shutdown()


def test_snapshots_are_consistent_while_running(wam, authors_primitive, authors_network):
    loop = _loop(wam, authors_primitive, authors_network, "unseen:25")
    loop.run()
    loop.start()
    try:
        ticks, errors = [], []
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            try:
                s = loop.snapshot()
                ticks.append(s.tick)
                assert s.q.shape == (wam.nq,) and not s.q.flags.writeable
                assert s.trail.shape[1] == 3 and s.tick >= len(s.trail)
                if s.tick > 1:  # the published ee position is FK of the published joints
                    np.testing.assert_allclose(wam.copy().ee_position(s.q), s.ee_position, atol=1e-9)
                assert set(s.obstacles_true) == {"unseen_25"}
                loop.move_obstacle("unseen_25", position=s.obstacles_true["unseen_25"].center)
            except BaseException as exc:
                errors.append(exc)
                break
            time.sleep(0.002)
        assert not errors, errors
        assert len(ticks) > 20 and np.all(np.diff(ticks) >= 0) and ticks[-1] > ticks[0]
    finally:
        loop.shutdown()
    assert loop.snapshot().status is LoopStatus.STOPPED  # shutdown stops the arm first


def test_realtime_300hz_deadline_misses(wam, authors_primitive, authors_network, capsys):
    loop = _loop(wam, authors_primitive, authors_network, "unseen:25")
    loop.run()
    loop.run_for(1.0, realtime=True)
    s = loop.summary()
    with capsys.disabled():
        print(f"\n[real time 300 Hz, 1 s] ticks {s['realtime_ticks']}, misses {s['deadline_misses']}"
              f" ({100 * s['miss_rate']:.2f} %), median {1e6 * s['tick_median_s']:.0f} us,"
              f" p99 {1e6 * s['tick_p99_s']:.0f} us")
    assert 290 <= s["realtime_ticks"] + loop.snapshot().ticks.skipped <= 302
    # target < 1 % (bench/bench_loop.py); lenient here: CI machines are shared and loaded
    assert s["miss_rate"] < float(os.environ.get("REACTIVE_DMP_RT_MISS_LIMIT", "0.25"))


def test_fast_and_library_paths_agree(wam, authors_primitive, authors_network):
    a = _loop(wam, authors_primitive, authors_network, "unseen:18")
    b = _loop(wam, authors_primitive, authors_network, "unseen:18", fast=False)
    for loop in (a, b):
        loop.run()
        loop.run_for(1.0)
    ha, hb = a.history(), b.history()
    np.testing.assert_allclose(ha["reference"], hb["reference"], atol=1e-9)
    np.testing.assert_allclose(ha["coupling"], hb["coupling"], atol=1e-6)
    # exact capsule-sphere distance vs the library's sampled one (1 cm spacing): within 1.25 mm
    ca, cb = ha["arm_clearance"][1:], hb["arm_clearance"][1:]  # record 0: before the first tick (inf)
    assert np.all(ca <= cb + 1e-12) and np.all(cb - ca < 1.5e-3)


def test_servo_and_1khz(wam, authors_primitive):
    loop = _loop(wam, authors_primitive, rate_hz=1000.0, servo_time_constant_s=0.01)
    loop.run()
    loop.run_for(3.0)
    s = loop.summary()
    assert s["ticks"] == 3001 and s["status"] == "finished" and s["goal_distance_m"] < 5e-3
    _assert_within_limits(loop, loop.history())


def test_sim_command(capsys):
    rc = sim_main(["--robot", "wam", "--scene", "unseen:25", "--seconds", "2",
                   "--primitive", str(AUTHORS_PRIMITIVE_DIR), "--network", str(AUTHORS_NETWORK_DIR)])
    out = capsys.readouterr().out
    assert rc == 0 and "hits               ee 0" in out and "max tracking error" in out
    assert sim_main(["--scene", "bogus", "--primitive", str(AUTHORS_PRIMITIVE_DIR)]) == 2
    assert "unknown scene" in capsys.readouterr().err


def test_unreachable_start_is_refused(wam, authors_primitive):
    loop = _loop(wam, authors_primitive)
    with pytest.raises(ValueError, match="not reachable"):
        loop.reset(start=[5.0, 5.0, 5.0])
    assert math.isfinite(loop.snapshot().ee_position.sum())
    # a point beyond the arm's reach is refused before any IK (no overflow for absurd coordinates)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="reaches at most 0.9"):
            loop.reset(start=[1e300, 0.0, 0.0])


def test_unreachable_goal_is_refused_and_the_movement_goes_on(wam, authors_primitive):
    """A goal 100 m away would make the DMP race its reference out of the arm's reach, where the
    tracking-error phase stop holds it for good: it is refused and the movement keeps its goal."""
    loop = _loop(wam, authors_primitive)
    loop.run()
    loop.run_for(0.2)
    with pytest.raises(ValueError, match="goal .* not reachable"):
        loop.set_goal([100.0, 2.0, 0.9])
    with pytest.raises(ValueError, match="goal .* not reachable"):
        loop.reset(goal=[100.0, 2.0, 0.9])
    loop.run_for(authors_primitive.duration + 1.0)
    snap = loop.snapshot()
    assert snap.status == "finished", snap.status
    assert np.linalg.norm(np.asarray(snap.ee_position) - authors_primitive.goal) < 0.02


def test_a_refused_start_leaves_the_loop_as_it_was(wam, authors_primitive):
    """A start on the goal is refused (no local frame), and the next reset still has the old start."""
    loop = _loop(wam, authors_primitive)
    with pytest.raises(ValueError, match="coincide"):
        loop.reset(start=authors_primitive.goal)
    loop.reset(run=True)  # the old start: accepted
    loop.run_for(authors_primitive.duration + 1.0)
    snap = loop.snapshot()
    assert snap.status == "finished" and np.linalg.norm(np.asarray(snap.ee_position) - authors_primitive.goal) < 0.02


def test_switching_coupling_off_while_running_reaches_the_controller(wam, authors_primitive, authors_network):
    """``loop.model = NoCoupling()`` (the scene's and the API's coupling switch) changes the very next
    ticks: the coupling term drops to zero and the arm heads into the obstacle it was avoiding."""
    from reactive_dmp.coupling import NoCoupling
    from reactive_dmp.postprocess import PostProcessing

    loop = _loop(wam, authors_primitive, authors_network, "unseen:25")
    loop.run()
    loop.run_for(0.5)
    assert np.abs(loop.snapshot().coupling).max() > 1.0
    loop.model = NoCoupling()
    loop.run_for(0.1)
    np.testing.assert_array_equal(loop.snapshot().coupling, np.zeros(3))
    loop.model = authors_network
    loop.post = PostProcessing(zero_x=False)
    loop.run_for(0.05)
    assert loop.snapshot().coupling[0] != 0.0  # the local-x component is no longer zeroed


def test_realtime_priority_is_used_or_reported(wam, authors_primitive):
    loop = _loop(wam, authors_primitive, realtime_priority=10)
    loop.run()
    loop.run_for(0.1, realtime=True)
    sched = loop.summary()["scheduler"]
    assert sched == "SCHED_FIFO 10" or sched.startswith("normal (SCHED_FIFO refused")
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the calling thread got its policy back
    with pytest.raises(ValueError, match="realtime_priority"):
        LoopConfig(realtime_priority=0)


def test_a_loop_rate_outside_the_dmps_dt_range_is_named():
    from reactive_dmp.control import LoopConfig

    with pytest.raises(ValueError, match=r"rate_hz must lie in \[10, 10000\] Hz"):
        LoopConfig(rate_hz=8.0)
    assert LoopConfig(rate_hz=10.0).rate_hz == 10.0


class _Unmeasurable(Box):
    """A box whose clearance cannot be measured (as a pose the tracker had let through once could not)."""

    def signed_distance(self, points):  # noqa: ANN001, ANN201
        raise ValueError("cannot measure this obstacle")


def test_an_obstacle_without_a_clearance_is_a_safety_stop_not_a_dead_loop(wam, authors_primitive):
    """An error measuring the clearance stops the arm with the reason, in simulated time and in the
    real-time thread, which lives on (it had died, and a later start answered as if it ran)."""
    box = _Unmeasurable(position=(authors_primitive.start + authors_primitive.goal) / 2 + [0, 0, 0.3],
                        size=np.array([0.05, 0.05, 0.05]))
    loop = _loop(wam, authors_primitive)
    loop.reset(run=True)
    loop.step_once()
    loop.set_obstacle("bad", box)
    for _ in range(3):
        loop.step_once()
    snap = loop.snapshot()
    assert snap.status is LoopStatus.SAFETY_STOP and "cannot measure this obstacle" in snap.reason

    live = _loop(wam, authors_primitive)
    live.reset(run=True)
    live.start()
    try:
        time.sleep(0.2)
        live.set_obstacle("bad", box)
        deadline = time.monotonic() + 5.0
        while live.snapshot().status is not LoopStatus.SAFETY_STOP and time.monotonic() < deadline:
            time.sleep(0.02)
        tick = live.snapshot().tick
        time.sleep(0.1)
        assert live.running_thread and live.snapshot().tick > tick  # still ticking
        assert "cannot measure this obstacle" in live.snapshot().reason
    finally:
        live.shutdown()


class _Pointless(Box):
    """A box with no feature points to give (its tracker estimate and the features cannot be made)."""

    def points(self):  # noqa: ANN201
        raise RuntimeError("no points for this obstacle")


def test_a_tick_failing_before_it_publishes_is_still_published_and_acknowledged(wam, authors_primitive):
    """A tick that raises outside every fault path (here: an obstacle without points, met while
    loading the estimate) still publishes a safety stop with its reason and acknowledges the commands
    it drained; the published state does not go stale while the thread lives."""
    live = _loop(wam, authors_primitive)
    live.reset(run=True)
    live.start()
    try:
        time.sleep(0.2)
        live.set_obstacle("bad", _Pointless(position=authors_primitive.goal + [0, 0, 0.3],
                                            size=np.array([0.05, 0.05, 0.05])))
        deadline = time.monotonic() + 5.0
        while live.snapshot().status is not LoopStatus.SAFETY_STOP and time.monotonic() < deadline:
            time.sleep(0.02)
        snap = live.snapshot()
        assert snap.status is LoopStatus.SAFETY_STOP and "no points for this obstacle" in snap.reason, snap.reason
        time.sleep(0.1)
        assert live.snapshot().tick > snap.tick and live.published_age_s < 0.5
        t0 = time.monotonic()
        live.pause()  # acknowledged by the next tick, not after the 1 s the caller waits at most
        assert time.monotonic() - t0 < 0.5
    finally:
        live.shutdown()
