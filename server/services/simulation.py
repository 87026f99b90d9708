"""SimulationService: the simulated 300 Hz WAM loop (``reactive_dmp.control.ControlLoop``) behind a
thread-safe, JSON-friendly facade for the REST routes, the WebSocket and the viser scene.

The loop runs in its own real-time thread and plans with the active model. ``ControlLoop`` takes its
model at construction, so when the active model changes the loop is rebuilt on the same obstacle
tracker (obstacles, start and goal are kept; the movement restarts from the start, stopped).
"""

from __future__ import annotations

import itertools
import logging
import math
import re
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np

from reactive_dmp.control import ControlLoop, LoopConfig, LoopStatus, ObstacleTracker
from reactive_dmp.coupling import NoCoupling
from reactive_dmp.obstacles import Obstacle, check_numbers
from reactive_dmp.postprocess import PostProcessing
from reactive_dmp.robot import RobotModel

from ..plan_worker import service_primitive
from .errors import Conflict, NotFound
from .models import ActiveModel, ModelRegistry
from .plan import (
    MAX_DURATION_S,
    MAX_OBSTACLES,
    MIN_DURATION_S,
    limited_obstacle,
    obstacle_footprint,
    obstacle_identity,
    obstacle_limits,
)

#: Obstacle ids appear in URL paths (PUT/DELETE /sim/obstacles/{id}): letters, digits, '.', '_', '-'.
#: A leading letter or digit: "." and ".." would be resolved away as path segments by clients.
OBSTACLE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
#: a loop thread that has published no tick for this long is reported down by the health check
STUCK_AFTER_S = 1.0


def checked_obstacle_id(obstacle_id: Any) -> str:
    """An obstacle id as the REST paths and the WebSocket accept it; ValueError otherwise."""
    if not isinstance(obstacle_id, str) or not OBSTACLE_ID.fullmatch(obstacle_id):
        raise ValueError(f"obstacle id must be 1-64 letters, digits, '.', '_' or '-', beginning with a letter or "
                         f"digit, got {obstacle_id!r}")
    return obstacle_id


log = logging.getLogger(__name__)


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(a: Any) -> list[float | None]:
    arr = np.asarray(a, dtype=float)
    return [v if math.isfinite(v) else None for v in arr.tolist()]



def _footprints(obstacles: dict[str, Obstacle]) -> dict[str, tuple[tuple[int, bytes], Obstacle]]:
    return {k: (obstacle_footprint(o.points()), o) for k, o in obstacles.items()}


def _check_not_a_copy(obstacle: Obstacle, others: dict[str, tuple[tuple[int, bytes], Obstacle]]) -> Obstacle:
    """``obstacle``, or Conflict (409) if it is the same as one of ``others`` (:func:`_footprints`): as
    ``/plan`` refuses a scene that lists one obstacle twice, the coupling terms of all obstacles add up
    (``combine_obstacles`` "sum", the default), so a copy would double the push of one object."""
    pts = obstacle.points()
    mine = obstacle_footprint(pts)
    for other_id, (footprint, other) in others.items():
        if footprint == mine and obstacle_identity(other.points()) == obstacle_identity(pts):
            raise Conflict(f"the same obstacle as {other_id!r} (the same points: kind, pose and size): the "
                           "coupling terms of all obstacles add up, so a copy would double its push; move or "
                           "remove that one instead")
    return obstacle


class SimulationService:
    """Run/pause/reset the simulated arm, move the goal and obstacles, read its state."""

    def __init__(self, registry: ModelRegistry, *, rate_hz: float = 300.0, autostart: bool = False,
                 trail_points: int = 200, realtime_priority: int | None = None) -> None:
        self.registry = registry
        self.rate_hz = float(rate_hz)
        self.realtime_priority = realtime_priority
        self.autostart = autostart
        self.trail_points = trail_points
        self.tracker = ObstacleTracker()
        self._lock = threading.RLock()
        # obstacle edits (count, ids, copy check) apart from _lock, which a model swap's loop rebuild holds:
        # a drag must not wait for that
        self._obstacle_lock = threading.Lock()
        self._hold_lock = threading.Lock()  # the run holds, apart from _lock for the same reason
        self._loop: ControlLoop | None = None
        self._model_id: int | None = None
        self._robot: RobotModel | None = None
        self._ids = itertools.count(1)
        self._error: str | None = None
        self._started = False
        self._start_point: np.ndarray | None = None
        self._goal_point: np.ndarray | None = None
        self._state_cache: tuple[float, dict[str, Any], ControlLoop | None] | None = None
        self._coupling_enabled = True
        self._post_flags: dict[str, Any] = {}
        self._duration: float | None = None
        self._holds: dict[str, str] = {}  # owner -> why runs are refused now (hold_runs)
        self._artifact: Any = None
        registry.subscribe(self._on_active_model)

    # --- life cycle --------------------------------------------------------------------------------

    def start(self) -> None:
        """Build the loop for the active model and start its real-time thread."""
        with self._lock:
            self._started = True
            self._rebuild(self.registry.active())
            if self.autostart and self._loop is not None:
                self._loop.run()

    def close(self) -> None:
        with self._lock:
            self._started = False
            loop, self._loop = self._loop, None
        if loop is not None:
            loop.shutdown()

    def _on_active_model(self, active: ActiveModel | None) -> None:
        with self._lock:
            if not self._started or (active is not None and active.id == self._model_id):
                return
            self._rebuild(active)

    def _rebuild(self, active: ActiveModel | None) -> None:
        old = self._loop
        if old is not None:
            snap = old.snapshot()
            self._start_point, self._goal_point = np.array(snap.start), np.array(snap.goal)
            old.shutdown()
        self._loop, self._model_id = None, None
        if active is None:
            self._error = "no active model"
            return
        try:
            if self._robot is None:
                self._robot = RobotModel.wam()
            art = active.artifact
            loop = ControlLoop(self._robot, service_primitive(art), model=art.coupling_model(),
                               post=art.post_processing, tracker=self.tracker,
                               config=LoopConfig(rate_hz=self.rate_hz, realtime_priority=self.realtime_priority),
                               start=self._start_point, goal=self._goal_point, duration=self._duration)
        except ValueError as exc:
            self._error = f"cannot build the loop for model {active.id}: {exc}"
            log.error("%s", self._error)
            return
        self._apply_coupling(loop, art)
        loop.start()
        self._loop, self._model_id, self._error = loop, active.id, None
        self._artifact = art

    def _apply_coupling(self, loop: ControlLoop, art: Any) -> None:
        """The coupling switch and post-processing flags on a loop (its public ``model`` / ``post``)."""
        loop.post = replace(art.post_processing, **self._post_flags)
        loop.model = art.coupling_model() if self._coupling_enabled else NoCoupling()

    def _require(self) -> ControlLoop:
        loop = self._loop
        if loop is None:
            raise Conflict(f"the simulation loop is not running: {self._error or 'not started'}")
        return loop

    # --- commands ----------------------------------------------------------------------------------

    def hold_runs(self, owner: str, reason: str | None) -> None:
        """While ``owner`` holds a ``reason``, ``run`` is refused with it (409): a scene's teleop mode
        drives the arm, and a movement started over REST would run out of its sight and be reset when it
        ends. ``reason`` None releases ``owner``'s hold only: two scenes on one service keep their own."""
        with self._hold_lock:
            if reason is None:
                self._holds.pop(owner, None)
            else:
                self._holds[owner] = reason

    def run(self) -> dict[str, Any]:
        """Run the movement (resume from pause; after a finished or stopped movement, restart it)."""
        with self._hold_lock:
            holds = list(self._holds.values())
        if holds:
            raise Conflict(f"not run: {holds[0]}" + (f" (and {len(holds) - 1} more holds)" if len(holds) > 1 else ""))
        loop = self._require()
        if loop.status in (LoopStatus.FINISHED, LoopStatus.SAFETY_STOP) or (
                loop.status is LoopStatus.STOPPED and loop.snapshot().dmp_time > 0):
            loop.reset(run=True)
        else:
            try:
                loop.run()
            except RuntimeError:
                loop.reset(run=True)
        # ControlLoop queues commands for its thread and stops waiting after ~1 s; on a loaded machine
        # the reply could precede the command, so wait (briefly) until the loop shows it.
        deadline = time.monotonic() + 3.0
        while loop.status not in (LoopStatus.RUNNING, LoopStatus.FINISHED, LoopStatus.SAFETY_STOP) and \
                time.monotonic() < deadline:
            time.sleep(0.005)
        return self.summary()

    def pause(self) -> dict[str, Any]:
        self._require().pause()
        return self.summary()

    def reset(self) -> dict[str, Any]:
        self._require().reset()
        return self.summary()

    def set_goal(self, position: Any) -> dict[str, Any]:
        loop = self._require()
        loop.set_goal(position)
        self._goal_point = np.asarray(position, dtype=float)
        return self.summary()

    def set_start(self, position: Any) -> dict[str, Any]:
        """The start of the next movement: the arm is placed there by a reset (unreachable -> 422)."""
        loop = self._require()
        p = np.asarray(position, dtype=float)
        loop.reset(start=p)
        self._start_point = p
        return self.summary()

    def set_duration(self, duration: float) -> dict[str, Any]:
        """The movement's duration T (s), from now on (kept across model swaps)."""
        d = float(duration)
        # the planner's range: the scene draws the movement the loop runs, and a plan takes no other
        if not (math.isfinite(d) and MIN_DURATION_S <= d <= MAX_DURATION_S):
            raise ValueError(f"duration must lie in [{MIN_DURATION_S:g}, {MAX_DURATION_S:g}] s, got {duration}")
        self._require().set_duration(d)
        self._duration = d
        return self.summary()

    def set_coupling(self, enabled: bool | None = None, post_processing: dict[str, Any] | None = None
                     ) -> dict[str, Any]:
        """Switch the coupling term on/off and post-processing steps for the loop (kept across model swaps)."""
        flags = dict(post_processing or {})
        try:
            replace(PostProcessing(), **flags)
        except TypeError as exc:
            raise ValueError(f"post_processing: {exc}") from exc
        with self._lock:
            if enabled is not None:
                self._coupling_enabled = bool(enabled)
            self._post_flags.update(flags)
            loop = self._require()
            self._apply_coupling(loop, self._artifact)
        return self.coupling()

    def coupling(self) -> dict[str, Any]:
        loop = self._loop
        return {"enabled": self._coupling_enabled,
                "post_processing": None if loop is None else loop.post.to_dict()}

    def add_obstacle(self, spec: dict[str, Any], obstacle_id: str | None = None) -> tuple[str, dict[str, Any]]:
        obstacle = limited_obstacle(spec)  # /plan's point limit: 100,000 points made a third of the ticks miss
        with self._obstacle_lock:
            existing = self.tracker.true_obstacles()
            if len(existing) >= MAX_OBSTACLES:  # as /plan: the per-obstacle point cap alone bounds no tick
                raise ValueError(f"at most {MAX_OBSTACLES} obstacles in the simulation; remove one first")
            if obstacle_id is None:
                obstacle_id = next(f"obstacle-{i}" for i in self._ids if f"obstacle-{i}" not in existing)
            elif checked_obstacle_id(obstacle_id) in existing:
                raise Conflict(f"obstacle {obstacle_id!r} exists; move or replace it with PUT /sim/obstacles/"
                               f"{obstacle_id} (WebSocket: update_obstacle)")
            _check_not_a_copy(obstacle, _footprints(existing))
            self.tracker.add(obstacle_id, obstacle)
        return obstacle_id, obstacle.to_dict()

    def update_obstacle(self, obstacle_id: str, fields: dict[str, Any]) -> dict[str, Any]:
        """Move (position / wxyz) or replace (``kind`` given) an obstacle."""
        with self._obstacle_lock:  # as add_obstacle: the copy check sees every other obstacle as it stands
            return self._update_obstacle(obstacle_id, fields)

    def _update_obstacle(self, obstacle_id: str, fields: dict[str, Any]) -> dict[str, Any]:
        current = self.tracker.true_obstacles()
        if obstacle_id not in current:
            raise NotFound(f"obstacle {obstacle_id!r} does not exist")
        # worked out before the move: its check runs under the tracker's lock, which every tick takes
        others = _footprints({k: o for k, o in current.items() if k != obstacle_id})
        if fields.get("kind") is not None:
            obstacle = limited_obstacle(fields)
            _check_not_a_copy(obstacle, others)
            self.tracker.add(obstacle_id, obstacle)
            return obstacle.to_dict()
        unknown = sorted(set(fields) - {"position", "wxyz"})
        if unknown:  # a misspelt "postion" would otherwise read as "no move given"
            raise ValueError(f"a move takes position and/or wxyz (give kind to replace the obstacle), not {unknown}")
        if fields.get("position") is None and fields.get("wxyz") is None:
            raise ValueError("give position and/or wxyz to move the obstacle, or kind (and its size) to replace it")
        for name in ("position", "wxyz"):  # as REST's schema: the WebSocket's messages come here unchecked
            if fields.get(name) is not None:
                check_numbers(fields[name], name)
        try:
            moved = self.tracker.move(obstacle_id, fields.get("position"), fields.get("wxyz"),
                                      check=lambda ob: _check_not_a_copy(obstacle_limits(ob), others))
        except KeyError as exc:
            raise NotFound(f"obstacle {obstacle_id!r} does not exist") from exc
        return moved.to_dict()

    def remove_obstacle(self, obstacle_id: str) -> None:
        with self._obstacle_lock:  # a replace running beside it must not bring the obstacle back
            if obstacle_id not in self.tracker.true_obstacles():
                raise NotFound(f"obstacle {obstacle_id!r} does not exist")
            self.tracker.remove(obstacle_id)

    def obstacles(self) -> dict[str, dict[str, Any]]:
        return {k: o.to_dict() for k, o in self.tracker.true_obstacles().items()}

    # --- observation -------------------------------------------------------------------------------

    @property
    def loop(self) -> ControlLoop | None:
        """The underlying loop (for in-process users such as the viser scene); may be replaced."""
        return self._loop

    def summary(self) -> dict[str, Any]:
        loop = self._loop
        if loop is None:
            return {"running": False, "status": "unavailable", "reason": self._error, "model_id": None}
        s = loop.snapshot()
        return {"running": s.status is LoopStatus.RUNNING, "status": s.status.value, "reason": s.reason,
                "model_id": self._model_id, "time": s.time, "dmp_time": s.dmp_time}

    def state(self, max_age_s: float = 0.004) -> dict[str, Any]:
        """The latest snapshot as JSON-ready data (world frame, m, rad, s; non-finite numbers as None).

        A state computed less than ``max_age_s`` ago is returned again (many WebSocket clients share it).
        """
        cached = self._state_cache
        now = time.monotonic()
        if cached is not None and now - cached[0] < max_age_s and cached[2] is self._loop:
            return cached[1]
        out = self._state()
        self._state_cache = (now, out, self._loop)
        return out

    def _state(self) -> dict[str, Any]:
        loop = self._loop
        if loop is None:
            return {"running": False, "status": "unavailable", "reason": self._error, "model_id": None,
                    "obstacles": self.obstacles(), "wall_time": time.time()}
        s = loop.snapshot()
        trail = s.trail
        if trail.shape[0] > self.trail_points:
            trail = trail[np.linspace(0, trail.shape[0] - 1, self.trail_points).astype(int)]
        tk, mv = s.ticks, s.movement
        return {
            "running": s.status is LoopStatus.RUNNING, "status": s.status.value, "reason": s.reason,
            "model_id": self._model_id, "tick": s.tick, "time": s.time, "wall_time": time.time(),
            "q": _vec(s.q), "qd": _vec(s.qd), "joint_names": list(getattr(loop.robot, "joint_names", []) or []),
            "ee_position": _vec(s.ee_position), "reference": _vec(s.reference),
            "reference_velocity": _vec(s.reference_velocity), "start": _vec(s.start), "goal": _vec(s.goal),
            "coupling": _vec(s.coupling), "coupling_enabled": self._coupling_enabled,
            "time_scale": _num(s.time_scale), "dmp_time": _num(s.dmp_time),
            "duration": _num(s.duration),
            "obstacles": {k: o.to_dict() for k, o in s.obstacles_true.items()},
            "estimate_age": _num(s.estimate_age), "estimate_seq": s.estimate_seq,
            "ee_clearance": _num(s.ee_clearance), "arm_clearance": _num(s.arm_clearance),
            "arm_clearance_link": s.arm_clearance_link, "tracking_error": _num(s.tracking_error),
            "ticks": {"ticks": tk.ticks, "realtime_ticks": tk.realtime_ticks, "deadline_misses": tk.misses,
                      "skipped": tk.skipped, "miss_rate": _num(tk.miss_rate), "median_s": _num(tk.median_s),
                      "p99_s": _num(tk.p99_s), "max_s": _num(tk.max_s)},
            "movement": {"max_tracking_error": _num(mv.max_tracking_error),
                         "min_ee_clearance": _num(mv.min_ee_clearance),
                         "min_arm_clearance": _num(mv.min_arm_clearance), "ee_hits": mv.ee_hits,
                         "arm_hits": mv.arm_hits, "goal_distance": _num(mv.goal_distance)},
            "trail": [_vec(p) for p in trail],
        }

    def health(self) -> dict[str, Any]:
        loop = self._loop
        if loop is None:
            return {"enabled": True, "ok": False, "reason": self._error, "rate_hz": self.rate_hz}
        s = loop.snapshot()
        # alive is not enough: a thread whose ticks no longer publish is stuck
        ticking = loop.running_thread and loop.published_age_s < STUCK_AFTER_S
        return {"enabled": True, "ok": ticking, "thread_alive": loop.running_thread,
                "published_age_s": _num(loop.published_age_s),
                "status": s.status.value, "rate_hz": self.rate_hz, "model_id": self._model_id,
                "deadline_misses": s.ticks.misses, "realtime_ticks": s.ticks.realtime_ticks,
                "miss_rate": _num(s.ticks.miss_rate), "tick_p99_s": _num(s.ticks.p99_s),
                "scheduler": loop.scheduler}
