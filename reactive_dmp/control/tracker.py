"""A simulated motion-capture (Vicon) obstacle tracker: sample-and-hold at a fixed rate.

The tracker holds the *true* obstacles (keyed by an id string; added, moved and removed at any time
from any thread) and produces *estimates* the way a motion-capture system would: at sample instants
``k / rate_hz`` (s, on the caller's clock, k = 0, 1, ...) it captures the true poses, adds optional
Gaussian position noise (a rigid offset per obstacle, m, seeded) and releases the frame ``latency_s``
later. ``sample(now)`` returns the latest released frame (held until the next one arrives) and its
age ``now - capture time`` (s), which includes the latency.

The tracker is driven lazily by the times passed to ``sample``/``estimate`` (simulated or monotonic
seconds, whichever the control loop uses), so it is deterministic in simulated time. Captures take the
true state at the moment of the call, so a caller that polls faster than the sample rate (the 300 Hz
loop) sees each capture within one of its ticks of the sample instant.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..obstacles import Obstacle

__all__ = ["ObstacleEstimate", "ObstacleTracker"]


@dataclass(frozen=True)
class ObstacleEstimate:
    """One held tracker frame.

    Attributes:
        ids: obstacle ids, in the order of ``obstacles``.
        obstacles: estimated obstacles (noisy copies of the true ones at capture time), world frame.
        stamp: capture time, s (tracker clock); ``-inf`` before the first frame is released.
        age: ``now - stamp`` at the query, s. Before the first frame: time since the tracker was first
            polled (so a tracker that never delivers becomes stale after the limit, not at once).
        seq: frame number, increasing by one per released frame (0 = no frame yet).
    """

    ids: tuple[str, ...]
    obstacles: tuple[Obstacle, ...]
    stamp: float
    age: float
    seq: int

    def as_dict(self) -> dict[str, Obstacle]:
        """The estimated obstacles by id."""
        return dict(zip(self.ids, self.obstacles, strict=True))


@dataclass(frozen=True)
class _Frame:
    release: float
    stamp: float
    ids: tuple[str, ...]
    obstacles: tuple[Obstacle, ...]


class ObstacleTracker:
    """Simulated Vicon: true obstacles in, sample-and-hold estimates out (thread-safe).

    Args:
        rate_hz: sample rate, Hz (> 0); 25 Hz like the paper's Vicon setup.
        latency_s: delay from capture to release, s (>= 0).
        noise_std_m: standard deviation of the Gaussian position noise per axis, m (>= 0); each
            obstacle of a frame is shifted rigidly by one draw.
        seed: seed of the noise generator.
        obstacles: initial true obstacles by id (world frame).
    """

    def __init__(self, rate_hz: float = 25.0, *, latency_s: float = 0.0, noise_std_m: float = 0.0,
                 seed: int | None = 0, obstacles: Mapping[str, Obstacle] | None = None) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self._lock = threading.Lock()
        self.rate_hz = float(rate_hz)
        self._period = 1.0 / self.rate_hz
        self._latency = 0.0
        self._noise = 0.0
        self.set_latency(latency_s)
        self.set_noise(noise_std_m)
        self._rng = np.random.default_rng(seed)
        self._true: dict[str, Obstacle] = {}
        self._version = 0
        self._running = True
        self._next_k: int | None = None  # index of the next sample instant to capture
        self._t_first: float | None = None
        self._last_now = -math.inf
        self._queue: deque[_Frame] = deque()
        self._held: _Frame | None = None
        self._seq = 0
        for key, obs in (obstacles or {}).items():
            self.add(key, obs)

    # ---------------------------------------------------------------- configuration
    @property
    def latency_s(self) -> float:
        """Capture-to-release delay, s."""
        return self._latency

    @property
    def noise_std_m(self) -> float:
        """Position noise standard deviation per axis, m."""
        return self._noise

    def set_latency(self, latency_s: float) -> None:
        """Change the latency (s, >= 0); applies to frames captured from now on."""
        latency_s = float(latency_s)
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"latency_s must be a non-negative number, got {latency_s}")
        self._latency = latency_s

    def set_noise(self, noise_std_m: float) -> None:
        """Change the position noise (m, >= 0)."""
        noise_std_m = float(noise_std_m)
        if not (math.isfinite(noise_std_m) and noise_std_m >= 0):
            raise ValueError(f"noise_std_m must be a non-negative number, got {noise_std_m}")
        self._noise = noise_std_m

    @property
    def running(self) -> bool:
        """Whether the tracker captures new frames (False after ``stop``: a simulated outage)."""
        return self._running

    def stop(self) -> None:
        """Stop capturing (frames already in flight are still released); the estimate goes stale."""
        with self._lock:
            self._running = False

    def start(self) -> None:
        """Resume capturing at the next sample instant."""
        with self._lock:
            self._running = True
            self._next_k = None

    def restart_clock(self) -> None:
        """Forget the caller's clock: the next ``sample`` may start again at any time (a new control
        loop, whose clock starts at 0, taking over this tracker). Frames in flight and the held frame are
        dropped, so the first estimate on the new clock is captured on it; ``seq`` keeps counting."""
        with self._lock:
            self._t_first, self._next_k, self._last_now = None, None, -math.inf
            self._queue.clear()
            self._held = None

    # ---------------------------------------------------------------- true obstacles
    @property
    def version(self) -> int:
        """Counter incremented by every change of the true obstacles."""
        return self._version

    def add(self, key: str, obstacle: Obstacle) -> None:
        """Add (or replace) the true obstacle ``key`` (world frame)."""
        if not isinstance(key, str) or not key:
            raise ValueError(f"obstacle id must be a non-empty string, got {key!r}")
        if not isinstance(obstacle, Obstacle):
            raise ValueError(f"obstacle {key!r} must be an Obstacle, got {type(obstacle).__name__}")
        with self._lock:
            self._true[key] = obstacle
            self._version += 1

    def move(self, key: str, position: ArrayLike | None = None, wxyz: ArrayLike | None = None, *,
             check: Callable[[Obstacle], Obstacle] | None = None) -> Obstacle:
        """Move the true obstacle ``key`` to a new pose (world frame; ``None`` keeps that part).

        Args:
            check: called with the moved obstacle before it replaces the current one (under the same
                lock, so a concurrent move cannot slip between); whatever it raises leaves the obstacle
                where it was.

        Returns:
            The moved obstacle. Raises KeyError for an unknown id.
        """
        with self._lock:
            if key not in self._true:
                raise KeyError(f"no obstacle with id {key!r}")
            moved = self._true[key].moved(position, wxyz)
            if check is not None:
                moved = check(moved)
            self._true[key] = moved
            self._version += 1
            return moved

    def remove(self, key: str) -> None:
        """Remove the true obstacle ``key`` (no error if absent)."""
        with self._lock:
            if self._true.pop(key, None) is not None:
                self._version += 1

    def clear(self) -> None:
        """Remove every true obstacle."""
        with self._lock:
            self._true.clear()
            self._version += 1

    def true_obstacles(self) -> dict[str, Obstacle]:
        """A copy of the true obstacles by id (the obstacles themselves are immutable)."""
        with self._lock:
            return dict(self._true)

    def true_state(self) -> tuple[int, dict[str, Obstacle]]:
        """``(version, true obstacles)`` read together."""
        with self._lock:
            return self._version, dict(self._true)

    # ---------------------------------------------------------------- estimates
    def _capture(self, instant: float) -> _Frame:
        ids = tuple(self._true)
        obs = tuple(self._true.values())
        if self._noise > 0 and obs:
            noise = self._rng.normal(0.0, self._noise, size=(len(obs), 3))
            obs = tuple(o.moved(o.center + n) for o, n in zip(obs, noise, strict=True))
        return _Frame(instant + self._latency, instant, ids, obs)

    def sample(self, now: float) -> ObstacleEstimate:
        """The latest released frame at time ``now`` (s, the caller's clock; non-decreasing).

        Raises:
            ValueError: ``now`` is earlier than the previous call's (a new clock needs
                :meth:`restart_clock` first; the frames would otherwise be held with a negative age).
        """
        with self._lock:
            if now < self._last_now - 1e-9:
                raise ValueError(f"tracker clock went backwards ({now:.6f} s after {self._last_now:.6f} s): "
                                 "call restart_clock() when a new clock takes over")
            self._last_now = max(self._last_now, now)
            if self._t_first is None:
                self._t_first = now
            if self._running:
                k_now = math.floor(now * self.rate_hz + 1e-9)
                if self._next_k is None:
                    self._next_k = k_now
                if k_now >= self._next_k:
                    # Older instants would be superseded before ``now`` anyway: capture at most the
                    # ones whose frames could still be the newest released one.
                    k_min = math.floor((now - self._latency) * self.rate_hz + 1e-9) - 1
                    for k in range(max(self._next_k, k_min), k_now + 1):
                        self._queue.append(self._capture(k * self._period))
                    self._next_k = k_now + 1
            queue = self._queue
            while queue and queue[0].release <= now + 1e-12:
                self._held = queue.popleft()
                self._seq += 1
            held = self._held
            if held is None:
                return ObstacleEstimate((), (), -math.inf, now - self._t_first, 0)
            return ObstacleEstimate(held.ids, held.obstacles, held.stamp, now - held.stamp, self._seq)

    def estimate(self, now: float) -> tuple[list[Obstacle], float]:
        """``(obstacles, age)``: the held estimate (world frame) and its age (s) at ``now``."""
        est = self.sample(now)
        return list(est.obstacles), est.age
