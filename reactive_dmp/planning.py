"""Coupled DMP unrolls: batched over many scenes, and one step at a time for a control loop.

Inputs and outputs are in the world frame (m, s); the features, the coupling model and the
post-processing run in each movement's local frame (REFERENCE §8).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _fused
from .coupling import CouplingModel, NoCoupling, scaled_coupling
from .dmp import DMPState, Primitive, check_dt, check_durations, dmp_step, forcing_sequence, n_steps
from .features import REFERENCE_DURATION, ObstacleBatch
from .frames import FrameRule, LocalFrame, as_point, batch_local_frames
from .metrics import virtual_sphere
from .obstacles import Obstacle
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


def _obstacle_batches(obstacle_points: Sequence[ArrayLike | Obstacle], s: int) -> list[NDArray[np.float64]]:
    """Each obstacle's points as an (S, P, 3) array; ``obstacle_points`` is a list (or tuple) with one
    entry per obstacle: a (P, 3) or (S, P, 3) array, or an :class:`~reactive_dmp.obstacles.Obstacle`."""
    if isinstance(obstacle_points, np.ndarray | Obstacle):
        what = (f"an array of shape {obstacle_points.shape}" if isinstance(obstacle_points, np.ndarray)
                else f"a bare {type(obstacle_points).__name__}")
        raise ValueError(f"obstacle_points must be a list with one entry per obstacle (an array (P, 3) or "
                         f"(S, P, 3), or an Obstacle), got {what}; e.g. [points] for one obstacle, [a, b] for two, "
                         "[np.stack(per_scene)] for one obstacle that differs between the scenes")
    out = []
    for k, pts in enumerate(obstacle_points):
        if isinstance(pts, Obstacle):
            pts = pts.points()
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
    """C_t (B, 3), local frame: each obstacle's post-processed term, combined by ``post.combine``."""
    if isinstance(model, NoCoupling) or not len(obstacles_local):
        return np.zeros_like(p)
    prepared = getattr(model, "accepts_prepared_obstacles", False)
    box = getattr(model, "far_gate_box", None)
    terms = []
    for pts in obstacles_local:
        arg = pts.points if isinstance(pts, ObstacleBatch) and not prepared else pts
        ct = np.array(model.coupling_term(p, v, arg, duration), dtype=float)
        terms.append(post.apply(ct, p, pts, goal_local, box))
    return post.combine(terms)


Backend = Literal["auto", "numpy", "compiled"]


#: samples (scenes x steps) one rollout may hold: its position, velocity, acceleration and coupling
#: arrays then take up to about 1 GB (an hour at 300 Hz for one scene)
MAX_ROLLOUT_SAMPLES = 10_000_000

#: a plan has reached its goal where it ends within this share of the start-goal distance of it, or
#: within GOAL_MISS_FLOOR_M (a lift-and-place whose goal is millimetres from its start); the authors'
#: primitive ends 0.2 % away, the shipped model's worst unseen plan 6 %, the paper's 18 %
GOAL_MISS_SHARE = 0.3
GOAL_MISS_FLOOR_M = 0.02
#: steps a primitive's check may unroll (five and a half minutes at 300 Hz)
MAX_CHECK_STEPS = 100_000


def goal_miss_allowed(reach: float) -> float:
    """How far (m) from its goal a plan over a start-goal distance ``reach`` (m) may end."""
    return max(GOAL_MISS_SHARE * float(reach), GOAL_MISS_FLOOR_M)


def goal_miss_reason(what: str, miss: float, reach: float) -> str | None:
    """Why ``what`` (a plan, an unroll), ending ``miss`` m from its goal over a ``reach`` m start-goal
    distance, has not reached it (:func:`goal_miss_allowed`), or None where it has."""
    if miss <= goal_miss_allowed(reach):
        return None
    return (f"{what} ends {miss:.3g} m from the goal, more than {GOAL_MISS_SHARE:.0%} of the {reach:.3g} m "
            f"reach (and than {GOAL_MISS_FLOOR_M * 100:g} cm)")


def check_primitive(primitive: Primitive) -> None:
    """Refuse a primitive whose own uncoupled unroll (start to goal, its duration) is not finite or
    ends farther from the goal than :func:`goal_miss_allowed`: finite but huge weights overflow, and
    every plan with it would be NaN or land elsewhere. ValueError if so, or if its duration takes
    more than :data:`MAX_CHECK_STEPS` steps to check."""
    steps = n_steps(primitive.duration, primitive.config.dt)
    if steps > MAX_CHECK_STEPS:
        longest = (MAX_CHECK_STEPS - 1) * primitive.config.dt
        raise ValueError(f"its duration of {primitive.duration:g} s is longer than the {longest:.4g} s a primitive may "
                         f"last at its dt of {primitive.config.dt:.4g} s ({MAX_CHECK_STEPS} steps)")
    with np.errstate(all="ignore"):
        path = rollout(primitive, backend="numpy").positions[0]
        miss = float(np.linalg.norm(path[-1] - primitive.goal))
    if not (np.all(np.isfinite(path)) and np.isfinite(miss)):
        raise ValueError("its uncoupled unroll from start to goal is not finite (weights too large?)")
    reason = goal_miss_reason("its uncoupled unroll from start to goal", miss, primitive.amplitude)
    if reason is not None:
        raise ValueError(reason)


def rollout(
    primitive: Primitive,
    starts: ArrayLike | None = None,
    goals: ArrayLike | None = None,
    *,
    durations: ArrayLike | None = None,
    obstacle_points: Sequence[ArrayLike | Obstacle] = (),
    model: CouplingModel | None = None,
    post: PostProcessing | None = None,
    dt: float | None = None,
    frame_rule: FrameRule | None = None,
    backend: Backend = "auto",
) -> Rollout:
    """Unroll the primitive for S scenes at once.

    Args:
        primitive: the baseline primitive.
        starts, goals: (S, 3) or (3,) world frame, m; default the primitive's own.
        durations: (S,) or scalar T, s; default the primitive's. At least
            :func:`reactive_dmp.dmp.min_duration` (0.042 s at the default dt): a shorter one raises
            ValueError, as explicit Euler would go unstable.
        obstacle_points: a list with one entry per obstacle: its points (S, P, 3) or (P, 3), world
            frame, m, or an :class:`~reactive_dmp.obstacles.Obstacle` (its ``points()``). A bare array
            is refused (it would be ambiguous). Each obstacle's coupling term is computed and
            post-processed separately, then combined by ``post.combine_obstacles``.
        model: coupling model; default none.
        post: post-processing steps; default all on.
        dt: integration step, s, in :data:`reactive_dmp.dmp.DT_RANGE`; default the primitive's.
        frame_rule: override the primitive's local-frame rule ("identity" = no local frame).
        backend: "numpy" (the reference implementation, any model), "compiled" (the fused numba
            kernel; the learned network or no coupling only) or "auto" (compiled where it applies).

    Returns:
        The batch of unrolls (world frame), with ``N = max_s round(T_s/dt) + 1`` samples.
    """
    cfg = primitive.config
    dt = cfg.dt if dt is None else check_dt(dt)
    s_count = max(np.atleast_2d(np.asarray(x)).shape[0] for x in (
        primitive.start if starts is None else starts, primitive.goal if goals is None else goals))
    starts_a = _batch_points(primitive.start if starts is None else starts, "starts", s_count)
    goals_a = _batch_points(primitive.goal if goals is None else goals, "goals", s_count)
    dur = np.broadcast_to(np.asarray(primitive.duration if durations is None else durations, float), (s_count,))
    tau_r = check_durations(cfg, dur, dt)  # positive, and long enough for the explicit Euler scheme at dt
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
    if n_max * s_count > MAX_ROLLOUT_SAMPLES:  # else a MemoryError, or minutes of swapping, for one call
        raise ValueError(f"{s_count} scene(s) of up to {float(dur.max()):g} s at dt = {dt:g} s take {n_max * s_count} "
                         f"samples; a rollout holds at most {MAX_ROLLOUT_SAMPLES} (split the batch, shorten T or "
                         "coarsen dt)")
    model = model or NoCoupling()
    post = post or PostProcessing()
    if _use_compiled(model, backend):
        net = None if isinstance(model, NoCoupling) or not obstacles_local else _packed(model)
        pts, meta, offsets = _fused.pack_obstacles([o.points for o in obstacles_local], s_count)
        unique_dur, which = np.unique(dur, return_inverse=True)
        forcing = np.stack([forcing_sequence(cfg, primitive.weights, T, dt, n_max) for T in unique_dur])
        pos, world, vel, acc, cts = _fused.unroll(
            _fused.initial_states(start_l, goal_l, tau_r, np.broadcast_to(amplitude, (s_count,))),
            steps, dur / REFERENCE_DURATION, forcing, which, pts, meta, offsets, net,
            _fused.params(cfg, post, net is not None, box=getattr(model, "far_gate_box", None), dt=dt), dt, rot, org)
    else:
        pos, vel, acc, cts = _unroll_numpy(primitive, dt, dur, steps, start_l, goal_l, amplitude, obstacles_local,
                                           model, post)
        world = np.einsum("snk,sjk->snj", pos, rot) + org[:, None, :]
        vel, acc = np.einsum("snk,sjk->snj", vel, rot), np.einsum("snk,sjk->snj", acc, rot)
    return Rollout(t=np.arange(n_max) * dt, positions=world, velocities=vel, accelerations=acc, coupling=cts,
                   n_steps=steps, rotations=rot, origins=org, positions_local=pos)


@dataclass(frozen=True)
class PlanCheck:
    """A plan-time clearance check (not the paper's; see :func:`checked_rollout`).

    Attributes:
        gains: the coupling gains tried, in this order; the first is the model as trained (1).
        margin: the normalised distance d_n (to each obstacle's virtual sphere, the paper's metric)
            a planned unroll must keep everywhere to pass.
    """

    gains: tuple[float, ...] = (1.0, 1.25, 1.5, 2.0, 3.0)
    margin: float = 0.3

    def __post_init__(self) -> None:
        gains = tuple(float(g) for g in self.gains)
        if not gains or not all(np.isfinite(g) and g > 0 for g in gains):
            raise ValueError(f"plan check gains must be positive numbers, got {self.gains!r}")
        if not np.isfinite(self.margin):
            raise ValueError(f"plan check margin must be finite, got {self.margin!r}")
        object.__setattr__(self, "gains", gains)
        object.__setattr__(self, "margin", float(self.margin))


@dataclass
class CheckedRollout:
    """The unrolls :func:`checked_rollout` chose: ``rollout`` (S scenes), the coupling ``gains`` (S,)
    they were unrolled with, their smallest d_n over the obstacles ``min_distance`` (S,), and
    ``passed`` (S,): whether that is above the check's margin."""

    rollout: Rollout
    gains: NDArray[np.float64]
    min_distance: NDArray[np.float64]
    passed: NDArray[np.bool_]


def checked_rollout(primitive: Primitive, starts: ArrayLike | None = None, goals: ArrayLike | None = None, *,
                    durations: ArrayLike | None = None, obstacle_points: Sequence[ArrayLike | Obstacle] = (),
                    model: CouplingModel | None = None, post: PostProcessing | None = None,
                    dt: float | None = None, frame_rule: FrameRule | None = None, backend: Backend = "auto",
                    check: PlanCheck | None = None) -> CheckedRollout:
    """:func:`rollout`, with each scene's plan checked for clearance before it is used.

    A learned coupling term can be too weak for an obstacle unlike its training ones. The planner
    knows the obstacle points it feeds the features, so it can predict each unroll and check it: a
    scene whose unroll comes within ``check.margin`` (d_n) of an obstacle's virtual sphere is unrolled
    again with the coupling term scaled by the next of ``check.gains``. Each scene keeps the first
    gain that passes, or, if none does, the one with the largest clearance. Scenes that pass with the
    first gain are unrolled once. The arguments are those of :func:`rollout`.
    """
    check = check or PlanCheck()
    model = model or NoCoupling()
    obstacle_points = list(obstacle_points)  # read twice below: an iterator would be empty the second time
    first = rollout(primitive, starts, goals, durations=durations, obstacle_points=obstacle_points,
                    model=scaled_coupling(model, check.gains[0]), post=post, dt=dt, frame_rule=frame_rule,
                    backend=backend)
    s_count = first.positions.shape[0]
    # each obstacle's virtual sphere per scene; a cloud of identical points has none (radius 0), and
    # is left out of the check (d_n = +inf), as the metrics leave it out
    obstacles = _obstacle_batches(obstacle_points, s_count)
    centers, radii = [], []
    for pts in obstacles:
        c, r = np.zeros((s_count, 3)), np.full(s_count, np.inf)
        for s in range(s_count):
            try:
                c[s], r[s] = virtual_sphere(pts[s])
            except ValueError:
                pass
        centers.append(c)
        radii.append(r)

    def clearance(ro: Rollout, scenes: NDArray[np.int64] | None = None) -> NDArray[np.float64]:
        """Smallest d_n of each of ``ro``'s unrolls (of the scenes ``scenes``, default all)."""
        valid = np.arange(ro.positions.shape[1])[None, :] < ro.n_steps[:, None]
        out = np.full(ro.positions.shape[0], np.inf)
        for c, r in zip(centers, radii, strict=True):
            if scenes is not None:
                c, r = c[scenes], r[scenes]
            measurable = np.isfinite(r)
            r = np.where(measurable, r, 1.0)[:, None]
            d = (np.linalg.norm(ro.positions - c[:, None, :], axis=-1) - r) / r
            d = np.where(valid & measurable[:, None], d, np.inf)
            out = np.minimum(out, d.min(axis=1))
        return out

    best = clearance(first)
    gains = np.full(s_count, check.gains[0])
    chosen: Rollout | None = None
    starts_a = _batch_points(primitive.start if starts is None else starts, "starts", s_count)
    goals_a = _batch_points(primitive.goal if goals is None else goals, "goals", s_count)
    dur = np.broadcast_to(np.asarray(primitive.duration if durations is None else durations, float), (s_count,))
    n_max = first.positions.shape[1]
    # without a coupling term a gain changes nothing: one unroll is all there is to check
    for gain in check.gains[1:] if not isinstance(model, NoCoupling) else ():
        failing = np.flatnonzero(best <= check.margin)
        if failing.size == 0:
            break
        # only the failing scenes are unrolled again
        ro = rollout(primitive, starts_a[failing], goals_a[failing], durations=dur[failing],
                     obstacle_points=[o[failing] for o in obstacles], model=scaled_coupling(model, gain), post=post,
                     dt=dt, frame_rule=frame_rule, backend=backend)
        d = np.full(s_count, -np.inf)
        d[failing] = clearance(ro, failing)
        take = (d > check.margin) | (d > best)  # False outside ``failing``
        if not take.any():
            continue
        if chosen is None:  # copy before the first change: the first rollout's arrays stay as they were
            chosen = Rollout(**{f: np.array(getattr(first, f)) for f in Rollout.__dataclass_fields__})
        rows = np.flatnonzero(take[failing])  # rows of ``ro``
        for f in ("positions", "velocities", "accelerations", "coupling", "positions_local"):
            block = getattr(ro, f)[rows]
            # a subset's unroll can be shorter (its longest duration): pad as rollout does, repeating
            # each scene's last sample
            pad = np.repeat(block[:, -1:], n_max - block.shape[1], axis=1)
            getattr(chosen, f)[failing[rows]] = np.concatenate([block, pad], axis=1)
        for f in ("n_steps", "rotations", "origins"):
            getattr(chosen, f)[failing[rows]] = getattr(ro, f)[rows]
        best[failing[rows]], gains[failing[rows]] = d[failing[rows]], gain
    chosen = first if chosen is None else chosen
    return CheckedRollout(rollout=chosen, gains=gains, min_distance=best, passed=best > check.margin)


def _use_compiled(model: CouplingModel, backend: Backend) -> bool:
    supported = isinstance(model, NoCoupling) or _packed(model) is not None
    if backend == "numpy":
        return False
    if backend == "compiled":
        if not supported:
            raise ValueError(f"backend='compiled' supports the learned network and no coupling, not {model.name!r}")
        return True
    if backend != "auto":
        raise ValueError(f"backend must be 'auto', 'numpy' or 'compiled', got {backend!r}")
    return supported and _fused.enabled()


def _packed(model: CouplingModel) -> _fused.PackedNet | None:
    """The model's network in the compiled kernel's layout, if it has one."""
    pack = getattr(model, "packed_network", None)
    return None if pack is None else pack()


def _unroll_numpy(primitive: Primitive, dt: float, dur: NDArray, steps: NDArray, start_l: NDArray, goal_l: NDArray,
                  amplitude: ArrayLike, obstacles_local: list[ObstacleBatch], model: CouplingModel,
                  post: PostProcessing) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """The reference unroll (local frame): position, velocity, acceleration and C_t, each (S, N, 3)."""
    cfg = primitive.config
    s_count, n_max = start_l.shape[0], int(steps.max())
    state = DMPState.initial(start_l, goal_l, dur, amplitude)
    pos = np.empty((s_count, n_max, 3))
    vel = np.empty_like(pos)
    acc = np.empty_like(pos)
    cts = np.empty_like(pos)
    uniform = bool(np.all(steps == n_max))
    # The phase is independent of the state: compute f for every step of each distinct duration up front.
    unique_dur, which = np.unique(dur, return_inverse=True)
    forcing = np.stack([forcing_sequence(cfg, primitive.weights, T, dt, n_max) for T in unique_dur])
    returns = post.return_past_obstacle and obstacles_local and not isinstance(model, NoCoupling)
    twin = state.copy()  # the same DMP without coupling: what the return pull brings the movement back to
    for i in range(n_max):
        active = None if uniform else i < steps
        ct = coupled_term(model, post, state.y, state.yd, obstacles_local, state.goal, dur)
        if returns:
            ct = ct + post.return_term(state.y, state.y - twin.y, state.z - twin.z, obstacles_local,
                                       state.goal[:, 0], state.tau_r, dur - i * dt, cfg.alpha_z, cfg.beta_z, dt)
            dmp_step(cfg, primitive.weights, twin, None, dt, active, forcing[which, i])
        dmp_step(cfg, primitive.weights, state, ct, dt, active, forcing[which, i])
        pos[:, i], vel[:, i], acc[:, i], cts[:, i] = state.y, state.yd, state.ydd, ct
    return pos, vel, acc, cts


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
    expressed in that frame, so the remaining motion does not swing round with it. With the learned
    network (or no coupling) each step is one call of the compiled kernel (:mod:`reactive_dmp._fused`);
    any other model computes its term through ``coupling_term`` on a batch of one.
    """

    def __init__(self, primitive: Primitive, *, model: CouplingModel | None = None,
                 post: PostProcessing | None = None, dt: float | None = None) -> None:
        self.primitive = primitive
        self.dt = primitive.config.dt if dt is None else check_dt(dt)
        c, d = primitive.config.basis()
        self._dmp = _fused.PackedDMP(primitive.weights, c, d)
        self.duration = primitive.duration
        self.set_coupling(model, post)
        self._out = np.zeros((4, 3))
        self._ct_in = np.zeros(3)
        self._obstacles_world: list[NDArray[np.float64]] = []
        self.reset()

    def set_coupling(self, model: CouplingModel | None, post: PostProcessing | None = None) -> None:
        """Use this coupling model and post-processing from the next step on (the state is kept)."""
        self._model: CouplingModel = model or NoCoupling()
        self._post = post or PostProcessing()
        self._net = _packed(self._model)
        self._uncoupled = isinstance(self._model, NoCoupling)
        self._box = getattr(self._model, "far_gate_box", None)
        self._p = _fused.params(self.primitive.config, self._post, self._net is not None,
                                self.duration / REFERENCE_DURATION, box=self._box, dt=self.dt)

    @property
    def model(self) -> CouplingModel:
        return self._model

    @property
    def post(self) -> PostProcessing:
        return self._post

    def reset(self, start: ArrayLike | None = None, goal: ArrayLike | None = None,
              duration: float | None = None) -> None:
        """Start a new movement (world frame, m; duration s)."""
        start = as_point(self.primitive.start if start is None else start, "start")
        goal = as_point(self.primitive.goal if goal is None else goal, "goal")
        duration = float(self.primitive.duration if duration is None else duration)
        tau_r = float(check_durations(self.primitive.config, duration, self.dt))
        self.frame = LocalFrame.from_start_goal(start, goal, self.primitive.frame_rule)
        amplitude = 1.0
        if self.primitive.config.scale_amplitude:
            amplitude = float(np.linalg.norm(goal - start)) / self.primitive.amplitude
        to_local = self.frame.points_to_local
        self._st = _fused.initial_states(to_local(start)[None], to_local(goal)[None], np.array([tau_r]),
                                         np.array([amplitude]))[0]
        self._set_duration(duration)
        self.time = 0.0
        self.step_index = 0
        self.start_world, self.goal_world = start, goal
        self._update_local_obstacles()

    @property
    def state(self) -> DMPState:
        """A batch-of-one copy of the current state, local frame."""
        st = self._st

        def row(k: int) -> NDArray[np.float64]:
            return st[None, k:k + 3].copy()

        return DMPState(y=row(_fused.S_Y), z=row(_fused.S_Z), yd=row(_fused.S_YD), ydd=row(_fused.S_YDD),
                        g=row(_fused.S_G), goal=row(_fused.S_GOAL), x=st[[_fused.S_X]].copy(),
                        v=st[[_fused.S_V]].copy(), tau_r=st[[_fused.S_TAU]].copy(), amplitude=st[[_fused.S_AMP]].copy())

    def local_state(self) -> tuple[list[float], list[float], list[float]]:
        """(position, velocity, goal G) of the current state, local frame."""
        st = self._st
        return (st[_fused.S_Y:_fused.S_Y + 3].tolist(), st[_fused.S_YD:_fused.S_YD + 3].tolist(),
                st[_fused.S_GOAL:_fused.S_GOAL + 3].tolist())

    def set_goal(self, goal: ArrayLike) -> None:
        """Move the goal G (world frame) during the movement; g follows through its filter."""
        self.goal_world = as_point(goal, "goal")
        self._st[_fused.S_GOAL:_fused.S_GOAL + 3] = self.frame.points_to_local(self.goal_world)

    def set_duration(self, duration: float) -> None:
        """Change the movement's duration T (s) from now on (temporal scaling); at least
        :func:`reactive_dmp.dmp.min_duration` for the controller's dt, else ValueError."""
        self._st[_fused.S_TAU] = float(check_durations(self.primitive.config, duration, self.dt))
        self._set_duration(float(duration))

    def _set_duration(self, duration: float) -> None:
        self.duration = duration
        self._p[_fused.P_DUR_SCALE] = duration / REFERENCE_DURATION

    def set_obstacles(self, obstacle_points: Sequence[ArrayLike | Obstacle]) -> None:
        """Replace the obstacle estimate: a list with one (P, 3) world-frame point array (or
        :class:`~reactive_dmp.obstacles.Obstacle`) per obstacle."""
        checked = _obstacle_batches(obstacle_points, 1)
        self._obstacles_world = [o[0].copy() for o in checked]
        self._update_local_obstacles()

    def _update_local_obstacles(self) -> None:
        local = [self.frame.points_to_local(o)[None] for o in self._obstacles_world]
        pts, meta, self._offsets = _fused.pack_obstacles(local, 1)
        self._pts, self._meta = pts[0], meta[0]
        self._local_batches = [ObstacleBatch(o) for o in local]

    @property
    def finished(self) -> bool:
        return self.step_index >= n_steps(self.duration, self.dt)

    def coupling(self, *, check_finite: bool = False) -> NDArray[np.float64]:
        """The post-processed C_t (3,) for the current state, local frame.

        With ``check_finite`` a NaN or Inf from the model raises :class:`NonFiniteCoupling` before
        post-processing could hide it (the control loop stops the arm on it).
        """
        ct = np.zeros(3)
        if self._uncoupled or not self._obstacles_world:
            return ct
        if self._net is not None:
            net = self._net
            bad = _fused.coupling_one(self._st, self._pts, self._meta, self._offsets, net.W, net.B, net.sizes,
                                      net.out_scale, net.out_shift, net.tanh_out, self._p, ct)
            if bad and check_finite:
                raise NonFiniteCoupling(f"coupling model {self.model.name!r} returned a non-finite term")
            return ct
        st = self._st
        p = st[None, _fused.S_Y:_fused.S_Y + 3].copy()
        v = st[None, _fused.S_YD:_fused.S_YD + 3].copy()
        goal = st[None, _fused.S_GOAL:_fused.S_GOAL + 3].copy()
        terms = []
        for batch in self._local_batches:
            if self.post.drop_beyond_goal and goal[0, 0] < batch.x_min[0]:
                continue  # post-processing would zero it: skip the model
            raw = np.array(self.model.coupling_term(p, v, batch.points, self.duration), dtype=float).reshape(1, 3)
            if check_finite and not np.all(np.isfinite(raw)):
                raise NonFiniteCoupling(f"coupling model {self.model.name!r} returned {raw[0].tolist()}")
            terms.append(self.post.apply(raw, p, batch, goal, self._box))
        if not terms:
            return ct
        out = self.post.combine(terms)
        if self.post.return_past_obstacle:
            cfg = self.primitive.config
            y_u, z_u, z = (st[None, k:k + 3] for k in (_fused.S_YU, _fused.S_ZU, _fused.S_Z))
            tau_r = st[[_fused.S_TAU]]
            out = out + self.post.return_term(p, p - y_u, z - z_u, self._local_batches, goal[:, 0], tau_r,
                                              0.5 / tau_r - st[_fused.S_T], cfg.alpha_z, cfg.beta_z, self.dt)
        return out[0]

    def step(self, coupling: ArrayLike | None = None) -> StepOutput:
        """Advance one step. ``coupling`` (3,), local frame, overrides the model's term if given."""
        if coupling is None and self._net is None and not self._uncoupled:
            coupling = self.coupling()
        if coupling is not None:
            self._ct_in[:] = np.asarray(coupling, dtype=float).reshape(3)
        out = self._kernel_step(coupling is not None, False)
        return StepOutput(position=out[0].copy(), velocity=out[1].copy(), acceleration=out[2].copy(),
                          coupling=out[3].copy(), time=self.time, finished=self.finished)

    def advance(self) -> NDArray[np.float64] | None:
        """One step with the model's own term, for the control loop: the (4, 3) rows world position,
        velocity, acceleration and C_t (local frame), in a buffer the next call overwrites; or None,
        without stepping, if the model's raw output was not finite."""
        use_in = self._net is None and not self._uncoupled
        if use_in:
            try:
                self._ct_in[:] = self.coupling(check_finite=True)
            except NonFiniteCoupling:
                return None
        return self._kernel_step(use_in, True)

    def _kernel_step(self, use_ct_in: bool, hold_if_bad: bool) -> NDArray[np.float64] | None:
        net, d, out = self._net or _NO_NET, self._dmp, self._out
        bad = _fused.step_one(self._st, self._ct_in, use_ct_in, hold_if_bad, self._pts, self._meta, self._offsets,
                              net.W, net.B, net.sizes, net.out_scale, net.out_shift, net.tanh_out, d.weights,
                              d.centers, d.widths, self._p, self.dt, self.frame.rotation, self.frame.origin, out)
        if bad and hold_if_bad:
            return None
        self.step_index += 1
        self.time += self.dt
        return out


_NO_NET = _fused.PackedNet.none()


_warm = False


def warm_up_kernels() -> None:
    """Compile (or load from numba's cache) the kernels every unroll and control step uses, so that the
    first request or tick does not pay for it (seconds on a fresh install); cheap after the first call."""
    global _warm
    if _warm:
        return
    from .coupling import MinMaxMLP, NeuralCoupling
    from .dmp import DMPConfig

    net = NeuralCoupling(MinMaxMLP([np.zeros((3, 17))], [np.zeros(3)], np.zeros(17), np.ones(17), np.zeros(3),
                                   np.ones(3)))
    prim = Primitive(np.zeros((3, DMPConfig().n_basis)), 0.1, np.zeros(3), np.array([0.1, 0.0, 0.0]))
    pts = np.array([[0.05, 0.01, 0.0]])
    for s in (1, _fused.PARALLEL_MIN_SCENES):
        rollout(prim, starts=np.zeros((s, 3)), obstacle_points=[pts], model=net)
    ctl = DMPController(prim, model=net)
    ctl.set_obstacles([pts])
    ctl.coupling()
    ctl.step()
    _warm = True
