"""DemonstrationService: validate uploaded demonstrations and store them, all or nothing."""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from reactive_dmp import jsonio
from reactive_dmp.demos.io import (
    demonstration_from_json,
    demonstration_to_json,
    load_demonstration,
    read_npz,
    same_obstacles,
    sniff_format,
    write_npz,
)
from reactive_dmp.demos.training_set import (
    SHAPES,
    TrainingDemos,
    matching_shapes,
    obstacle_shapes,
    select_training_demos,
)
from reactive_dmp.demos.types import Demonstration, DemonstrationError
from reactive_dmp.obstacles import Obstacle, obstacle_from_dict

from ..storage import DemoRecord, NewDemo, Storage
from .errors import Conflict, NotFound, PayloadTooLarge
from .plan import MAX_OBSTACLES, within_point_limit

#: Uncompressed total of one NPZ upload (its arrays), bytes: a demonstration of 100,000 samples with
#: positions, velocities and accelerations is 7 MB; anything far larger is an archive bomb.
MAX_NPZ_UNCOMPRESSED = 32 * 1024 * 1024
MAX_NPZ_MEMBERS = 32


def check_file_name(name: str, label: str = "files") -> str:
    """A client file name must be a plain name: no directories, no '..', no control characters.

    Names are only labels here (nothing is written under them), but one that tries to climb out of a
    folder is refused rather than stored, so no later export can be tricked by it.
    """
    if not name or name in (".", "..") or "/" in name or "\\" in name or any(ord(ch) < 32 for ch in name):
        raise DemonstrationError(f"file name {name!r} must be a plain file name (no path, no control characters)",
                                 field=label)
    if len(name) > 255:
        raise DemonstrationError("file name is longer than 255 characters", field=label)
    return name


def check_npz_limits(data: bytes, label: str, max_total: int = MAX_NPZ_UNCOMPRESSED) -> None:
    """Refuse an NPZ whose arrays would need more than ``max_total`` bytes, before numpy allocates them.

    Both the zip members' declared sizes and each ``.npy`` header's shape x itemsize are bounded (a
    header may declare far more elements than the member holds: numpy would allocate them all first).
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:
        return  # not a zip: the library reports what it is
    with zf:
        infos = zf.infolist()
        if len(infos) > MAX_NPZ_MEMBERS:
            raise PayloadTooLarge(f"{label}: NPZ holds {len(infos)} arrays, at most {MAX_NPZ_MEMBERS} allowed")
        total = sum(info.file_size for info in infos)
        if total > max_total:
            raise PayloadTooLarge(f"{label}: NPZ arrays total {total} bytes uncompressed, at most {max_total} allowed")
        for info in infos:
            if not info.filename.endswith(".npy"):
                continue
            try:
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                        np.lib.format.read_array_header_2_0
                    shape, _, dtype = read(fh)
            except Exception:  # noqa: BLE001 - malformed headers are reported by the library's loader
                continue
            declared = int(np.prod(shape, dtype=object)) * max(int(dtype.itemsize), 1)
            if declared > max_total or declared > info.file_size:
                raise PayloadTooLarge(f"{label}: array {info.filename[:-4]!r} declares {declared} bytes "
                                      f"(shape {tuple(shape)}), more than it holds or than {max_total} allowed")


@dataclass
class UploadedFile:
    """One uploaded file: its client-side name and its bytes."""

    filename: str
    data: bytes


def parse_obstacles(raw: str | list[Any] | None, label: str = "obstacles") -> list[Obstacle] | None:
    """Obstacles given with an upload (a JSON list of obstacle dicts), or None."""
    if raw is None or raw == "":
        return None
    items = raw
    if isinstance(raw, str):
        try:
            items = jsonio.loads(raw)
        except json.JSONDecodeError as exc:
            raise DemonstrationError(f"is not valid JSON ({exc.msg})", field=label) from exc
    if not isinstance(items, list):
        raise DemonstrationError("must be a JSON list of obstacle objects", field=label)
    out = []
    for i, item in enumerate(items):
        try:
            out.append(obstacle_from_dict(item))
        except ValueError as exc:
            raise DemonstrationError(str(exc), field=f"{label}[{i}]") from exc
    return out


def _motion_key(demo: Demonstration) -> str:
    """What makes two demonstrations one: the time stamps, positions and obstacles (not the name, the
    labels or the metadata, which a renamed copy changes)."""
    h = hashlib.sha256()
    for arr in (demo.t, demo.positions):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    h.update(json.dumps([o.to_dict() for o in demo.obstacles], sort_keys=True).encode())
    return h.hexdigest()


def _check_setting(demo: Demonstration, label: str) -> None:
    """Refuse an avoidance demo labelled ``"baseline"``, the formats' default when no setting is given:
    it would be listed and trained as a baseline reach (the dataset loader refuses the same)."""
    if demo.obstacles and demo.setting == "baseline":
        raise DemonstrationError("has obstacles but the setting 'baseline' (the default when none is given): give "
                                 "the setting it belongs to ('setting' form field or JSON key); the settings group "
                                 "a task's demonstrations among one obstacle, baseline reaches carry none",
                                 name=label, field="setting")


def _check_label(value: str | None, field: str) -> str | None:
    """``value`` if it is a label the store takes: 1 to 100 characters, no white space at its ends
    (refused, not stripped: a JSON body and a form field with the same label must store the same)."""
    if value is None:
        return None
    if value != value.strip():
        raise DemonstrationError("must not start or end with white space", field=field)
    if not value or len(value) > 100:
        raise DemonstrationError("must be 1 to 100 characters", field=field)
    return value


class DemonstrationService:
    """Stores validated demonstrations; usable in-process (e.g. by the viser scene) without HTTP."""

    def __init__(self, storage: Storage, *, max_file_bytes: int, max_files: int) -> None:
        self.storage = storage
        self.max_file_bytes = max_file_bytes
        self.max_files = max_files

    # --- parsing ---------------------------------------------------------------------------------------

    def parse_files(self, files: Sequence[UploadedFile], *, setting: str | None = None, shape: str | None = None,
                    source: str | None = None, obstacles: list[Obstacle] | None = None) -> list[Demonstration]:
        """Validate every file (nothing is stored); raises DemonstrationError naming the file and field."""
        if not files:
            raise DemonstrationError("at least one file is required", field="files")
        if len(files) > self.max_files:
            raise PayloadTooLarge(f"files: {len(files)} files in one batch, at most {self.max_files} allowed")
        setting, source = _check_label(setting, "setting"), _check_label(source, "source")
        if shape is not None and shape not in SHAPES:
            raise DemonstrationError(f"must be one of {list(SHAPES)}, got {shape!r}", field="shape")
        demos = []
        for f in files:
            if len(f.data) > self.max_file_bytes:
                raise PayloadTooLarge(f"{f.filename}: {len(f.data)} bytes, at most {self.max_file_bytes} per file")
            check_file_name(f.filename)
            if not f.data:
                raise DemonstrationError("is empty", name=f.filename)
            if f.data[:4] == b"PK\x03\x04":
                check_npz_limits(f.data, f.filename)
            # NPZ and JSON carry their obstacles (none for a baseline reach): the form field, for formats that
            # carry none, must not replace them silently (an empty list made a detour demo a baseline reach)
            carries = sniff_format(f.data, f.filename or "upload") in ("npz", "json")
            try:
                demo = load_demonstration(f.data, name=f.filename or "upload",
                                          obstacles=None if carries else obstacles, setting=setting, source=source)
            except ArithmeticError as exc:  # e.g. OverflowError from time stamps near 1e308
                raise DemonstrationError(f"numbers out of range ({exc})", name=f.filename) from exc
            if carries and obstacles is not None and not same_obstacles(obstacles, demo.obstacles):
                raise DemonstrationError(
                    f"carries its own obstacles ({len(demo.obstacles)}), and the 'obstacles' form field gives "
                    "others: the field is for formats that carry none (CSV, reference text); leave it out",
                    name=f.filename, field="obstacles")
            self._check_shape(demo, shape, f.filename)
            _check_setting(demo, f.filename)
            if not demo.name:
                demo.name = f.filename or "upload"
            demos.append(demo)
        return demos

    @staticmethod
    def _check_shape(demo: Demonstration, shape: str | None, label: str) -> None:
        if shape is None or demo.shape in matching_shapes(shape):
            return
        if not demo.obstacles:
            raise DemonstrationError(f"shape {shape!r} given but the demonstration carries no obstacle; "
                                     "pass its geometry in 'obstacles'", name=label, field="shape")
        raise DemonstrationError(f"shape {shape!r} given but the obstacles are of shape {demo.shape!r}", name=label,
                                 field="shape")

    def parse_json(self, body: dict[str, Any], *, name: str | None = None) -> Demonstration:
        try:
            demo = demonstration_from_json(body, name=name or str(body.get("name") or "<json>"))
        except ArithmeticError as exc:  # e.g. OverflowError from time stamps near 1e308
            raise DemonstrationError(f"numbers out of range ({exc})", name=name or "<json>") from exc
        if "shape" in body and body["shape"] is not None:
            self._check_shape(demo, str(body["shape"]), name or demo.name or "<json>")
        _check_setting(demo, name or demo.name or "<json>")
        return demo

    # --- storing ---------------------------------------------------------------------------------------

    def store(self, demos: Sequence[Demonstration]) -> list[DemoRecord]:
        """Store all demos in one transaction (all or nothing)."""
        rows = []
        for d in demos:
            # every way in (files, JSON, the scene) ends here: labels as the multipart form limits them
            for field in ("setting", "source"):
                try:
                    _check_label(getattr(d, field), field)
                except DemonstrationError as exc:
                    raise DemonstrationError(exc.reason, name=d.name, field=field) from None
            _check_setting(d, d.name)
            if len(d.name or "") > 200:
                raise DemonstrationError("must be at most 200 characters", name=d.name[:40] + "...", field="name")
            # /plan and the simulation take no more; a stored scene must be one they can replay
            if len(d.obstacles) > MAX_OBSTACLES:
                raise DemonstrationError(f"at most {MAX_OBSTACLES} obstacles, got {len(d.obstacles)}", name=d.name,
                                         field="obstacles")
            for i, ob in enumerate(d.obstacles):
                try:
                    within_point_limit(ob)
                except ValueError as exc:
                    raise DemonstrationError(str(exc), name=d.name, field=f"obstacles[{i}]") from None
            buf = io.BytesIO()
            write_npz(d, buf)
            data = buf.getvalue()
            rows.append(NewDemo(name=d.name or "demo", setting=d.setting, shape=d.shape, source=d.source,
                                n_samples=d.n_samples, duration_s=d.duration,
                                obstacles=[o.to_dict() for o in d.obstacles], meta=d.meta, data=data,
                                sha256=hashlib.sha256(data).hexdigest()))
        keys = self._motion_keys(demos)
        ids = self.storage.insert_demos(rows, check=lambda: self._check_not_stored(demos, keys))
        return [self.get_record(i) for i in ids]

    @staticmethod
    def _motion_keys(demos: Sequence[Demonstration]) -> list[str]:
        """Each demo's :func:`_motion_key`; Conflict (409) for a batch holding one demonstration twice (it
        would weigh twice in training). Needs no database, so it runs before the insert's transaction."""
        first: dict[str, str] = {}
        keys = []
        for d in demos:
            key = _motion_key(d)
            if key in first:
                raise Conflict(f"{d.name}: the batch holds the same demonstration twice (also as {first[key]!r}): "
                               "the same motion among the same obstacles would weigh twice in training")
            first[key] = d.name
            keys.append(key)
        return keys

    def _check_not_stored(self, demos: Sequence[Demonstration], keys: Sequence[str]) -> None:
        """Conflict (409) for a demonstration stored already: the same motion among the same obstacles,
        whatever its file name, labels or metadata. Runs inside the insert's transaction."""
        for d, key in zip(demos, keys, strict=True):
            for demo_id, blob in self.storage.demo_blobs_like(d.shape, d.n_samples, d.duration):
                if _motion_key(read_npz(blob, name=f"#{demo_id}", validate=False)) == key:
                    raise Conflict(f"{d.name}: stored already as demonstration #{demo_id} (the same motion among "
                                   "the same obstacles); a copy would weigh twice in training: delete the stored "
                                   "one to store it again")

    def upload(self, files: Sequence[UploadedFile], **kw: Any) -> list[DemoRecord]:
        """Validate every file, then store them all in one transaction."""
        return self.store(self.parse_files(files, **kw))

    def add(self, demo: Demonstration) -> DemoRecord:
        """Store one demonstration (e.g. recorded by teleoperation in the scene)."""
        return self.store([demo])[0]

    # --- reading ---------------------------------------------------------------------------------------

    def list(self, *, shape: str | None = None, setting: str | None = None, source: str | None = None,
             offset: int = 0, limit: int = 100) -> tuple[list[DemoRecord], int]:
        if shape is not None and shape not in SHAPES:  # as uploads and jobs: a misspelt shape lists nothing
            raise DemonstrationError(f"must be one of {list(SHAPES)}, got {shape!r}", field="shape")
        shapes = None if shape is None else matching_shapes(shape)  # ?shape=box lists the cubes too
        items = self.storage.list_demos(shape=shapes, setting=setting, source=source, offset=offset, limit=limit)
        return items, self.storage.count_demos(shape=shapes, setting=setting, source=source)

    def count(self) -> int:
        return self.storage.count_demos()

    def get_record(self, demo_id: int) -> DemoRecord:
        found = self.storage.get_demo(demo_id)
        if found is None:
            raise NotFound(f"demonstration {demo_id} does not exist")
        return found[0]

    def get(self, demo_id: int) -> tuple[DemoRecord, Demonstration]:
        found = self.storage.get_demo(demo_id)
        if found is None:
            raise NotFound(f"demonstration {demo_id} does not exist")
        record, blob = found
        demo = read_npz(blob, name=record.name, validate=False)
        demo.setting, demo.source, demo.name = record.setting, record.source, record.name
        return record, demo

    def get_json(self, demo_id: int) -> tuple[DemoRecord, dict[str, Any]]:
        record, demo = self.get(demo_id)
        return record, demonstration_to_json(demo)

    def delete(self, demo_id: int) -> None:
        if not self.storage.delete_demo(demo_id):
            raise NotFound(f"demonstration {demo_id} does not exist")


def count_multi_obstacle_demos(storage: Storage, *, shapes: Sequence[str] | None = None,
                               settings: Sequence[str] | None = None) -> int:
    """Stored demonstrations that match the filter but have several obstacles (left out by
    :func:`load_stored_demos`, which counts them itself in the same read)."""
    kw = {"shape": obstacle_shapes(shapes), "setting": list(settings) if settings else None}
    return storage.count_demos(**kw) - storage.count_demos(**kw, n_obstacles=1)


#: What a training job reads from the database (:func:`load_stored_demos`): the library's selection.
StoredDemos = TrainingDemos


def load_stored_demos(storage: Storage, *, shapes: Sequence[str] | None = None,
                      settings: Sequence[str] | None = None,
                      baseline_settings: Sequence[str] | None = None) -> StoredDemos:
    """Baseline demos (filtered by ``baseline_settings``) and obstacle demos (filtered by shape/setting)
    from the database.

    Which of them a job trains on is the library's rule (:func:`reactive_dmp.demos.training_set.
    select_training_demos`, as ``reactive-dmp train`` applies it): only demonstrations with exactly
    one obstacle are obstacle demos, and one among several obstacles stays stored and listed but is
    counted in ``n_multi_obstacle``. The obstacle demos and that count come from one query, so an
    upload in between cannot make them disagree.
    """
    def read(rows: list[tuple[DemoRecord, bytes]]) -> list[Demonstration]:
        out = []
        for rec, blob in rows:
            d = read_npz(blob, name=rec.name, validate=False)
            d.setting, d.source = rec.setting, rec.source
            out.append(d)
        return out

    baseline = read(storage.demo_blobs(shape="none", setting=list(baseline_settings) if baseline_settings else None))
    matching = read(storage.demo_blobs(shape=obstacle_shapes(shapes), setting=list(settings) if settings else None))
    return select_training_demos([*baseline, *matching], shapes=shapes, settings=settings,
                                 baseline_settings=baseline_settings)
