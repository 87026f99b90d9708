"""The reactive-dmp FastAPI service.

Public surface: ``create_app(settings)``, ``Settings``, ``build_services(settings)`` / ``Services``
(the in-process services the viser scene binds to). Imports are lazy so that the training worker
process, which imports ``server.worker``, stays light.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Services", "Settings", "build_services", "create_app"]


def __getattr__(name: str) -> Any:
    if name == "create_app":
        from .app import create_app

        return create_app
    if name == "Settings":
        from .settings import Settings

        return Settings
    if name in ("Services", "build_services"):
        from . import services

        return getattr(services, name)
    raise AttributeError(name)
