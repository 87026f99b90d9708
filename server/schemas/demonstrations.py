"""Demonstration schemas."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from .common import Number, ObstacleSpec, Page, Vec3


class DemonstrationCreate(BaseModel):
    """A demonstration as JSON (world frame, SI units)."""

    # a misspelt field ("velocity") would otherwise be dropped and the demo stored without it
    model_config = {"extra": "forbid"}

    t: list[Number] = Field(description="(N,) time stamps, s")
    positions: list[Vec3] = Field(description="(N, 3) end-effector positions, m")
    velocities: list[Vec3] | None = None
    accelerations: list[Vec3] | None = None
    obstacles: list[ObstacleSpec] = Field(default_factory=list)
    obstacle_points: list[Vec3] | None = Field(default=None, description="(P, 3) one more obstacle as raw points, "
                                               "m (as in a JSON demo file)")
    setting: str = "baseline"
    shape: str | None = Field(default=None, description="optional check: must match the obstacles' shape")
    source: str = "upload"
    name: str | None = None
    meta: dict[str, Any] = Field(default_factory=dict)

    def to_library(self) -> dict[str, Any]:
        body = self.model_dump(exclude_none=True, exclude={"obstacles"})
        body["obstacles"] = [o.to_library() for o in self.obstacles]
        return body


class DemonstrationPublic(BaseModel):
    id: int
    name: str
    setting: str
    shape: str
    source: str
    n_samples: int
    duration_s: float
    obstacles: list[dict[str, Any]]
    sha256: str
    created_at: float
    warnings: list[str] = Field(default_factory=list)


class DemonstrationWithData(DemonstrationPublic):
    data: dict[str, Any] = Field(description="the demonstration's JSON body (t, positions, velocities, ...)")


class DemonstrationsCreated(BaseModel):
    created: list[DemonstrationPublic]


class DemonstrationList(Page):
    items: list[DemonstrationPublic]
