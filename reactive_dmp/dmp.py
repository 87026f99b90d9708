"""Discrete DMPs: the reference formulation (REFERENCE §1), fitting, targets and batched unrolls.

Notation (one home for the DMP equations in this project; all vectors are in the DMP's local frame):

* ``tau_r = 0.5 / T`` (T = movement duration, s); explicit Euler with step ``dt``.
* canonical system, 2nd order (default): ``v' = tau_r * alpha_v * (beta_v * (0 - x) - v)``,
  ``x' = tau_r * v``, ``x0 = 1, v0 = 0``; 1st order (the paper's eq. 2): ``s' = -tau_r * alpha_s * s``.
* goal filter: ``g' = tau_r * alpha_g * (G - g)``, ``g0 = y0`` at unroll.
* transformation system: ``z' = tau_r * (alpha_z * (beta_z * (g - y) - z) + f + C_t)``, ``y' = tau_r * z``.
* forcing term: ``f = sum_i(psi_i * w_i) / sum_i(psi_i) * v`` (2nd order) or ``* s * a`` (1st order,
  ``a`` the ratio of start-goal distances, the paper's amplitude scaling).

One reference step, in this order: ``f`` from (x, v); ``y += yd * dt`` (old yd);
``zd = tau_r * (alpha_z * (beta_z * (g - y) - z) + f + C_t)`` (new y); ``ydd = tau_r * zd``;
``yd = tau_r * z`` (old z); ``z += zd * dt``; then x, v and g advance by explicit Euler. An unroll of
duration T has ``N = round(T / dt) + 1`` steps and records each step's output, so its first sample
is the start.
"""

from __future__ import annotations

import functools
import numbers
import threading
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .frames import FrameRule, LocalFrame, as_point

CanonicalOrder = Literal[1, 2]


@dataclass(frozen=True)
class DMPConfig:
    """Constants of the DMP (REFERENCE §1 defaults)."""

    alpha_z: float = 25.0
    beta_z: float = 6.25
    alpha_g: float = 12.5
    alpha_v: float = 25.0
    beta_v: float = 6.25
    alpha_s: float = 25.0 / 3.0
    n_basis: int = 25
    dt: float = 1.0 / 300.0
    canonical_order: CanonicalOrder = 2
    scale_amplitude: bool = False

    def __post_init__(self) -> None:
        for name in ("alpha_z", "beta_z", "alpha_g", "alpha_v", "beta_v", "alpha_s"):
            value = getattr(self, name)
            # a negative or zero gain makes the spring push away from the goal, or never pull
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
            object.__setattr__(self, name, float(value))  # frozen; a numpy float32 would not save as JSON
        if self.canonical_order not in (1, 2):
            raise ValueError(f"canonical_order must be 1 or 2, got {self.canonical_order}")
        if self.n_basis < 2:
            raise ValueError(f"n_basis must be at least 2, got {self.n_basis}")
        check_dt(self.dt)

    @classmethod
    def paper(cls, **kw: float) -> DMPConfig:
        """The paper's variant: 1st-order canonical system with amplitude scaling (eq. 1-3)."""
        return cls(canonical_order=1, scale_amplitude=True, **kw)  # type: ignore[arg-type]

    def basis(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Basis centres ``c`` (K,) in phase and precisions ``D`` (K,) (computed once per config)."""
        return _basis(self)


@functools.lru_cache(maxsize=64)
def _basis(cfg: DMPConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    t = np.linspace(0.0, 0.5, cfg.n_basis)
    if cfg.canonical_order == 2:
        h = cfg.alpha_v / 2.0  # the 2nd-order system is critically damped: x = (1 + h t) e^{-h t}
        c = (1.0 + h * t) * np.exp(-h * t)
    else:
        c = np.exp(-cfg.alpha_s * t)
    d = 1.0 / (0.55 * np.diff(c)) ** 2
    d = np.append(d, d[-1])
    c.setflags(write=False)  # shared by every caller through the cache
    d.setflags(write=False)
    return c, d


def tau_reciprocal(duration: ArrayLike) -> NDArray[np.float64]:
    """``tau_r = 0.5 / T`` for durations T (s); raises ValueError for non-positive T."""
    t = np.asarray(duration, dtype=float)
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise ValueError(f"duration must be positive and finite, got {t.tolist()}")
    return 0.5 / t


#: Range of the integration step dt, s: below it an unroll takes millions of steps (1e-7 s made one
#: plan 1.6e7), above it the explicit Euler scheme needs movements of several seconds (see below).
DT_RANGE = (1e-4, 0.1)

#: Largest ``tau_r * alpha * dt`` allowed for the fastest rate alpha of the DMP (:func:`min_duration`).
#: Explicit Euler on the critically damped transformation system (double eigenvalue ``-tau_r*alpha_z/2``)
#: diverges beyond 4 and the goal filter beyond 2; 1 keeps a factor of 2 or more and at least
#: ``alpha/2 + 1`` steps a movement (13 with the defaults). The paper's T = 1.6 s at 300 Hz is at 0.026.
MAX_RATE_DT = 1.0


def check_dt(dt: float) -> float:
    """``dt`` as a float; ValueError unless it lies in :data:`DT_RANGE`."""
    lo, hi = DT_RANGE
    d = float(dt)
    if not (np.isfinite(d) and lo <= d <= hi):
        raise ValueError(f"dt must lie in [{lo:g}, {hi:g}] s, got {dt}")
    return d


def min_duration(cfg: DMPConfig, dt: float | None = None) -> float:
    """Shortest movement duration T (s) an unroll at step ``dt`` (default ``cfg.dt``) accepts:
    ``tau_r * max(alpha_z, alpha_g, alpha_v or alpha_s) * dt <= MAX_RATE_DT`` with ``tau_r = 0.5 / T``."""
    dt = cfg.dt if dt is None else float(dt)
    return 0.5 * _fastest_rate(cfg) * dt / MAX_RATE_DT


def _fastest_rate(cfg: DMPConfig) -> float:
    return max(cfg.alpha_z, cfg.alpha_g, cfg.alpha_v if cfg.canonical_order == 2 else cfg.alpha_s)


def check_durations(cfg: DMPConfig, duration: ArrayLike, dt: float | None = None) -> NDArray[np.float64]:
    """``tau_r = 0.5 / T`` (:func:`tau_reciprocal`) after checking that every T is long enough for the
    explicit Euler scheme at step ``dt`` (:func:`min_duration`); ValueError saying the minimum if not.
    Used by :func:`reactive_dmp.planning.rollout` and :class:`reactive_dmp.planning.DMPController`."""
    tau_r = tau_reciprocal(duration)
    dt = cfg.dt if dt is None else float(dt)
    t_min = min_duration(cfg, dt)
    t = np.asarray(duration, dtype=float)
    if np.any(t < t_min * (1 - 1e-9)):
        raise ValueError(f"duration {float(t.min()):g} s is too short for dt = {dt:.6g} s: the DMP's explicit Euler "
                         f"unroll needs T >= {t_min:.4g} s (tau_r * alpha * dt <= {MAX_RATE_DT:g}, tau_r = 0.5 / T, "
                         f"alpha = {_fastest_rate(cfg):g})")
    return tau_r


def n_steps(duration: float, dt: float) -> int:
    """Number of samples of an unroll of ``duration`` s at step ``dt`` s (start included)."""
    return int(round(duration / dt)) + 1


def _phase_weights(cfg: DMPConfig, x: NDArray, v: NDArray) -> NDArray:
    """Normalised, phase-modulated basis activations (S, K): f = weights @ w.T."""
    c, d = cfg.basis()
    psi = np.exp(-0.5 * d * (x[:, None] - c) ** 2)
    gate = v if cfg.canonical_order == 2 else x
    return psi * (gate / psi.sum(axis=1))[:, None]


@dataclass
class Primitive:
    """A Cartesian position DMP learned in its own local frame.

    Attributes:
        weights: (3, K) forcing-term weights, local frame.
        duration: T of the demonstrations, s.
        start, goal: (3,) the demonstrations' mean start and goal, world frame, m.
        frame_rule: how the local frame is built from start and goal ("reference", "paper" or
            "identity"; "identity" means no local frame).
        config: the DMP constants.
    """

    weights: NDArray[np.float64]
    duration: float
    start: NDArray[np.float64]
    goal: NDArray[np.float64]
    frame_rule: FrameRule = "reference"
    config: DMPConfig = field(default_factory=DMPConfig)

    def __post_init__(self) -> None:
        self.weights = np.asarray(self.weights, dtype=float)
        if self.weights.shape != (3, self.config.n_basis):
            raise ValueError(f"weights must have shape (3, {self.config.n_basis}), got {self.weights.shape}")
        if not np.all(np.isfinite(self.weights)):
            raise ValueError("weights must be finite")
        tau_reciprocal(self.duration)  # validates
        self.duration = float(self.duration)
        self.start = as_point(self.start, "start")
        self.goal = as_point(self.goal, "goal")
        _ = self.frame  # validates start != goal

    @property
    def frame(self) -> LocalFrame:
        """The local frame of the demonstrations' mean start and goal."""
        return LocalFrame.from_start_goal(self.start, self.goal, self.frame_rule)

    @property
    def amplitude(self) -> float:
        """Start-goal distance of the demonstrations, m (the denominator of the paper's ``a``)."""
        return float(np.linalg.norm(self.goal - self.start))

    def with_config(self, **changes: object) -> Primitive:
        return replace(self, config=replace(self.config, **changes))

    def to_json_dict(self) -> dict:
        cfg = self.config
        return {
            "format": "reactive_dmp.primitive/1",
            "weights": self.weights.tolist(), "duration": self.duration,
            "start": self.start.tolist(), "goal": self.goal.tolist(), "frame_rule": self.frame_rule,
            "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        }

    @classmethod
    def from_json_dict(cls, data: dict) -> Primitive:
        if not isinstance(data, dict) or data.get("format") != "reactive_dmp.primitive/1":
            raise ValueError("not a reactive_dmp.primitive/1 description")
        try:
            cfg = DMPConfig(**data.get("config", {}))
            return cls(weights=np.asarray(data["weights"], dtype=float), duration=float(data["duration"]),
                       start=np.asarray(data["start"], dtype=float), goal=np.asarray(data["goal"], dtype=float),
                       frame_rule=data.get("frame_rule", "reference"), config=cfg)
        except KeyError as exc:
            raise ValueError(f"primitive description lacks field {exc.args[0]!r}") from exc
        except TypeError as exc:
            raise ValueError(f"invalid primitive description: {exc}") from exc


#: Largest entry-wise difference (rotation, m) allowed between a stored local-frame transform and the
#: frame rebuilt from start and goal (the authors' files agree to ~1e-15; text rounding stays far below).
FRAME_TOLERANCE = 1e-6


def load_authors_primitive(directory: str | Path) -> Primitive:
    """Load a primitive in the authors' ``learned_prims_params/position/primK/`` layout.

    Files (whitespace-separated text): ``w`` (3 x K), ``tau`` (s), ``start_global``, ``goal_global``
    (m, world), ``canonical_sys_order``, ``ctraj_local_coordinate_frame_selection`` (0 none, 1 the
    reference blend, 2 the paper's rule). The local frame follows from start, goal and that rule;
    ``T_local_to_global_H`` / ``T_global_to_local_H``, where present, must agree with it.
    """
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"primitive directory {str(d)!r} does not exist")

    def read(name: str) -> NDArray[np.float64]:
        path = d / name
        if not path.is_file():
            raise ValueError(f"primitive directory {str(d)!r} lacks {name!r}")
        try:
            with warnings.catch_warnings():  # an empty file: numpy warns and returns no numbers
                warnings.simplefilter("ignore", UserWarning)
                values = np.atleast_1d(np.loadtxt(path, dtype=float))
        except ValueError as exc:
            raise ValueError(f"{name}: not a numeric table ({exc})") from exc
        if values.size == 0:
            raise ValueError(f"primitive file {str(path)!r} holds no numbers")
        return values

    w = np.atleast_2d(read("w"))
    order = int(read("canonical_sys_order")[0]) if (d / "canonical_sys_order").is_file() else 2
    sel = int(read("ctraj_local_coordinate_frame_selection")[0]) \
        if (d / "ctraj_local_coordinate_frame_selection").is_file() else 1
    rules: dict[int, FrameRule] = {0: "identity", 1: "reference", 2: "paper"}
    if sel not in rules:
        raise ValueError(f"unsupported local frame selection {sel} (supported: {sorted(rules)})")
    cfg = DMPConfig(n_basis=w.shape[1], canonical_order=order)  # type: ignore[arg-type]
    prim = Primitive(weights=w, duration=float(read("tau")[0]), start=read("start_global"),
                     goal=read("goal_global"), frame_rule=rules[sel], config=cfg)
    # w lives in the local frame; the frame is rebuilt from start and goal by the selection rule, so a
    # stored transform that says otherwise means w would be read in the wrong frame
    frame = prim.frame
    h_l2g = np.eye(4)
    h_l2g[:3, :3], h_l2g[:3, 3] = frame.rotation, frame.origin
    for name, expected in (("T_local_to_global_H", h_l2g), ("T_global_to_local_H", np.linalg.inv(h_l2g))):
        if not (d / name).is_file():
            continue
        stored = read(name)
        if stored.shape != (4, 4):
            raise ValueError(f"{name}: expected a 4 x 4 matrix, got shape {stored.shape}")
        err = float(np.abs(stored - expected).max())
        if not err <= FRAME_TOLERANCE:
            raise ValueError(f"{name} differs from the local frame that ctraj_local_coordinate_frame_selection={sel} "
                             f"gives for start_global and goal_global (by up to {err:.3g}); the weights w would "
                             "be used in another frame than they were learned in")
    return prim


# --- fitting ------------------------------------------------------------------------------------------


#: Largest deviation of a :class:`Trajectory`'s time steps from their mean, as a fraction of the mean:
#: the fit integrates the phase with one step (the mean), so uneven stamps would be read at wrong phases.
#: Resampled demonstrations (reactive_dmp.demos.preprocess) are even to rounding (~1e-13).
TIME_STEP_TOLERANCE = 0.01


def time_step_spread(t: ArrayLike) -> float:
    """Largest deviation of the steps of (N,) increasing times ``t`` from their mean, as a fraction of it."""
    steps = np.diff(np.asarray(t, dtype=float))
    mean = float(np.mean(steps))
    return float(np.max(np.abs(steps - mean))) / mean


@dataclass(frozen=True)
class Trajectory:
    """A sampled end-effector trajectory, world frame.

    Attributes:
        t: (N,) time stamps, s, strictly increasing and evenly spaced (steps within
            :data:`TIME_STEP_TOLERANCE` of their mean, else ValueError).
        positions, velocities, accelerations: (N, 3) in m, m/s, m/s^2.
    """

    t: NDArray[np.float64]
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    accelerations: NDArray[np.float64]

    @classmethod
    def from_positions(cls, t: ArrayLike, positions: ArrayLike) -> Trajectory:
        """Derivatives by second-order finite differences (``numpy.gradient``)."""
        t = np.asarray(t, dtype=float)
        y = np.asarray(positions, dtype=float)
        yd = np.gradient(y, t, axis=0)
        return cls(t, y, yd, np.gradient(yd, t, axis=0))

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1 or t.size < 3:
            raise ValueError(f"trajectory time must be a vector of at least 3 samples, got shape {t.shape}")
        for name in ("positions", "velocities", "accelerations"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != (t.size, 3):
                raise ValueError(f"trajectory {name} must have shape ({t.size}, 3), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"trajectory {name} contains NaN or Inf")
            object.__setattr__(self, name, arr)
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError("trajectory time must be finite and strictly increasing")
        spread = time_step_spread(t)
        if spread > TIME_STEP_TOLERANCE:
            steps = np.diff(t)
            mean = float(np.mean(steps))
            raise ValueError(
                f"trajectory time stamps must be evenly spaced (the fit uses one step, their mean {mean:.6g} s): "
                f"steps range from {steps.min():.6g} to {steps.max():.6g} s, up to {100 * spread:.3g} % off the mean "
                f"(at most {100 * TIME_STEP_TOLERANCE:g} % allowed); resample the samples first, e.g. with the "
                "resample step of reactive_dmp.demos.preprocess (preprocess(demo), or resample_uniform(t, positions))")
        object.__setattr__(self, "t", t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def dt(self) -> float:
        return float(np.mean(np.diff(self.t)))


def _simulate_phase_goal(cfg: DMPConfig, n: int, dt: float, tau_r: float, g0: NDArray, goal: NDArray):
    """Phase (x, v) (n,) and goal g (n, 3) along a demonstration, by the unroll's Euler scheme."""
    x = np.empty(n)
    v = np.empty(n)
    g = np.empty((n, 3))
    xs, vs, gs = 1.0, 0.0, g0.astype(float).copy()
    for i in range(n):
        x[i], v[i], g[i] = xs, vs, gs
        if cfg.canonical_order == 2:
            xd = tau_r * vs
            vd = tau_r * cfg.alpha_v * (cfg.beta_v * (0.0 - xs) - vs)
            xs, vs = xs + xd * dt, vs + vd * dt
        else:
            xs = xs - tau_r * cfg.alpha_s * xs * dt
            vs = 0.0
        gs = gs + tau_r * cfg.alpha_g * (goal - gs) * dt
    if cfg.canonical_order == 1:
        v[:] = 0.0
    return x, v, g


GoalInit = Literal["reference", "unroll"]


def _transform_terms(cfg: DMPConfig, traj_local: tuple[NDArray, NDArray, NDArray], duration: float,
                     dt: float, goal: NDArray, goal_init: GoalInit = "reference"):
    """Phase, goal trajectory and the spring-damper residual ``a/tau_r^2 - alpha_z(beta_z(g-y) - yd/tau_r)``.

    ``goal_init``: the goal filter's g0, "reference" (the target is continuous at t = 0, REFERENCE §1)
    or "unroll" (g0 = y0, as an unroll starts it).
    """
    y, yd, ydd = traj_local
    tau_r = float(tau_reciprocal(duration))
    if goal_init == "reference":
        g0 = ((ydd[0] / tau_r**2) / cfg.alpha_z + yd[0] / tau_r) / cfg.beta_z + y[0]
    elif goal_init == "unroll":
        g0 = y[0]
    else:
        raise ValueError(f"goal_init must be 'reference' or 'unroll', got {goal_init!r}")
    x, v, g = _simulate_phase_goal(cfg, y.shape[0], dt, tau_r, g0, goal)
    residual = ydd / tau_r**2 - cfg.alpha_z * (cfg.beta_z * (g - y) - yd / tau_r)
    return x, v, residual


def fit_primitive(
    demos: Sequence[Trajectory], *, config: DMPConfig | None = None, frame_rule: FrameRule = "reference",
    regularization: float = 1e-10,
) -> Primitive:
    """Fit forcing-term weights to one or many demonstrations (REFERENCE §1).

    Each demonstration is expressed in its own local frame (its own start and goal) with its own
    duration; the weights solve the per-basis weighted least squares over all stacked samples.

    Returns:
        A primitive whose start, goal and duration are the demonstrations' means (world frame).
    """
    cfg = config or DMPConfig()
    if len(demos) == 0:
        raise ValueError("fit_primitive needs at least one demonstration")
    c, d = cfg.basis()
    num = np.zeros((3, cfg.n_basis))
    den = np.zeros(cfg.n_basis)
    for k, demo in enumerate(demos):
        if not isinstance(demo, Trajectory):
            raise ValueError(f"demonstration {k} must be a Trajectory, got {type(demo).__name__}")
    distances = [float(np.linalg.norm(demo.positions[-1] - demo.positions[0])) for demo in demos]
    mean_distance = float(np.mean(distances))
    for demo, distance in zip(demos, distances, strict=True):
        frame = LocalFrame.from_start_goal(demo.positions[0], demo.positions[-1], frame_rule)
        local = (frame.points_to_local(demo.positions), frame.vectors_to_local(demo.velocities),
                 frame.vectors_to_local(demo.accelerations))
        x, v, residual = _transform_terms(cfg, local, demo.duration, demo.dt, local[0][-1])
        # Locally weighted regression per basis function: f_t ~ w_i * gate, weighted by psi_i.
        psi = np.exp(-0.5 * d * (x[:, None] - c) ** 2)  # (N, K)
        gate = v if cfg.canonical_order == 2 else x
        if cfg.scale_amplitude:
            gate = gate * (distance / mean_distance)
        num += ((psi * gate[:, None]).T @ residual).T
        den += (psi * gate[:, None] ** 2).sum(axis=0)
    weights = num / (den + regularization)
    starts = np.mean([demo.positions[0] for demo in demos], axis=0)
    goals = np.mean([demo.positions[-1] for demo in demos], axis=0)
    duration = float(np.mean([demo.duration for demo in demos]))
    return Primitive(weights=weights, duration=duration, start=starts, goal=goals, frame_rule=frame_rule,
                     config=cfg)


def coupling_term_targets(
    primitive: Primitive, demo: Trajectory, *, frame: LocalFrame | None = None, goal_init: GoalInit = "reference",
) -> tuple[NDArray[np.float64], tuple[NDArray, NDArray, NDArray]]:
    """The coupling term a demonstration implies relative to the baseline (REFERENCE §3, paper eq. 7).

    ``C_t = a/tau_r^2 - alpha_z*(beta_z*(g - y) - v/tau_r) - f_baseline(x, v)`` with G the baseline's
    goal and the demonstration's own duration; the goal filter starts at g0 (``goal_init``).

    Args:
        primitive: the baseline primitive.
        demo: an avoidance demonstration (world frame).
        frame: local frame to use; default the primitive's own frame.
        goal_init: "reference" (g0 from the demonstration's own first state, the reference's rule) or
            "unroll" (g0 = y0, as the unroll starts it; see ``reactive_dmp.learning.coupling_targets``).

    Returns:
        C_t (N, 3), local frame, and the demonstration's (positions, velocities, accelerations) in that
        local frame, each (N, 3).
    """
    cfg = primitive.config
    frame = frame or primitive.frame
    local = (frame.points_to_local(demo.positions), frame.vectors_to_local(demo.velocities),
             frame.vectors_to_local(demo.accelerations))
    goal_local = frame.points_to_local(primitive.goal)
    x, v, residual = _transform_terms(cfg, local, demo.duration, demo.dt, goal_local, goal_init)
    f = _phase_weights(cfg, x, v) @ primitive.weights.T
    return residual - f, local


def forcing_sequence(cfg: DMPConfig, weights: NDArray, duration: float, dt: float, n: int) -> NDArray[np.float64]:
    """Forcing term f (n, 3) at each of the first n steps of an unroll of ``duration``, before
    amplitude scaling; the phase evolves exactly as in :func:`dmp_step`. Read-only: the result is
    cached (:data:`FORCING_CACHE_SIZE`)."""
    w = np.asarray(weights, dtype=float)
    key = (cfg, w.shape, w.tobytes(), float(duration), float(dt), int(n))
    with _forcing_lock:
        hit = _forcing_cache.get(key)
        if hit is not None:
            _forcing_cache.move_to_end(key)
            return hit
    tau_r = float(tau_reciprocal(duration))
    x, v, _ = _simulate_phase_goal(cfg, n, dt, tau_r, np.zeros(3), np.zeros(3))
    f = _phase_weights(cfg, x, v) @ w.T
    f.flags.writeable = False
    with _forcing_lock:  # the service unrolls from several threads
        _forcing_cache[key] = f
        if len(_forcing_cache) > FORCING_CACHE_SIZE:
            _forcing_cache.popitem(last=False)
    return f


#: Forcing sequences kept by :func:`forcing_sequence` (least recently used out). Its phase is a
#: Python-level recurrence (~1 ms for a 1.5 s unroll), and the closed-loop training steps unroll
#: the same primitive for the same durations hundreds of times (5 of the ~60 s of a multi-setting
#: training before the cache). Keyed by the exact arguments, so a hit returns what the call would
#: compute, bit for bit. ~12 KB an entry.
FORCING_CACHE_SIZE = 512
_forcing_cache: OrderedDict[tuple, NDArray[np.float64]] = OrderedDict()
_forcing_lock = threading.Lock()


# --- stepping and unrolling ---------------------------------------------------------------------------


@dataclass
class DMPState:
    """Batched DMP state, local frame. Arrays have a leading batch axis S.

    y, yd, ydd: (S, 3) position (m), velocity (m/s), acceleration (m/s^2); z: (S, 3) scaled velocity;
    g: (S, 3) filtered goal; goal: (S, 3) target goal G; x, v: (S,) phase; tau_r: (S,) 0.5/T;
    amplitude: (S,) forcing-term scale.
    """

    y: NDArray[np.float64]
    z: NDArray[np.float64]
    yd: NDArray[np.float64]
    ydd: NDArray[np.float64]
    g: NDArray[np.float64]
    goal: NDArray[np.float64]
    x: NDArray[np.float64]
    v: NDArray[np.float64]
    tau_r: NDArray[np.float64]
    amplitude: NDArray[np.float64]

    @classmethod
    def initial(cls, start: NDArray, goal: NDArray, duration: ArrayLike, amplitude: ArrayLike = 1.0) -> DMPState:
        start = np.atleast_2d(np.asarray(start, dtype=float))
        goal = np.atleast_2d(np.asarray(goal, dtype=float))
        s = start.shape[0]
        tau_r = np.broadcast_to(tau_reciprocal(duration), (s,)).astype(float)
        return cls(y=start.copy(), z=np.zeros((s, 3)), yd=np.zeros((s, 3)), ydd=np.zeros((s, 3)),
                   g=start.copy(), goal=goal.copy(), x=np.ones(s), v=np.zeros(s), tau_r=tau_r,
                   amplitude=np.broadcast_to(np.asarray(amplitude, dtype=float), (s,)).astype(float))

    def copy(self) -> DMPState:
        return DMPState(**{k: np.array(getattr(self, k)) for k in self.__dataclass_fields__})


def dmp_step(cfg: DMPConfig, weights: NDArray, s: DMPState, coupling: NDArray | None, dt: float,
             active: NDArray | None = None, forcing: NDArray | None = None) -> None:
    """Advance the batched state ``s`` by one reference step in place (see the module docstring).

    Args:
        cfg: DMP constants.
        weights: (3, K) forcing-term weights.
        s: the state (modified in place).
        coupling: (S, 3) coupling term C_t, or None for none.
        dt: step, s.
        active: optional (S,) bool; rows that are False keep their state (finished unrolls).
        forcing: optional (S, 3) forcing term f for the current phase, precomputed by the caller
            (the phase does not depend on the position, so a batch can compute it ahead).
    """
    if forcing is None:
        forcing = _phase_weights(cfg, s.x, s.v) @ weights.T
    f = forcing * s.amplitude[:, None]
    tr = s.tau_r[:, None]
    y = s.y + s.yd * dt
    zd = tr * (cfg.alpha_z * (cfg.beta_z * (s.g - y) - s.z) + f + (0.0 if coupling is None else coupling))
    ydd = tr * zd
    yd = tr * s.z
    z = s.z + zd * dt
    if cfg.canonical_order == 2:
        xd = s.tau_r * s.v
        vd = s.tau_r * cfg.alpha_v * (cfg.beta_v * (0.0 - s.x) - s.v)
        x, v = s.x + xd * dt, s.v + vd * dt
    else:
        x, v = s.x - s.tau_r * cfg.alpha_s * s.x * dt, s.v
    g = s.g + tr * cfg.alpha_g * (s.goal - s.g) * dt
    if active is None:
        s.y, s.z, s.yd, s.ydd, s.x, s.v, s.g = y, z, yd, ydd, x, v, g
    else:
        a3 = active[:, None]
        s.y, s.z, s.yd, s.ydd = (np.where(a3, y, s.y), np.where(a3, z, s.z), np.where(a3, yd, s.yd),
                                 np.where(a3, ydd, s.ydd))
        s.x, s.v, s.g = np.where(active, x, s.x), np.where(active, v, s.v), np.where(a3, g, s.g)
