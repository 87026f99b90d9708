"""The services layer between the HTTP routes (and the viser scene) and the library.

``build_services(settings)`` wires them up; ``Services.start()`` opens what runs in the background
(the training dispatcher, the simulation loop) and ``Services.close()`` stops it. Everything here is
usable in-process without HTTP: the frontend binds to the same ``Services`` object.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..storage import Storage
from .demonstrations import DemonstrationService, UploadedFile
from .errors import Conflict, NotFound, PayloadTooLarge, ServiceError, Unavailable
from .models import ActiveModel, ModelRegistry
from .plan import PlanService
from .training import JobParams, TrainingService

if TYPE_CHECKING:
    from ..settings import Settings
    from .simulation import SimulationService

log = logging.getLogger(__name__)

DEFAULT_MODEL_KEY = "default_model_registered"


@dataclass
class Services:
    """All services of one server instance."""

    settings: Settings
    storage: Storage
    demonstrations: DemonstrationService
    models: ModelRegistry
    training: TrainingService
    plan: PlanService
    simulation: SimulationService | None = None
    startup_notes: list[str] = field(default_factory=list)
    extras: dict[str, Any] = field(default_factory=dict)

    def start(self) -> None:
        """Register the shipped default model on first start, load the active model, start background work."""
        self.models.sweep_orphans()  # leftovers of a crash: never visible, never mistaken for models
        self._register_default_model()
        problem = self.models.load_active_from_db()
        if problem is not None:
            self.startup_notes.append(problem)
        self.training.start()
        if self.simulation is not None:
            if self.settings.switch_interval_s is not None:
                self.extras["previous_switch_interval"] = sys.getswitchinterval()
                sys.setswitchinterval(self.settings.switch_interval_s)
            self.simulation.start()

    def _register_default_model(self) -> None:
        if self.storage.get_meta(DEFAULT_MODEL_KEY) is not None:
            return
        path = Path(self.settings.default_model_path)
        if not path.is_file():
            self.startup_notes.append(f"default model {path} not found: no model registered")
            log.warning("default model %s not found; starting without a model", path)
            return
        try:
            rec = self.models.register_file(path, origin=f"default:{path.name}",
                                            activate=self.storage.active_model() is None)
        except ValueError as exc:
            self.startup_notes.append(f"default model {path} is invalid: {exc}")
            log.error("default model %s is invalid: %s", path, exc)
            return
        self.storage.set_meta(DEFAULT_MODEL_KEY, str(rec.id))

    def close(self) -> None:
        if self.simulation is not None:
            self.simulation.close()
            if "previous_switch_interval" in self.extras:
                sys.setswitchinterval(self.extras.pop("previous_switch_interval"))
        self.training.close()
        self.plan.close()
        self.storage.close()

    def health(self) -> dict[str, Any]:
        active = self.models.active()
        db_ok = self.storage.ping()
        sim = self.simulation.health() if self.simulation is not None else {"enabled": False}
        loop_ok = not sim.get("enabled") or bool(sim.get("ok"))  # an enabled 300 Hz loop must be running
        return {
            "status": "ok" if db_ok and active is not None and loop_ok else "degraded",
            "database": {"ok": db_ok, "path": str(self.storage.path)},
            "model": None if active is None else {"id": active.id, "name": active.artifact.name,
                                                  "kind": active.artifact.kind},
            "loop": sim,
            "training": {"running_job": self.training.running_job()},
            "notes": list(self.startup_notes),
        }


def build_services(settings: Settings) -> Services:
    """Open the database and build every service (nothing runs until ``start``)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    storage = Storage(settings.database_path)
    registry = ModelRegistry(storage, settings.artifacts_dir)
    services = Services(
        settings=settings,
        storage=storage,
        demonstrations=DemonstrationService(storage, max_file_bytes=settings.max_upload_bytes,
                                            max_files=settings.max_upload_files),
        models=registry,
        training=TrainingService(storage, registry, max_epochs_cap=settings.training_max_epochs),
        plan=PlanService(registry, max_scenes=settings.max_plan_scenes,
                         batch_window_s=settings.plan_batch_window_ms / 1000.0, workers=settings.plan_workers),
    )
    if settings.sim_enabled:
        try:
            from .simulation import SimulationService

            services.simulation = SimulationService(registry, rate_hz=settings.sim_rate_hz,
                                                    autostart=settings.sim_autostart,
                                                    realtime_priority=settings.sim_realtime_priority)
        except ImportError as exc:
            services.startup_notes.append(f"simulation unavailable: {exc}")
            log.warning("simulation unavailable: %s", exc)
    return services


__all__ = [
    "ActiveModel", "Conflict", "DemonstrationService", "JobParams", "ModelRegistry", "NotFound", "PayloadTooLarge",
    "PlanService", "ServiceError", "Services", "TrainingService", "Unavailable", "UploadedFile", "build_services",
]
