"""Planning schemas."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field, model_validator

from .common import Number, ObstacleSpec, Vec3


class SceneSpec(BaseModel):
    model_config = {"extra": "forbid"}  # a misspelt "durration" would otherwise plan with the default

    start: Vec3
    goal: Vec3
    obstacles: list[ObstacleSpec] = Field(default_factory=list)
    duration: Number | None = Field(default=None, gt=0, description="movement duration T, s (default the primitive's)")

    def to_library(self) -> dict[str, Any]:
        return {"start": self.start, "goal": self.goal, "duration": self.duration,
                "obstacles": [o.to_library() for o in self.obstacles]}


class PostProcessingSpec(BaseModel):
    model_config = {"extra": "forbid"}  # a misspelt switch would otherwise leave the step as it is

    zero_x: bool | None = None
    fade_past_obstacle: bool | None = None
    drop_beyond_goal: bool | None = None
    finite_only: bool | None = None
    fade_gain: Number | None = Field(default=None, ge=0)
    far_gate: bool | None = Field(default=None, description="no coupling for an obstacle farther away than "
                                  "the network's training range (not the paper's)")
    far_gate_margin: Number | None = Field(default=None, gt=0, le=10, description="m over which far_gate fades")
    combine_obstacles: Literal["sum", "strongest"] | None = Field(
        default=None, description="how several obstacles' terms make one (not the paper's: it has one "
        "obstacle): their sum (the default), or per axis the strongest push each way (touching obstacles do "
        "not add up their detours: plans end nearer the goal, but hit more often)")
    return_past_obstacle: bool | None = Field(default=None, description="past every obstacle, bring the movement "
                                              "back to its uncoupled path return_speedup times faster (not the "
                                              "paper's)")
    return_speedup: Number | None = Field(default=None, ge=1, le=20, description="how much faster the return is")
    return_ramp: Number | None = Field(default=None, gt=0, le=1, description="m past the obstacle over which "
                                       "the return pull comes in")


class PlanCheckSpec(BaseModel):
    """The plan-time clearance check (``reactive_dmp.planning.checked_rollout``; not the paper's): a
    coupled plan that comes within ``margin`` (d_n, virtual sphere) of an obstacle is unrolled again with
    the coupling term scaled by each of ``gains`` in turn; the first that passes is kept, else the clearest."""

    model_config = {"extra": "forbid"}

    margin: Number = Field(default=0.3, ge=-1.0, le=10.0, description="d_n a plan must keep from every obstacle")
    gains: list[Number] = Field(default_factory=lambda: [1.0, 1.25, 1.5, 2.0, 3.0], min_length=1, max_length=8,
                               description="coupling gains tried in this order (the first is the plan as is)")

    @model_validator(mode="after")
    def _positive_gains(self) -> PlanCheckSpec:
        if not all(0.0 < g <= 10.0 for g in self.gains):
            raise ValueError(f"plan_check.gains must lie in (0, 10], got {self.gains}")
        return self


class PlanRequest(BaseModel):
    """One scene (start, goal, obstacles, duration) or a batch in ``scenes``."""

    model_config = {"extra": "forbid", "json_schema_extra": {"examples": [{
        "start": [-0.725, 2.0015, 0.9435], "goal": [-0.0622, 2.0383, 0.9402],
        "obstacles": [{"kind": "sphere", "position": [-0.39, 2.02, 0.94], "radius": 0.05}]}]}}

    start: Vec3 | None = None
    goal: Vec3 | None = None
    obstacles: list[ObstacleSpec] = Field(default_factory=list)
    duration: Number | None = Field(default=None, gt=0)
    scenes: list[SceneSpec] | None = None
    model_id: int | None = Field(default=None, ge=0, le=2**63 - 1,
                                 description="model to plan with (default the active one)")
    post_processing: PostProcessingSpec | None = None
    plan_check: PlanCheckSpec | None = Field(default=None, description="check each coupled plan's clearance "
                                             "and scale its coupling term where it comes too close (default off)")
    include_uncoupled: bool = True
    include_velocities: bool = False
    every: int = Field(default=1, ge=1, le=1000, description="return every k-th sample")

    @model_validator(mode="after")
    def _one_form(self) -> PlanRequest:
        if self.scenes is None and (self.start is None or self.goal is None):
            raise ValueError("give either start and goal (one scene) or scenes (a batch)")
        if self.scenes is not None:
            # an explicit null or empty list says nothing, and a client that sends every field may send them
            single = [name for name in ("start", "goal", "obstacles", "duration")
                      if getattr(self, name) not in (None, [])]
            if single:  # each scene carries its own; a top-level one would be dropped without a word
                raise ValueError(f"give either one scene (start, goal, obstacles, duration) or scenes, not both: "
                                 f"with scenes, put {', '.join(single)} in each scene")
        return self

    def scene_dicts(self) -> list[dict[str, Any]]:
        if self.scenes is not None:
            return [s.to_library() for s in self.scenes]
        return [{"start": self.start, "goal": self.goal, "duration": self.duration,
                 "obstacles": [o.to_library() for o in self.obstacles]}]


class ObstacleMetrics(BaseModel):
    min_normalized_distance: float | None
    min_clearance: float | None = Field(description="smallest true signed distance to the obstacle's surface, m "
                                        "(a point cloud's: to its nearest point)")
    hit: bool = Field(description="the path enters the obstacle. A point cloud is entered inside what its points "
                                  "enclose (a dense closed scan: that volume on a voxel grid, notches left out "
                                  "beyond about three point spacings from their walls; sparse markers or an open "
                                  "scan: their convex hull, so send several objects as separate clouds) or through "
                                  "its sampled surface (closer to a point than their spacing, at most 1 cm)")
    far_gated: bool | None = Field(default=None, description="coupled plan of a model with a training range, "
                                   "far_gate on: true if the obstacle lay beyond that range at every step, so the "
                                   "plan did not react to it (not the paper's)")


class PathMetrics(BaseModel):
    obstacles: list[ObstacleMetrics]
    min_clearance: float | None = Field(description="smallest true signed distance to any obstacle surface, m")
    min_normalized_distance: float | None = Field(description="paper's d_n = (|p - c| - r) / r, virtual sphere")
    goal_distance: float = Field(description="|p_end - goal|, m")
    hit: bool = Field(description="the path enters any obstacle (see ObstacleMetrics.hit)")


class PlanCheckResult(BaseModel):
    coupling_gain: float = Field(description="the gain the coupled plan was unrolled with")
    passed: bool = Field(description="whether the plan keeps the check's margin from every obstacle")


class PathPublic(BaseModel):
    positions: list[list[float | None]]
    velocities: list[list[float | None]] | None = None
    metrics: PathMetrics
    plan_check: PlanCheckResult | None = Field(default=None, description="with plan_check: its outcome")


class ScenePlan(BaseModel):
    t: list[float]
    coupled: PathPublic
    uncoupled: PathPublic | None
    coupling: list[list[float | None]] = Field(description="(N, 3) coupling term C_t, local frame")
    frame: dict[str, Any]


class PlanResponse(BaseModel):
    model: dict[str, Any]
    dt: float
    post_processing: dict[str, Any]
    scenes: list[ScenePlan]
