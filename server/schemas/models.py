"""Model registry schemas."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel


class ModelPublic(BaseModel):
    id: int
    name: str
    kind: str
    origin: str
    active: bool
    created_at: float
    sha256: str
    metrics: dict[str, Any]


class ModelCard(ModelPublic):
    card: dict[str, Any]


class ModelList(BaseModel):
    items: list[ModelPublic]
    active_id: int | None
