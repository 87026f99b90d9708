"""Simulation schemas."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from .common import Number, ObstacleSpec, Vec3
from .plan import PostProcessingSpec


class PointBody(BaseModel):
    position: Vec3


class SimObstacleCreate(ObstacleSpec):
    id: str | None = Field(default=None, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                           description="optional id (default generated): letters, digits, '.', '_', '-', "
                                       "beginning with a letter or digit")


class SimObstacleUpdate(BaseModel):
    """Move an obstacle (position / orientation) or replace it (give ``kind``).

    A point cloud has no orientation of its own: its ``wxyz`` turns the cloud as it is now about its
    centroid (each move composes with the ones before), where a shape's ``wxyz`` is its absolute pose."""

    model_config = {"extra": "allow"}

    kind: str | None = None
    position: Vec3 | None = None
    wxyz: list[Number] | None = Field(default=None, min_length=4, max_length=4)


class SimState(BaseModel):
    model_config = {"extra": "allow"}

    running: bool
    state: dict[str, Any]


class ObstacleCreated(BaseModel):
    id: str
    obstacle: dict[str, Any]


class DurationBody(BaseModel):
    duration: float = Field(gt=0, description="movement duration T, s")


class CouplingBody(BaseModel):
    enabled: bool | None = Field(default=None, description="coupling term on/off")
    post_processing: PostProcessingSpec | None = Field(
        default=None, description="the steps to switch, as in POST /plan (unnamed steps keep their setting)")
