"""SQLite storage for demonstrations, the model registry and training jobs (stdlib ``sqlite3``).

One connection, opened with ``check_same_thread=False`` and guarded by a lock, in WAL mode so the
training worker process can read while the server writes. Demonstrations are stored as NPZ blobs
(with their sha256) in the database itself, so a batch upload is one transaction: all or nothing.
Model artifacts live on disk under ``<data_dir>/artifacts`` (written atomically by the caller); a
model row, which names its file relative to that folder, is committed only after the file exists.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS demonstrations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    setting TEXT NOT NULL,
    shape TEXT NOT NULL,
    source TEXT NOT NULL,
    n_samples INTEGER NOT NULL,
    duration_s REAL NOT NULL,
    obstacles TEXT NOT NULL,
    meta TEXT NOT NULL,
    data BLOB NOT NULL,
    sha256 TEXT NOT NULL,
    created_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS demonstrations_filter ON demonstrations (shape, setting, source);
CREATE TABLE IF NOT EXISTS models (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    kind TEXT NOT NULL,
    card TEXT NOT NULL,
    artifact_path TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    origin TEXT NOT NULL,
    active INTEGER NOT NULL DEFAULT 0,
    created_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS models_sha256 ON models (sha256);
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    status TEXT NOT NULL,
    params TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    info TEXT NOT NULL DEFAULT '{}',
    loss_curve TEXT NOT NULL DEFAULT '[]',
    model_id INTEGER,
    activated INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""

JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
FINAL_STATUSES = ("succeeded", "failed", "cancelled")


@dataclass(kw_only=True)
class _DemoFields:
    """The columns a demonstration row has from its insertion on."""

    name: str
    setting: str
    shape: str
    source: str
    n_samples: int
    duration_s: float
    obstacles: list[dict[str, Any]]
    meta: dict[str, Any]
    sha256: str


@dataclass(kw_only=True)
class DemoRecord(_DemoFields):
    """A demonstration row without its data blob."""

    id: int
    created_at: float


@dataclass(kw_only=True)
class NewDemo(_DemoFields):
    """What is inserted for one demonstration."""

    data: bytes


@dataclass
class ModelRecord:
    id: int
    name: str
    kind: str
    card: dict[str, Any]
    artifact_path: str
    sha256: str
    origin: str
    active: bool
    created_at: float


@dataclass
class JobRecord:
    id: int
    status: str
    params: dict[str, Any]
    progress: float
    info: dict[str, Any]
    loss_curve: list[dict[str, Any]]
    model_id: int | None
    activated: bool
    error: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None


_DEMO_COLS = "id, name, setting, shape, source, n_samples, duration_s, obstacles, meta, sha256, created_at"


def _demo(row: sqlite3.Row) -> DemoRecord:
    return DemoRecord(id=row["id"], name=row["name"], setting=row["setting"], shape=row["shape"],
                      source=row["source"], n_samples=row["n_samples"], duration_s=row["duration_s"],
                      obstacles=json.loads(row["obstacles"]), meta=json.loads(row["meta"]), sha256=row["sha256"],
                      created_at=row["created_at"])


def _model(row: sqlite3.Row) -> ModelRecord:
    return ModelRecord(id=row["id"], name=row["name"], kind=row["kind"], card=json.loads(row["card"]),
                       artifact_path=row["artifact_path"], sha256=row["sha256"], origin=row["origin"],
                       active=bool(row["active"]), created_at=row["created_at"])


def _job(row: sqlite3.Row) -> JobRecord:
    return JobRecord(id=row["id"], status=row["status"], params=json.loads(row["params"]), progress=row["progress"],
                     info=json.loads(row["info"]), loss_curve=json.loads(row["loss_curve"]),
                     model_id=row["model_id"], activated=bool(row["activated"]), error=row["error"],
                     created_at=row["created_at"], started_at=row["started_at"], finished_at=row["finished_at"])


def database_problem(path: Path) -> str | None:
    """Why ``path`` cannot be opened as the service's database (not SQLite, damaged), or None (also when
    there is no file yet). ``PRAGMA quick_check`` reads every page: a truncated file is found here, at
    start, and not by the first request that reaches a missing page."""
    if not path.exists():
        return None
    try:
        conn = sqlite3.connect(path, timeout=30)
        try:
            result = str(conn.execute("PRAGMA quick_check").fetchone()[0])
        finally:
            conn.close()
    except sqlite3.Error as exc:
        result = str(exc)
    return None if result == "ok" else f"database {path} is not a usable SQLite database ({result})"


class Storage:
    """Thread-safe access to the service's SQLite database."""

    def __init__(self, path: str | Path, *, read_only: bool = False) -> None:
        self.path = Path(path)
        self._lock = threading.RLock()
        if read_only:
            self._conn = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, check_same_thread=False, timeout=30)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._conn = sqlite3.connect(self.path, check_same_thread=False, timeout=30)
        self._conn.row_factory = sqlite3.Row
        if not read_only:
            with self._lock:
                self._conn.execute("PRAGMA journal_mode=WAL")
                self._conn.execute("PRAGMA synchronous=NORMAL")
                self._conn.executescript(SCHEMA)
                self._conn.commit()

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One transaction: committed on success, rolled back on any exception."""
        with self._lock:
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                yield self._conn
                self._conn.execute("COMMIT")
            except BaseException:
                # SQLite may already have rolled back by itself (SQLITE_FULL, I/O errors): a second
                # ROLLBACK would raise "no transaction is active" and hide the real error.
                if self._conn.in_transaction:
                    with contextlib.suppress(sqlite3.Error):
                        self._conn.execute("ROLLBACK")
                raise

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._conn.execute(sql, args).fetchall()

    def ping(self) -> bool:
        try:
            self._query("SELECT 1")
            return True
        except sqlite3.Error:
            return False

    # --- meta -------------------------------------------------------------------------------------

    def get_meta(self, key: str) -> str | None:
        rows = self._query("SELECT value FROM meta WHERE key = ?", (key,))
        return rows[0]["value"] if rows else None

    def set_meta(self, key: str, value: str) -> None:
        with self.transaction() as c:
            c.execute("INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET value = ?",
                      (key, value, value))

    # --- demonstrations ---------------------------------------------------------------------------

    def insert_demos(self, demos: Sequence[NewDemo], *, check: Callable[[], None] | None = None) -> list[int]:
        """Insert all demos in one transaction (all or nothing); returns their ids in order. ``check`` runs
        inside the transaction, before the inserts: what it reads cannot change until they are committed
        (two uploads of one demonstration cannot both pass a duplicate check), and what it raises rolls
        back."""
        now = time.time()
        ids: list[int] = []
        with self.transaction() as c:
            if check is not None:
                check()
            for d in demos:
                cur = c.execute(
                    "INSERT INTO demonstrations (name, setting, shape, source, n_samples, duration_s, obstacles,"
                    " meta, data, sha256, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (d.name, d.setting, d.shape, d.source, d.n_samples, d.duration_s, json.dumps(d.obstacles),
                     json.dumps(d.meta), d.data, d.sha256, now))
                ids.append(int(cur.lastrowid or 0))
        return ids

    @staticmethod
    def _demo_where(shape: str | Sequence[str] | None, setting: str | Sequence[str] | None,
                    source: str | None, n_obstacles: int | None = None) -> tuple[str, list[Any]]:
        clauses: list[str] = []
        args: list[Any] = []
        for col, value in (("shape", shape), ("setting", setting), ("source", source)):
            if value is None:
                continue
            values = [value] if isinstance(value, str) else list(value)
            clauses.append(f"{col} IN ({', '.join('?' * len(values))})")
            args.extend(values)
        if n_obstacles is not None:
            clauses.append("json_array_length(obstacles) = ?")
            args.append(int(n_obstacles))
        return (" WHERE " + " AND ".join(clauses)) if clauses else "", args

    def list_demos(self, *, shape: str | Sequence[str] | None = None, setting: str | Sequence[str] | None = None,
                   source: str | None = None, offset: int = 0, limit: int | None = 100) -> list[DemoRecord]:
        where, args = self._demo_where(shape, setting, source)
        sql = f"SELECT {_DEMO_COLS} FROM demonstrations{where} ORDER BY id LIMIT ? OFFSET ?"
        return [_demo(r) for r in self._query(sql, [*args, -1 if limit is None else limit, offset])]

    def count_demos(self, *, shape: str | Sequence[str] | None = None, setting: str | Sequence[str] | None = None,
                    source: str | None = None, n_obstacles: int | None = None) -> int:
        where, args = self._demo_where(shape, setting, source, n_obstacles)
        return int(self._query(f"SELECT COUNT(*) AS n FROM demonstrations{where}", args)[0]["n"])

    def get_demo(self, demo_id: int) -> tuple[DemoRecord, bytes] | None:
        rows = self._query(f"SELECT {_DEMO_COLS}, data FROM demonstrations WHERE id = ?", (demo_id,))
        if not rows:
            return None
        return _demo(rows[0]), bytes(rows[0]["data"])

    def demo_blobs(self, *, shape: str | Sequence[str] | None = None, setting: str | Sequence[str] | None = None,
                   n_obstacles: int | None = None) -> list[tuple[DemoRecord, bytes]]:
        where, args = self._demo_where(shape, setting, None, n_obstacles)
        rows = self._query(f"SELECT {_DEMO_COLS}, data FROM demonstrations{where} ORDER BY id", args)
        return [(_demo(r), bytes(r["data"])) for r in rows]

    def demo_blobs_like(self, shape: str, n_samples: int, duration_s: float) -> list[tuple[int, bytes]]:
        """``(id, blob)`` of the stored demos with this shape, sample count and duration: the only ones
        that can hold the same motion as a new one (``DemonstrationService``'s duplicate check)."""
        rows = self._query("SELECT id, data FROM demonstrations WHERE shape = ? AND n_samples = ? AND duration_s = ?"
                           " ORDER BY id", [shape, int(n_samples), float(duration_s)])
        return [(int(r["id"]), bytes(r["data"])) for r in rows]

    def delete_demo(self, demo_id: int) -> bool:
        with self.transaction() as c:
            return c.execute("DELETE FROM demonstrations WHERE id = ?", (demo_id,)).rowcount > 0

    # --- models -----------------------------------------------------------------------------------

    def insert_model(self, *, name: str, kind: str, card: dict[str, Any], artifact_path: str, sha256: str,
                     origin: str, activate: bool = False,
                     job_update: tuple[int, dict[str, Any]] | None = None) -> int:
        """Insert a model row (flagged active if ``activate``). ``job_update``: ``(job_id, fields)`` of
        the job that made it, written in the same transaction with ``model_id`` set, so a crash cannot
        leave a registered model beside a job that reads unfinished."""
        with self.transaction() as c:
            cur = c.execute(
                "INSERT INTO models (name, kind, card, artifact_path, sha256, origin, active, created_at)"
                " VALUES (?, ?, ?, ?, ?, ?, 0, ?)",
                (name, kind, json.dumps(card), artifact_path, sha256, origin, time.time()))
            model_id = int(cur.lastrowid or 0)
            if activate:
                c.execute("UPDATE models SET active = (id = ?)", (model_id,))
            if job_update is not None:
                job_id, fields = job_update
                self._set_job(c, job_id, {**fields, "model_id": model_id})
        return model_id

    def list_models(self) -> list[ModelRecord]:
        return [_model(r) for r in self._query("SELECT * FROM models ORDER BY id")]

    def model_with_sha256(self, sha256: str) -> ModelRecord | None:
        """The first registered model whose artifact file has this sha256 (an indexed lookup: an import's
        duplicate check must not read every model's row and card)."""
        rows = self._query("SELECT * FROM models WHERE sha256 = ? ORDER BY id LIMIT 1", (sha256,))
        return _model(rows[0]) if rows else None

    def get_model(self, model_id: int) -> ModelRecord | None:
        rows = self._query("SELECT * FROM models WHERE id = ?", (model_id,))
        return _model(rows[0]) if rows else None

    def active_model(self) -> ModelRecord | None:
        rows = self._query("SELECT * FROM models WHERE active = 1 ORDER BY id DESC LIMIT 1")
        return _model(rows[0]) if rows else None

    def set_active_model(self, model_id: int) -> bool:
        """Flag ``model_id`` as the one active model; False (and nothing changed) if it has no row: an
        unconditional ``SET active = (id = ?)`` for a deleted id clears every flag."""
        with self.transaction() as c:
            if c.execute("SELECT 1 FROM models WHERE id = ?", (model_id,)).fetchone() is None:
                return False
            c.execute("UPDATE models SET active = (id = ?)", (model_id,))
            return True

    def update_model_card(self, model_id: int, card: dict[str, Any]) -> None:
        with self.transaction() as c:
            c.execute("UPDATE models SET card = ? WHERE id = ?", (json.dumps(card), model_id))

    def delete_model(self, model_id: int) -> bool:
        with self.transaction() as c:
            if c.execute("DELETE FROM models WHERE id = ? AND active = 0", (model_id,)).rowcount == 0:
                return False
            # the jobs that made it keep their record but no longer point at a model that is gone
            c.execute("UPDATE jobs SET model_id = NULL WHERE model_id = ?", (model_id,))
            return True

    # --- jobs -------------------------------------------------------------------------------------

    def insert_job(self, params: dict[str, Any]) -> int:
        with self.transaction() as c:
            cur = c.execute("INSERT INTO jobs (status, params, created_at) VALUES ('queued', ?, ?)",
                            (json.dumps(params), time.time()))
            return int(cur.lastrowid or 0)

    def get_job(self, job_id: int) -> JobRecord | None:
        rows = self._query("SELECT * FROM jobs WHERE id = ?", (job_id,))
        return _job(rows[0]) if rows else None

    def list_jobs(self, *, status: str | None = None, offset: int = 0, limit: int = 100) -> list[JobRecord]:
        if status is None:
            rows = self._query("SELECT * FROM jobs ORDER BY id DESC LIMIT ? OFFSET ?", (limit, offset))
        else:
            rows = self._query("SELECT * FROM jobs WHERE status = ? ORDER BY id DESC LIMIT ? OFFSET ?",
                               (status, limit, offset))
        return [_job(r) for r in rows]

    def count_jobs(self, *, status: str | None = None) -> int:
        if status is None:
            return int(self._query("SELECT COUNT(*) AS n FROM jobs")[0]["n"])
        return int(self._query("SELECT COUNT(*) AS n FROM jobs WHERE status = ?", (status,))[0]["n"])

    def update_job(self, job_id: int, **fields: Any) -> None:
        """Update job columns; dict/list values are stored as JSON."""
        if not fields:
            return
        with self.transaction() as c:
            self._set_job(c, job_id, fields)

    @staticmethod
    def _set_job(c: sqlite3.Connection, job_id: int, fields: dict[str, Any]) -> None:
        cols, args = [], []
        for key, value in fields.items():
            if key not in ("status", "progress", "info", "loss_curve", "model_id", "activated", "error",
                           "started_at", "finished_at"):
                raise KeyError(key)
            cols.append(f"{key} = ?")
            args.append(json.dumps(value) if isinstance(value, dict | list) else value)
        c.execute(f"UPDATE jobs SET {', '.join(cols)} WHERE id = ?", (*args, job_id))

    def fail_unfinished_jobs(self, reason: str) -> int:
        """Mark queued/running jobs failed (used at start-up: their worker died with the old server)."""
        with self.transaction() as c:
            return c.execute("UPDATE jobs SET status = 'failed', error = ?, finished_at = ? "
                             "WHERE status IN ('queued', 'running')", (reason, time.time())).rowcount
