"""/api/v1/demonstrations: upload (multipart or JSON), list, read, delete."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Query, UploadFile, status
from starlette.concurrency import run_in_threadpool

from ..deps import Limit, Offset, RequireToken, ResourceId, ServicesDep
from ..schemas.demonstrations import (
    DemonstrationCreate,
    DemonstrationList,
    DemonstrationPublic,
    DemonstrationsCreated,
    DemonstrationWithData,
)
from ..services import PayloadTooLarge, UploadedFile
from ..services.demonstrations import parse_obstacles
from ..storage import DemoRecord

router = APIRouter(prefix="/demonstrations", tags=["demonstrations"])


def public(rec: DemoRecord) -> DemonstrationPublic:
    return DemonstrationPublic(id=rec.id, name=rec.name, setting=rec.setting, shape=rec.shape, source=rec.source,
                               n_samples=rec.n_samples, duration_s=rec.duration_s, obstacles=rec.obstacles,
                               sha256=rec.sha256, created_at=rec.created_at,
                               warnings=list(rec.meta.get("warnings", [])) if isinstance(rec.meta, dict) else [])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=DemonstrationsCreated,
             dependencies=[RequireToken], summary="Upload one or many demonstration files (all or nothing)")
async def upload(
    services: ServicesDep,
    files: Annotated[list[UploadFile], File(description="reference 10-column text, CSV, NPZ or JSON files")],
    setting: Annotated[str | None, Form()] = None,
    shape: Annotated[str | None, Form(description="optional check of the obstacles' shape")] = None,
    source: Annotated[str | None, Form()] = None,
    obstacles: Annotated[str | None, Form(description="JSON list of obstacles for formats without any")] = None,
) -> DemonstrationsCreated:
    svc = services.demonstrations
    if len(files) > svc.max_files:
        raise PayloadTooLarge(f"files: {len(files)} files in one batch, at most {svc.max_files} allowed")
    uploaded = []
    for f in files:
        data = await f.read(svc.max_file_bytes + 1)
        if len(data) > svc.max_file_bytes:
            raise PayloadTooLarge(f"{f.filename}: larger than {svc.max_file_bytes} bytes per file")
        uploaded.append(UploadedFile(f.filename or "upload", data))
    obs = parse_obstacles(obstacles)
    records = await run_in_threadpool(svc.upload, uploaded, setting=setting, shape=shape, source=source,
                                      obstacles=obs)
    return DemonstrationsCreated(created=[public(r) for r in records])


@router.post("/json", status_code=status.HTTP_201_CREATED, response_model=DemonstrationsCreated,
             dependencies=[RequireToken], summary="Store one demonstration given as JSON")
def create_json(body: DemonstrationCreate, services: ServicesDep) -> DemonstrationsCreated:
    svc = services.demonstrations
    demo = svc.parse_json(body.to_library(), name=body.name)
    return DemonstrationsCreated(created=[public(r) for r in svc.store([demo])])


@router.get("", response_model=DemonstrationList, summary="List demonstrations (filters and pagination)")
def list_demos(services: ServicesDep, offset: Offset = 0, limit: Limit = 100,
               shape: Annotated[str | None, Query()] = None, setting: Annotated[str | None, Query()] = None,
               source: Annotated[str | None, Query()] = None) -> DemonstrationList:
    items, total = services.demonstrations.list(shape=shape, setting=setting, source=source, offset=offset,
                                                limit=limit)
    return DemonstrationList(items=[public(r) for r in items], total=total, offset=offset, limit=limit)


@router.get("/{demo_id}", response_model=DemonstrationWithData, summary="One demonstration with its data")
def get_demo(demo_id: ResourceId, services: ServicesDep) -> DemonstrationWithData:
    rec, data = services.demonstrations.get_json(demo_id)
    return DemonstrationWithData(**public(rec).model_dump(), data=data)


@router.delete("/{demo_id}", status_code=status.HTTP_204_NO_CONTENT, dependencies=[RequireToken])
def delete_demo(demo_id: ResourceId, services: ServicesDep) -> None:
    services.demonstrations.delete(demo_id)
