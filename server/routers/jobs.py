"""/api/v1/jobs: training jobs."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, status

from ..deps import Limit, Offset, RequireToken, ResourceId, ServicesDep
from ..schemas.jobs import JobCreate, JobDetail, JobList, JobPublic
from ..services import JobParams
from ..storage import JobRecord

router = APIRouter(prefix="/jobs", tags=["jobs"])


def public(job: JobRecord) -> JobPublic:
    return JobPublic(id=job.id, status=job.status, params=job.params, progress=job.progress, info=job.info,  # type: ignore[arg-type]
                     model_id=job.model_id, activated=job.activated, error=job.error, created_at=job.created_at,
                     started_at=job.started_at, finished_at=job.finished_at)


def detail(job: JobRecord) -> JobDetail:
    return JobDetail(**public(job).model_dump(), loss_curve=job.loss_curve)  # type: ignore[arg-type]


@router.post("", status_code=status.HTTP_202_ACCEPTED, response_model=JobDetail, dependencies=[RequireToken],
             summary="Start a training job (runs in a worker process)")
def start_job(body: JobCreate, services: ServicesDep) -> JobDetail:
    job = services.training.submit(JobParams(**body.model_dump()))
    return detail(job)


@router.get("", response_model=JobList)
def list_jobs(services: ServicesDep, offset: Offset = 0, limit: Limit = 100,
              status_: Annotated[Literal["queued", "running", "succeeded", "failed", "cancelled"] | None,
                                 Query(alias="status")] = None) -> JobList:
    items, total = services.training.list(status=status_, offset=offset, limit=limit)
    return JobList(items=[public(j) for j in items], total=total, offset=offset, limit=limit)


@router.get("/{job_id}", response_model=JobDetail, summary="Status, progress and loss curve")
def get_job(job_id: ResourceId, services: ServicesDep) -> JobDetail:
    return detail(services.training.get(job_id))


@router.post("/{job_id}/cancel", response_model=JobDetail, dependencies=[RequireToken])
def cancel_job(job_id: ResourceId, services: ServicesDep) -> JobDetail:
    return detail(services.training.cancel(job_id))
