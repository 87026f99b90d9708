"""The fixed-rate control loop: obstacle estimate -> coupling -> post-processing -> DMP -> IK -> joints.

One tick (period ``dt = 1 / rate_hz``, default 300 Hz):

1. apply queued commands (run / pause / stop / reset / set_goal ..., from any thread);
2. read the tracker's held obstacle estimate (world frame) and map it to the DMP's local frame when
   a new frame arrives (25 Hz);
3. safety checks: estimate age <= ``stale_limit_s``; finite raw coupling output, DMP reference and
   IK result; otherwise a controlled stop (below);
4. coupling term C_t (local frame) = sum over obstacles of the post-processed model output;
5. one DMP step (``dt`` times the pause time scale) -> reference position (world, m);
6. one differential-IK step from the last joint command towards the reference;
7. the joint command is clamped (last line: acceleration, velocity and position limits) and applied to
   the simulated joints (ideal tracking, or a first-order servo ``q' = (q_cmd - q) / T_servo``);
8. measurements on the true obstacles: tracking error ``|FK(q) - reference|``, end-effector clearance
   (signed distance of the ee point), whole-arm clearance (capsules), all in m.

Controlled stop: the joint command velocity ``qd0`` at the fault is ramped linearly to zero in
``T = max_i |qd0_i| / a_max_i``, all joints together (so the joint-space path is kept and every
joint's deceleration is within its limit), then held. Pause is different: it ramps the DMP's time
scale smoothly to zero (``pause_ramp_s``) so the arm stops *on* its plan and can resume.

Threads: ``start()`` runs the ticks on a monotonic clock (``time.perf_counter``: sleep until shortly
before the release, then spin) in a daemon thread; ``step_once`` / ``run_for`` run ticks as fast as
possible in simulated time on the caller's thread. Commands from other threads are queued and
applied at the next tick (the call waits for that). Published state is guarded by one lock
(``_lock``), held only to copy values in (tick) and out (``snapshot``); a second lock only
serialises ticks with commands applied while no loop thread runs.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from types import MappingProxyType
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from ..coupling import CouplingModel, NoCoupling
from ..dmp import DT_RANGE, Primitive, check_durations
from ..frames import as_point
from ..obstacles import Obstacle
from ..planning import DMPController, NonFiniteCoupling, warm_up_kernels
from ..postprocess import PostProcessing
from ..robot import DLSIK, IKConfig, RobotModel
from ..robot.clearance import min_clearance
from ._fast import CapsuleKinematics, ball_params, clamp_command
from .tracker import ObstacleEstimate, ObstacleTracker

__all__ = ["ControlLoop", "LoopConfig", "LoopSnapshot", "LoopStatus", "MovementStats", "TickStats"]

log = logging.getLogger(__name__)


class LoopStatus(StrEnum):
    """What the arm is doing."""

    RUNNING = "running"  #: executing the movement
    PAUSED = "paused"  #: time scale ramping to / held at zero; ``run`` resumes
    STOPPED = "stopped"  #: no movement: ready after ``reset`` (``run`` starts), or stopped by ``stop``
    FINISHED = "finished"  #: past the movement's duration and settled (the DMP keeps converging)
    SAFETY_STOP = "safety_stop"  #: controlled stop after a fault (``reason``); ``reset`` required


_ACTIVE = (LoopStatus.RUNNING, LoopStatus.PAUSED, LoopStatus.FINISHED)
_STATUS_CODE = {s: i for i, s in enumerate(LoopStatus)}


@dataclass(frozen=True)
class LoopConfig:
    """Loop settings (SI units).

    Attributes:
        rate_hz: tick rate, Hz (also the DMP's integration rate).
        stale_limit_s: largest accepted obstacle-estimate age, s.
        servo_time_constant_s: first-order joint servo time constant, s; ``None`` = ideal tracking.
        joint_acceleration_limit: rad/s^2, scalar or (nv,); ``None`` = the robot's ``a_max`` if it has
            one, else ``5 * v_max`` (full speed stops in 0.2 s).
        clamp_acceleration: also clamp the joint command's acceleration every tick (not only in stops).
        ik: differential-IK gains; ``IKConfig()`` if ``None``.
        pause_ramp_s: time for the pause/resume time-scale ramp, s.
        phase_stop_gain: DMP phase stopping, 1/m: the DMP's time runs at ``1 / (1 + k e)`` of real
            time, ``e`` the kinematic tracking error of the joint command (m), so a reference the arm
            cannot follow within its velocity/acceleration limits slows down instead of running away
            (Ijspeert et al. 2013, sec. 3.2); 0 disables it.
        history: ring-buffer length of the per-tick records (ticks).
        trail_length: number of executed ee positions kept; trail_every: record one every n ticks.
        arm_clearance_every: whole-arm clearance every n ticks (the last value is held in between).
        clearance_spacing_m: sample spacing for the whole-arm clearance of non-sphere obstacles, m.
        settle_speed: reference speed below which a movement past its duration counts as finished, m/s.
        spin_s: busy-wait before each release in real time (sleep until then), s.
        prewarm: at the start of that spin, run the tick's compiled calls once and discard their results,
            so that the tick itself finds code and data in the caches (a sleeping thread on a VM comes
            back to cold ones); it only reads the loop's state.
        realtime_priority: run the real-time ticks under Linux ``SCHED_FIFO`` at this priority (1-99),
            as a robot's control thread runs, so that other work on the machine cannot delay a tick;
            ``None`` keeps the normal scheduler. Needs the privilege to (root or CAP_SYS_NICE); without
            it the loop runs normally and ``summary()["scheduler"]`` says so.
        fast: with spheres only, compute the whole-arm clearance exactly from one kinematics pass
            (``False``: the library's sampled ``robot.clearance.min_clearance``).
        start_tolerance_m: largest accepted IK error of the start pose at ``reset``, m.
    """

    rate_hz: float = 300.0
    stale_limit_s: float = 0.2
    servo_time_constant_s: float | None = None
    joint_acceleration_limit: float | tuple[float, ...] | None = None
    clamp_acceleration: bool = False
    ik: IKConfig | None = None
    pause_ramp_s: float = 0.3
    phase_stop_gain: float = 1000.0
    history: int = 4096
    trail_length: int = 2048
    trail_every: int = 1
    arm_clearance_every: int = 1
    clearance_spacing_m: float = 0.01
    settle_speed: float = 1e-3
    spin_s: float = 2e-4
    prewarm: bool = True
    realtime_priority: int | None = None
    fast: bool = True
    start_tolerance_m: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("rate_hz", "stale_limit_s", "clearance_spacing_m", "settle_speed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"LoopConfig.{name} must be positive, got {value}")
        lo, hi = 1.0 / DT_RANGE[1], 1.0 / DT_RANGE[0]  # the loop's rate is the DMP's integration rate
        if not lo <= self.rate_hz <= hi:
            raise ValueError(f"LoopConfig.rate_hz must lie in [{lo:g}, {hi:g}] Hz (the DMP integrates at the loop's "
                             f"rate, dt = 1/rate in [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s), got {self.rate_hz}")
        for name in ("pause_ramp_s", "spin_s", "phase_stop_gain"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"LoopConfig.{name} must be non-negative, got {getattr(self, name)}")
        for name in ("history", "trail_length", "trail_every", "arm_clearance_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"LoopConfig.{name} must be at least 1, got {getattr(self, name)}")
        prio = self.realtime_priority
        if prio is not None and not (isinstance(prio, int) and 1 <= prio <= 99):
            raise ValueError(f"LoopConfig.realtime_priority must be an integer in 1..99 or None, got {prio!r}")
        tc = self.servo_time_constant_s
        if tc is not None and not (math.isfinite(tc) and tc > 0):
            raise ValueError(f"LoopConfig.servo_time_constant_s must be positive or None, got {tc}")


@dataclass(frozen=True)
class TickStats:
    """Tick timing over the ring buffer (durations, s) and deadline misses since construction.

    ``misses`` counts real-time ticks that finished after their deadline (the next release) plus
    releases skipped after an overrun (``skipped``); ``miss_rate`` = misses / (realtime_ticks + skipped).
    """

    ticks: int
    realtime_ticks: int
    misses: int
    skipped: int
    miss_rate: float
    window: int
    median_s: float
    p99_s: float
    max_s: float
    mean_s: float
    max_wake_latency_s: float


@dataclass(frozen=True)
class MovementStats:
    """Figures of the current movement (since the last ``reset``), m.

    ``ee_hits`` / ``arm_hits`` count contact episodes (clearance dropping to <= 0) of the end-effector
    point / of any capsule with the true obstacles. The tracking error counts only while tracking
    (running, paused, finished), not during stops.
    """

    max_tracking_error: float
    min_ee_clearance: float
    min_arm_clearance: float
    min_arm_clearance_link: str
    ee_hits: int
    arm_hits: int
    goal_distance: float
    time: float


@dataclass(frozen=True)
class LoopSnapshot:
    """A consistent, immutable view of the loop (arrays are read-only copies; world frame, SI).

    Attributes:
        tick: ticks run so far (monotonic); time: loop time of the last tick, s.
        status, reason: what the arm does, and why it stopped (``None`` unless stopped).
        q, qd: (nq,) simulated joint positions (rad) and velocities (rad/s); q_command: (nq,) command.
        ee_position: (3,) FK(q), m; reference, reference_velocity: (3,) the DMP's output, m and m/s.
        start, goal: (3,) of the current movement (``start`` applies at the next ``reset``), m.
        coupling: (3,) C_t of the last tick, local frame; time_scale: pause scale in [0, 1];
        dmp_time: the movement's DMP time, s; duration: its T, s.
        obstacles_true, obstacles_estimated: by id; estimate_age (s) and estimate_seq of the estimate.
        ee_clearance, arm_clearance (m) and arm_clearance_link; tracking_error (m).
        ticks, movement: statistics; trail: (M, 3) executed ee positions, oldest first, m.
    """

    tick: int
    time: float
    status: LoopStatus
    reason: str | None
    q: NDArray[np.float64]
    qd: NDArray[np.float64]
    q_command: NDArray[np.float64]
    ee_position: NDArray[np.float64]
    reference: NDArray[np.float64]
    reference_velocity: NDArray[np.float64]
    start: NDArray[np.float64]
    goal: NDArray[np.float64]
    coupling: NDArray[np.float64]
    time_scale: float
    dmp_time: float
    duration: float
    obstacles_true: Mapping[str, Obstacle]
    obstacles_estimated: Mapping[str, Obstacle]
    estimate_age: float
    estimate_seq: int
    ee_clearance: float
    arm_clearance: float
    arm_clearance_link: str
    tracking_error: float
    ticks: TickStats
    movement: MovementStats
    trail: NDArray[np.float64]


@dataclass
class _Command:
    kind: str
    args: tuple[Any, ...] = ()
    done: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None


def _ro(a: ArrayLike) -> NDArray[np.float64]:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


class ControlLoop:
    """Fixed-rate reactive-DMP control of any ``RobotModel`` against tracked obstacles.

    Args:
        robot: the arm (WAM, Panda or any ``RobotModel``); the loop works on its own copies.
        primitive: the baseline DMP.
        model: coupling model (``NoCoupling`` if ``None``).
        post: post-processing of the coupling term (all steps on if ``None``).
        tracker: obstacle tracker (a 25 Hz ``ObstacleTracker`` without obstacles if ``None``).
        config: loop settings.
        start, goal: (3,) world frame, m; default the primitive's. duration: T, s (the primitive's).

    Raises:
        ValueError: a start the IK cannot reach within ``config.start_tolerance_m``.
    """

    def __init__(self, robot: RobotModel, primitive: Primitive, *, model: CouplingModel | None = None,
                 post: PostProcessing | None = None, tracker: ObstacleTracker | None = None,
                 config: LoopConfig | None = None, start: ArrayLike | None = None,
                 goal: ArrayLike | None = None, duration: float | None = None) -> None:
        cfg = config or LoopConfig()
        self.config = cfg
        self.robot = robot
        self.primitive = primitive
        self._model: CouplingModel = model or NoCoupling()
        self._post = post or PostProcessing()
        self.tracker = tracker if tracker is not None else ObstacleTracker()
        self.tracker.restart_clock()  # this loop's time starts at 0, whoever sampled the tracker before
        self.dt = 1.0 / cfg.rate_hz
        self._robot = robot.copy()  # used by the tick only
        self._reset_robot = robot.copy()  # used by ``reset`` callers only (under _reset_lock)
        self._ik = DLSIK(self._robot, cfg.ik)
        self._reset_ik = DLSIK(self._reset_robot, cfg.ik)
        self._reach = robot.reach()  # refuses unreachable starts before any IK
        self._pin_model, self._pin_data = self._robot.model, self._robot.data
        self._kin = CapsuleKinematics(self._robot)
        self._cmd_data = self._robot.model.createData()
        self._cmd_err = 0.0
        self._ee_id = self._robot.ee_frame_id
        nq, nv = robot.nq, robot.nv
        if nq != nv:
            raise ValueError(f"ControlLoop needs nq == nv, got nq={nq}, nv={nv}")
        self._q_lo, self._q_hi = robot.q_lower.copy(), robot.q_upper.copy()
        self._vstep = robot.v_max * self.dt
        a = cfg.joint_acceleration_limit
        if a is None:
            a = getattr(robot, "a_max", None)
        self.a_max = np.broadcast_to(np.asarray(5.0 * robot.v_max if a is None else a, dtype=float), (nv,)).copy()
        if np.any(~np.isfinite(self.a_max)) or np.any(self.a_max <= 0):
            raise ValueError(f"joint acceleration limits must be positive, got {self.a_max.tolist()}")
        self._adt2 = self.a_max * self.dt * self.dt
        tc = cfg.servo_time_constant_s
        self._servo_alpha = None if tc is None else 1.0 - math.exp(-self.dt / tc)

        # the first real-time tick (or reset) must not wait for numba to compile or load a kernel
        warm_up_kernels()
        home = robot.home.copy()
        self._ik.step(home, robot.ee_position(home), self.dt)
        self._kin.sphere_clearances(home, np.zeros((1, 3)), np.ones(1))
        self._kin.ee_position(home)
        clamp_command(home, np.zeros_like(home), home, True, np.ones_like(home), np.ones_like(home), home - 1, home + 1,
                      self.dt, np.empty_like(home), np.empty_like(home))
        self.controller = DMPController(primitive, model=self._model, post=self._post, dt=self.dt)
        self._scheduler = "not run in real time"
        self._fast = cfg.fast

        self._lock = threading.Lock()
        self._tick_lock = threading.Lock()
        self._reset_lock = threading.Lock()
        self._commands: deque[_Command] = deque()
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()

        h, m = int(cfg.history), int(cfg.trail_length)
        # one float row per tick: time, duration, missed, tracking error, ee clearance, arm clearance,
        # status code, C_t (3), reference (3), ee position (3), q (nq), qd (nv)
        self._cols: dict[str, slice] = {}
        widths = {"time": 1, "duration": 1, "missed": 1, "tracking_error": 1, "ee_clearance": 1,
                  "arm_clearance": 1, "status": 1, "coupling": 3, "reference": 3, "ee_position": 3,
                  "q": nq, "qd": nv}
        col = 0
        for name, w in widths.items():
            self._cols[name] = slice(col, col + w)
            col += w
        self._rec = np.zeros((h, col))
        self._trail = np.zeros((m, 3))
        self._trail_n = 0
        self._tick_count = 0
        self._rt_ticks = 0
        self._misses = 0
        self._skipped = 0
        self._max_wake = 0.0
        self._time = 0.0
        self._q_cache: tuple[tuple[float, ...], NDArray[np.float64]] | None = None

        # state owned by the tick
        self._status = LoopStatus.STOPPED
        self._reason: str | None = None
        self._published_at = -math.inf
        self._fresh = False
        self._braking = False
        self._brake_qd0 = np.zeros(nv)
        self._brake_T = 0.0
        self._brake_k = 0
        self._u = 1.0
        self._u_target = 1.0
        self._scale = 1.0
        self._ct = [0.0, 0.0, 0.0]
        self._ref = [0.0, 0.0, 0.0]
        self._ref_vel = [0.0, 0.0, 0.0]
        self._est: ObstacleEstimate | None = None
        self._est_seq = -1
        self._true_version = -1
        self._true: Mapping[str, Obstacle] = MappingProxyType({})
        self._true_list: list[Obstacle] = []
        # the true obstacles as balls (spheres, point clouds' points) for the exact fast path, or None
        self._balls: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._arm_clear, self._arm_link = math.inf, ""
        self._ee_clear = math.inf
        self._track_err = 0.0
        self._ee = [0.0, 0.0, 0.0]

        self._start = as_point(primitive.start if start is None else start, "start")
        self._goal = as_point(primitive.goal if goal is None else goal, "goal")
        self._duration = float(primitive.duration if duration is None else duration)
        q0 = self._solve_start(self._start)
        self._apply_reset(q0, self._start, self._goal, self._duration, False)
        with self._tick_lock:
            self._load_true()
            self._measure(self._q)
            self._publish(0.0, False, 0.0)

    # ================================================================ public commands
    @property
    def scheduler(self) -> str:
        """How the real-time ticks are scheduled: "SCHED_FIFO <priority>", "normal" (with the reason if
        SCHED_FIFO was asked for and refused), or "not run in real time"."""
        return self._scheduler

    @property
    def model(self) -> CouplingModel:
        """The coupling model; assigning one takes effect from the next tick (e.g. coupling on/off)."""
        return self._model

    @model.setter
    def model(self, model: CouplingModel | None) -> None:
        with self._tick_lock:
            self._model = model or NoCoupling()
            self.controller.set_coupling(self._model, self._post)

    @property
    def post(self) -> PostProcessing:
        """The post-processing steps; assigning takes effect from the next tick."""
        return self._post

    @post.setter
    def post(self, post: PostProcessing | None) -> None:
        with self._tick_lock:
            self._post = post or PostProcessing()
            self.controller.set_coupling(self._model, self._post)

    def run(self) -> None:
        """Start the movement (after ``reset``) or resume from pause. RuntimeError after a stop."""
        self._submit(_Command("run"))

    def pause(self) -> None:
        """Pause: ramp the DMP's time scale to zero (the arm stops on its plan); ``run`` resumes."""
        self._submit(_Command("pause"))

    def stop(self) -> None:
        """Controlled stop (decelerate the joints and hold), status ``stopped``; ``reset`` to go on."""
        self._submit(_Command("stop"))

    def reset(self, start: ArrayLike | None = None, goal: ArrayLike | None = None,
              duration: float | None = None, *, run: bool = False) -> None:
        """New movement: the arm back at the start pose (IK from ``robot.home``), the DMP restarted.

        Args:
            start, goal: (3,) world frame, m; default the current ones. duration: T, s.
            run: start moving at once (status ``running``); otherwise ``stopped`` until ``run``.

        The simulated arm is placed at the start pose directly (a simulation reset, not a motion).
        Raises ValueError if the start is unreachable.
        """
        s = self._start if start is None else as_point(start, "start")
        g = self._goal if goal is None else as_point(goal, "goal")
        d = self._duration if duration is None else float(duration)
        if goal is not None:
            self._check_within_reach(g, "goal")
        check_durations(self.primitive.config, d, self.dt)  # positive, long enough: here, not in the loop's thread
        q0 = self._solve_start(s)
        self._submit(_Command("reset", (q0, s, g, d, bool(run))))

    def set_goal(self, goal: ArrayLike) -> None:
        """Move the goal G (world frame, m) now; the DMP's goal filter makes the change smooth.

        A goal beyond the arm's reach is refused (ValueError): the DMP would race its reference towards
        it while the arm cannot follow, and the tracking-error phase stop would hold the movement there.
        """
        g = as_point(goal, "goal")
        self._check_within_reach(g, "goal")
        self._submit(_Command("goal", (g,)))

    def set_start(self, start: ArrayLike) -> None:
        """Set the start (world frame, m) used by the next ``reset``."""
        self._submit(_Command("start", (as_point(start, "start"),)))

    def set_duration(self, duration: float) -> None:
        """Change the movement's duration T (s) from now on."""
        d = float(duration)
        check_durations(self.primitive.config, d, self.dt)  # positive, long enough: here, not in the loop's thread
        self._submit(_Command("duration", (d,)))

    def set_obstacle(self, key: str, obstacle: Obstacle) -> None:
        """Add or replace the true obstacle ``key`` (world frame) in the tracker."""
        self.tracker.add(key, obstacle)

    def move_obstacle(self, key: str, position: ArrayLike | None = None, wxyz: ArrayLike | None = None) -> None:
        """Move the true obstacle ``key`` (world frame, m; quaternion wxyz)."""
        self.tracker.move(key, position, wxyz)

    def remove_obstacle(self, key: str) -> None:
        """Remove the true obstacle ``key``."""
        self.tracker.remove(key)

    # ================================================================ running
    @property
    def running_thread(self) -> bool:
        """Whether the real-time loop thread runs."""
        t = self._thread
        return t is not None and t.is_alive()

    def start(self) -> None:
        """Run the ticks in real time in a daemon thread (until ``shutdown``)."""
        if self.running_thread:
            return
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._realtime, args=(self._stop_event, None),
                                        name="reactive-dmp-control", daemon=True)
        self._thread.start()

    def shutdown(self, timeout: float = 2.0) -> None:
        """Stop the loop thread (after a controlled stop if the arm is moving)."""
        if not self.running_thread:
            return
        if self._status in _ACTIVE:
            self.stop()
            t_end = time.monotonic() + timeout
            while np.abs(self.snapshot().qd).max() > 1e-6 and time.monotonic() < t_end:
                time.sleep(self.dt)
        self._stop_event.set()
        assert self._thread is not None
        self._thread.join(timeout)

    def step_once(self) -> None:
        """One tick in simulated time (the loop time advances by ``dt``); not while the thread runs."""
        if self.running_thread:
            raise RuntimeError("step_once while the real-time thread runs")
        with self._tick_lock:
            self._tick(self._time, None, 0.0)
            self._time += self.dt

    def run_for(self, seconds: float, realtime: bool = False) -> None:
        """Run ``round(seconds * rate_hz)`` ticks: as fast as possible (simulated time), or in real time."""
        if self.running_thread:
            raise RuntimeError("run_for while the real-time thread runs")
        if realtime:
            self._realtime(threading.Event(), float(seconds))
            return
        for _ in range(int(round(seconds * self.config.rate_hz))):
            self.step_once()

    # ================================================================ observation
    @property
    def status(self) -> LoopStatus:
        return self._status

    def snapshot(self) -> LoopSnapshot:
        """A consistent immutable copy of the loop state (safe from any thread)."""
        with self._lock:
            pub = self._pub
            n = min(self._tick_count, self.config.history)
            durations = self._rec[:, self._cols["duration"]][:, 0].copy()
            m = min(self._trail_n, self.config.trail_length)
            trail = self._trail.copy()
            tn = self._trail_n
            counts = (self._tick_count, self._rt_ticks, self._misses, self._skipped, self._max_wake)
        p = self._snapshot_fields(pub)
        ticks = self._tick_stats(durations[:n] if n < len(durations) else durations, *counts)
        idx = (np.arange(tn - m, tn) % self.config.trail_length) if m else np.zeros(0, int)
        p["trail"] = _ro(trail[idx])
        p["ticks"] = ticks
        return LoopSnapshot(**p)

    @staticmethod
    def _tick_stats(d: NDArray[np.float64], ticks: int, rt: int, misses: int, skipped: int,
                    wake: float) -> TickStats:
        if d.size:
            med, p99 = np.percentile(d, [50.0, 99.0])
            mx, mean = float(d.max()), float(d.mean())
        else:
            med = p99 = mx = mean = math.nan
        total = rt + skipped
        return TickStats(ticks, rt, misses, skipped, misses / total if total else 0.0, int(d.size),
                         float(med), float(p99), mx, mean, wake)

    def history(self) -> dict[str, NDArray[np.float64]]:
        """The per-tick records in the ring buffer, oldest first.

        Keys: time (s), duration (s), missed (bool), tracking_error, ee_clearance, arm_clearance (m),
        coupling (n, 3) local frame, status (codes in ``LoopStatus`` order), q (n, nq) rad,
        qd (n, nv) rad/s, reference and ee_position (n, 3) world, m.
        """
        with self._lock:
            n = min(self._tick_count, self.config.history)
            idx = np.arange(self._tick_count - n, self._tick_count) % self.config.history
            rec = self._rec[idx]
        out = {k: rec[:, c] if c.stop - c.start > 1 or k in ("q", "qd") else rec[:, c.start]
               for k, c in self._cols.items()}
        out["missed"] = out["missed"].astype(bool)
        out["status"] = out["status"].astype(np.int8)
        return out

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary: status, movement figures (m) and tick statistics (s)."""
        s = self.snapshot()
        mv, tk = s.movement, s.ticks
        return {
            "robot": self.robot.name, "rate_hz": self.config.rate_hz, "status": s.status.value,
            "reason": s.reason, "time_s": s.time, "ticks": tk.ticks,
            "ee_hits": mv.ee_hits, "arm_hits": mv.arm_hits,
            "min_ee_clearance_m": mv.min_ee_clearance, "min_arm_clearance_m": mv.min_arm_clearance,
            "min_arm_clearance_link": mv.min_arm_clearance_link,
            "max_tracking_error_m": mv.max_tracking_error, "goal_distance_m": mv.goal_distance,
            "tick_median_s": tk.median_s, "tick_p99_s": tk.p99_s, "tick_max_s": tk.max_s,
            "realtime_ticks": tk.realtime_ticks, "deadline_misses": tk.misses, "miss_rate": tk.miss_rate,
            "max_wake_latency_s": tk.max_wake_latency_s, "scheduler": self.scheduler,
        }

    # ================================================================ commands (internal)
    def _submit(self, cmd: _Command) -> None:
        if cmd.kind == "run" and self._status is LoopStatus.SAFETY_STOP:
            raise RuntimeError(f"safety stop ({self._reason}): reset before running again")
        self._commands.append(cmd)
        if self.running_thread:
            if not cmd.done.wait(max(1.0, 50 * self.dt)) and not self.running_thread:
                with self._tick_lock:
                    self._drain()
        else:
            with self._tick_lock:
                self._drain()
        if cmd.error is not None:
            raise cmd.error

    def _drain(self, notify: bool = True) -> list[_Command]:
        """Apply the queued commands; with ``notify`` tell their callers at once, else return them for
        the tick to tell once it has published their effect (so a caller's next snapshot shows it)."""
        cmds, applied = self._commands, []
        while cmds:
            cmd = cmds.popleft()
            try:
                self._apply(cmd)
            except Exception as exc:  # reported to the caller
                cmd.error = exc
            if notify:
                cmd.done.set()
            else:
                applied.append(cmd)
        return applied

    def _apply(self, cmd: _Command) -> None:
        k, st = cmd.kind, self._status
        if k == "run":
            if st is LoopStatus.SAFETY_STOP:
                raise RuntimeError(f"safety stop ({self._reason}): reset before running again")
            if st is LoopStatus.STOPPED:
                if not self._fresh:
                    raise RuntimeError("the movement was stopped: reset before running again")
                self._fresh = False
                self._u = self._u_target = 1.0
            self._status = LoopStatus.RUNNING
            self._u_target = 1.0
        elif k == "pause":
            if st in (LoopStatus.RUNNING, LoopStatus.FINISHED):
                self._status = LoopStatus.PAUSED
                self._u_target = 0.0
        elif k == "stop":
            if st in _ACTIVE or (st is LoopStatus.STOPPED and self._fresh):
                self._begin_brake(LoopStatus.STOPPED, "stopped by request")
                self._fresh = False
        elif k == "reset":
            self._apply_reset(*cmd.args)
        elif k == "goal":
            self._goal = cmd.args[0]
            self.controller.set_goal(self._goal)
            if st is LoopStatus.FINISHED:
                self._status = LoopStatus.RUNNING
        elif k == "start":
            self._start = cmd.args[0]
        elif k == "duration":
            self._duration = cmd.args[0]
            self.controller.set_duration(self._duration)
        else:  # pragma: no cover
            raise ValueError(f"unknown command {k!r}")

    def _solve_start(self, start: NDArray[np.float64]) -> NDArray[np.float64]:
        key = tuple(start.tolist())
        cache = self._q_cache
        if cache is not None and cache[0] == key:
            return cache[1]
        self._check_within_reach(start, "start")  # no IK for a point no arm pose reaches
        with self._reset_lock:
            res = self._reset_ik.solve(start, self._reset_robot.home, 3000, tol=1e-5)
        if not res.position_error <= self.config.start_tolerance_m:
            raise ValueError(f"start {start.tolist()} is not reachable by {self.robot.name} "
                             f"(IK error {res.position_error:.4f} m)")
        self._q_cache = (key, res.q)
        return res.q.copy()

    def _check_within_reach(self, point: NDArray[np.float64], name: str) -> None:
        centre, radius = self._reach
        with np.errstate(over="ignore"):  # absurd coordinates: an infinite distance, refused below
            distance = float(np.linalg.norm(point - centre))
        if not distance <= radius + self.config.start_tolerance_m:
            raise ValueError(f"{name} {point.tolist()} is not reachable by {self.robot.name}: {distance:.3g} m "
                             f"from its first joint, which reaches at most {radius:.3f} m")

    def _apply_reset(self, q0: NDArray[np.float64], start: NDArray[np.float64], goal: NDArray[np.float64],
                     duration: float, run: bool) -> None:
        self.controller.reset(start, goal, duration)  # first: it refuses (start == goal, say) before any change
        self._start, self._goal, self._duration = start, goal, duration
        self._q = q0.copy()
        self._q_cmd = q0.copy()
        self._qd = np.zeros(self.robot.nv)
        self._qd_cmd = np.zeros(self.robot.nv)
        self._braking = False
        self._reason = None
        self._status = LoopStatus.RUNNING if run else LoopStatus.STOPPED
        self._fresh = not run
        self._u = self._u_target = self._scale = 1.0
        self._ct = [0.0, 0.0, 0.0]
        self._cmd_err = 0.0
        self._ref = self._start.tolist()
        self._ref_vel = [0.0, 0.0, 0.0]
        self._mv_max_err = 0.0
        self._mv_min_ee = math.inf
        self._mv_min_arm, self._mv_min_link = math.inf, ""
        self._ee_hits = self._arm_hits = 0
        self._in_ee_contact = self._in_arm_contact = False
        self._mv_t0 = self._time
        self._trail_n = 0
        if self._est is not None:
            self._load_estimate(self._est)

    # ================================================================ the tick
    def _realtime(self, stop: threading.Event, seconds: float | None) -> None:
        restore = self._enter_realtime_scheduler()
        try:
            self._realtime_ticks(stop, seconds)
        finally:
            if restore is not None:
                os.sched_setscheduler(0, *restore)

    def _enter_realtime_scheduler(self) -> tuple[int, os.sched_param] | None:
        """Switch this thread to SCHED_FIFO if configured; returns the policy to restore (or None)."""
        prio = self.config.realtime_priority
        if prio is None or not hasattr(os, "sched_setscheduler"):
            self._scheduler = "normal"
            return None
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except OSError as exc:
            self._scheduler = f"normal (SCHED_FIFO refused: {exc.strerror})"
            return None
        self._scheduler = f"SCHED_FIFO {prio}"
        return old

    def _realtime_ticks(self, stop: threading.Event, seconds: float | None) -> None:
        period, spin = self.dt, self.config.spin_s
        clock = time.perf_counter
        with self._tick_lock:
            origin = clock() - self._time  # loop time = clock() - origin
        release = clock()
        end = None if seconds is None else release + seconds - 0.5 * period
        while not stop.is_set() and (end is None or release < end):
            remaining = release - clock()
            if remaining > spin:
                time.sleep(remaining - spin)
                if self.config.prewarm:
                    with self._tick_lock:
                        try:
                            self._prewarm()
                        except Exception:  # noqa: BLE001, S110 - pure calls whose results are thrown away;
                            pass  # the tick makes the same calls and reports what fails
            while clock() < release:
                pass
            wake = clock() - release
            with self._tick_lock:
                try:
                    self._tick(release - origin, release + period, wake)
                except Exception as exc:  # noqa: BLE001 - publishing failed: the thread outlives any one tick
                    self._tick_failed(exc)
            release += period
            late = clock() - release
            if late > 0:  # overran into the next release: skip the releases already past
                n = int(late // period) + 1
                if n > 1 or late > 0.5 * period:
                    with self._lock:
                        self._skipped += n
                    release += n * period
        with self._tick_lock:
            self._time = release - origin

    def _tick_failed(self, exc: Exception) -> None:
        """A tick raised where no fault path caught it: a safety stop (braking within the acceleration
        limits where the next ticks get that far; ``reset`` to go on) that says why, logged once per
        distinct error; the thread lives on."""
        reason = f"error in tick: {type(exc).__name__}: {exc}"
        if self._reason == reason and self._status is LoopStatus.SAFETY_STOP:
            return
        log.error("control loop tick failed: %s", reason, exc_info=exc)
        try:
            self._begin_brake(LoopStatus.SAFETY_STOP, reason)
        except Exception:  # noqa: BLE001 - the state to brake from is broken too: hold where commanded
            self._status, self._reason, self._braking = LoopStatus.SAFETY_STOP, reason, False

    def _prewarm(self) -> None:
        """Run the tick's compiled calls once on the current state and throw the results away: after a
        sleep the caches are cold (on a VM each call then costs several times its warm time), and this
        runs in the spin window before the release instead of in the tick. Pure calls only."""
        q = self._q_cmd
        if self._balls is not None and self._balls[0].shape[0]:
            self._kin.sphere_clearances(q, *self._balls)  # what _measure calls with balls
        else:
            self._kin.ee_position(q)
        self.controller.coupling()
        self._ik.step(q, self._ref, self.dt)

    def _tick(self, now: float, deadline: float | None, wake: float) -> None:
        t0 = time.perf_counter()
        applied = self._drain(notify=False) if self._commands else ()
        try:
            self._tick_core(now)
        except Exception as exc:  # noqa: BLE001 - a tick that fails is a safety stop, never a dead loop
            self._tick_failed(exc)
        finally:
            try:  # published and acknowledged whatever happened above, so no state or command goes stale
                missed = deadline is not None and time.perf_counter() > deadline
                self._publish(now, missed, time.perf_counter() - t0, deadline is not None, wake)
            finally:
                for cmd in applied:
                    cmd.done.set()

    def _tick_core(self, now: float) -> None:
        try:
            est = self.tracker.sample(now)
        except ValueError as exc:  # e.g. another loop's clock on the same tracker: stop, never die
            est = ObstacleEstimate(self._est.ids, self._est.obstacles, self._est.stamp, math.inf, self._est.seq) \
                if self._est is not None else ObstacleEstimate((), (), -math.inf, math.inf, 0)
            if self._status in _ACTIVE:
                self._begin_brake(LoopStatus.SAFETY_STOP, f"obstacle tracker: {exc}")
        if est.seq != self._est_seq:
            self._load_estimate(est)
        self._est = est
        if self.tracker.version != self._true_version:
            self._load_true()
        q_cand = None
        if self._status in _ACTIVE:
            reason = None
            try:
                if not est.age <= self.config.stale_limit_s:
                    reason = f"stale obstacle estimate (age {est.age:.3f} s > {self.config.stale_limit_s:.3f} s)"
                else:
                    reason, q_cand = self._track()
            except Exception as exc:  # a controlled stop, never a dead loop thread
                reason = f"error in tick: {type(exc).__name__}: {exc}"
            if reason is not None:
                q_cand = None
                self._begin_brake(LoopStatus.SAFETY_STOP, reason)
        if self._braking:
            q_cand = self._brake_candidate()
        self._command(self._q_cmd if q_cand is None else q_cand)
        try:
            self._measure(self._q)
        except Exception as exc:  # an obstacle no clearance can be measured against: stop, never die
            self._ee_clear = self._arm_clear = math.nan
            if self._status in _ACTIVE:
                self._begin_brake(LoopStatus.SAFETY_STOP, f"error measuring clearance: {type(exc).__name__}: {exc}")

    def _load_true(self) -> None:
        version, true = self.tracker.true_state()
        self._true_version, self._true = version, MappingProxyType(true)
        self._true_list = list(true.values())
        self._balls = ball_params(self._true_list)

    def _track(self) -> tuple[str | None, NDArray[np.float64] | None]:
        """Coupling -> DMP -> IK; returns (fault reason, joint candidate)."""
        # time scale (pause / resume ramp, smoothstep)
        ramp = self.config.pause_ramp_s
        if self._u != self._u_target:
            step = self.dt / ramp if ramp > 0 else 1.0
            self._u = min(self._u + step, 1.0) if self._u_target > self._u else max(self._u - step, 0.0)
            u = self._u
            self._scale = u * u * (3.0 - 2.0 * u)
        scale = self._scale / (1.0 + self.config.phase_stop_gain * self._cmd_err)
        if scale > 0.0:
            self.controller.dt = self.dt * scale
            out = self.controller.advance()  # C_t from the current state, then the DMP step
            self.controller.dt = self.dt
            if out is None:
                return "non-finite coupling output", None
            self._ct = out[3].tolist()
            ref, vel, dmp_time = out[0].tolist(), out[1].tolist(), self.controller.time
            if not all(map(math.isfinite, ref)):
                return "non-finite DMP reference", None
            self._ref = ref
            self._ref_vel = [scale * vel[0], scale * vel[1], scale * vel[2]]
            if self._status is LoopStatus.RUNNING and dmp_time >= self._duration - 1e-9 and \
                    math.sqrt(sum(v * v for v in self._ref_vel)) < self.config.settle_speed:
                self._status = LoopStatus.FINISHED
        else:
            ct = self._coupling()
            if ct is None:
                return "non-finite coupling output", None
            self._ct = ct
            self._ref_vel = [0.0, 0.0, 0.0]
        q_new = self._ik.step(self._q_cmd, np.array(self._ref), self.dt)
        if not np.isfinite(q_new).all():
            return "non-finite IK result", None
        return None, q_new

    def _coupling(self) -> list[float] | None:
        """C_t (3 floats, local frame), or None if the model's raw output is not finite."""
        try:
            return self.controller.coupling(check_finite=True).tolist()
        except NonFiniteCoupling:
            return None

    def _load_estimate(self, est: ObstacleEstimate) -> None:
        """Hand the new estimate to the DMP controller (which maps it to the movement's local frame)."""
        self.controller.set_obstacles([o.points() for o in est.obstacles])
        self._est_seq = est.seq

    def _begin_brake(self, status: LoopStatus, reason: str) -> None:
        self._status, self._reason = status, reason
        qd0 = self._qd_cmd.copy()
        self._brake_qd0 = qd0
        self._brake_T = float(np.max(np.abs(qd0) / self.a_max))
        self._brake_k = 0
        self._braking = True

    def _brake_candidate(self) -> NDArray[np.float64]:
        self._brake_k += 1
        frac = 0.0 if self._brake_T <= 0 else max(0.0, 1.0 - self._brake_k * self.dt / self._brake_T)
        if frac == 0.0:
            self._braking = False
        return self._q_cmd + self._brake_qd0 * (frac * self.dt)

    def _command(self, q_cand: NDArray[np.float64]) -> None:
        """The last line: clamp the command (acceleration, velocity, position) and move the joints."""
        # new arrays every tick: published snapshots hold the old ones
        q_new, qd_new = np.empty_like(q_cand), np.empty_like(q_cand)
        clamp_command(self._q_cmd, self._qd_cmd, q_cand, self.config.clamp_acceleration, self._adt2, self._vstep,
                      self._q_lo, self._q_hi, self.dt, q_new, qd_new)
        self._qd_cmd = qd_new
        self._q_cmd = q_new
        if self._servo_alpha is None:
            self._q, self._qd = q_new, self._qd_cmd
        else:
            q = self._q + self._servo_alpha * (q_new - self._q)
            self._qd = (q - self._q) / self.dt
            self._q = q

    def _measure(self, q: NDArray[np.float64]) -> None:
        """Tracking error and clearances against the true obstacles (m)."""
        model = self._pin_model
        obstacles = self._true_list
        arm_due = obstacles and (self._tick_count % self.config.arm_clearance_every == 0)
        fast_arm = arm_due and self._fast and self._balls is not None
        if fast_arm:  # ee position, ee and whole-arm clearance to the balls, in one pass
            ee, ee_clear, arm_clear, k = self._kin.sphere_clearances(q, *self._balls)  # type: ignore[misc]
        else:
            ee = self._kin.ee_position(q)
        self._ee = ee
        r = self._ref
        e0, e1, e2 = ee[0] - r[0], ee[1] - r[1], ee[2] - r[2]
        self._track_err = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if self._servo_alpha is None:
            self._cmd_err = self._track_err
        else:
            pin.framesForwardKinematics(model, self._cmd_data, self._q_cmd)
            c = self._cmd_data.oMf[self._ee_id].translation.tolist()
            self._cmd_err = math.dist(c, r)
        balls = self._balls
        if not obstacles:
            self._ee_clear, self._arm_clear, self._arm_link = math.inf, math.inf, ""
            return
        if fast_arm:
            self._ee_clear, self._arm_clear, self._arm_link = ee_clear, arm_clear, self._kin.names[k]
            return
        if balls is not None:
            centres, radii = balls
            self._ee_clear = float(np.min(np.linalg.norm(centres - np.asarray(ee), axis=1) - radii))
        else:
            p = np.array(ee)
            self._ee_clear = min(float(o.signed_distance(p)) for o in obstacles)
        if arm_due:
            self._arm_clear, self._arm_link = min_clearance(self._robot, q, obstacles,
                                                            self.config.clearance_spacing_m)

    @property
    def published_age_s(self) -> float:
        """Seconds (monotonic clock) since a tick last published its state; inf before the first. A
        thread that is alive but publishes nothing is stuck (health reads this)."""
        return time.monotonic() - self._published_at

    def _publish(self, now: float, missed: bool, duration: float, realtime: bool = False,
                 wake: float = 0.0) -> None:
        self._published_at = time.monotonic()
        st = self._status
        tracking = st in _ACTIVE
        with self._lock:
            if tracking and self._track_err > self._mv_max_err:
                self._mv_max_err = self._track_err
            ee_c, arm_c = self._ee_clear, self._arm_clear
            if ee_c < self._mv_min_ee:
                self._mv_min_ee = ee_c
            if arm_c < self._mv_min_arm:
                self._mv_min_arm, self._mv_min_link = arm_c, self._arm_link
            if (ee_c <= 0.0) != self._in_ee_contact:
                self._in_ee_contact = ee_c <= 0.0
                self._ee_hits += self._in_ee_contact
            if (arm_c <= 0.0) != self._in_arm_contact:
                self._in_arm_contact = arm_c <= 0.0
                self._arm_hits += self._in_arm_contact
            n = self._tick_count
            i = n % self.config.history
            self._rec[i] = [now, duration, missed, self._track_err, ee_c, arm_c, _STATUS_CODE[st], *self._ct,
                            *self._ref, *self._ee, *self._q.tolist(), *self._qd.tolist()]
            if n % self.config.trail_every == 0:
                self._trail[self._trail_n % self.config.trail_length] = self._ee
                self._trail_n += 1
            self._tick_count = n + 1
            if realtime:
                self._rt_ticks += 1
                self._misses += missed
                if wake > self._max_wake:
                    self._max_wake = wake
            self._pub = (self._tick_count, now, st, self._reason, self._q, self._qd, self._q_cmd, self._ee,
                         self._ref, self._ref_vel, self._start, self._goal, self._ct, self._scale,
                         self.controller.time, self._duration, self._true,
                         self._est, self._ee_clear, self._arm_clear, self._arm_link, self._track_err,
                         (self._mv_max_err, self._mv_min_ee, self._mv_min_arm, self._mv_min_link,
                          self._ee_hits, self._arm_hits, now - self._mv_t0))

    @staticmethod
    def _snapshot_fields(pub: tuple[Any, ...]) -> dict[str, Any]:
        """The snapshot fields from the raw values a tick published (no array is mutated after)."""
        (tick, now, st, reason, q, qd, q_cmd, ee, ref, ref_vel, start, goal, ct, scale, dmp_time, duration,
         true, est, ee_c, arm_c, arm_link, err, mv) = pub
        mv_stats = MovementStats(mv[0], mv[1], mv[2], mv[3], mv[4], mv[5], math.dist(ee, list(goal)), mv[6])
        return {
            "tick": tick, "time": now, "status": st, "reason": reason,
            "q": _ro(q), "qd": _ro(qd), "q_command": _ro(q_cmd), "ee_position": _ro(ee),
            "reference": _ro(ref), "reference_velocity": _ro(ref_vel), "start": _ro(start),
            "goal": _ro(goal), "coupling": _ro(ct), "time_scale": scale, "dmp_time": dmp_time,
            "duration": duration, "obstacles_true": true,
            "obstacles_estimated": MappingProxyType(est.as_dict() if est is not None else {}),
            "estimate_age": est.age if est is not None else math.inf,
            "estimate_seq": est.seq if est is not None else 0,
            "ee_clearance": ee_c, "arm_clearance": arm_c, "arm_clearance_link": arm_link,
            "tracking_error": err, "movement": mv_stats,
        }
