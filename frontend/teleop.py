"""Teleoperation: the arm follows a dragged end-effector target through differential IK.

``TeleopSession`` owns a copy of the loop's robot and steps ``reactive_dmp.robot.DLSIK`` towards the
target at a fixed rate (each step bounded by the joint velocity limits, so the arm moves like the
real one would). While recording, the flange positions are kept; ``demonstration`` turns them into a
``reactive_dmp.demos.types.Demonstration`` (source ``"teleop"``) with the obstacles present.

The session is driven by the scene's own thread; it does not move the control loop's arm (the loop is
paused during teleop and reset after). See the final report for a server-side teleop hook.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from reactive_dmp.robot import DLSIK

if TYPE_CHECKING:
    from reactive_dmp.demos.types import Demonstration
    from reactive_dmp.obstacles import Obstacle
    from reactive_dmp.robot import RobotModel

RECORD_RATE_HZ = 100.0
"""Rate (Hz) of the IK steps and of the recorded samples."""


class TeleopSession:
    """Differential-IK teleoperation of one arm (thread-safe: methods may be called from any thread).

    Args:
        robot: the arm; a private copy is used.
        q0: (nq,) initial configuration, rad.
        rate_hz: IK step rate and recording rate.
    """

    def __init__(self, robot: RobotModel, q0: ArrayLike, *, rate_hz: float = RECORD_RATE_HZ) -> None:
        self.robot = robot.copy()
        self._ik = DLSIK(self.robot)
        self.dt = 1.0 / float(rate_hz)
        self._lock = threading.Lock()
        self._q = self.robot.clip(np.asarray(q0, dtype=float))
        self._target = self.robot.ee_position(self._q)
        self._recording = False
        self._t: list[float] = []
        self._p: list[NDArray[np.float64]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rdmp-teleop", daemon=True)
        self._thread.start()

    # --- control -----------------------------------------------------------------------------------

    @property
    def q(self) -> NDArray[np.float64]:
        with self._lock:
            return self._q.copy()

    @property
    def ee_position(self) -> NDArray[np.float64]:
        """(3,) the flange position now, world frame, m."""
        return self.robot.ee_position(self.q)

    @property
    def target(self) -> NDArray[np.float64]:
        with self._lock:
            return self._target.copy()

    def set_target(self, position: ArrayLike) -> None:
        """The desired flange position (3,), world frame, m."""
        p = np.asarray(position, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"teleop target must be 3 finite numbers (world, m), got {position!r}")
        with self._lock:
            self._target = p

    @property
    def recording(self) -> bool:
        return self._recording

    @property
    def n_samples(self) -> int:
        with self._lock:
            return len(self._t)

    def start_recording(self) -> None:
        with self._lock:
            self._t, self._p = [], []
            self._recording = True

    def stop_recording(self) -> None:
        self._recording = False

    def clear_recording(self) -> None:
        """Drop what was recorded (after it was stored)."""
        with self._lock:
            self._recording = False
            self._t, self._p = [], []

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    # --- result ------------------------------------------------------------------------------------

    def demonstration(self, obstacles: list[Obstacle], *, name: str, setting: str = "teleop") -> Demonstration:
        """The recorded motion as a Demonstration (world frame, m, s; source ``"teleop"``).

        Raises:
            ValueError: fewer than 2 samples recorded, or a motion too short to keep after trimming.
        """
        from reactive_dmp.demos.preprocess import preprocess
        from reactive_dmp.demos.types import Demonstration

        with self._lock:
            t, p = np.array(self._t), np.array(self._p)
        if t.shape[0] < 2:
            raise ValueError("nothing recorded: start recording and move the target first")
        raw = Demonstration(t=t - t[0], positions=p, obstacles=list(obstacles), setting=setting, source="teleop",
                            name=name, meta={"recorded_by": "frontend.teleop", "rate_hz": 1.0 / self.dt})
        # A recording is a raw capture like a human's: trim the still ends, resample to the control rate
        # and low-pass it (the reference preprocessing), so target jumps do not become absurd accelerations.
        return preprocess(raw)

    # --- thread ------------------------------------------------------------------------------------

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                q, target = self._q, self._target
            q_new = self._ik.step(q, target, self.dt)
            ee = self.robot.ee_position(q_new)
            with self._lock:
                self._q = q_new
                if self._recording:  # nominal time stamps: each IK step is one dt of motion
                    self._t.append(len(self._t) * self.dt)
                    self._p.append(ee)
            next_t += self.dt
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()
