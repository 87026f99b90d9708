"""/api/v1/plan: coupled and uncoupled trajectories with their metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response

from ..deps import ServicesDep
from ..schemas.plan import PlanRequest, PlanResponse
from ..services.plan import json_bytes

router = APIRouter(prefix="/plan", tags=["plan"])


@router.post("", response_model=PlanResponse, summary="Plan one scene or a batch ('scenes')")
def plan(body: PlanRequest, services: ServicesDep) -> Response:
    post = body.post_processing.model_dump(exclude_none=True) if body.post_processing else None
    check = body.plan_check.model_dump() if body.plan_check else None
    result = services.plan.plan(body.scene_dicts(), model_id=body.model_id, post_processing=post, plan_check=check,
                                include_uncoupled=body.include_uncoupled,
                                include_velocities=body.include_velocities, every=body.every, arrays=True)
    # Serialised directly: the result is large; validating it against PlanResponse (which documents its
    # shape) would cost more than the unroll.
    return Response(json_bytes(result), media_type="application/json")


