"""/healthz: model, loop and database state."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import ServicesDep

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz(services: ServicesDep) -> dict[str, Any]:
    return services.health()
