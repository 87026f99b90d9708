"""The FastAPI application factory.

``create_app(settings)`` builds the app; its lifespan opens the database, registers and activates
the shipped default model on first start, starts the training dispatcher and the simulation loop
and, when ``settings.scene_enabled``, the viser scene through ``frontend.scene.start_scene(services,
settings)`` (a missing frontend package is reported in /healthz, not an error).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, FastAPI

from .errors import BodyLimitMiddleware, document_errors, install_error_handlers
from .routers import demonstrations, health, jobs, models, plan, sim
from .security import install_log_redaction
from .services import Services, build_services
from .settings import Settings

log = logging.getLogger("server")

API_PREFIX = "/api/v1"


def _start_scene(services: Services, settings: Settings) -> Any:
    try:
        from frontend.scene import start_scene  # type: ignore[import-not-found]
    except ImportError as exc:
        services.startup_notes.append(f"scene not started: frontend.scene.start_scene unavailable ({exc})")
        log.warning("scene not started: %s", exc)
        return None
    try:
        return start_scene(services, settings)
    except Exception as exc:  # the API keeps running without the scene
        services.startup_notes.append(f"scene failed to start: {exc}")
        log.exception("scene failed to start")
        return None


def _stop_scene(handle: Any) -> None:
    for name in ("stop", "close"):
        fn = getattr(handle, name, None)
        if callable(fn):
            try:
                fn()
            except Exception:
                log.exception("scene failed to stop")
            return


def create_app(settings: Settings | None = None, *, services: Services | None = None) -> FastAPI:
    """Build the app. ``services`` may be given to share an already built set (else built at start-up)."""
    settings = settings or Settings()
    install_log_redaction()
    token = settings.resolve_token()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        svc = services or build_services(settings)
        svc.start()
        app.state.services = svc
        scene = _start_scene(svc, settings) if settings.scene_enabled else None
        svc.extras["scene"] = scene
        try:
            yield
        finally:
            if scene is not None:
                _stop_scene(scene)
            svc.close()

    app = FastAPI(title="reactive-dmp service", version="0.1.0", lifespan=lifespan,
                  description="DMPs with a learned obstacle-avoidance coupling term (Rai et al., ICRA 2017): "
                              "demonstrations, training jobs, a model registry, planning and a simulated "
                              "300 Hz WAM loop. Mutating endpoints need `Authorization: Bearer <token>`.")
    app.state.settings = settings
    app.state.token = token
    install_error_handlers(app)
    max_body = min(settings.max_request_bytes, settings.max_upload_bytes * settings.max_upload_files + 1024 * 1024)
    app.add_middleware(BodyLimitMiddleware, max_bytes=max_body)
    api = APIRouter(prefix=API_PREFIX)
    for r in (demonstrations.router, models.router, jobs.router, plan.router, sim.router):
        api.include_router(r)
    app.include_router(api)
    app.include_router(health.router)
    document_errors(app)
    return app
