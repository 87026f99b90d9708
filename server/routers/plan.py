"""/api/v1/plan: coupled and uncoupled trajectories with their metrics."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from ..deps import ServicesDep
from ..schemas.plan import PlanRequest, PlanResponse

router = APIRouter(prefix="/plan", tags=["plan"])


@router.post("", response_model=PlanResponse, summary="Plan one scene or a batch ('scenes')")
def plan(body: PlanRequest, services: ServicesDep) -> JSONResponse:
    post = body.post_processing.model_dump(exclude_none=True) if body.post_processing else None
    result = services.plan.plan(body.scene_dicts(), model_id=body.model_id, post_processing=post,
                                include_uncoupled=body.include_uncoupled,
                                include_velocities=body.include_velocities, every=body.every)
    # Returned directly: the result is already JSON-ready and large; re-validating it would cost more
    # than the unroll. Its shape is documented by PlanResponse.
    return JSONResponse(result)


