"""FastAPI dependencies as ``Annotated`` aliases."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Query, Request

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
Offset = Annotated[int, Query(ge=0, description="items to skip")]
Limit = Annotated[int, Query(ge=1, le=1000, description="page size")]
