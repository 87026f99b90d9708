"""Shared schema pieces."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, Field

#: A JSON number only: not "0.1" or true (which lax parsing took as numbers), nor one too large for a
#: float; an integer is taken as a float
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Vec3 = Annotated[list[Number], Field(min_length=3, max_length=3, description="x, y, z (world frame, m)")]
Quat = Annotated[list[Number], Field(min_length=4, max_length=4, description="w, x, y, z (rotation to world)")]


class Message(BaseModel):
    detail: str


class ObstacleSpec(BaseModel):
    """An obstacle (``reactive_dmp.obstacles.obstacle_from_dict``): kind sphere/box/cube/cylinder/points."""

    model_config = {"extra": "allow", "json_schema_extra": {
        "examples": [{"kind": "sphere", "position": [-0.4, 2.02, 0.94], "radius": 0.05}]}}

    kind: str = Field(description="sphere | box | cube | cylinder | points")
    position: Vec3 | None = None
    wxyz: Quat | None = None
    radius: Number | None = None
    size: Vec3 | None = None
    height: Number | None = None
    points: list[Vec3] | None = None

    def to_library(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


class Page(BaseModel):
    total: int
    offset: int
    limit: int
