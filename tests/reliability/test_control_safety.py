"""Control-loop safety, as properties over random scenes (hypothesis): whatever the start, goal,
obstacles and coupling-model outputs (NaN, Inf, huge values included), the commanded joints of the
simulated WAM stay finite and within their position and velocity limits; a tracker that goes stale
brings the arm to a stop (``safety_stop``) within its acceleration limits, and it stays stopped.

The fake model implements only ``coupling_term`` (no ``packed_network``: not the compiled path), so the
controller's general path is exercised."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from reactive_dmp.control import ControlLoop, LoopConfig, LoopStatus, ObstacleTracker
from reactive_dmp.obstacles import obstacle_from_dict

SETTINGS = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def wam():
    from reactive_dmp.robot import RobotModel

    return RobotModel.wam()


class FakeModel:
    """A coupling model that returns scripted values (cycled), one 3-vector per call."""

    name = "fake"

    def __init__(self, outputs: list[list[float]]) -> None:
        self.outputs, self.calls = outputs, 0

    def coupling_term(self, p, v, obstacle_points, duration):  # noqa: ANN001
        out = np.asarray(self.outputs[self.calls % len(self.outputs)], dtype=float)
        self.calls += 1
        return np.broadcast_to(out, (np.asarray(p).shape[0], 3)).copy()


special = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e150])
value = st.one_of(st.floats(-50.0, 50.0), st.floats(-1e6, 1e6), special)
outputs = st.lists(st.lists(value, min_size=3, max_size=3), min_size=1, max_size=40)
offset = st.lists(st.floats(-0.15, 0.15), min_size=3, max_size=3)
sphere = st.fixed_dictionaries({"t": st.floats(0.1, 0.9), "off": st.lists(st.floats(-0.1, 0.1), min_size=3,
                                                                             max_size=3),
                                "radius": st.floats(0.02, 0.12)})


def _loop(wam, primitive, model, start_off, goal_off, spheres, tracker_kw=None):  # noqa: ANN001, ANN202
    start = np.asarray(primitive.start) + start_off
    goal = np.asarray(primitive.goal) + goal_off
    tracker = ObstacleTracker(**(tracker_kw or {}))
    for k, s in enumerate(spheres):
        centre = start + s["t"] * (goal - start) + np.asarray(s["off"])
        tracker.add(f"s{k}", obstacle_from_dict({"kind": "sphere", "position": centre.tolist(),
                                                 "radius": s["radius"]}))
    try:
        return ControlLoop(wam, primitive, model=model, tracker=tracker, config=LoopConfig(history=2048),
                           start=start, goal=goal)
    except ValueError:
        reject()  # a start the arm cannot reach: not a scene for this property


def _assert_within_limits(loop: ControlLoop) -> None:
    h = loop.history()
    q, qd = h["q"], h["qd"]
    robot = loop.robot
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd))
    assert np.all(q >= robot.q_lower - 1e-12) and np.all(q <= robot.q_upper + 1e-12)
    assert np.all(np.abs(qd) <= robot.v_max * (1 + 1e-9))
    assert np.all(np.abs(np.diff(q, axis=0)) <= robot.v_max * loop.dt * (1 + 1e-9))
    snap = loop.snapshot()
    assert np.all(np.isfinite(snap.q_command)) and np.all(np.isfinite(snap.q))


@SETTINGS
@given(outs=outputs, start_off=offset, goal_off=offset, spheres=st.lists(sphere, max_size=3))
def test_joints_stay_finite_and_within_limits(wam, authors_primitive, outs, start_off, goal_off,  # noqa: ANN001
                                              spheres) -> None:
    model = FakeModel(outs)
    loop = _loop(wam, authors_primitive, model, start_off, goal_off, spheres)
    loop.run()
    loop.run_for(1.0)
    _assert_within_limits(loop)
    snap = loop.snapshot()
    finite = all(math.isfinite(v) for o in outs for v in o)
    if not finite and model.calls >= len(outs):  # a non-finite output was seen: the loop must have stopped
        assert snap.status is LoopStatus.SAFETY_STOP, (snap.status, snap.reason)
    if snap.status is LoopStatus.SAFETY_STOP:
        with pytest.raises(RuntimeError, match="reset"):
            loop.run()


@SETTINGS
@given(start_off=offset, goal_off=offset, spheres=st.lists(sphere, min_size=1, max_size=2),
       outage_at=st.floats(0.05, 0.8), latency=st.floats(0.0, 0.1))
def test_stale_tracking_stops_the_arm(wam, authors_primitive, authors_network, start_off, goal_off, spheres,  # noqa: ANN001
                                      outage_at, latency) -> None:
    loop = _loop(wam, authors_primitive, authors_network, start_off, goal_off, spheres, {"latency_s": latency})
    loop.run()
    loop.run_for(outage_at)
    assert loop.status in (LoopStatus.RUNNING, LoopStatus.FINISHED), loop.snapshot().reason
    loop.tracker.stop()  # the motion capture goes dark
    limit = loop.config.stale_limit_s
    brake = float(np.max(loop.robot.v_max / loop.a_max))
    loop.run_for(limit + brake + 0.1)
    snap = loop.snapshot()
    assert snap.status is LoopStatus.SAFETY_STOP and "stale" in (snap.reason or ""), (snap.status, snap.reason)
    assert np.all(snap.qd == 0.0)  # stopped ...
    q_stopped = snap.q.copy()
    loop.run_for(0.2)
    assert np.array_equal(loop.snapshot().q, q_stopped)  # ... and holding
    _assert_within_limits(loop)
    h = loop.history()
    acc = np.abs(np.diff(h["qd"], axis=0)) / loop.dt
    stopping = h["status"][1:] == list(LoopStatus).index(LoopStatus.SAFETY_STOP)
    assert np.all(acc[stopping] <= loop.a_max * (1 + 1e-9))  # the stop respects the acceleration limits
