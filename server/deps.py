"""FastAPI dependencies as ``Annotated`` aliases."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Query, Request

from .security import check_bearer
from .services import Services
from .settings import Settings


def get_services(request: Request) -> Services:
    return request.app.state.services


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


ServicesDep = Annotated[Services, Depends(get_services)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
#: Add to a route's ``dependencies`` (or as a parameter) to require ``Authorization: Bearer <token>``.
RequireToken = Depends(check_bearer)
Authorized = Annotated[None, Depends(check_bearer)]
#: SQLite integers are 64-bit: larger ids and offsets are refused at the boundary (422), not by the driver (500).
MAX_SQL_INT = 2**63 - 1
Offset = Annotated[int, Query(ge=0, le=MAX_SQL_INT, description="items to skip")]
ResourceId = Annotated[int, Path(ge=0, le=MAX_SQL_INT, description="resource id")]
Limit = Annotated[int, Query(ge=1, le=1000, description="page size")]
