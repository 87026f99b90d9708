"""Coupled DMP unrolls: batched over many scenes, and one step at a time for a control loop.

Inputs and outputs are in the world frame (m, s); the features, the coupling model and the
post-processing run in each movement's local frame (REFERENCE §8).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .coupling import CouplingModel, NoCoupling
from .dmp import DMPState, DMPStateOne, Primitive, dmp_step, dmp_step_one, forcing_sequence, n_steps, tau_reciprocal
from .features import ObstacleBatch
from .frames import FrameRule, LocalFrame, as_point, batch_local_frames
from .postprocess import PostProcessing


@dataclass
class Rollout:
    """A batch of S unrolls of up to N steps.

    Attributes:
        t: (N,) time of each sample, s (sample 0 is the start).
        positions, velocities, accelerations: (S, N, 3), world frame. Samples past a scene's own
            ``n_steps`` repeat its last state.
        coupling: (S, N, 3) the post-processed coupling term used at each step, local frame.
        n_steps: (S,) number of valid samples per scene.
        rotations: (S, 3, 3) to the world frame from each local frame; origins: (S, 3), m.
        positions_local: (S, N, 3), local frame.
    """

    t: NDArray[np.float64]
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    accelerations: NDArray[np.float64]
    coupling: NDArray[np.float64]
    n_steps: NDArray[np.int64]
    rotations: NDArray[np.float64]
    origins: NDArray[np.float64]
    positions_local: NDArray[np.float64]

    def final_positions(self) -> NDArray[np.float64]:
        """(S, 3) the last valid position of each scene, world frame."""
        return self.positions[np.arange(self.positions.shape[0]), self.n_steps - 1]


def _batch_points(value: ArrayLike, name: str, s: int | None = None) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (S, 3) or (3,), got {arr.shape}")
    if s is not None and arr.shape[0] not in (1, s):
        raise ValueError(f"{name} has {arr.shape[0]} rows, expected {s}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or Inf")
    return arr if s is None else np.broadcast_to(arr, (s, 3)).copy()


def _obstacle_batches(obstacle_points: Sequence[ArrayLike], s: int) -> list[NDArray[np.float64]]:
    out = []
    for k, pts in enumerate(obstacle_points):
        arr = np.asarray(pts, dtype=float)
        if arr.ndim == 2:
            arr = np.broadcast_to(arr, (s, *arr.shape))
        if arr.ndim != 3 or arr.shape[0] != s or arr.shape[2] != 3:
            raise ValueError(f"obstacle {k}: points must have shape ({s}, P, 3) or (P, 3), got {arr.shape}")
        if arr.shape[1] == 0:
            raise ValueError(f"obstacle {k} has no points")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"obstacle {k}: points contain NaN or Inf")
        out.append(arr)
    return out


def coupled_term(model: CouplingModel, post: PostProcessing, p: NDArray, v: NDArray,
                 obstacles_local: Sequence[NDArray], goal_local: NDArray, duration: ArrayLike) -> NDArray:
    """C_t (B, 3), local frame: each obstacle's post-processed term, summed over obstacles."""
    total = np.zeros_like(p)
    if isinstance(model, NoCoupling):
        return total
    prepared = getattr(model, "accepts_prepared_obstacles", False)
    for pts in obstacles_local:
        arg = pts.points if isinstance(pts, ObstacleBatch) and not prepared else pts
        ct = np.array(model.coupling_term(p, v, arg, duration), dtype=float)
        total += post.apply(ct, p, pts, goal_local)
    return total


def rollout(
    primitive: Primitive,
    starts: ArrayLike | None = None,
    goals: ArrayLike | None = None,
    *,
    durations: ArrayLike | None = None,
    obstacle_points: Sequence[ArrayLike] = (),
    model: CouplingModel | None = None,
    post: PostProcessing | None = None,
    dt: float | None = None,
    frame_rule: FrameRule | None = None,
) -> Rollout:
    """Unroll the primitive for S scenes at once.

    Args:
        primitive: the baseline primitive.
        starts, goals: (S, 3) or (3,) world frame, m; default the primitive's own.
        durations: (S,) or scalar T, s; default the primitive's.
        obstacle_points: one array per obstacle, each (S, P, 3) or (P, 3), world frame, m. Each
            obstacle's coupling term is computed and post-processed separately and the terms summed.
        model: coupling model; default none.
        post: post-processing steps; default all on.
        dt: integration step, s; default the primitive's.
        frame_rule: override the primitive's local-frame rule ("identity" = no local frame).

    Returns:
        The batch of unrolls (world frame), with ``N = max_s round(T_s/dt) + 1`` samples.
    """
    cfg = primitive.config
    dt = cfg.dt if dt is None else float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt}")
    s_count = max(np.atleast_2d(np.asarray(x)).shape[0] for x in (
        primitive.start if starts is None else starts, primitive.goal if goals is None else goals))
    starts_a = _batch_points(primitive.start if starts is None else starts, "starts", s_count)
    goals_a = _batch_points(primitive.goal if goals is None else goals, "goals", s_count)
    dur = np.broadcast_to(np.asarray(primitive.duration if durations is None else durations, float), (s_count,))
    tau_reciprocal(dur)
    rule = frame_rule or primitive.frame_rule
    rot, org = batch_local_frames(starts_a, goals_a, rule)
    obstacles = _obstacle_batches(obstacle_points, s_count)
    obstacles_local = [ObstacleBatch(np.einsum("spk,skj->spj", o - org[:, None, :], rot)) for o in obstacles]
    start_l = np.einsum("sk,skj->sj", starts_a - org, rot)
    goal_l = np.einsum("sk,skj->sj", goals_a - org, rot)
    amplitude = 1.0
    if cfg.scale_amplitude:
        amplitude = np.linalg.norm(goals_a - starts_a, axis=1) / primitive.amplitude
    steps = np.array([n_steps(T, dt) for T in dur], dtype=np.int64)
    n_max = int(steps.max())
    state = DMPState.initial(start_l, goal_l, dur, amplitude)
    model = model or NoCoupling()
    post = post or PostProcessing()
    pos = np.empty((s_count, n_max, 3))
    vel = np.empty_like(pos)
    acc = np.empty_like(pos)
    cts = np.empty_like(pos)
    uniform = bool(np.all(steps == n_max))
    # The phase is independent of the state: compute f for every step of each distinct duration up front.
    unique_dur, which = np.unique(dur, return_inverse=True)
    forcing = np.stack([forcing_sequence(cfg, primitive.weights, T, dt, n_max) for T in unique_dur])
    for i in range(n_max):
        ct = coupled_term(model, post, state.y, state.yd, obstacles_local, state.goal, dur)
        dmp_step(cfg, primitive.weights, state, ct, dt, None if uniform else i < steps, forcing[which, i])
        pos[:, i], vel[:, i], acc[:, i], cts[:, i] = state.y, state.yd, state.ydd, ct
    return Rollout(
        t=np.arange(n_max) * dt,
        positions=np.einsum("snk,sjk->snj", pos, rot) + org[:, None, :],
        velocities=np.einsum("snk,sjk->snj", vel, rot),
        accelerations=np.einsum("snk,sjk->snj", acc, rot),
        coupling=cts, n_steps=steps, rotations=rot, origins=org, positions_local=pos,
    )


@dataclass
class StepOutput:
    """One control step of a single arm: world-frame reference and the coupling used (local frame)."""

    position: NDArray[np.float64]
    velocity: NDArray[np.float64]
    acceleration: NDArray[np.float64]
    coupling: NDArray[np.float64]
    time: float
    finished: bool


class NonFiniteCoupling(ValueError):
    """The coupling model returned NaN or Inf (raised by ``DMPController.coupling(check_finite=True)``)."""


class DMPController:
    """Steps one coupled DMP at a time, for a control loop (not thread-safe: guard it from outside).

    The local frame is fixed when a movement starts (``reset``): a goal moved during the movement is
    expressed in that frame, so the remaining motion does not swing round with it. The state is kept
    as floats (:class:`reactive_dmp.dmp.DMPStateOne`); ``state`` gives a batch-of-one copy.
    """

    def __init__(self, primitive: Primitive, *, model: CouplingModel | None = None,
                 post: PostProcessing | None = None, dt: float | None = None) -> None:
        self.primitive = primitive
        self.model: CouplingModel = model or NoCoupling()
        self.post = post or PostProcessing()
        self.dt = primitive.config.dt if dt is None else float(dt)
        self._obstacles_world: list[NDArray[np.float64]] = []
        self.reset()

    def reset(self, start: ArrayLike | None = None, goal: ArrayLike | None = None,
              duration: float | None = None) -> None:
        """Start a new movement (world frame, m; duration s)."""
        start = as_point(self.primitive.start if start is None else start, "start")
        goal = as_point(self.primitive.goal if goal is None else goal, "goal")
        self.duration = float(self.primitive.duration if duration is None else duration)
        tau_reciprocal(self.duration)
        self.frame = LocalFrame.from_start_goal(start, goal, self.primitive.frame_rule)
        amplitude = 1.0
        if self.primitive.config.scale_amplitude:
            amplitude = float(np.linalg.norm(goal - start)) / self.primitive.amplitude
        self._s = DMPStateOne(self.frame.points_to_local(start).tolist(), self.frame.points_to_local(goal).tolist(),
                              self.duration, amplitude)
        self.time = 0.0
        self.step_index = 0
        self.start_world, self.goal_world = start, goal
        self._update_local_obstacles()

    @property
    def state(self) -> DMPState:
        """A batch-of-one copy of the current state, local frame."""
        return self._s.as_batch()

    def local_state(self) -> tuple[list[float], list[float], list[float]]:
        """(position, velocity, goal G) of the current state, local frame."""
        return list(self._s.y), list(self._s.yd), list(self._s.goal)

    def set_goal(self, goal: ArrayLike) -> None:
        """Move the goal G (world frame) during the movement; g follows through its filter."""
        self.goal_world = as_point(goal, "goal")
        self._s.goal = self.frame.points_to_local(self.goal_world).tolist()

    def set_duration(self, duration: float) -> None:
        """Change the movement's duration T (s) from now on (temporal scaling)."""
        tau_r = float(tau_reciprocal(duration))
        self.duration = float(duration)
        self._s.tau_r = tau_r

    def set_obstacles(self, obstacle_points: Sequence[ArrayLike]) -> None:
        """Replace the obstacle estimate: one (P, 3) world-frame point array per obstacle."""
        checked = _obstacle_batches(obstacle_points, 1)
        self._obstacles_world = [o[0].copy() for o in checked]
        self._update_local_obstacles()

    def _update_local_obstacles(self) -> None:
        # (points, centroid, x_min, x_max) per obstacle, local frame: what every step needs.
        self._obstacles_local = []
        for o in self._obstacles_world:
            pts = self.frame.points_to_local(o)
            self._obstacles_local.append((pts, pts.mean(axis=0).tolist(), float(pts[:, 0].min()),
                                          float(pts[:, 0].max())))

    @property
    def finished(self) -> bool:
        return self.step_index >= n_steps(self.duration, self.dt)

    def coupling(self, *, check_finite: bool = False) -> NDArray[np.float64]:
        """The post-processed C_t (3,) for the current state, local frame.

        With ``check_finite`` a NaN or Inf from the model raises :class:`NonFiniteCoupling` before
        post-processing could hide it (the control loop stops the arm on it).
        """
        if isinstance(self.model, NoCoupling) or not self._obstacles_local:
            return np.zeros(3)
        s, post = self._s, self.post
        y, yd, goal = s.y, s.yd, s.goal
        one = getattr(self.model, "coupling_term_one", None)
        t0 = t1 = t2 = 0.0
        for pts, centroid, x_min, x_max in self._obstacles_local:
            if post.drop_beyond_goal and goal[0] < x_min:
                continue  # post-processing would zero it: skip the model
            if one is not None:
                ct = one(y, yd, pts, centroid, self.duration).tolist()
            else:
                ct = np.asarray(self.model.coupling_term(np.array([y]), np.array([yd]), pts[None],
                                                         self.duration), dtype=float).reshape(-1, 3)[0].tolist()
            if check_finite and not all(math.isfinite(c) for c in ct):
                raise NonFiniteCoupling(f"coupling model {self.model.name!r} returned {ct}")
            c0, c1, c2 = post.apply_one(ct, y, x_min, x_max, goal)
            t0, t1, t2 = t0 + c0, t1 + c1, t2 + c2
        return np.array([t0, t1, t2])

    def step(self, coupling: ArrayLike | None = None) -> StepOutput:
        """Advance one step. ``coupling`` (3,), local frame, overrides the model's term if given."""
        ct = self.coupling() if coupling is None else np.asarray(coupling, dtype=float).reshape(3)
        s = self._s
        dmp_step_one(self.primitive.config, self.primitive.weights, s, ct.tolist(), self.dt)
        self.step_index += 1
        self.time += self.dt
        world = self.frame.rotation @ np.array((s.y, s.yd, s.ydd)).T  # columns: position, velocity, accel.
        return StepOutput(position=world[:, 0] + self.frame.origin, velocity=world[:, 1],
                          acceleration=world[:, 2], coupling=ct, time=self.time, finished=self.finished)
