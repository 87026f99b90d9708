"""ModelRegistry: model artifacts on disk, their rows in the database, and the active model.

The active model is held as one immutable ``(id, artifact)`` pair swapped under a lock, so a plan
request that takes ``registry.active()`` once at its start uses one model from start to end even if
another request activates a different one meanwhile. Listeners (the simulation, the viser scene) are
called after every swap.
"""

from __future__ import annotations

import hashlib
import io
import logging
import threading
import uuid
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from reactive_dmp.artifacts import ModelArtifact
from reactive_dmp.coupling import NeuralCoupling, authors_network_from_texts, is_authors_network_file

from ..storage import ModelRecord, Storage
from .errors import Conflict, NotFound, PayloadTooLarge, ServiceError

log = logging.getLogger(__name__)

MAX_ZIP_MEMBERS = 64


@dataclass(frozen=True)
class ActiveModel:
    """The active model: its registry id and its loaded artifact (never mutated; swapped whole)."""

    id: int
    artifact: ModelArtifact


def _sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_network_zip(data: bytes, *, max_total: int) -> dict[str, bytes]:
    """The authors' network files from a zip, read in memory with size limits (never extracted by name).

    Only members whose base name is an authors' network file
    (:func:`reactive_dmp.coupling.is_authors_network_file`) are read; the declared and the actual
    uncompressed sizes are both bounded by ``max_total`` in sum.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        raise ValueError(f"network archive is not a valid zip file ({exc})") from exc
    with zf:
        infos = zf.infolist()
        if len(infos) > MAX_ZIP_MEMBERS:
            raise PayloadTooLarge(f"network archive has {len(infos)} members, at most {MAX_ZIP_MEMBERS} allowed")
        out: dict[str, bytes] = {}
        total = 0
        for info in infos:
            if info.is_dir():
                continue
            base = PurePosixPath(info.filename.replace("\\", "/")).name
            if not is_authors_network_file(base):
                continue
            if base in out:
                raise ValueError(f"network archive holds {base} twice")
            if info.file_size > max_total or total + info.file_size > max_total:
                raise PayloadTooLarge(f"network archive: uncompressed size exceeds {max_total} bytes")
            with zf.open(info) as fh:
                chunk = fh.read(max_total - total + 1)
            if total + len(chunk) > max_total:
                raise PayloadTooLarge(f"network archive: uncompressed size exceeds {max_total} bytes")
            total += len(chunk)
            out[base] = chunk
        return out


def network_from_files(files: dict[str, bytes]) -> NeuralCoupling:
    """Build the coupling network from the authors' text files given as ``{file name: bytes}`` (parsed
    in memory by their base names; any number of layers, see
    :func:`reactive_dmp.coupling.authors_network_from_texts`)."""
    by_base = {PurePosixPath(k.replace("\\", "/")).name: v for k, v in files.items()}
    network_files = {k: v for k, v in by_base.items() if is_authors_network_file(k)}
    if not network_files:
        raise ValueError("authors' network format needs the files IW1_1.txt, b1.txt, LW2_1.txt, b2.txt, ... and "
                         f"x1_step1_*.txt, y1_step1_*.txt (got {sorted(by_base)})")
    params = authors_network_from_texts(network_files, where="uploaded network")
    params.metadata = {"source": "authors_export_upload"}
    return NeuralCoupling(params)


class ModelRegistry:
    """Registered models (artifact files + database rows) and the active one."""

    def __init__(self, storage: Storage, artifacts_dir: Path) -> None:
        self.storage = storage
        self.artifacts_dir = Path(artifacts_dir)
        self.artifacts_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._cache: dict[int, ModelArtifact] = {}
        self._active: ActiveModel | None = None
        self._listeners: list[Callable[[ActiveModel | None], None]] = []

    # --- start-up ----------------------------------------------------------------------------------

    def sweep_orphans(self) -> list[str]:
        """Remove the temporary files of an interrupted atomic write (``.<name>.<random>.tmp``, never
        visible under a model's name) from ``artifacts/``; called at start-up, before anything registers.
        Artifact files no model row references (a ``kill -9`` between the file and its row, a file copied
        in by hand, or the artifacts of another database on this data directory) are kept and logged:
        an orphan costs disk space only, a wrong delete costs a model. Returns the removed names."""
        referenced = {Path(r.artifact_path).name for r in self.storage.list_models()}
        removed, kept = [], []
        for path in sorted(self.artifacts_dir.iterdir()):
            if not path.is_file():
                continue
            if path.name.startswith(".") and path.name.endswith(".tmp"):
                path.unlink(missing_ok=True)
                removed.append(path.name)
            elif path.name not in referenced:
                kept.append(path.name)
        if removed:
            log.warning("removed %d unfinished temporary file(s) from %s: %s", len(removed), self.artifacts_dir,
                        removed)
        if kept:
            log.warning("kept %d file(s) in %s that no model of database %s references: %s", len(kept),
                        self.artifacts_dir, self.storage.path, kept)
        return removed

    # --- loading -----------------------------------------------------------------------------------

    def load_active_from_db(self) -> str | None:
        """Load the model the database flags active; returns why it could not be (for /healthz), else None."""
        rec = self.storage.active_model()
        active, problem = None, None
        if rec is not None:
            try:
                active = ActiveModel(rec.id, self.artifact(rec.id))
            except (ValueError, ServiceError) as exc:
                problem = f"active model {rec.id} ({rec.name}) could not be loaded: {exc}"
                log.error("%s", problem)
        self._swap(active)
        return problem

    def artifact(self, model_id: int) -> ModelArtifact:
        """The loaded artifact of a registered model (cached; artifacts are immutable once registered)."""
        with self._lock:
            if model_id in self._cache:
                return self._cache[model_id]
        art = ModelArtifact.loads(self.artifact_bytes(model_id))
        with self._lock:
            self._cache[model_id] = art
        return art

    def artifact_file(self, rec: ModelRecord) -> Path:
        """Where a model's artifact file is. Rows store its name relative to ``artifacts/``; an older row's
        absolute path is used while its file is there, else the same name in this ``artifacts/`` (a
        moved or restored data directory)."""
        path = Path(rec.artifact_path)
        if path.is_absolute():
            return path if path.is_file() else self.artifacts_dir / path.name
        return self.artifacts_dir / path

    def artifact_bytes(self, model_id: int) -> bytes:
        """The artifact file of a registered model, checked against its registered sha256: Conflict (409)
        naming it when it cannot be read, ValueError (422) when its contents changed."""
        rec = self.record(model_id)
        path = self.artifact_file(rec)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise Conflict(f"model {model_id}: its artifact file {path.name} cannot be read from "
                           f"{self.artifacts_dir} ({exc.strerror or exc})") from exc
        # a file replaced or damaged on disk must not be used (or served) under the registered model's name
        sha256 = hashlib.sha256(data).hexdigest()
        if sha256 != rec.sha256:
            raise ValueError(f"model {model_id}: its artifact file {path.name} has changed since it was registered "
                             f"(sha256 {sha256[:12]}..., registered {rec.sha256[:12]}...); refusing to load it")
        return data

    def record(self, model_id: int) -> ModelRecord:
        rec = self.storage.get_model(model_id)
        if rec is None:
            raise NotFound(f"model {model_id} does not exist")
        return rec

    def list(self) -> list[ModelRecord]:
        return self.storage.list_models()

    def count(self) -> int:
        return len(self.storage.list_models())

    # --- registering -------------------------------------------------------------------------------

    def register(self, artifact: ModelArtifact, *, origin: str, activate: bool = False,
                 job_update: tuple[int, dict[str, Any]] | None = None, unique: bool = False) -> ModelRecord:
        """Write the artifact atomically under ``artifacts/``, then commit its row (and maybe activate it;
        ``job_update``: the job that made it, finished in the same transaction, see ``insert_model``).
        ValueError, with nothing written, for a model the planner could not use. ``unique`` (imports):
        Conflict, with nothing written, when a registered model's file holds the same bytes."""
        from .plan import check_plannable  # plan imports this module

        try:
            check_plannable(artifact.primitive)
        except ValueError as exc:
            raise ValueError(f"model {artifact.name!r}: {exc}") from exc
        path = self.artifacts_dir / f"{uuid.uuid4().hex}.json"
        artifact.save(path)
        sha256 = _sha256_file(path)
        # Under the lock activate() and delete() take: the active flag committed here and the model in
        # memory change together, with no other activation in between (which left them disagreeing).
        with self._lock:
            twin = self.storage.model_with_sha256(sha256) if unique else None
            if twin is not None:
                path.unlink(missing_ok=True)
                raise Conflict(f"this artifact is registered already, as model {twin.id} ({twin.name!r}); "
                               "import it under another name to keep a second copy")
            try:
                model_id = self.storage.insert_model(name=artifact.name, kind=artifact.kind, card=artifact.card(),
                                                     artifact_path=path.name, sha256=sha256, origin=origin,
                                                     activate=activate, job_update=job_update)
            except BaseException:
                path.unlink(missing_ok=True)
                raise
            self._cache[model_id] = artifact
            if activate:
                self._swap(ActiveModel(model_id, artifact))
        return self.record(model_id)

    def register_file(self, path: str | Path, *, origin: str, activate: bool = False) -> ModelRecord:
        return self.register(ModelArtifact.load(path), origin=origin, activate=activate)

    def import_artifact_bytes(self, data: bytes, *, name: str | None = None, activate: bool = False) -> ModelRecord:
        art = ModelArtifact.loads(data, name=name)
        return self.register(art, origin="import:artifact", activate=activate, unique=True)

    def import_authors_network(self, files: dict[str, bytes], *, name: str | None = None,
                               primitive_from: int | None = None, activate: bool = False) -> ModelRecord:
        """A network in the authors' text format, planned with the primitive of a registered model
        (``primitive_from``, default the active model)."""
        net = network_from_files(files)
        base = self.active() if primitive_from is None else ActiveModel(primitive_from, self.artifact(primitive_from))
        if base is None:
            raise Conflict("importing a network in the authors' format needs a baseline primitive: "
                           "activate a model first or pass primitive_from")
        art = ModelArtifact.from_model(name or "authors-network", net, base.artifact.primitive,
                                       post_processing=base.artifact.post_processing,
                                       training={"source": "authors' exported network", "primitive_from": base.id})
        return self.register(art, origin="import:authors", activate=activate)

    # --- active model ------------------------------------------------------------------------------

    def active(self) -> ActiveModel | None:
        """One consistent reference to the active model (read once per request)."""
        return self._active

    def activate(self, model_id: int) -> ActiveModel:
        # Serialised with delete() and register() by the registry lock; the row is checked in the same
        # transaction that moves the flag, as the artifact cache may still hold a model deleted meanwhile.
        with self._lock:
            art = self.artifact(model_id)
            if not self.storage.set_active_model(model_id):
                raise NotFound(f"model {model_id} does not exist")
            active = ActiveModel(model_id, art)
            self._swap(active)
        return active

    def _swap(self, active: ActiveModel | None) -> None:
        with self._lock:
            self._active = active
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn(active)
            except Exception:  # a listener must not break activation
                log.exception("active-model listener failed")

    def subscribe(self, fn: Callable[[ActiveModel | None], None]) -> None:
        """Call ``fn(active)`` after every change of the active model."""
        with self._lock:
            self._listeners.append(fn)

    def update_metrics(self, model_id: int, metrics: dict[str, Any]) -> ModelRecord:
        """Merge evaluation numbers into the card in the database (the artifact file stays as written)."""
        rec = self.record(model_id)
        card = dict(rec.card)
        card["metrics"] = {**card.get("metrics", {}), **metrics}
        self.storage.update_model_card(model_id, card)
        return self.record(model_id)

    def delete(self, model_id: int) -> None:
        with self._lock:  # not between an activation's check of the row and its swap
            rec = self.record(model_id)
            if rec.active or not self.storage.delete_model(model_id):
                if self._active is None or self._active.id != model_id:  # listed inactive: say why it is kept
                    raise Conflict(f"model {model_id} is flagged active in the database but could not be loaded "
                                   "(see /healthz); activate another model before deleting it")
                raise Conflict(f"model {model_id} is the active model; activate another one before deleting it")
            self._cache.pop(model_id, None)
        try:
            path = self.artifact_file(rec)
            if path.parent.resolve() == self.artifacts_dir.resolve():
                path.unlink(missing_ok=True)
        except OSError as exc:
            log.warning("could not remove artifact of model %s: %s", model_id, exc)


def unseen_summary(card: dict[str, Any]) -> dict[str, Any] | None:
    """The 63-sphere benchmark summary stored on a card, if any."""
    metrics = card.get("metrics") or {}
    found = metrics.get("unseen")
    return found if isinstance(found, dict) else None


__all__: Sequence[str] = ("ActiveModel", "ModelRegistry", "network_from_files", "read_network_zip")
