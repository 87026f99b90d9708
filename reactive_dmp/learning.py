"""From demonstrations to a trained coupling model (REFERENCE §1, §3, §4, §5, §7).

The pipeline: baseline demonstrations -> baseline primitive (each demo in its own local frame);
avoidance demonstrations -> C_t targets in the baseline's local frame with each demo's own duration
-> features with the one-step shift (the features of sample i use the demo's state at sample i-1,
as the unroll computes C_t from the previous step's state) -> a coupling model (the neural network,
or the Rai-2014 baseline) -> a :class:`ModelArtifact`.

Where the network training goes beyond the paper (each switchable in :func:`train_from_demonstrations`;
``closed_loop_rounds=0, fade_aware=False, select="first", row_stride=1, unroll_tuning=False`` is the
paper's procedure):

* **Closed-loop data aggregation** (:func:`closed_loop_rows`, DAgger): the paper's net, fitted to
  demonstrated states only, fails in closed loop on most synthetic settings (it starts at rest where
  the demos are already moving, and errors compound); rounds of unroll -> label the reached states
  with the demonstrations' C_t at the same phase -> continue training fix that.
* **Fade-aware targets** (:func:`fade_compensated`): the safety post-processing fades the coupling
  past the obstacle; fitting the raw output to C_t divided by that fade gives the unroll the
  demonstrated coupling back, so it returns to the goal on time.
* **Closed-loop selection** (:func:`closed_loop_check`): rounds stop once the net's unrolls on the
  training settings clear the obstacles and reach the goal; otherwise the best round of up to
  ``candidates`` seeds is kept; the seeds are raced: after round 1 only the one nearest to passing
  goes on.
* **Unroll tuning** (:mod:`reactive_dmp.training.unroll_tuning`): a kept net that still fails the
  check is tuned by gradient steps through its own unroll on the training settings (to the goal,
  clear of the obstacle, and of the obstacle moved a few cm, near its fitted outputs), and kept
  only where the check ranks it better.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .artifacts import ModelArtifact
from .demos.types import Demonstration
from .demos.validate import BASELINE_TOLERANCE_M, check_against_baseline
from .dmp import (
    TIME_STEP_TOLERANCE,
    DMPConfig,
    Primitive,
    Trajectory,
    coupling_term_targets,
    fit_primitive,
    tau_reciprocal,
    time_step_spread,
)
from .features import MIRROR_Y_SIGNS, obstacle_features
from .frames import FrameRule, local_axes
from .postprocess import PostProcessing

if TYPE_CHECKING:
    from .training.unroll_tuning import UnrollTuning

ProgressCallback = Callable[[float, dict[str, Any]], None]


def as_trajectory(demo: Demonstration) -> Trajectory:
    """The demonstration's samples as a DMP :class:`Trajectory` (world frame).

    Stamps further from even than a Trajectory takes (a raw capture with jitter, stored as uploaded)
    are first resampled onto the control rate, derivatives anew (the reference's resample step alone:
    no trim, no filter), so such a demo trains instead of failing.
    """
    if time_step_spread(demo.t) > TIME_STEP_TOLERANCE:
        from .demos.preprocess import preprocess

        demo = preprocess(demo, trim=False, smooth=False)
    return Trajectory(demo.t - demo.t[0], demo.positions, demo.velocities, demo.accelerations)


def baseline_primitive(baseline_demos: Sequence[Demonstration], *, config: DMPConfig | None = None,
                       frame_rule: FrameRule = "reference") -> Primitive:
    """Fit the baseline (obstacle-free) primitive; raises ValueError if a demo has an obstacle."""
    if not baseline_demos:
        raise ValueError("need at least one baseline (obstacle-free) demonstration")
    for d in baseline_demos:
        if d.obstacles:
            raise ValueError(f"baseline demonstration {d.name or d.setting!r} has obstacles")
    prim = fit_primitive([as_trajectory(d) for d in baseline_demos], config=config, frame_rule=frame_rule)
    from .planning import check_primitive

    try:  # here, not when its artifact is imported: a model that training writes must load
        check_primitive(prim)
    except ValueError as exc:
        raise ValueError(f"the primitive fitted from {len(baseline_demos)} baseline demonstration(s) is unusable: "
                         f"{exc}; raw captures need the reference preprocessing first (trim, resample, low-pass: "
                         "reactive-dmp train --preprocess, a job's \"preprocess\": true, or "
                         "reactive_dmp.demos.preprocess)") from exc
    return prim


@dataclass
class _Candidate:
    """One candidate seed of the closed-loop selection: its rows so far, its latest net and check."""

    index: int
    seed: int
    X: NDArray[np.float64]
    Y: NDArray[np.float64]
    round: int = -1
    result: Any = None
    check: dict[str, Any] = field(default_factory=dict)
    key: tuple = ()
    best: tuple | None = None  # (key, result, check, round) of its best round so far
    passed: bool = False
    probe: dict[str, Any] = field(default_factory=dict)  # probe_check of its best round (probe_shifts)


@dataclass
class TrainingData:
    """Stacked training samples of many avoidance demonstrations, all in the baseline's local frame.

    Attributes:
        features: (M, 17) features (state of the previous sample).
        targets: (M, 3) C_t targets.
        p, v: (M, 3) the states the features were computed from, m and m/s.
        clouds: each demonstration's obstacle points (P_k, 3), m; ``obstacle_points`` stacks them
            per row, which needs the same P in every demonstration (the Rai-2014 features need it).
        duration: (M,) each demo's duration, s.
        demo_index: (M,) which demonstration each row came from.
    """

    features: NDArray[np.float64]
    targets: NDArray[np.float64]
    p: NDArray[np.float64]
    v: NDArray[np.float64]
    clouds: list[NDArray[np.float64]]
    duration: NDArray[np.float64]
    demo_index: NDArray[np.int64]

    @property
    def n(self) -> int:
        return int(self.targets.shape[0])

    @property
    def obstacle_points(self) -> NDArray[np.float64]:
        """(M, P, 3) the obstacle points of every row; ValueError if P differs between demonstrations."""
        sizes = {c.shape[0] for c in self.clouds}
        if len(sizes) > 1:
            raise ValueError("the demonstrations describe their obstacles with different numbers of points "
                             f"({sorted(sizes)}); per-row obstacle points (Rai-2014 features) need one number")
        return np.stack(self.clouds)[self.demo_index]

    def rai2014_features(self) -> NDArray[np.float64]:
        """The Rai-2014 features of every row (default grid), each against its own demonstration's
        obstacle, so the obstacles may have different numbers of points."""
        from .training.rai2014 import rai2014_features

        phi: NDArray[np.float64] | None = None
        for k in np.unique(self.demo_index):
            rows = np.flatnonzero(self.demo_index == k)
            part = rai2014_features(self.p[rows], self.v[rows], self.clouds[k], self.duration[rows])
            if phi is None:
                phi = np.empty((self.n, *part.shape[1:]))
            phi[rows] = part
        assert phi is not None, "training data without rows"
        return phi


#: Smallest fade factor a target is divided by (:func:`fade_compensated`): far past the obstacle the
#: fade is ~0 and dividing by it would only amplify noise; the fade there wins anyway.
MIN_FADE = 0.1


def fade_compensated(targets: NDArray[np.float64], p_x: NDArray[np.float64], o_max: NDArray[np.float64],
                     post: PostProcessing) -> NDArray[np.float64]:
    """Targets for the raw network output such that, after the fade-past-obstacle step of ``post``
    (REFERENCE §6, step 2), the unrolled coupling term equals the demonstrated C_t.

    The paper fits the network to C_t and fades its output once the end effector is past the obstacle,
    so the coupling that steers a demonstrated detour back down to the goal reaches the DMP only
    partly (a factor 0.2 at 0.4 m past), and the unroll comes in late and high. Dividing the targets
    by the fade factor at the state the features come from (clipped at :data:`MIN_FADE`) undoes that
    where it matters and keeps the paper's safety step as it is.
    """
    factor = np.maximum(post.fade(p_x, o_max), MIN_FADE)
    return targets / factor[:, None]


def _single_obstacle_points(demo: Demonstration) -> NDArray[np.float64]:
    if len(demo.obstacles) != 1:
        raise ValueError(f"demonstration {demo.name or demo.setting!r}: training needs exactly one obstacle, "
                         f"got {len(demo.obstacles)}")
    return demo.obstacles[0].points()


TARGET_GOALS = ("reference", "unroll")
#: Which goal G the C_t targets' spring pulls to (:func:`coupling_targets` ``end``).
TARGET_ENDS = ("baseline", "demo")


def coupling_targets(primitive: Primitive, traj: Trajectory, *, goal_init: str = "unroll", end: str = "baseline"
                     ) -> tuple[NDArray[np.float64], tuple[NDArray, NDArray, NDArray]]:
    """C_t targets of one demonstration in the primitive's local frame (REFERENCE §3), with a choice of
    the goal filter's initial value g0.

    ``C_t = a/tau_r^2 - alpha_z*(beta_z*(g - y) - v/tau_r) - f_baseline(x, v)``, G = the baseline's goal,
    the demonstration's own duration; g(t) follows the goal filter from g0:

    * ``"reference"``: g0 makes the target continuous at t = 0 (REFERENCE §1/§3,
      ``g0 = ((a0/tau_r^2)/alpha_z + v0/tau_r)/beta_z + y0``; :func:`reactive_dmp.dmp.coupling_term_targets`).
      A trimmed demo starts moving (the 1.5 cm rule), so this g0 lies well ahead of y0 - across the path
      too, for a demo that starts its detour at once (about 0.1 m up for an over-the-top detour) - and
      the spring term ``alpha_z*beta_z*(g0 - y0)`` that pushes the demo at its onset is booked to the
      goal, not to C_t. The unroll starts with g0 = y0, so it never gets that push: in closed loop a
      net trained on these targets starts its detour late and low.
    * ``"unroll"`` (default): g0 = y0, the demonstration's first position, as the unroll sets it. The
      onset push is then part of C_t, so replaying C_t from the demo's state with the unroll's goal
      filter reproduces the demo.

    ``end``: the goal G of the targets' goal filter. ``"baseline"`` (default, REFERENCE §3): the baseline's
    goal, so a demonstration that ends off it (a detour that arrives obliquely and is trimmed 1.5 cm
    short, or a human's imprecise end) books the spring's pull towards its own end to C_t, about
    ``alpha_z*beta_z`` (156) per m of offset for most of the movement. ``"demo"``: the demonstration's own
    last position, as the baseline primitive's fit treats each baseline demo; C_t then holds no goal
    offset, and an unroll to the baseline goal ends there, its detour shifted by the offset.

    Returns C_t (N, 3) and the demo's (positions, velocities, accelerations) in the local frame, each (N, 3).
    """
    if goal_init not in TARGET_GOALS:
        raise ValueError(f"goal_init must be one of {TARGET_GOALS}, got {goal_init!r}")
    if end not in TARGET_ENDS:
        raise ValueError(f"target end must be one of {TARGET_ENDS}, got {end!r}")
    towards = primitive if end == "baseline" else replace(primitive, goal=np.array(traj.positions[-1], dtype=float))
    return coupling_term_targets(towards, traj, frame=primitive.frame, goal_init=goal_init)  # type: ignore[arg-type]


def training_data(primitive: Primitive, demos: Sequence[Demonstration], *, goal_init: str = "unroll",
                  end: str = "baseline") -> TrainingData:
    """C_t targets (:func:`coupling_targets`, ``goal_init``, ``end``) and one-step-shifted features of every
    avoidance demonstration."""
    if not demos:
        raise ValueError("need at least one avoidance demonstration")
    frame = primitive.frame
    rows: dict[str, list[NDArray]] = {k: [] for k in ("features", "targets", "p", "v", "o", "T", "idx")}
    for k, demo in enumerate(demos):
        pts_world = _single_obstacle_points(demo)
        traj = as_trajectory(demo)
        ct, (y, yd, _) = coupling_targets(primitive, traj, goal_init=goal_init, end=end)
        pts = frame.points_to_local(pts_world)
        p, v = y[:-1], yd[:-1]
        m = p.shape[0]
        rows["features"].append(obstacle_features(p, v, pts, traj.duration))
        rows["targets"].append(ct[1:])
        rows["p"].append(p)
        rows["v"].append(v)
        rows["o"].append(pts)
        rows["T"].append(np.full(m, traj.duration))
        rows["idx"].append(np.full(m, k))
    return TrainingData(
        features=np.concatenate(rows["features"]), targets=np.concatenate(rows["targets"]),
        p=np.concatenate(rows["p"]), v=np.concatenate(rows["v"]), clouds=rows["o"],
        duration=np.concatenate(rows["T"]), demo_index=np.concatenate(rows["idx"]).astype(np.int64),
    )


def pull_back(cfg: DMPConfig, dp: NDArray[np.float64], dv: NDArray[np.float64], tau_r: ArrayLike, stiffness: float
              ) -> NDArray[np.float64]:
    """The change of C_t (rows, 3) that makes an error ``dp`` (m), ``dv`` (m/s) (local frame, the state
    minus the demonstrated one) decay ``stiffness`` times faster across the path (local y, z; C_t,x is
    zeroed at unroll) than the DMP's own spring-damper would pull it back, critically damped like it:
    ``-alpha_z*beta_z*(k^2 - 1)*dp - alpha_z*(k - 1)*dv/tau_r``; zero for k = 1."""
    out = np.zeros(np.shape(dp))
    k = float(stiffness)
    if k != 1.0:
        tau = np.asarray(tau_r, dtype=float).reshape(-1, 1)  # one per row, or one for all
        out[:, 1:] = -(cfg.alpha_z * cfg.beta_z * (k * k - 1.0) * dp[:, 1:] + cfg.alpha_z * (k - 1.0) * dv[:, 1:] / tau)
    return out


def augment_states(primitive: Primitive, demos: Sequence[Demonstration], data: TrainingData, *, copies: int,
                   position_std: float, velocity_std: float, seed: int, stiffness: float = 1.0,
                   size_jitter: float = 0.0) -> tuple[NDArray, NDArray]:
    """Input-noise augmentation: ``copies`` noisy copies of every training row (targets: see ``stiffness``).

    Each copy perturbs the state (p, v) the features come from (local frame; Gaussian, ``position_std``
    m and ``velocity_std`` m/s per axis) and recomputes all 17 features from the perturbed state, so
    the features stay mutually consistent. Keeping the target means: a state off the demonstration
    gets the coupling term of the demonstrated state it is near, i.e. the DMP's own spring-damper
    (alpha_z * beta_z, alpha_z) pulls it back towards the demonstration rather than the network
    extrapolating there (training with input noise is a Tikhonov-type regulariser, Bishop 1995).

    ``stiffness`` k > 1 labels a perturbed state with the coupling term that makes the error to the
    demonstrated state decay k times faster across the path (local y, z; C_t,x is zeroed at unroll):
    ``C = C_t - alpha_z*beta_z*(k^2 - 1)*dp - alpha_z*(k - 1)*dv/tau_r`` (critically damped like the
    DMP itself); k = 1 keeps the target.
    Returns the extra (features, targets).
    """
    rng = np.random.default_rng([int(seed), 17])
    cfg = primitive.config
    gain = float(stiffness)
    tau_r = tau_reciprocal(data.duration)
    xs, ys = [], []
    for _ in range(int(copies)):
        dp = rng.standard_normal(data.p.shape) * position_std
        dv = rng.standard_normal(data.v.shape) * velocity_std
        p, v = data.p + dp, data.v + dv
        x = np.empty_like(data.features)
        for k, cloud in enumerate(data.clouds):  # per demonstration: point counts may differ between shapes
            rows = np.flatnonzero(data.demo_index == k)
            if rows.size and size_jitter > 0:
                c = cloud.mean(axis=0)
                scale = rng.uniform(1.0 - size_jitter, 1.0 + size_jitter, rows.size)
                clouds = c + scale[:, None, None] * (cloud - c)[None]
                x[rows] = obstacle_features(p[rows], v[rows], clouds, data.duration[rows])
            elif rows.size:
                x[rows] = obstacle_features(p[rows], v[rows], cloud, data.duration[rows])
        xs.append(x)
        ys.append(data.targets + pull_back(cfg, dp, dv, tau_r, gain))
    return np.concatenate(xs), np.concatenate(ys)


def _setting_groups(demos: Sequence[Demonstration]) -> dict[str, list[int]]:
    """The settings of ``demos``: name -> indices of its demonstrations, in first-seen order. One
    obstacle per setting: demos that share a setting name but not an obstacle (same points) are split
    into ``"name#0"``, ``"name#1"``, ..."""
    by_name: dict[str, dict[bytes, list[int]]] = {}
    rounded: dict[str | None, bytes] = {}  # obstacle description -> its rounded points: a setting's demos share one
    for k, d in enumerate(demos):
        description = repr(d.obstacles[0].to_dict()) if len(d.obstacles) == 1 else None
        if description not in rounded:  # _single_obstacle_points raises unless there is one obstacle
            rounded[description] = np.round(_single_obstacle_points(d), 6).tobytes()
        by_name.setdefault(str(d.setting), {}).setdefault(rounded[description], []).append(k)
    groups: dict[str, list[int]] = {}
    for name, by_obstacle in by_name.items():
        for n, members in enumerate(by_obstacle.values()):
            groups[name if len(by_obstacle) == 1 else f"{name}#{n}"] = members
    return groups


def _at_phase(phase: NDArray[np.float64], phase_demo: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray:
    """``values`` (m, D), sampled at ``phase_demo``, linearly interpolated at ``phase``."""
    return np.stack([np.interp(phase, phase_demo, values[:, j]) for j in range(values.shape[1])], axis=1)


#: The local directions (+y, -y, +z, -z) a training obstacle is moved along by
#: :func:`closed_loop_rows` (``jitter``) and :func:`probe_check`.
SIDE_SHIFTS = tuple(np.array([0.0, sy, sz]) for sy, sz in ((1, 0), (-1, 0), (0, 1), (0, -1)))

#: Closed-loop rows (:func:`closed_loop_rows`) come from this many unrolls per setting, at quantiles of
#: its demonstrations' durations: the unrolls of neighbouring durations nearly coincide.
CLOSED_LOOP_UNROLLS = 3


def closed_loop_rows(primitive: Primitive, demos: Sequence[Demonstration], data: TrainingData, model: Any, *,
                     stride: int = 1, post: PostProcessing | None = None, fade_aware: bool = False,
                     unrolls: int = CLOSED_LOOP_UNROLLS, jitter: float = 0.0, stiffness: float = 1.0
                     ) -> tuple[NDArray, NDArray]:
    """Training rows from the model's own closed-loop unrolls, labelled by the demonstrations (DAgger).

    A net trained only on demonstrated states meets other states when it drives the DMP: from the
    very first step, since the unroll starts at rest at the baseline start while a trimmed
    demonstration is already moving, and more and more as small errors compound (Ross, Gordon &
    Bagnell, AISTATS 2011). Here each setting (the demonstrations that share an obstacle) is unrolled
    as the experiments score it (baseline start and goal, its obstacle, ``model`` in the loop, ``post``)
    for ``unrolls`` of its demonstrations' durations, and the state the unroll reaches at each step is
    labelled with the mean of the setting's C_t targets at the same phase (normalised time). Driven by
    exactly those labels the DMP would follow the mean demonstration, its error decaying with the DMP's
    own spring-damper. ``fade_aware`` labels with :func:`fade_compensated` targets.

    ``jitter`` > 0 (m) adds, per setting, unrolls at the median duration with the obstacle moved by that
    much along local +-y and +-z, labelled as the unmoved setting (the net learns to keep a setting's
    avoidance when the obstacle is a little off).

    ``stiffness`` k > 1 adds :func:`pull_back` towards the setting's mean demonstrated state at the same
    phase (its velocity rescaled to the unroll's duration), so that the labels steer an unroll that
    has drifted from the demonstrations back to them k times faster than the DMP's own spring-damper.

    ``data`` must hold every sample of ``demos`` (no stride). Features use the unroll's state one step
    earlier, as the unroll computes them. Returns the extra (features, targets), every ``stride``-th step.
    """
    from .planning import rollout

    frame = primitive.frame
    post = post or PostProcessing()
    xs, ys = [], []
    for group in _setting_groups(demos).values():
        rows = [np.flatnonzero(data.demo_index == k) for k in group]
        group = [k for k, r in zip(group, rows, strict=True) if r.size >= 2]
        rows = [r for r in rows if r.size >= 2]
        if not group:
            continue
        all_durations = np.array([float(demos[k].duration) for k in group])
        levels = np.linspace(0.0, 1.0, int(unrolls)) if int(unrolls) > 1 else np.array([0.5])
        scenes = [(float(d), np.zeros(3)) for d in np.unique(np.quantile(all_durations, levels))]
        if jitter > 0:
            median = float(np.median(all_durations))
            scenes += [(median, direction * jitter) for direction in SIDE_SHIFTS]
        pts_world = _single_obstacle_points(demos[group[0]])
        clouds_world = np.stack([pts_world + frame.vectors_to_world(shift) for _, shift in scenes])
        ro = rollout(primitive, starts=np.broadcast_to(primitive.start, (len(scenes), 3)),
                     goals=np.broadcast_to(primitive.goal, (len(scenes), 3)),
                     durations=np.array([d for d, _ in scenes]), obstacle_points=[clouds_world], model=model,
                     post=post)
        for s, (duration, shift) in enumerate(scenes):
            cloud = data.clouds[group[0]] + shift
            n = int(ro.n_steps[s])
            if n < 2:
                continue
            # Row i of a demo holds its target at sample i + 1 (the one-step shift): phase (i + 1) / m.
            phase = np.arange(1, n) / (n - 1)
            label = np.zeros((n - 1, data.targets.shape[1]))
            p_demo, v_demo = np.zeros((n - 1, 3)), np.zeros((n - 1, 3))
            for k, r in zip(group, rows, strict=True):
                phase_demo = np.arange(1, r.size + 1) / r.size
                label += _at_phase(phase, phase_demo, data.targets[r])
                if stiffness != 1.0:
                    p_demo += _at_phase(phase, phase_demo, data.p[r])
                    v_demo += _at_phase(phase, phase_demo, data.v[r]) * (float(demos[k].duration) / duration)
            label /= len(rows)
            p = frame.points_to_local(ro.positions[s, :n])
            v = frame.vectors_to_local(ro.velocities[s, :n])
            if stiffness != 1.0:
                # towards the demonstrations moved with the obstacle (jitter scenes are labelled as the
                # unmoved setting: the same avoidance, relative to the obstacle)
                label += pull_back(primitive.config, p[:-1] - (p_demo / len(rows) + shift),
                                   v[:-1] - v_demo / len(rows), tau_reciprocal(duration), stiffness)
            if fade_aware:
                label = fade_compensated(label, p[:-1, 0], float(cloud[:, 0].max()), post)
            take = slice(0, n - 1, int(stride))
            xs.append(obstacle_features(p[:-1][take], v[:-1][take], cloud, float(duration)))
            ys.append(label[take])
    if not xs:
        return np.empty((0, data.features.shape[1])), np.empty((0, data.targets.shape[1]))
    return np.concatenate(xs), np.concatenate(ys)


#: :func:`far_obstacle_rows`: nearest obstacle point to the straight start-goal segment, m. The
#: demonstrator detours only where its keep-out (a few cm of margin) meets the path; its own "far"
#: settings lie 0.3-0.4 m off it.
FAR_MIN_DISTANCE = 0.25
FAR_MAX_DISTANCE = 2.0


def far_obstacle_rows(primitive: Primitive, data: TrainingData, *, scenes: int, seed: int = 0, stride: int = 1,
                      min_distance: float = FAR_MIN_DISTANCE, max_distance: float = FAR_MAX_DISTANCE
                      ) -> tuple[NDArray, NDArray]:
    """Rows that teach "an obstacle far from the path needs no coupling term" (target C_t = 0).

    A demonstrator who reaches past a far obstacle moves as without it, so the coupling term there is
    zero; a net that saw only a few far settings extrapolates instead (a ReLU net linearly, up to its
    bounded output) and bends the path for an obstacle metres away. Each of ``scenes`` scenes takes
    one training obstacle (its points, local frame) and one demonstrated duration at random, moves the
    obstacle so that its nearest point lies ``min_distance``..``max_distance`` (log-uniform) from the
    start-goal segment, in a random direction around it and anywhere from 20 % before the start to
    20 % past the goal, and unrolls the primitive without coupling; its states (every ``stride``-th,
    the one-step shift as everywhere) are labelled 0. Seeded by ``seed``.
    """
    from .planning import rollout

    n = int(scenes)
    if n <= 0:
        return np.empty((0, data.features.shape[1])), np.empty((0, data.targets.shape[1]))
    if not 0 < min_distance < max_distance:
        raise ValueError(f"need 0 < min_distance < max_distance, got {min_distance}, {max_distance}")
    rng = np.random.default_rng([seed, 7])
    frame = primitive.frame
    start, goal = primitive.start, primitive.goal
    axes = local_axes(start, goal, "reference")  # along the segment, then two across it (any frame rule)
    length = float(np.linalg.norm(goal - start))
    durations = np.unique(data.duration)
    clouds, taus = [], []
    for _ in range(n):
        cloud = frame.points_to_world(data.clouds[int(rng.integers(len(data.clouds)))])
        cloud = cloud - cloud.mean(axis=0)
        angle = rng.uniform(0.0, 2.0 * np.pi)
        direction = np.cos(angle) * axes[:, 1] + np.sin(angle) * axes[:, 2]
        along = rng.uniform(-0.2, 1.2) * length
        gap = float(np.exp(rng.uniform(np.log(min_distance), np.log(max_distance))))
        placed = cloud + start + along * axes[:, 0]
        # push out along ``direction`` until the nearest point is ``gap`` from the start-goal segment
        for _ in range(3):
            t = np.clip((placed - start) @ axes[:, 0], 0.0, length)
            d = np.linalg.norm(placed - start - t[:, None] * axes[:, 0], axis=1).min()
            placed = placed + direction * (gap - d)
        clouds.append(placed)
        taus.append(float(durations[int(rng.integers(durations.size))]))
    tau = np.array(taus)
    ro = rollout(primitive, starts=np.broadcast_to(primitive.start, (n, 3)),
                 goals=np.broadcast_to(primitive.goal, (n, 3)), durations=tau)
    xs = []
    for k in range(n):
        m = int(ro.n_steps[k])
        p = frame.points_to_local(ro.positions[k, :m])
        v = frame.vectors_to_local(ro.velocities[k, :m])
        take = slice(0, m - 1, int(stride))
        xs.append(obstacle_features(p[:-1][take], v[:-1][take], frame.points_to_local(clouds[k]), tau[k]))
    x = np.concatenate(xs)
    return x, np.zeros((len(x), data.targets.shape[1]))


#: Racing (``train_from_demonstrations(race=True)``): the candidate seeds are compared after this closed-loop
#: round. Not round 0, the open-loop net: the later winner is often behind there (the cylinder
#: multi-setting model of the report at cc3cc18 kept seed 1000, which failed 34 settings after round 0
#: against seed 0's 29, but 17 against 19 after round 1, and 6 after round 2).
RACE_FROM_ROUND = 1

#: Racing: a seed that fails at most this fraction of its settings after round ``RACE_FROM_ROUND`` goes
#: on without waiting for the other seeds' turn (it is near passing: the sphere multi-setting model
#: of the report at cc3cc18 failed 2 of 40 after round 1 and passed after round 2; racing it against
#: seed 1000 first would have cost two more trainings, 48 s).
NEAR_PASSING = 0.25


#: ``row_stride="auto"`` thins the demonstrated rows to at most about this many (:func:`auto_row_stride`).
MAX_AUTO_ROWS = 25_000


def mirrored_rows(features: NDArray[np.float64], targets: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rows of the demonstrations mirrored across the local x-z plane (y -> -y): a detour to the
    left of an obstacle on the right, seen in a mirror, is one to the right of an obstacle on the left.
    Features by :data:`~reactive_dmp.features.MIRROR_Y_SIGNS`, targets with C_t,y negated."""
    return features * MIRROR_Y_SIGNS, targets * np.array([1.0, -1.0, 1.0])


def auto_row_stride(n_samples: int) -> int:
    """The row stride ``train_from_demonstrations`` uses by default: every 3rd sample (100 Hz at the
    control rate: one setting's 15 demonstrations give ~2,400 rows, enough for the 603 weights without
    over-fitting), coarser as the data grow so at most ~25,000 rows reach the trainer (a multi-setting
    set of 40 settings: every 12th)."""
    return max(3, -(-int(n_samples) // MAX_AUTO_ROWS))


def _data_summary(baseline: Sequence[Demonstration], demos: Sequence[Demonstration], data: TrainingData) -> dict:
    return {
        "n_baseline_demos": len(baseline), "n_demos": len(demos), "n_samples": data.n,
        "settings": sorted({d.setting for d in demos}), "shapes": sorted({d.shape for d in demos}),
        "sources": sorted({d.source for d in demos}),
    }


def train_from_demonstrations(
    baseline_demos: Sequence[Demonstration],
    demos: Sequence[Demonstration],
    *,
    algorithm: str = "nn",
    seed: int = 0,
    name: str | None = None,
    progress: ProgressCallback | bool | None = None,
    cancel: Callable[[], bool] | None = None,
    primitive: Primitive | None = None,
    select: str = "closed_loop",
    candidates: int = 2,
    clearance_margin: float = 0.005,
    goal_tolerance: float = 0.02,
    augment: int = 0,
    augment_std: tuple[float, float] = (0.01, 0.05),
    augment_stiffness: float = 1.0,
    augment_size: float = 0.0,
    row_stride: int | str = "auto",
    target_goal: str = "unroll",
    target_end: str = "baseline",
    closed_loop_rounds: int = 3,
    fade_aware: bool = True,
    post: PostProcessing | None = None,
    closed_loop_jitter: float = 0.0,
    closed_loop_stiffness: float = 1.0,
    race: bool = True,
    mirror: bool = False,
    probe_shifts: Sequence[float] = (),
    far_scenes: int = 0,
    far_distance: tuple[float, float] = (FAR_MIN_DISTANCE, FAR_MAX_DISTANCE),
    unroll_tuning: int | dict[str, Any] | UnrollTuning | bool = True,
    **train_options: Any,
) -> ModelArtifact:
    """Train a coupling model from demonstrations and wrap it as an artifact.

    Args:
        baseline_demos: obstacle-free demonstrations for the baseline primitive (ignored when
            ``primitive`` is given).
        demos: avoidance demonstrations, one obstacle each.
        algorithm: "nn" (Levenberg-Marquardt, the paper's), "nn-adam" (first-order) or "rai2014".
        seed: makes the training repeatable.
        progress: ``progress(fraction, info)`` called during training; True shows a terminal bar.
        cancel: polled during training; returning True raises ``TrainingCancelled``.
        select: how the network is chosen. ``"first"``: one call of the trainer with ``seed`` (the
            paper's procedure: up to 5 restarts, the first that meets the NMSE rule). ``"closed_loop"``
            (default): the same, then the net is unrolled in closed loop on the training settings
            themselves (see :func:`closed_loop_check`); if it touches an obstacle (clearance below
            ``clearance_margin``, m) or ends farther than ``goal_tolerance`` (m) from the goal, the
            trainer is run again with the next candidate seed (``seed + 1000 * j``), up to
            ``candidates`` trainings, and the best by :func:`closed_loop_check` is kept. It uses the
            training demonstrations only; when the first net passes, the result equals ``"first"``.
            Ignored for ``"rai2014"``. With ``race`` (default) the seeds are raced (successive halving):
            each in turn runs its rounds up to :data:`RACE_FROM_ROUND`; one that then fails at most
            :data:`NEAR_PASSING` of the settings goes on at once, otherwise the next seed gets its turn,
            and only the one nearest to passing runs the remaining rounds. That costs at most
            ``candidates * (RACE_FROM_ROUND + 1) + closed_loop_rounds - RACE_FROM_ROUND`` trainings
            instead of ``candidates * (closed_loop_rounds + 1)``.
        augment: number of input-noise copies of the training rows (:func:`augment_states`); 0 = none.
        augment_std: (position m, velocity m/s) standard deviations of that noise.
        augment_stiffness: how much faster than the DMP's own spring-damper the noisy rows' targets
            pull back to the demonstration (:func:`augment_states`; 1 = the demo's target unchanged).
        augment_size: relative half-range of the obstacle-size jitter of the noisy rows
            (:func:`augment_states` ``size_jitter``); 0 = none.
        row_stride: train on every ``row_stride``-th sample of each demonstration (neighbouring samples
            at 300 Hz are nearly identical; a stride keeps large multi-setting sets affordable), or
            ``"auto"`` (:func:`auto_row_stride`).
        target_goal: the goal filter's start in the C_t targets, ``"unroll"`` (g0 = the demo's first
            position, as the unroll) or ``"reference"`` (continuity at t = 0); see :func:`coupling_targets`.
        target_end: the goal the C_t targets' spring pulls to, ``"baseline"`` (REFERENCE §3) or
            ``"demo"`` (each demonstration's own end); see :func:`coupling_targets` ``end``. Measured
            with the seed study (``--set target_end=demo``, ``synthetic/4`` demos, training seeds 0-3):
            the worst final goal distance on the training settings falls (medians per shape 1.7 / 2.0 /
            2.4 cm against 2.1 / 2.7 / 3.5 cm), but the unseen spheres get 21 hits against 10, 13 of
            them the cylinder model's (our reading, not shown: the detour, shifted by the 1.5-3 cm end
            offset, passes closer).
            ``reports/synthetic-40x15-seed0/seed_study_target_end.md``. Default ``"baseline"``.
        closed_loop_jitter: also unroll each setting with its obstacle moved this far (m) along local
            +-y and +-z, labelled like the unmoved one (:func:`closed_loop_rows` ``jitter``); 0 = off.
            Measured on the 63 unseen spheres (seeds 0 and 1, 1.5 cm): fewer hits for the sphere and
            cube models, more for the cylinder's, so it is off by default.
        closed_loop_stiffness: k > 1 adds to the closed-loop rows' labels the coupling that pulls the
            unroll back to the setting's mean demonstrated state k times faster than the DMP's own
            spring-damper (:func:`closed_loop_rows` ``stiffness``); 1 = off. Measured with the seed study
            (``python -m reactive_dmp.experiments.seed_study --seeds 0,1,2,3 --set closed_loop_stiffness=2``,
            multi-setting models, 40 settings x 15 ``synthetic/3`` demos, training seeds 0-3): hits on the 63 unseen
            spheres sphere 0,0,1,3 / cube 10,6,4,4 / cylinder 10,1,0,6 against 7,1,6,0 / 9,3,5,9 /
            9,5,2,5 with k = 1 (45 against 61 in all), but more hits on the models' own training
            settings (19 against 12) and their worst unroll ends farther from the goal (median over the
            12 models 3.2 cm against 2.1 cm); k = 1.5 gave 78 unseen hits, so the gain at k = 2 may be
            seed noise. On the ``synthetic/4`` demos (the same study): 11 unseen hits against 10, and the
            worst goal distance on the training settings 3.8 / 4.4 / 5.7 cm against 2.1 / 2.7 / 3.5 cm
            (medians per shape). Off by default.
        mirror: also train on every row mirrored across the local x-z plane (:func:`mirrored_rows`),
            closed-loop rows included, so the net treats left and right alike; the automatic row
            stride is doubled to keep the row count. Measured with the seed study (``--set
            mirror=true``, ``synthetic/4`` demos, training seeds 0-3): unseen hits sphere 0,0,7,2 /
            cube 1,5,3,2 / cylinder 2,1,7,0 (30) against 10 without, and 3 hits on the models' own
            training settings against 0 (our guess why: a symmetric net cannot pick a side for an
            obstacle centred on the path and blends over and under; most of its hits are spheres
            2.5 cm above the path). ``reports/synthetic-40x15-seed0/seed_study_mirror.md``. Off by default.
        race: race the candidate seeds (see ``select``); False trains each seed through all its rounds,
            one after the other, until one passes.
        probe_shifts: with ``select="closed_loop"`` and ``candidates`` > 1, choose between the candidate
            seeds by how they generalise. Each candidate's best round is unrolled on the training
            settings with each obstacle moved by each of these distances (m) along local +-y and +-z
            (:func:`probe_check`, no labels needed); the one with the fewest probe hits plus training
            settings failing the closed-loop check wins (ties: the closed-loop order). With ``race``
            every candidate runs its rounds up to :data:`RACE_FROM_ROUND` (no early leader), is probed,
            and only the probe's choice runs the remaining rounds; without, every candidate runs all
            its rounds (each stops when it passes) before the probe. The kept net is the chosen
            candidate's best round. ``training["probe"]`` records each candidate's probe. Empty
            (default): off.
        far_scenes: add the rows of this many scenes with a training obstacle ``far_distance`` (m,
            nearest point to the start-goal segment) from the path and C_t = 0 targets
            (:func:`far_obstacle_rows`, every ``row_stride``-th step) to the fit rows; 0: off.
            Measured with the seed study (seeds 0-3, session 12): ``far_scenes=80`` (0.25-2 m) keeps
            spheres 0.4-2 m away from bending the plans but gives 20 unseen hits against 10 and
            54-69 s training medians; ``far_scenes=40, far_distance=(0.5, 3)`` gave 14 on seed 0
            alone. The post-processing's ``far_gate`` stops the far deflection without retraining
            and without changing the unseen results, so this stays off.
        closed_loop_rounds: at most this many rounds of closed-loop data aggregation
            (:func:`closed_loop_rows`, DAgger): the net is unrolled on the training settings, the states
            it reaches are added with the demonstrations' mean labels (every ``row_stride``-th step),
            and training continues from the current net on all rows. With ``select="closed_loop"`` a
            round runs only while :func:`closed_loop_check` fails (each round's net is a candidate);
            with ``"first"`` all rounds run. 0 = the paper's procedure.
        fade_aware: fit the network to :func:`fade_compensated` targets, so that after the
            post-processing's fade the unrolled coupling equals the demonstrated one (the reported
            NMSE is then that of the faded output against C_t). False = the paper's targets.
        post: the post-processing the model will be unrolled with (stored in the artifact; used by
            ``fade_aware`` and the closed-loop steps); default the paper's.
        unroll_tuning: with ``select="closed_loop"``, when the kept net still fails the closed-loop check,
            tune it by gradient steps through its own unroll on the training settings
            (:mod:`reactive_dmp.training.unroll_tuning`): the number of steps, or the options of
            :class:`~reactive_dmp.training.unroll_tuning.UnrollTuning` as a dict or that object; 0 = off.
            The tuned net is kept only where the closed-loop check ranks it better (no more settings
            that touch their obstacle, then fewer failing ones, then a smaller shortfall, then a nearer
            worst goal). ``training["unroll_tuning"]``
            records what it did.
        train_options: passed to the trainer (e.g. ``max_epochs``, ``restarts``).
    """
    if algorithm not in ("nn", "nn-adam", "rai2014"):
        raise ValueError(f"algorithm must be 'nn', 'nn-adam' or 'rai2014', got {algorithm!r}")
    if select not in ("first", "closed_loop"):
        raise ValueError(f"select must be 'first' or 'closed_loop', got {select!r}")
    if int(candidates) < 1:
        raise ValueError(f"candidates must be >= 1, got {candidates}")
    if row_stride != "auto" and (isinstance(row_stride, str) or int(row_stride) < 1):
        raise ValueError(f"row_stride must be 'auto' or an integer >= 1, got {row_stride!r}")
    if int(closed_loop_rounds) < 0:
        raise ValueError(f"closed_loop_rounds must be >= 0, got {closed_loop_rounds}")
    if int(far_scenes) < 0:
        raise ValueError(f"far_scenes must be >= 0, got {far_scenes}")
    _check_probe_shifts(probe_shifts)
    tuning = _unroll_tuning_options(unroll_tuning)
    if target_end not in TARGET_ENDS:
        raise ValueError(f"target_end must be one of {TARGET_ENDS}, got {target_end!r}")
    primitive = primitive or baseline_primitive(baseline_demos)
    post = post or PostProcessing()
    # The closed-loop rounds, check, probe and unroll tuning judge the net itself: without the far gate, a
    # guard for obstacles beyond the training range (which the training obstacles themselves define), and
    # without the return pull, a guard that would hide a net's slow return (and that the tuning's adjoint
    # does not model), so that neither the states aggregated nor the kept net depend on them. The artifact
    # stores ``post``.
    train_post = replace(post, far_gate=False, return_past_obstacle=False)
    data = training_data(primitive, demos, goal_init=target_goal, end=target_end)
    full_data = data
    row_stride = auto_row_stride(data.n * (2 if mirror else 1)) if row_stride == "auto" else int(row_stride)
    if row_stride > 1:
        keep = np.arange(0, data.n, int(row_stride))
        data = TrainingData(features=data.features[keep], targets=data.targets[keep], p=data.p[keep],
                            v=data.v[keep], clouds=data.clouds, duration=data.duration[keep],
                            demo_index=data.demo_index[keep])
    summary = {**_data_summary(baseline_demos, demos, data), "row_stride": row_stride}
    if algorithm == "rai2014":
        from .training.rai2014 import fit_rai2014_features

        check: dict[str, Any] | None = None  # no closed-loop selection for Rai-2014
        if callable(progress):
            progress(0.0, {"stage": "fitting rai2014"})
        phi = data.rai2014_features()
        model = fit_rai2014_features(phi, data.targets)
        pred = model.predict_features(phi)
        from .metrics import nmse

        metrics = {"nmse_train": nmse(pred, data.targets).tolist()}
        training = {"algorithm": "rai2014", "seed": seed, "data": summary, "target_goal": target_goal,
                    "target_end": target_end}
        if callable(progress):
            progress(1.0, {"stage": "done"})
    else:
        from .metrics import nmse as nmse_per_axis
        from .training.nn import split_indices, train_coupling_network

        o_max = np.array([c[:, 0].max() for c in data.clouds])[data.demo_index]
        fade_rows = post.fade(data.p[:, 0], o_max) if fade_aware else np.ones(data.n)
        X = data.features
        Y = fade_compensated(data.targets, data.p[:, 0], o_max, post) if fade_aware else data.targets
        test_fraction = float(train_options.pop("test_fraction", 0.2))
        # One hold-out of the demonstrated rows for every training below; a noisy copy of a row goes
        # with it (a copy of a test row in the fit set would leak it), closed-loop rows are fit rows.
        held_out = split_indices(data.n, (1.0 - test_fraction, test_fraction), np.random.default_rng([seed, 0]))[1]
        test_rows = held_out
        if augment:
            xa, ya = augment_states(primitive, demos, data, copies=augment, position_std=augment_std[0],
                                    velocity_std=augment_std[1], seed=seed, stiffness=augment_stiffness,
                                    size_jitter=augment_size)
            if fade_aware:  # at the unperturbed state: the noise (~1 cm) barely moves the fade
                ya = fade_compensated(ya, np.tile(data.p[:, 0], int(augment)), np.tile(o_max, int(augment)), post)
            X, Y = np.concatenate([X, xa]), np.concatenate([Y, ya])
            test_rows = np.concatenate([held_out + c * data.n for c in range(int(augment) + 1)])
        if far_scenes:  # fit rows: "far from the path, no coupling" (far_obstacle_rows)
            xf, yf = far_obstacle_rows(primitive, data, scenes=int(far_scenes), seed=seed, stride=row_stride,
                                       min_distance=float(far_distance[0]), max_distance=float(far_distance[1]))
            X, Y = np.concatenate([X, xf]), np.concatenate([Y, yf])
        if mirror:  # a mirrored test row stays a test row
            xm, ym = mirrored_rows(X, Y)
            test_rows = np.concatenate([test_rows, test_rows + len(X)])
            X, Y = np.concatenate([X, xm]), np.concatenate([Y, ym])
        n_cand = 1 if select == "first" else int(candidates)
        n_rounds = int(closed_loop_rounds)
        probing = bool(len(probe_shifts)) and n_cand > 1
        probe_summary: dict[str, Any] | None = None
        # Racing: each seed in turn runs rounds 0..screen; one that then nearly passes goes on at once,
        # otherwise the next seed gets its turn, and only the one nearest to passing runs the rest.
        screen = min(RACE_FROM_ROUND, n_rounds) if race and n_cand > 1 else n_rounds
        max_trainings = n_cand * (screen + 1) + n_rounds - screen
        near_passing = NEAR_PASSING * len(_setting_groups(demos))
        trainer = "adam" if algorithm == "nn-adam" else "lm"
        best: tuple[tuple, Any, dict[str, Any] | None, int] | None = None
        checks: list[dict[str, Any]] = []
        n_trained = 0

        def advance(cand: _Candidate) -> bool:
            """Train ``cand`` one more round (round 0: from scratch; later rounds: add its closed-loop rows
            and continue from its net), check it (``select="closed_loop"``); True if it passes."""
            nonlocal best, n_trained
            rnd = cand.round + 1
            prog: ProgressCallback | bool = progress if progress is not None else False
            if callable(progress):
                k = n_trained

                def prog(frac: float, info: dict[str, Any]) -> None:  # one bar over every training it may run
                    progress(min(1.0, (k + frac) / max_trainings), {**info, "candidate": cand.index, "round": rnd})
            if rnd == 0:
                result = train_coupling_network(X, Y, seed=cand.seed, algorithm=trainer, progress=prog,
                                                cancel=cancel, test_index=test_rows, **train_options)
            else:
                xc, yc = closed_loop_rows(primitive, demos, full_data, cand.result.coupling(), stride=row_stride,
                                          post=train_post, fade_aware=fade_aware, jitter=closed_loop_jitter,
                                          stiffness=closed_loop_stiffness)
                if mirror:
                    xm, ym = mirrored_rows(xc, yc)
                    xc, yc = np.concatenate([xc, xm]), np.concatenate([yc, ym])
                cand.X, cand.Y = np.concatenate([cand.X, xc]), np.concatenate([cand.Y, yc])
                result = train_coupling_network(cand.X, cand.Y, seed=cand.seed, algorithm=trainer,
                                                progress=prog, cancel=cancel, initial=cand.result.params,
                                                test_index=test_rows, **{**train_options, "restarts": 1})
            n_trained += 1
            cand.result, cand.round = result, rnd
            if select == "first":
                best = ((), result, None, cand.seed)
                return False
            check = closed_loop_check(primitive, demos, result.coupling(), clearance_margin=clearance_margin,
                                      goal_tolerance=goal_tolerance, post=train_post)
            cand.check = {"seed": cand.seed, "round": rnd, **{k: v for k, v in check.items() if k != "per_setting"}}
            checks.append(cand.check)
            # among nets that fail, the one nearest to passing: fewest failed settings, then the
            # smallest summed shortfall (a net that misses the goal by 1 cm more does not win by
            # clearing the obstacle by a few mm more), then the largest clearance
            cand.key = (not check["passed"], check["n_failed"], round(check["shortfall"], 4), -check["clearance_min"])
            if cand.best is None or cand.key < cand.best[0]:
                cand.best = (cand.key, result, check, rnd)
            if best is None or cand.key < best[0]:
                best = (cand.key, result, check, cand.seed)
            return bool(check["passed"])

        def probe(cand: _Candidate) -> None:
            """Probe ``cand``'s best round so far (:func:`probe_check`)."""
            assert cand.best is not None
            _, result, _, rnd = cand.best
            found = probe_check(primitive, demos, result.coupling(), shifts=probe_shifts, post=train_post)
            cand.probe = {"seed": cand.seed, "round": rnd, **{k: v for k, v in found.items() if k != "per_setting"}}

        pool: list[_Candidate] = []
        leader: _Candidate | None = None
        passed = False
        for j in range(n_cand):
            cand = _Candidate(index=j, seed=int(seed) + 1000 * j, X=X, Y=Y)
            pool.append(cand)
            while cand.round < screen and not cand.passed:
                cand.passed = advance(cand)
            if probing:  # every candidate is screened: the probe decides between them
                probe(cand)
                continue
            if cand.passed:
                passed = True
                break
            if screen < n_rounds and cand.check["n_failed"] <= near_passing:
                leader = cand
                break
        if probing:
            # a probe hit counts as much as a training setting that fails the closed-loop check
            leader = min(pool, key=lambda c: (c.probe["hits"] + c.best[2]["n_failed"], c.best[0]))
            if screen < n_rounds:  # raced: only the probe's choice runs the remaining rounds
                for cand in pool:
                    if cand is not leader:
                        cand.check["raced_out"] = True
                while leader.round < n_rounds and not leader.passed:
                    leader.passed = advance(leader)
                probe(leader)
            assert leader.best is not None
            best = (leader.best[0], leader.best[1], leader.best[2], leader.seed)
            probe_summary = {"shifts": [float(d) for d in probe_shifts], "raced": screen < n_rounds,
                             "candidates": [c.probe for c in pool]}
        elif not passed and screen < n_rounds:
            leader = leader or min(pool, key=lambda c: c.key)
            for cand in pool:
                if cand is not leader:
                    cand.check["raced_out"] = True
            while leader.round < n_rounds and not passed:
                passed = advance(leader)
        assert best is not None
        _, result, check, kept_seed = best
        tuning_summary: dict[str, Any] | None = None
        if tuning.steps and check is not None and not check["passed"]:
            result, check, tuning_summary = _tune_kept_net(
                result, check, primitive, demos, data, tuning, post=train_post, cancel=cancel,
                clearance_margin=clearance_margin, goal_tolerance=goal_tolerance,
                progress=progress, done=n_trained / max_trainings,
                parallel=train_options.get("num_threads") != 1)  # one thread asked for: the tuning's too
        # The far gate's range: every row a round trained on, held-out and closed-loop rows included
        # (the input scaling saw round 0's fit rows only).
        seen = np.concatenate([X, *(c.X for c in pool)])
        result.params.metadata = {**result.params.metadata, "feature_min": seen.min(axis=0).tolist(),
                                  "feature_max": seen.max(axis=0).tolist()}
        model = result.coupling()
        s = result.summary()
        metrics: dict[str, Any] = {"nmse_train": s["nmse_train"], "nmse_test": s["nmse_test"],
                                   "accepted": s["accepted"]}
        if augment or closed_loop_rounds or fade_aware:
            # The trainer's split mixes demonstrated and extra rows, and with fade_aware its targets are
            # not C_t: report the NMSE of the coupling the unroll gets (the faded output) against C_t on
            # the demonstrated rows of each part.
            for part, idx in (("train", result.train_index), ("test", result.test_index)):
                clean = idx[idx < data.n]
                pred = result.params.forward(data.features[clean]) * fade_rows[clean, None]
                metrics[f"nmse_{part}"] = nmse_per_axis(pred, data.targets[clean]).tolist()
            metrics["nmse_trainer"] = {"train": s["nmse_train"], "test": s["nmse_test"]}
        training = {"algorithm": algorithm, "seed": seed, "data": summary, "result": s, "select": select,
                    "target_goal": target_goal, "target_end": target_end, "fade_aware": bool(fade_aware),
                    "closed_loop_rounds": int(closed_loop_rounds), "mirror": bool(mirror),
                    "far_scenes": int(far_scenes), "far_distance": [float(d) for d in far_distance],
                    "augment": {"copies": int(augment), "std": list(map(float, augment_std)),
                                "stiffness": float(augment_stiffness), "size_jitter": float(augment_size)}}
        if check is not None:
            metrics["closed_loop"] = {k: v for k, v in check.items() if k != "per_setting"}
            training["closed_loop_candidates"] = checks
            training["kept_seed"] = kept_seed
        if probe_summary is not None:
            training["probe"] = probe_summary
        if tuning_summary is not None:
            training["unroll_tuning"] = tuning_summary
    training["warnings"] = training_warnings(primitive, baseline_demos, demos, check,
                                             clearance_margin=clearance_margin, goal_tolerance=goal_tolerance)
    return ModelArtifact.from_model(name or f"{algorithm}-seed{seed}", model, primitive, training=training,
                                    metrics=metrics, post_processing=post)


def _unroll_tuning_options(value: int | dict[str, Any] | UnrollTuning) -> UnrollTuning:
    """``train_from_demonstrations``'s ``unroll_tuning`` as :class:`UnrollTuning` (0 steps = off)."""
    from .training.unroll_tuning import UnrollTuning  # torch: imported only where a net is trained
    if isinstance(value, UnrollTuning):
        return value
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(UnrollTuning.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unroll_tuning takes {sorted(UnrollTuning.__dataclass_fields__)}, not {unknown}")
        return UnrollTuning(**value)
    if isinstance(value, bool):  # True: the default options, False: off
        return UnrollTuning() if value else UnrollTuning(steps=0)
    if not isinstance(value, int | np.integer):
        raise ValueError(f"unroll_tuning must be true, false, a number of steps or a dict of options, got {value!r}")
    return UnrollTuning(steps=int(value))


def _tune_kept_net(result: Any, check: dict[str, Any], primitive: Primitive, demos: Sequence[Demonstration],
                   data: TrainingData, tuning: UnrollTuning, *, post: PostProcessing,
                   cancel: Callable[[], bool] | None, clearance_margin: float, goal_tolerance: float,
                   progress: ProgressCallback | bool | None, done: float, parallel: bool = True
                   ) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """Tune the kept net through its unroll (:func:`~reactive_dmp.training.unroll_tuning.tune_through_unroll`)
    on the training settings; returns the (possibly unchanged) result, its closed-loop check and a summary."""
    from .coupling import NeuralCoupling
    from .training.unroll_tuning import tune_through_unroll

    checks: dict[int, dict[str, Any]] = {}

    def score(params: Any) -> tuple:
        """Fewest settings that touch their obstacle, then fewest failing the check, then the shortfall and the
        worst goal: a net that reaches the goal on more settings never wins by touching an obstacle more often."""
        found = closed_loop_check(primitive, demos, NeuralCoupling(params), clearance_margin=clearance_margin,
                                  goal_tolerance=goal_tolerance, post=post)
        checks[id(params)] = found
        touching = sum(v["clearance"] <= clearance_margin or v["d_n"] <= 0.0 for v in found["per_setting"].values())
        return (touching, found["n_failed"], round(found["shortfall"], 4), round(found["goal_max"], 5))

    frame = primitive.frame
    settings = [(frame.points_to_local(demos[group[0]].obstacles[0].points()),
                 [float(demos[k].duration) for k in group], demos[group[0]].obstacles[0])
                for group in _setting_groups(demos).values()]
    bar = None
    report: Callable[[float, dict[str, Any]], None] | None = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=tuning.steps, unit="step", desc="unroll tuning", leave=False)

        def report(frac: float, info: dict[str, Any]) -> None:
            bar.update(1)
    elif callable(progress):
        def report(frac: float, info: dict[str, Any]) -> None:
            progress(min(1.0, done), info)
    # the anchor rows: every demonstrated row the fit saw, thinned to a few thousand
    anchor = data.features[:: max(1, data.n // 4000)]
    try:
        tuned, summary = tune_through_unroll(result.params, primitive, settings, anchor, score, options=tuning,
                                             post=post, progress=report, cancel=cancel, parallel=parallel,
                                             good_enough=lambda key: key[0] == 0 and key[1] == 0)
    finally:
        if bar is not None:
            bar.close()
    if tuned is result.params:
        return result, check, summary
    return replace(result, params=tuned), checks[id(tuned)], summary


#: Per-demo notes a training warning lists by name before it only counts the rest.
_NAMED_IN_WARNING = 5
#: m; a baseline reach this far from the primitive's start or goal (their mean) is another movement:
#: people repeat one reach to within 1-3 cm (the synthetic demonstrator: 3 mm per axis)
BASELINE_SPREAD_M = 0.05


def training_warnings(primitive: Primitive, baseline_demos: Sequence[Demonstration],
                      demos: Sequence[Demonstration], check: dict[str, Any] | None, *,
                      tol: float = BASELINE_TOLERANCE_M, clearance_margin: float = 0.005,
                      goal_tolerance: float = 0.02) -> list[str]:
    """What a user must know about a model that trained without error (the artifact keeps them under
    ``training["warnings"]``; a REST job shows them in its ``info``).

    - Avoidance demonstrations that start or end more than ``tol`` m from the baseline primitive's
      start or goal (:func:`reactive_dmp.demos.check_against_baseline`), and baseline ones more than
      :data:`BASELINE_SPREAD_M`: the coupling term is learned relative to the baseline's start and
      goal, so a baseline mixed from several tasks' reaches, or avoidance demos of another task,
      teach it the wrong movement.
    - The closed-loop check on the training settings (``check``, :func:`closed_loop_check`) failed:
      the model does not clear, or does not reach the goal on, obstacles it was shown.
    """
    out: list[str] = []
    # The primitive is the baseline reaches' mean: two tasks 15 cm apart leave each reach 7.5 cm from it
    for what, group, limit in (("baseline", baseline_demos, BASELINE_SPREAD_M), ("avoidance", demos, tol)):
        far = [(d, m) for d in group
               if (m := check_against_baseline(d, primitive.start, primitive.goal, tol=limit))]
        if far:
            named = "; ".join(m[0] for _, m in far[:_NAMED_IN_WARNING])
            more = f"; and {len(far) - _NAMED_IN_WARNING} more" if len(far) > _NAMED_IN_WARNING else ""
            out.append(f"{len(far)} of {len(group)} {what} demonstrations start or end more than {limit * 100:g} cm "
                       f"from the baseline primitive's start {np.round(primitive.start, 4).tolist()} / goal "
                       f"{np.round(primitive.goal, 4).tolist()}, so they show another movement than the one "
                       f"the model plans: {named}{more}")
    if check is not None and not check.get("passed", True):
        failed = {k: v for k, v in check.get("per_setting", {}).items() if v.get("failed")}
        worst = sorted(failed.items(), key=lambda kv: -kv[1]["shortfall"])[:_NAMED_IN_WARNING]
        detail = "; ".join(f"setting {k}: clearance {v['clearance'] * 100:.1f} cm, d_n {v['d_n']:.2f}, goal "
                           f"{v['goal'] * 100:.1f} cm" for k, v in worst)
        more = (f"; and {len(failed) - len(worst)} more (all in the card's metrics.closed_loop.failed_settings)"
                if len(failed) > len(worst) else "")
        out.append(f"the closed-loop check fails on {check['n_failed']} of {len(check.get('per_setting', {}))} "
                   f"training settings (an unroll within {clearance_margin * 1000:g} mm of the obstacle's "
                   f"surface, inside its virtual sphere, or ending more than {goal_tolerance * 100:g} cm from the "
                   f"goal), the farthest from passing first: {detail}{more}")
    return out


def closed_loop_check(primitive: Primitive, demos: Sequence[Demonstration], model: Any, *,
                      clearance_margin: float = 0.005, goal_tolerance: float = 0.02,
                      post: PostProcessing | None = None) -> dict[str, Any]:
    """Unroll ``model`` in closed loop on the settings of ``demos`` (training data only).

    Per setting (the distinct obstacles among the demos): one unroll from the baseline start to its
    goal per demo duration (as the per-setting experiment scores them), the paper's post-processing.
    A setting fails when the smallest true-surface clearance (``signed_distance``, m) is at most
    ``clearance_margin`` or when the paper's normalised virtual-sphere distance d_n is <= 0, or when
    an unroll ends farther than ``goal_tolerance`` (m) from the goal.

    Returns ``passed``, ``n_failed``, ``failed_settings`` (their names, in the demos' order),
    ``shortfall`` (m, summed over the settings: how far each is
    from passing, as surface clearance below the margin + virtual-sphere depth (-d_n r) + distance
    to the goal beyond the tolerance), ``clearance_min`` (m), ``d_n_min``, ``goal_max`` (m) and
    ``per_setting`` (setting -> the same numbers).
    """
    from .metrics import normalized_distance, virtual_sphere
    from .planning import rollout

    groups = _setting_groups(demos)
    obstacles = {key: demos[group[0]].obstacles[0] for key, group in groups.items()}
    points = {key: ob.points() for key, ob in obstacles.items()}
    # One rollout for all settings whose obstacles have as many points (each scene with its own): a
    # batch large enough for the compiled unroll's threads, instead of one small rollout per setting.
    by_size: dict[int, list[str]] = {}
    for key, pts in points.items():
        by_size.setdefault(pts.shape[0], []).append(key)
    per_unsorted: dict[str, dict[str, float]] = {}
    for keys in by_size.values():
        dur = np.array([float(demos[k].duration) for key in keys for k in groups[key]])
        cloud = np.concatenate([np.broadcast_to(points[key], (len(groups[key]), *points[key].shape)) for key in keys])
        ro = rollout(primitive, starts=np.broadcast_to(primitive.start, (dur.size, 3)),
                     goals=np.broadcast_to(primitive.goal, (dur.size, 3)), durations=dur,
                     obstacle_points=[cloud], model=model, post=post)
        valid = np.arange(ro.positions.shape[1])[None, :] < ro.n_steps[:, None]
        finals = ro.final_positions()
        first = 0
        for key in keys:
            rows = slice(first, first + len(groups[key]))
            first = rows.stop
            ob, pts = obstacles[key], points[key]
            clear = np.where(valid[rows], ob.signed_distance(ro.positions[rows]), np.inf).min()
            c, r = virtual_sphere(pts)
            dn = np.where(valid[rows], normalized_distance(ro.positions[rows], c, r), np.inf).min()
            goal = float(np.linalg.norm(finals[rows] - primitive.goal, axis=1).max())
            # how far (m) the setting is from passing: surface clearance, virtual-sphere depth, goal
            shortfall = max(0.0, clearance_margin - clear) + max(0.0, -dn) * r + max(0.0, goal - goal_tolerance)
            per_unsorted[key] = {"clearance": float(clear), "d_n": float(dn), "goal": goal,
                                 "shortfall": float(shortfall),
                                 "failed": bool(clear <= clearance_margin or dn <= 0.0 or goal > goal_tolerance)}
    per = {key: per_unsorted[key] for key in groups}  # the demos' order
    failed = [key for key, v in per.items() if v["failed"]]
    return {"passed": not failed, "n_failed": len(failed), "failed_settings": failed,
            "shortfall": float(sum(v["shortfall"] for v in per.values())),
            "clearance_min": float(min(v["clearance"] for v in per.values())),
            "d_n_min": float(min(v["d_n"] for v in per.values())),
            "goal_max": float(max(v["goal"] for v in per.values())), "per_setting": per}


def _check_probe_shifts(shifts: Sequence[float]) -> None:
    try:
        values = [float(d) for d in shifts]
    except (TypeError, ValueError):
        raise ValueError(f"probe_shifts must be a sequence of distances in m, got {shifts!r}") from None
    if any(not np.isfinite(d) or d <= 0 for d in values):
        raise ValueError(f"probe_shifts must be positive finite distances (m), got {values}")


def probe_check(primitive: Primitive, demos: Sequence[Demonstration], model: Any, *, shifts: Sequence[float],
                post: PostProcessing | None = None) -> dict[str, Any]:
    """How ``model`` copes with the training obstacles moved a little: a generalisation probe that needs
    no demonstrations of the moved obstacles.

    Each setting of ``demos`` (its obstacle) is moved by each distance in ``shifts`` (m) along local
    +y, -y, +z and -z, and unrolled once from the baseline start to its goal at the setting's median
    demonstration duration with ``post``. A probe is hit when the paper's normalised distance to the
    moved obstacle's virtual sphere (REFERENCE §8) reaches 0.

    Returns ``hits``, ``n`` (probes), ``d_n_min`` and ``per_setting`` (setting -> hits).
    """
    from .metrics import normalized_distance, virtual_sphere
    from .planning import rollout

    _check_probe_shifts(shifts)
    frame = primitive.frame
    offsets = [direction * float(d) for d in shifts for direction in SIDE_SHIFTS]
    clouds, durations, owners = [], [], []
    for key, group in _setting_groups(demos).items():
        pts = _single_obstacle_points(demos[group[0]])
        duration = float(np.median([float(demos[k].duration) for k in group]))
        for off in offsets:
            clouds.append(pts + frame.vectors_to_world(off))
            durations.append(duration)
            owners.append(key)
    clouds_w = np.stack(clouds)
    n = clouds_w.shape[0]
    ro = rollout(primitive, starts=np.broadcast_to(primitive.start, (n, 3)),
                 goals=np.broadcast_to(primitive.goal, (n, 3)), durations=np.asarray(durations),
                 obstacle_points=[clouds_w], model=model, post=post)
    d_n = np.array([normalized_distance(ro.positions[s, :ro.n_steps[s]], *virtual_sphere(clouds_w[s])).min()
                    for s in range(n)])
    per: dict[str, int] = {}
    for key, dn in zip(owners, d_n, strict=True):
        per[key] = per.get(key, 0) + int(dn <= 0.0)
    return {"hits": int((d_n <= 0.0).sum()), "n": int(n), "d_n_min": float(d_n.min()), "per_setting": per}


def evaluate_unseen(artifact: ModelArtifact) -> dict[str, Any]:
    """The 63-sphere unseen-settings benchmark (REFERENCE §8) for an artifact: the summary dict, with
    ``reach_m``, the primitive's start-goal distance."""
    from .experiments.unseen import run_unseen

    prim = artifact.primitive
    summary = run_unseen(prim, artifact.coupling_model(), post=artifact.post_processing).summary()
    return {**summary, "reach_m": prim.amplitude}


def misses_goal(summary: dict[str, Any]) -> str | None:
    """Why an unseen-benchmark summary's plans do not reach the goal (non-finite, or a plan ending
    farther than :func:`reactive_dmp.planning.goal_miss_allowed` of ``reach_m`` from it), or None
    where they do."""
    from .planning import goal_miss_reason

    worst = float(summary.get("goal_distance_max", float("nan")))
    if not np.isfinite(worst) or not np.isfinite(float(summary.get("obstacle_distance_min", float("nan")))):
        return "its plans are not finite"
    reach = summary.get("reach_m")
    return None if reach is None else goal_miss_reason("a plan", worst, float(reach))


def beats(candidate: dict[str, Any], incumbent: dict[str, Any] | None) -> bool:
    """Whether one unseen-benchmark summary beats another: a model whose plans miss the goal
    (:func:`misses_goal`) never beats one whose plans reach it (steering far from everything clears
    every sphere); then fewer hits, then a larger closest approach."""
    if misses_goal(candidate) is not None:
        return False
    if incumbent is None or misses_goal(incumbent) is not None:
        return True
    if candidate["hits"] != incumbent["hits"]:
        return candidate["hits"] < incumbent["hits"]
    return candidate["obstacle_distance_min"] > incumbent["obstacle_distance_min"]
