"""/healthz: model, loop and database state."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response, status

from ..deps import ServicesDep

router = APIRouter(tags=["health"])


@router.get("/healthz", responses={503: {"description": "degraded: the database, the active model or an "
                                                     "enabled simulation loop is down (the body says which)"}})
def healthz(services: ServicesDep, response: Response) -> dict[str, Any]:
    health = services.health()
    if health["status"] != "ok":  # health checks (Docker's among them) read the status code
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return health
