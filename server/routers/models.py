"""/api/v1/models: the model registry."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, UploadFile, status
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from reactive_dmp.artifacts import MAX_NAME_CHARS

from ..deps import MAX_SQL_INT, RequireToken, ResourceId, ServicesDep
from ..schemas.models import ModelCard, ModelList, ModelPublic
from ..services import PayloadTooLarge, Services
from ..services.models import read_network_zip
from ..storage import ModelRecord

router = APIRouter(prefix="/models", tags=["models"])

MAX_IMPORT_FILES = 32


def public(rec: ModelRecord, active_id: int | None) -> ModelPublic:
    # 'active' is the model in use (plans, the loop), as active_id says: a row flagged active whose
    # artifact could not be loaded at start is not in use (/healthz says why)
    return ModelPublic(id=rec.id, name=rec.name, kind=rec.kind, origin=rec.origin, active=rec.id == active_id,
                       created_at=rec.created_at, sha256=rec.sha256, metrics=rec.card.get("metrics", {}))


def current_active_id(services: Services) -> int | None:
    active = services.models.active()
    return None if active is None else active.id


@router.get("", response_model=ModelList)
def list_models(services: ServicesDep) -> ModelList:
    current = current_active_id(services)
    return ModelList(items=[public(r, current) for r in services.models.list()], active_id=current)


@router.get("/{model_id}", response_model=ModelCard, summary="A model's card (everything but the weights)")
def get_card(model_id: ResourceId, services: ServicesDep) -> ModelCard:
    rec = services.models.record(model_id)
    return ModelCard(**public(rec, current_active_id(services)).model_dump(), card=rec.card)


@router.get("/{model_id}/artifact", summary="Download the model artifact (JSON)",
            responses={409: {"description": "the artifact file cannot be read"},
                       422: {"description": "the artifact file changed since it was registered"}})
def download(model_id: ResourceId, services: ServicesDep) -> Response:
    return Response(services.models.artifact_bytes(model_id), media_type="application/json",
                    headers={"Content-Disposition": f'attachment; filename="model-{model_id}.json"'})


@router.post("/{model_id}/activate", response_model=ModelPublic, dependencies=[RequireToken])
def activate(model_id: ResourceId, services: ServicesDep) -> ModelPublic:
    services.models.activate(model_id)
    return public(services.models.record(model_id), current_active_id(services))


@router.delete("/{model_id}", status_code=status.HTTP_204_NO_CONTENT, dependencies=[RequireToken],
               responses={409: {"description": "the model is active"}})
def delete(model_id: ResourceId, services: ServicesDep) -> None:
    services.models.delete(model_id)


@router.post("/import", status_code=status.HTTP_201_CREATED, response_model=ModelPublic, dependencies=[RequireToken],
             responses={409: {"description": "the artifact is registered already (as the model named in the "
                                             "message); import it with a name to keep a second copy"}},
             summary="Import a project artifact (one JSON file) or a network in the authors' format "
                     "(IW1_1.txt, b1.txt, ... as files, or one zip)")
async def import_model(
    services: ServicesDep,
    files: Annotated[list[UploadFile], File()],
    name: Annotated[str | None, Form(max_length=MAX_NAME_CHARS)] = None,
    primitive_from: Annotated[int | None, Form(ge=0, le=MAX_SQL_INT,
                                               description="model whose primitive an authors' network uses "
                                                           "(default the active model)")] = None,
    activate: Annotated[bool, Form()] = False,
) -> ModelPublic:
    settings = services.settings
    if len(files) > MAX_IMPORT_FILES:
        raise PayloadTooLarge(f"files: at most {MAX_IMPORT_FILES} files, got {len(files)}")
    blobs: dict[str, bytes] = {}
    for f in files:
        data = await f.read(settings.max_upload_bytes + 1)
        if len(data) > settings.max_upload_bytes:
            raise PayloadTooLarge(f"{f.filename}: larger than {settings.max_upload_bytes} bytes")
        blobs[f.filename or f"file{len(blobs)}"] = data
    reg = services.models
    if len(blobs) == 1:
        fname, data = next(iter(blobs.items()))
        if data[:4] == b"PK\x03\x04":
            members = read_network_zip(data, max_total=settings.max_zip_bytes)
            rec = await run_in_threadpool(reg.import_authors_network, members, name=name,
                                          primitive_from=primitive_from, activate=activate)
            return public(rec, current_active_id(services))
        if data.lstrip()[:1] == b"{":
            rec = await run_in_threadpool(reg.import_artifact_bytes, data, name=name, activate=activate)
            return public(rec, current_active_id(services))
        raise ValueError(f"{fname}: expected a model artifact (JSON), a zip of the authors' network files, "
                         "or the network files themselves")
    rec = await run_in_threadpool(reg.import_authors_network, blobs, name=name, primitive_from=primitive_from,
                                  activate=activate)
    return public(rec, current_active_id(services))
