"""A seeded, human-like synthetic demonstrator for the paper's reaching task.

The human Vicon recordings behind Rai et al. (ICRA 2017) are not public, so this module writes
demonstrations that look like them, without any DMP or coupling model:

* every reach is a **minimum-jerk** movement (Flash & Hogan 1985): the jerk-optimal trajectory through
  given points at given times, i.e. a C4 quintic spline with zero velocity and acceleration at both
  ends (``scipy.interpolate.make_interp_spline``, k = 5); its via-point times follow the min-jerk
  time course of the path fraction;
* baseline reaches pass one via-point that bows the path slightly (about 1-2 cm, mostly upward);
* an avoidance reach passes a via-point displaced from the baseline path in one direction of the
  plane across the path. The direction is chosen once per setting from the geometry: for each of
  8 directions (over, over-left, left, ..., under) the detour that clears the obstacle's true
  surface (``signed_distance``) by 5 cm and keeps the berth from the virtual sphere below is computed,
  weighted by a human preference (over < sideways < under), and the cheapest is kept - so obstacles
  on the path, and those up to about 8 cm above it, are passed over (the tall cylinder too: the berth
  from its virtual sphere makes going over about as short as going around), obstacles beside the
  path on the far side and obstacles high above it under or beside them. Each demo then draws its own margin (3-7 cm)
  and the detour size is solved (bisection) so the *preprocessed* demo clears the surface by that
  margin, and the obstacle's virtual sphere (the paper's hit metric) by 1.4 of its radius, as the
  paper's demonstrations do (less for an obstacle near the start or the goal); an obstacle the
  baseline path already clears so causes no detour;
* per-demo variation: duration +-10 %, endpoints (3 mm), margin, bow, still periods before and after
  the movement; isotropic marker noise (0.5 mm) at the capture rate (120 Hz); then the reference
  preprocessing (:mod:`reactive_dmp.demos.preprocess`: 1.5 cm trim, 300 Hz, Butterworth, gradients).

Setting layout (``generate_dataset``): ``"baseline"`` (21 reaches), then per shape (sphere, cube,
cylinder) ``n_settings`` settings numbered ``SHAPES.index(shape) * n_settings + i + 1`` (1-40 sphere,
41-80 cube, 81-120 cylinder by default), 15 demos each. The 40 setting templates per shape cover
obstacles on the path, beside it, above and below it, near the start and the goal, and far away
(:func:`setting_templates`), with seeded jitter of the obstacle pose.

All positions are in the world frame of the authors' Vicon setup, m; times in s.
"""

from __future__ import annotations

import errno
import json
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import make_interp_spline
from scipy.optimize import brentq

from ..frames import LocalFrame, matrix_to_quat_wxyz
from ..metrics import virtual_sphere
from ..obstacles import Box, Cylinder, Obstacle, Sphere, is_number
from ..paper_setup import AUTHORS_GOAL, AUTHORS_START, AUTHORS_TAU  # the paper's mean start, goal, duration
from .preprocess import CONTROL_RATE_HZ, TRIM_THRESHOLD_M, preprocess_arrays
from .types import Dataset, Demonstration
from .validate import check_against_baseline, validate_demonstration

__all__ = [
    "AUTHORS_GOAL",
    "AUTHORS_START",
    "AUTHORS_TAU",
    "CUBE_EDGE",
    "CYLINDER_HEIGHT",
    "CYLINDER_RADIUS",
    "DETOUR_PROFILES",
    "SHAPES",
    "SPHERE_RADIUS",
    "DemonstratorConfig",
    "SettingTemplate",
    "demos_generate_main",
    "detour_direction_map",
    "direction_map_text",
    "generate_baseline",
    "generate_dataset",
    "generate_setting",
    "make_obstacle",
    "min_jerk_through",
    "setting_number",
    "setting_templates",
]


# Object sizes after the authors' objects (vicon_objects/*.txt, marker coordinates in mm): the sphere's
# markers fit a sphere of radius 61 mm; the cube is about 0.1 m; the cylinder's marker ring has a radius
# of about 25 mm and its augmented markers span 0.19 m in height (it stands vertically).
#: m; the shortest reach the 40 setting templates fit (measured: 0.35 m makes all 120, 0.3 m fails 6)
MIN_SETTING_REACH_M = 0.35
SPHERE_RADIUS = 0.061
CUBE_EDGE = 0.1
CYLINDER_RADIUS = 0.025
CYLINDER_HEIGHT = 0.19

SHAPES = ("sphere", "cube", "cylinder")
_SHAPE_CODE = {"sphere": 1, "cube": 2, "cylinder": 3}
_N_TEMPLATES = 40
DETOUR_PROFILES = ("via", "submovement")
#: m beyond 0.11 m from the obstacle's edge to the start (goal) of the near_start (near_goal) settings
NEAR_END_GAPS = (0.0, 0.02, 0.03, 0.05)
#: the demonstrator's version, in every demo's and dataset's meta: a new one makes other demonstrations
#: from the same seed (5: the over-first detour preference, see ``DemonstratorConfig.sideways_cost``)
GENERATOR = "synthetic/5"
_FILTER_END_PULL_M = 0.0065  # m; measured: filtfilt of the trimmed reach moves its ends this far inwards


@dataclass(frozen=True)
class DemonstratorConfig:
    """Parameters of the synthetic demonstrator (SI units; local offsets in the start-goal frame).

    Attributes:
        start, goal: (3,) mean start and goal of the trimmed reaches, world frame, m.
        duration: mean duration of the trimmed reach, s.
        duration_jitter: relative half-range of the per-demo duration (uniform).
        endpoint_std: per-axis standard deviation of the per-demo start and goal, m.
        margin_range: per-demo clearance from the obstacle surface (uniform), m.
        bow: mean (y, z) offset of the path midpoint in the local frame, m; bow_std its per-demo std.
        still_range: still time before and after the movement (uniform), s.
        capture_hz: marker capture rate, Hz; noise_std: per-axis marker noise, m.
        rate_hz: output (control) rate, Hz.
        min_clearance: hard lower bound on the clearance of every avoidance demo, m.
        nominal_margin: margin used to choose a setting's detour direction, m.
        virtual_sphere_clearance: every avoidance demo also stays at least this normalised distance
            d_n = (|p - c| - r) / r outside the obstacle's virtual sphere (REFERENCE §8: centre c =
            mean of its points, radius r = their mean distance), the paper's hit metric. 1.4 matches the
            paper's human demonstrations, whose smallest d_n over its 120 settings is 1.409 (Table I);
            where the start or the goal leaves less room (an obstacle near an end), 0.7 of that room.
        virtual_sphere_margin: the least margin (m) outside the virtual sphere in every case, also
            where ``virtual_sphere_clearance`` and the room at the ends allow less.
        sideways_cost, under_cost: the human preference among detour directions: a detour's size is
            weighted by 1 + ``sideways_cost`` |sin a| + ``under_cost`` max(0, -cos a), a the angle from
            local up (over) towards local +y, and a setting takes the cheapest direction. The default
            (over 1.0, sideways 1.65, under 2.67: ``synthetic/5``) passes obstacles up to about 8 cm
            above the path over them; ``synthetic/4``'s (0.15, 0.6) passed those 3 cm or more above
            it beside them, on the side their jitter put them away from, so the left-right turn of the
            demonstrated push lay right above the path, where the unseen row of spheres 2.5 cm above
            it is (``reports/synthetic-40x15-seed0/seed_study_over_first_tuned.md``).
        detour_profile: the shape of a detour in time. ``"via"`` (default): the min-jerk reach through
            the displaced via-point, so the detour starts at motion onset and the reach arrives at
            the goal obliquely; the 1.5 cm trim then ends the demo 1.5-3 cm from the goal, on the
            detour's side. ``"submovement"``: the baseline reach plus one out-and-back min-jerk
            excursion that is zero outside the part the trim keeps (:meth:`_Reach.detour_share`), so
            every demo begins and ends within about 1 cm of its drawn start and goal. Measured with
            the seed study (``--demonstrator detour_profile=submovement``, training seeds 0-3): the
            sphere model ends every training-setting unroll within 1.3-1.8 cm of the goal (``"via"``:
            2.0-2.4 cm), but 24 unseen hits over the 12 models against 10, most of them the cylinder
            model's (10,1,1,0). So ``"via"`` stays the default.
        near_end_gaps: the four ``near_start`` and four ``near_goal`` settings put the obstacle's
            edge 0.11 m plus these (m) from the start or the goal (:func:`setting_templates`).
            Measured with the seed study (``--demonstrator 'near_end_gaps=[-0.03,-0.01,0.01,0.03]'``,
            3 cm closer, training seeds 0-3): 7 unseen hits over the 12 models against 10, but a hit
            on the cube model's own training settings (seed 0) and the worst training-setting goal
            distance farther (medians 2.7 / 3.1 / 3.2 cm against 2.1 / 2.7 / 3.5 cm).
            ``reports/synthetic-40x15-seed0/seed_study_near_ends.md``. The default stays.
    """

    start: tuple[float, float, float] = tuple(AUTHORS_START.tolist())  # type: ignore[assignment]
    goal: tuple[float, float, float] = tuple(AUTHORS_GOAL.tolist())  # type: ignore[assignment]
    duration: float = AUTHORS_TAU
    duration_jitter: float = 0.10
    endpoint_std: float = 0.003
    margin_range: tuple[float, float] = (0.03, 0.07)
    bow: tuple[float, float] = (-0.006, 0.014)
    bow_std: float = 0.004
    still_range: tuple[float, float] = (0.25, 0.5)
    capture_hz: float = 120.0
    noise_std: float = 0.0005
    rate_hz: float = CONTROL_RATE_HZ
    min_clearance: float = 0.01
    nominal_margin: float = 0.05
    virtual_sphere_clearance: float = 1.4
    virtual_sphere_margin: float = 0.03
    sideways_cost: float = 0.65
    under_cost: float = 1.67
    trim_threshold: float = TRIM_THRESHOLD_M
    trim_window: int = 1
    detour_profile: str = "via"
    near_end_gaps: tuple[float, float, float, float] = NEAR_END_GAPS

    def __post_init__(self) -> None:
        """Refuse a configuration the demonstrator cannot honour, naming the field, instead of
        silently making demos that break it (a NaN clearance, say, would fall back to the floor)."""
        def bad(field_name: str, why: str) -> ValueError:
            return ValueError(f"DemonstratorConfig.{field_name} = {getattr(self, field_name)!r}: {why}")

        def number(field_name: str) -> float:
            value = getattr(self, field_name)
            if not is_number(value):
                raise bad(field_name, "must be a number")
            return float(value)

        def finite(field_name: str, size: int, what: str) -> None:
            value = getattr(self, field_name)
            items = list(value) if isinstance(value, tuple | list | np.ndarray) else []
            if len(items) != size or not all(is_number(x) and np.isfinite(x) for x in items):
                raise bad(field_name, f"must be {size} finite {what}")
            object.__setattr__(self, field_name, tuple(float(x) for x in items))  # one type, whatever came in

        for name in ("start", "goal"):
            finite(name, 3, "coordinates (m)")
        if not self.length >= 0.05:
            raise bad("goal", f"is {self.length:.4f} m from the start; a reach needs at least 0.05 m")
        for name in ("margin_range", "still_range", "bow"):
            finite(name, 2, "numbers")
        for name in ("margin_range", "still_range"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise bad(name, "must be (low, high) with 0 <= low <= high")
        positive = ("duration", "capture_hz", "rate_hz", "nominal_margin", "trim_threshold")
        non_negative = ("endpoint_std", "bow_std", "noise_std", "min_clearance", "virtual_sphere_clearance",
                        "virtual_sphere_margin", "sideways_cost", "under_cost")
        for name in positive:
            if not number(name) > 0:  # also refuses NaN
                raise bad(name, "must be a positive number")
        for name in non_negative:
            if not number(name) >= 0:
                raise bad(name, "must be a number >= 0")
        if not 0 <= number("duration_jitter") < 1:
            raise bad("duration_jitter", "must be in [0, 1)")
        if self.min_clearance > self.margin_range[0]:
            raise bad("min_clearance", f"exceeds the smallest drawn margin {self.margin_range[0]} m")
        window = number("trim_window")
        if int(window) != window or window < 1:
            raise bad("trim_window", "must be an integer >= 1")
        if self.detour_profile not in DETOUR_PROFILES:
            raise bad("detour_profile", f"must be one of {DETOUR_PROFILES}")
        finite("near_end_gaps", 4, "gaps (m)")

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> DemonstratorConfig:
        """The configuration with ``options`` (field -> value) changed; ValueError naming an option
        that is no field (with the fields) or a value the field refuses."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise ValueError(f"no demonstrator option {', '.join(map(repr, unknown))}; the options are "
                             + ", ".join(known))
        return cls(**options)

    def changed_options(self) -> dict[str, Any]:
        """The fields that differ from the default configuration, JSON-ready."""
        default = DemonstratorConfig()
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if not np.array_equal(np.asarray(value), np.asarray(getattr(default, f.name))):
                out[f.name] = np.asarray(value).tolist() if isinstance(value, tuple | list | np.ndarray) else value
        return out

    @property
    def frame(self) -> LocalFrame:
        """The start-goal local frame (reference rule): x along the movement, z about world up."""
        return LocalFrame.from_start_goal(np.asarray(self.start), np.asarray(self.goal))

    @property
    def length(self) -> float:
        """|goal - start|, m."""
        return float(np.linalg.norm(np.asarray(self.goal) - np.asarray(self.start)))


@dataclass(frozen=True)
class SettingTemplate:
    """Where a setting's obstacle sits, in the start-goal local frame (m): ``x`` along the movement
    from the start, ``y`` sideways, ``z`` up; ``jitter`` the half-range (m) of the seeded position jitter."""

    category: str
    x: float
    y: float
    z: float
    jitter: float = 0.01
    extra: dict[str, Any] = field(default_factory=dict)


def _half_extents(shape: str) -> tuple[float, float]:
    """(half-width across the path, half-height), m."""
    if shape == "sphere":
        return SPHERE_RADIUS, SPHERE_RADIUS
    if shape == "cube":
        return 0.5 * CUBE_EDGE, 0.5 * CUBE_EDGE
    if shape == "cylinder":
        return CYLINDER_RADIUS, 0.5 * CYLINDER_HEIGHT
    raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")


def setting_templates(shape: str, length: float | None = None,
                      near_end_gaps: tuple[float, ...] | None = None) -> list[SettingTemplate]:
    """The 40 deterministic obstacle placements for ``shape``, categories interleaved.

    Categories (counts): on_path (8), beside (8), above (6), below (6), near_start (4),
    near_goal (4), far (4). ``length`` is the start-goal distance (m; default: the authors');
    ``near_end_gaps`` the near_start / near_goal gaps (default :data:`NEAR_END_GAPS`).
    """
    L = DemonstratorConfig().length if length is None else float(length)
    hw, hz = _half_extents(shape)
    on_path = [SettingTemplate("on_path", f * L, y, z) for f, y, z in zip(
        (0.30, 0.38, 0.46, 0.54, 0.62, 0.70, 0.42, 0.58),
        (0.0, 0.015, -0.015, 0.01, -0.01, 0.0, 0.025, -0.025),
        (0.0, -0.02, 0.02, 0.0, 0.025, -0.025, 0.0, 0.01), strict=True)]
    beside = [SettingTemplate("beside", f * L, s * (hw + g), 0.0) for f, s, g in zip(
        (0.35, 0.45, 0.55, 0.65, 0.40, 0.50, 0.60, 0.50),
        (1, -1, 1, -1, -1, 1, -1, 1),
        (-0.02, 0.0, 0.02, 0.045, -0.01, 0.01, 0.03, 0.06), strict=True)]
    gaps = (-0.02, 0.0, 0.02, 0.01, 0.035, 0.05)
    xs = (0.40, 0.50, 0.60, 0.45, 0.55, 0.50)
    above = [SettingTemplate("above", f * L, 0.0, hz + g) for f, g in zip(xs, gaps, strict=True)]
    below = [SettingTemplate("below", f * L, 0.0, -(hz + g)) for f, g in zip(xs[::-1], gaps, strict=True)]
    offsets = ((0.0, 0.0), (0.02, 0.0), (0.0, -0.02), (-0.02, 0.01))
    dists = tuple(NEAR_END_GAPS if near_end_gaps is None else near_end_gaps)
    near_start = [SettingTemplate("near_start", hw + 0.11 + d, y, z) for d, (y, z) in zip(dists, offsets,
                                                                                           strict=True)]
    near_goal = [SettingTemplate("near_goal", L - (hw + 0.11 + d), -y, z) for d, (y, z) in zip(dists, offsets,
                                                                                                 strict=True)]
    far = [SettingTemplate("far", 0.5 * L, 0.35, 0.0, 0.03), SettingTemplate("far", 0.5 * L, -0.30, 0.15, 0.03),
           SettingTemplate("far", 0.3 * L, 0.0, 0.40, 0.03), SettingTemplate("far", L + 0.28, 0.05, 0.0, 0.03)]
    groups = [on_path, beside, above, below, near_start, near_goal, far]
    out: list[SettingTemplate] = []
    for k in range(max(len(g) for g in groups)):
        out.extend(g[k] for g in groups if k < len(g))
    assert len(out) == _N_TEMPLATES
    return out


def setting_number(shape: str, index: int, n_settings: int = _N_TEMPLATES) -> int:
    """The 1-based setting number of ``shape``'s setting ``index`` (0-based).

    Shapes take blocks of ``max(n_settings, 40)`` numbers in SHAPES order (sphere 1-40, cube 41-80,
    cylinder 81-120 by default), so a setting keeps its number in smaller or partial datasets.
    """
    return SHAPES.index(_canonical(shape)) * max(int(n_settings), _N_TEMPLATES) + index + 1


def _canonical(shape: str) -> str:
    s = "cube" if shape == "box" else shape
    if s not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    return s


def make_obstacle(shape: str, center: ArrayLike, *, yaw: float = 0.0) -> Obstacle:
    """The paper-sized obstacle of ``shape`` at ``center`` (world, m): sphere r = 61 mm, cube 0.1 m
    (rotated by ``yaw`` rad about world z), cylinder r = 25 mm, 0.19 m tall, standing on world z."""
    c = np.asarray(center, dtype=float)
    shape = _canonical(shape)
    if shape == "sphere":
        return Sphere(position=c, radius=SPHERE_RADIUS)
    if shape == "cube":
        cy, sy = np.cos(yaw), np.sin(yaw)
        rot = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        return Box(position=c, wxyz=matrix_to_quat_wxyz(rot), size=np.full(3, CUBE_EDGE))
    return Cylinder(position=c, radius=CYLINDER_RADIUS, height=CYLINDER_HEIGHT)


# --- minimum-jerk trajectories --------------------------------------------------------------------------


def min_jerk_through(points: ArrayLike, times: ArrayLike, t_eval: ArrayLike) -> NDArray[np.float64]:
    """The minimum-jerk trajectory through ``points`` (K, 3) at ``times`` (K,), at rest at both ends.

    The jerk-optimal interpolant with fixed via-point times is the quintic spline with continuous
    derivatives up to the 4th order and zero velocity and acceleration at the ends; with K = 2 it is
    the classic 10 s^3 - 15 s^4 + 6 s^5 profile. Returns (M, 3) positions at ``t_eval`` (M,), clamped
    to the end points outside [times[0], times[-1]].
    """
    pts = np.asarray(points, dtype=float)
    ts = np.asarray(times, dtype=float)
    zero = np.zeros(pts.shape[1])
    spline = make_interp_spline(ts, pts, k=5, bc_type=([(1, zero), (2, zero)], [(1, zero), (2, zero)]))
    te = np.clip(np.asarray(t_eval, dtype=float), ts[0], ts[-1])
    return spline(te)


def _min_jerk_phase(sigma: float) -> float:
    """The time fraction at which a min-jerk reach has covered the path fraction ``sigma``."""
    sigma = float(np.clip(sigma, 1e-9, 1 - 1e-9))
    return float(brentq(lambda s: 10 * s**3 - 15 * s**4 + 6 * s**5 - sigma, 0.0, 1.0))


@dataclass
class _DemoDraw:
    """One demo's random draws (all drawn up front so re-solving the detour reuses them)."""

    start: NDArray[np.float64]
    goal: NDArray[np.float64]
    duration: float
    still_pre: float
    still_post: float
    bow: NDArray[np.float64]
    margin: float
    via_shift: float
    noise_seed: int


def _draw(rng: np.random.Generator, cfg: DemonstratorConfig) -> _DemoDraw:
    e = np.clip(rng.standard_normal((2, 3)), -3, 3) * cfg.endpoint_std
    return _DemoDraw(
        start=np.asarray(cfg.start) + e[0], goal=np.asarray(cfg.goal) + e[1],
        duration=cfg.duration * (1 + rng.uniform(-cfg.duration_jitter, cfg.duration_jitter)),
        still_pre=rng.uniform(*cfg.still_range), still_post=rng.uniform(*cfg.still_range),
        bow=np.asarray(cfg.bow) + np.clip(rng.standard_normal(2), -3, 3) * cfg.bow_std,
        margin=rng.uniform(*cfg.margin_range), via_shift=float(np.clip(rng.standard_normal(), -2, 2) * 0.01),
        noise_seed=int(rng.integers(0, 2**63 - 1)))


class _Reach:
    """The noise-free reach of one demo: raw start/goal extended by the trim distance, timing, via."""

    def __init__(self, draw: _DemoDraw, frame: LocalFrame, sigma0: float | None, direction: NDArray[np.float64],
                 trim: float = TRIM_THRESHOLD_M, profile: str = "via"):
        self.trim = trim
        self.profile = profile
        u = draw.goal - draw.start
        length = float(np.linalg.norm(u))
        u /= length
        # The 1.5 cm trim removes the first and last 1.5 cm and the Butterworth filter then pulls the
        # ends inwards by about 6.5 mm: start and end the raw reach that much farther out.
        ext = self.trim + _FILTER_END_PULL_M
        self.p0 = draw.start - ext * u
        self.p1 = draw.goal + ext * u
        raw_len = length + 2 * ext
        tau0 = _min_jerk_phase(self.trim / raw_len)  # the trimmed part of the movement time
        self.T = draw.duration / (1.0 - 2.0 * tau0)
        self.draw = draw
        self.frame = frame
        self.direction = direction  # (3,) world unit vector of the detour
        sigma = 0.5 if sigma0 is None else float(np.clip(sigma0 + draw.via_shift / raw_len, 0.2, 0.8))
        self.sigma = sigma
        bow_world = frame.vectors_to_world(np.array([0.0, draw.bow[0], draw.bow[1]]))
        self.base_via = self.p0 + sigma * (self.p1 - self.p0) + 4 * sigma * (1 - sigma) * bow_world
        self.t_via = _min_jerk_phase(sigma) * self.T
        self.t_kept = (tau0 * self.T, (1.0 - tau0) * self.T)  # the part of the reach the trim keeps

    def detour_share(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """The ``"submovement"`` detour's share (0..1) of its size h at times ``t`` (s): a min-jerk
        excursion out to the via time and one back, superposed on the reach (submovements, Flash &
        Henis 1991), zero outside :attr:`t_kept` so the demo leaves and reaches its ends along the
        baseline's direction."""
        a, b = self.t_kept
        peak = float(np.clip(self.t_via, a + 0.2 * (b - a), b - 0.2 * (b - a)))
        tt = np.asarray(t, dtype=float)
        s = np.where(tt <= peak, np.clip((tt - a) / (peak - a), 0.0, 1.0), np.clip((b - tt) / (b - peak), 0.0, 1.0))
        return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)

    def positions(self, h: float, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """(M, 3) positions at movement times ``t`` (s, 0 at motion onset) for detour size h (m)."""
        times = np.array([0.0, self.t_via, self.T])
        if self.profile == "submovement":
            base = min_jerk_through(np.stack([self.p0, self.base_via, self.p1]), times, t)
            return base + h * self.detour_share(t)[:, None] * self.direction
        via = self.base_via + h * self.direction
        return min_jerk_through(np.stack([self.p0, via, self.p1]), times, t)

    def check_grid(self) -> NDArray[np.float64]:
        return np.linspace(0.0, self.T, 160)


class _KeepOut:
    """What a demo must clear: the obstacle's surface by the target, and its virtual sphere by
    ``sphere_margin``, as one number: ``clearance(p) >= target`` holds exactly when both do."""

    def __init__(self, obstacle: Obstacle, sphere_margin: float):
        self.obstacle = obstacle
        self.sphere_margin = float(sphere_margin)
        self.center, self.radius = virtual_sphere(obstacle.points())

    @classmethod
    def for_setting(cls, obstacle: Obstacle, cfg: DemonstratorConfig) -> _KeepOut:
        """The keep-out of ``cfg`` (its ``virtual_sphere_clearance``, ``virtual_sphere_margin``)."""
        keep_out = cls(obstacle, cfg.virtual_sphere_margin)
        # room the mean start and goal leave outside the virtual sphere: a demo must start and end there
        room = min(float(np.linalg.norm(np.asarray(end) - keep_out.center)) - keep_out.radius
                   for end in (cfg.start, cfg.goal))
        wanted = min(cfg.virtual_sphere_clearance * keep_out.radius, 0.7 * room)
        keep_out.sphere_margin = max(keep_out.sphere_margin, wanted)
        return keep_out

    def clearance(self, p: NDArray[np.float64], target: float) -> float:
        sphere = float(np.min(np.linalg.norm(p - self.center, axis=-1))) - self.radius
        return min(self.surface(p), sphere - self.sphere_margin + target)

    def surface(self, p: NDArray[np.float64]) -> float:
        return float(np.min(self.obstacle.signed_distance(p)))


def _solve_detour(reach: _Reach, keep_out: _KeepOut, target: float, h_max: float = 0.5) -> float | None:
    """Smallest h (m, to 0.5 mm) with clearance >= target on the noise-free reach; None if h_max fails."""
    grid = reach.check_grid()
    if keep_out.clearance(reach.positions(0.0, grid), target) >= target:
        return 0.0
    if keep_out.clearance(reach.positions(h_max, grid), target) < target:
        return None
    lo, hi = 0.0, h_max
    while hi - lo > 5e-4:
        mid = 0.5 * (lo + hi)
        if keep_out.clearance(reach.positions(mid, grid), target) >= target:
            hi = mid
        else:
            lo = mid
    return hi


_DIRECTIONS_DEG = np.arange(0, 360, 45)  # angle from local +z (over) towards local +y


def _direction_cost(angle_deg: float, cfg: DemonstratorConfig) -> float:
    """Human preference weight of a detour direction (default: over 1.0, sideways 1.65, under 2.67)."""
    a = np.deg2rad(angle_deg)
    return 1.0 + cfg.sideways_cost * abs(np.sin(a)) + cfg.under_cost * max(0.0, -np.cos(a))


def _local_direction(angle_deg: float) -> NDArray[np.float64]:
    a = np.deg2rad(angle_deg)
    return np.array([0.0, np.sin(a), np.cos(a)])


def _choose_direction(keep_out: _KeepOut, cfg: DemonstratorConfig, sigma0: float) -> tuple[float, dict[str, float]]:
    """The setting's detour direction (angle from local up towards local +y, deg) and each direction's cost."""
    frame = cfg.frame
    nominal = _DemoDraw(np.asarray(cfg.start), np.asarray(cfg.goal), cfg.duration, 0.0, 0.0, np.asarray(cfg.bow),
                        cfg.nominal_margin, 0.0, 0)
    costs: dict[str, float] = {}
    for ang in _DIRECTIONS_DEG:
        reach = _Reach(nominal, frame, sigma0, frame.vectors_to_world(_local_direction(float(ang))), cfg.trim_threshold,
                       cfg.detour_profile)
        h = _solve_detour(reach, keep_out, cfg.nominal_margin)
        costs[str(int(ang))] = float("inf") if h is None else h * _direction_cost(float(ang), cfg)
    best = min(costs, key=lambda k: (costs[k], int(k)))
    return float(best), costs


def detour_direction_map(shape: str, ys: ArrayLike, zs: ArrayLike, *, x_fraction: float = 0.5,
                         config: DemonstratorConfig | None = None) -> NDArray[np.float64]:
    """The detour direction the demonstrator takes for ``shape`` placed at each local (y, z) offset.

    The obstacle (no jitter, no yaw) sits ``x_fraction`` of the way from the start to the goal and
    ``ys[j]``, ``zs[i]`` (m) beside and above the start-goal line. Returns (len(zs), len(ys)) angles in
    degrees from local up (over, 0) towards local +y (90; under is 180), NaN where no detour is needed.
    Where neighbouring cells take opposite directions (90 next to 270, 0 next to 180), a network fit to
    these demonstrations must turn through a weak push: obstacles there are the likeliest to be hit.
    """
    cfg = config or DemonstratorConfig()
    shape = _canonical(shape)
    y_arr, z_arr = np.atleast_1d(np.asarray(ys, dtype=float)), np.atleast_1d(np.asarray(zs, dtype=float))
    sigma0 = float(np.clip(x_fraction, 0.0, 1.0))
    out = np.full((len(z_arr), len(y_arr)), np.nan)
    for i, z in enumerate(z_arr):
        for j, y in enumerate(y_arr):
            local = np.array([sigma0 * cfg.length, y, z])
            keep_out = _KeepOut.for_setting(make_obstacle(shape, cfg.frame.points_to_world(local)), cfg)
            angle, costs = _choose_direction(keep_out, cfg, sigma0)
            if any(c > 0 for c in costs.values()):
                out[i, j] = angle
    return out


def direction_map_text(shape: str, *, half_width: float = 0.06, step: float = 0.015, x_fraction: float = 0.5,
                       config: DemonstratorConfig | None = None) -> str:
    """:func:`detour_direction_map` on a square grid (y left to right, z top to bottom, in cm) as text:
    each cell the direction in degrees, ``.`` where the demonstrator makes no detour."""
    n = int(np.floor(half_width / step + 1e-9))
    offsets = np.arange(-n, n + 1) * step
    angles = detour_direction_map(shape, offsets, offsets[::-1], x_fraction=x_fraction, config=config)
    lines = [f"{shape} at {x_fraction:g} of the reach: detour direction (deg from over towards local +y; "
             "180 = under), obstacle centre offset in cm",
             "  z \\ y " + "".join(f"{100 * y:>6.1f}" for y in offsets)]
    for z, row in zip(offsets[::-1], angles, strict=True):
        cells = "".join(f"{'.' if np.isnan(a) else int(a):>6}" for a in row)
        lines.append(f"{100 * z:>8.1f}" + cells)
    return "\n".join(lines)


def _sample_demo(reach: _Reach, h: float, cfg: DemonstratorConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Raw capture: still, reach, still at capture_hz with marker noise. Returns t (N,), positions (N, 3)."""
    d = reach.draw
    total = d.still_pre + reach.T + d.still_post
    t = np.arange(int(np.floor(total * cfg.capture_hz)) + 1) / cfg.capture_hz
    p = reach.positions(h, t - d.still_pre)
    noise = np.random.default_rng(d.noise_seed).standard_normal(p.shape) * cfg.noise_std
    return t, p + noise


def _final_demo(reach: _Reach, h: float, cfg: DemonstratorConfig) -> tuple[NDArray[np.float64], ...]:
    t_raw, p_raw = _sample_demo(reach, h, cfg)
    return preprocess_arrays(t_raw, p_raw, rate_hz=cfg.rate_hz, trim_threshold=cfg.trim_threshold,
                             trim_window=cfg.trim_window)


def _setting_rng(seed: int, shape: str, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), _SHAPE_CODE[shape], int(index), 0])


def _demo_rng(seed: int, shape_code: int, index: int, k: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), shape_code, int(index), int(k) + 1])


def _setting_obstacle(shape: str, index: int, seed: int, cfg: DemonstratorConfig
                      ) -> tuple[Obstacle, SettingTemplate, float]:
    template = setting_templates(shape, cfg.length, tuple(cfg.near_end_gaps))[index % _N_TEMPLATES]
    rng = _setting_rng(seed, shape, index)
    jitter = rng.uniform(-template.jitter, template.jitter, 3) * (1 + index // _N_TEMPLATES)
    yaw = float(rng.uniform(0.0, 0.5 * np.pi)) if shape == "cube" else 0.0
    local = np.array([template.x, template.y, template.z]) + jitter
    center = cfg.frame.points_to_world(local)
    sigma0 = float(np.clip(local[0] / cfg.length, 0.0, 1.0))
    return make_obstacle(shape, center, yaw=yaw), template, sigma0


def _demo_record(t: NDArray[np.float64], p: NDArray[np.float64], v: NDArray[np.float64], a: NDArray[np.float64],
                 obstacles: list[Obstacle], setting: str, name: str, meta: dict[str, Any],
                 cfg: DemonstratorConfig) -> Demonstration:
    demo = Demonstration(t, p, v, a, obstacles=obstacles, setting=setting, source="synthetic", name=name, meta=meta)
    validate_demonstration(demo)
    check_against_baseline(demo, cfg.start, cfg.goal, strict=True)
    return demo


def generate_baseline(seed: int = 0, n_demos: int = 21, *, config: DemonstratorConfig | None = None
                      ) -> list[Demonstration]:
    """``n_demos`` obstacle-free reaches (setting ``"baseline"``), preprocessed, 300 Hz, world frame."""
    cfg = config or DemonstratorConfig()
    frame = cfg.frame
    demos = []
    for k in range(n_demos):
        draw = _draw(_demo_rng(seed, 0, 0, k), cfg)
        reach = _Reach(draw, frame, None, np.zeros(3), cfg.trim_threshold)
        t, p, v, a = _final_demo(reach, 0.0, cfg)
        meta = {"generator": GENERATOR, "seed": int(seed), "demo": k + 1, "category": "baseline",
                "duration_drawn_s": draw.duration, "bow_local_yz_m": draw.bow.tolist()}
        demos.append(_demo_record(t, p, v, a, [], "baseline", f"baseline_{k + 1}", meta, cfg))
    return demos


def generate_setting(shape: str, index: int, seed: int = 0, n_demos: int = 15, *,
                     setting: str | None = None, config: DemonstratorConfig | None = None) -> list[Demonstration]:
    """The ``n_demos`` avoidance demos of ``shape``'s setting ``index`` (0-based, template ``index % 40``).

    Every demo clears the obstacle's true surface by its drawn margin (3-7 cm; at least
    ``config.min_clearance``) and passes validation. ``setting`` defaults to :func:`setting_number`.
    Per-demo meta: category, detour direction (deg from local up towards local +y), detour profile
    (``config.detour_profile``), detour size (m, 0 = no detour), margin and achieved clearance (m).
    """
    cfg = config or DemonstratorConfig()
    shape = _canonical(shape)
    if cfg.length < MIN_SETTING_REACH_M:
        raise ValueError(f"the setting templates need a reach of at least {MIN_SETTING_REACH_M:g} m, this one is "
                         f"{cfg.length:.3g} m: obstacles of the authors' sizes leave no room to pass them between "
                         "its start and goal (obstacle-free baseline reaches of any length are made)")
    name = str(setting_number(shape, index)) if setting is None else str(setting)
    obstacle, template, sigma0 = _setting_obstacle(shape, index, seed, cfg)
    keep_out = _KeepOut.for_setting(obstacle, cfg)
    angle, costs = _choose_direction(keep_out, cfg, sigma0)
    direction = cfg.frame.vectors_to_world(_local_direction(angle))
    demos = []
    for k in range(n_demos):
        draw = _draw(_demo_rng(seed, _SHAPE_CODE[shape], index, k), cfg)
        reach = _Reach(draw, cfg.frame, sigma0, direction, cfg.trim_threshold, cfg.detour_profile)
        target = draw.margin
        clearance = -np.inf
        h: float | None = 0.0
        for _ in range(12):
            h = _solve_detour(reach, keep_out, target)
            if h is None:
                break
            t, p, v, a = _final_demo(reach, h, cfg)
            clearance = keep_out.clearance(p, draw.margin)
            if clearance >= draw.margin - 0.002 and clearance > cfg.min_clearance:
                break
            target += (draw.margin - clearance) + 0.001
        if h is None or clearance <= cfg.min_clearance:
            raise RuntimeError(f"setting {name} ({shape}, template {index}) demo {k + 1}: no detour clears the "
                               f"obstacle by {draw.margin:.3f} m (best {clearance:.3f} m)")
        meta = {"generator": GENERATOR, "seed": int(seed), "demo": k + 1, "shape": shape,
                "template_index": int(index), "category": template.category,
                "detour_direction_deg": angle, "detour_profile": cfg.detour_profile, "detour_m": float(h),
                "margin_m": float(draw.margin),
                "clearance_m": keep_out.surface(p), "duration_drawn_s": draw.duration}
        demos.append(_demo_record(t, p, v, a, [obstacle], name, f"{name}_{k + 1}", meta, cfg))
    return demos


def generate_dataset(seed: int = 0, shapes: tuple[str, ...] = SHAPES, n_settings: int = 40, n_demos: int = 15,
                     n_baseline: int = 21, *, config: DemonstratorConfig | None = None) -> Dataset:
    """The full synthetic dataset: ``n_baseline`` baseline reaches, then for each shape ``n_settings``
    settings of ``n_demos`` avoidance demos (settings numbered by :func:`setting_number`)."""
    cfg = config or DemonstratorConfig()
    demos = generate_baseline(seed, n_baseline, config=cfg)
    for shape in shapes:
        for i in range(n_settings):
            demos += generate_setting(shape, i, seed, n_demos, setting=str(setting_number(shape, i, n_settings)),
                                      config=cfg)
    meta = {"generator": f"reactive_dmp.demos.{GENERATOR}", "seed": int(seed),
            "shapes": [_canonical(s) for s in shapes],
            "n_settings": int(n_settings), "n_demos": int(n_demos), "n_baseline": int(n_baseline),
            "start": list(cfg.start), "goal": list(cfg.goal), "duration_s": cfg.duration,
            "rate_hz": cfg.rate_hz, "capture_hz": cfg.capture_hz}
    changed = cfg.changed_options()
    if changed:  # so the manifest says how a non-default dataset was made
        meta["demonstrator_options"] = changed
    return Dataset(demos, meta)


def demos_generate_main(out_dir: str | Path, seed: int = 0, *, shapes: tuple[str, ...] = SHAPES,
                        n_settings: int = 40, n_demos: int = 15, n_baseline: int = 21,
                        reference_layout: bool = True, npz: bool = True, quiet: bool = False,
                        config: DemonstratorConfig | None = None) -> Dataset:
    """Generate the dataset and write it to ``out_dir``; prints a short summary unless ``quiet``.

    Writes ``out_dir/manifest.json`` + ``out_dir/demos/*.npz`` (the project's format, read back by
    :func:`reactive_dmp.demos.io.load_dataset`) and ``out_dir/reference/`` in the authors' layout
    (``baseline/`` and numbered setting folders with ``endeff_trajs/<k>.txt``,
    ``obs_markers_global_coord.txt`` and ``obstacle.json``, plus ``baseline_mean_*.txt``).
    ``config``: the demonstrator's options (default :class:`DemonstratorConfig`); the manifest's meta
    lists those that differ from the default under ``demonstrator_options``.
    """
    from .io import save_dataset, write_reference_folder

    out = Path(out_dir)
    if out.exists() and not out.is_dir():  # before the generation, not after it
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a directory", str(out))
    t0 = time.perf_counter()
    ds = generate_dataset(seed, shapes, n_settings, n_demos, n_baseline, config=config)
    t_gen = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    if npz:
        save_dataset(ds, out)
    if reference_layout:
        ref = out / "reference"
        write_reference_folder(ds, ref)
        base = ds.baseline()
        if base:
            np.savetxt(ref / "baseline_mean_start_position.txt", np.mean([d.start for d in base], axis=0))
            np.savetxt(ref / "baseline_mean_goal_position.txt", np.mean([d.goal for d in base], axis=0))
            np.savetxt(ref / "baseline_mean_tau.txt", [np.mean([d.duration for d in base])])
    if not quiet:
        base = ds.baseline()
        obs = ds.with_obstacles()
        print(f"synthetic demonstrations, seed {seed}: {len(ds)} demos in {len(ds.settings())} settings "
              f"({t_gen:.1f} s), written to {out}")
        if ds.meta.get("demonstrator_options"):
            print(f"  demonstrator options: {json.dumps(ds.meta['demonstrator_options'], sort_keys=True)}")
        if base:
            print(f"  baseline: {len(base)} demos, mean duration {np.mean([d.duration for d in base]):.3f} s, "
                  f"mean start {np.round(np.mean([d.start for d in base], axis=0), 4).tolist()}, "
                  f"mean goal {np.round(np.mean([d.goal for d in base], axis=0), 4).tolist()}")
        for shape in shapes:
            sd = [d for d in obs if d.meta.get("shape") == _canonical(shape)]
            if sd:
                detoured = sum(d.meta["detour_m"] > 0 for d in sd)
                print(f"  {_canonical(shape)}: {len(sd)} demos, {detoured} with a detour, min clearance "
                      f"{min(d.min_clearance() for d in sd) * 100:.1f} cm")
    return ds
