"""Fixtures and helpers of the reliability tests.

The in-process server (``start_server`` / ``server_factory`` / ``authors_artifact_path``) is the one
of ``tests/server/conftest.py``, imported here; a service in its own process (for ``kill -9``) is
``ServiceProcess``. ``data_state(data_dir)`` fingerprints what a service has stored (table counts,
a digest of every row, and the sha256 of every file under ``artifacts/``), so a test can say
"nothing changed" precisely.
"""

from __future__ import annotations

import hashlib
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from server import testing
from tests.server.conftest import (  # noqa: F401  (fixtures re-exported for this package)
    TOKEN,
    RunningServer,
    authors_artifact_path,
    csv_bytes,
    free_port,
    npz_bytes,
    server_factory,
    start_server,
)

API = "/api/v1"
TABLES = ("demonstrations", "models", "jobs", "meta")


@dataclass(frozen=True)
class DataState:
    """What a data directory holds: row counts, a digest per table, and artifact files with checksums."""

    counts: dict[str, int]
    digests: dict[str, str]
    artifacts: dict[str, str]


def data_state(data_dir: Path) -> DataState:
    """Fingerprint of ``data_dir`` read through a separate read-only connection (WAL: sees commits)."""
    db = data_dir / "rdmp.sqlite3"
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        counts, digests = {}, {}
        for table in TABLES:
            rows = conn.execute(f"SELECT * FROM {table} ORDER BY rowid").fetchall()
            counts[table] = len(rows)
            digests[table] = hashlib.sha256(repr(rows).encode()).hexdigest()
    finally:
        conn.close()
    art_dir = data_dir / "artifacts"
    artifacts = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(art_dir.iterdir())} \
        if art_dir.is_dir() else {}
    return DataState(counts, digests, artifacts)


def integrity(data_dir: Path) -> list[str]:
    """Problems found in a (stopped or running) service's data: SQLite integrity, artifact files."""
    db = data_dir / "rdmp.sqlite3"
    problems: list[str] = []
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        result = conn.execute("PRAGMA integrity_check").fetchone()[0]
        if result != "ok":
            problems.append(f"integrity_check: {result}")
        rows = conn.execute("SELECT id, artifact_path, sha256 FROM models").fetchall()
        unfinished = conn.execute("SELECT id, status FROM jobs WHERE status IN ('queued', 'running')").fetchall()
        actives = conn.execute("SELECT COUNT(*) FROM models WHERE active = 1").fetchone()[0]
    finally:
        conn.close()
    art_dir = data_dir / "artifacts"
    for model_id, path, sha in rows:
        p = Path(path)  # relative to artifacts/; an old absolute path still counts where its file is
        p = art_dir / p.name if not p.is_absolute() or not p.is_file() else p
        if not p.is_file():
            problems.append(f"model {model_id}: artifact {p} missing")
        elif hashlib.sha256(p.read_bytes()).hexdigest() != sha:
            problems.append(f"model {model_id}: artifact checksum mismatch")
    # (files no row references are kept on purpose: a crash between a file and its row leaves one)
    for p in art_dir.iterdir() if art_dir.is_dir() else []:
        if p.name.endswith(".tmp"):
            problems.append(f"unfinished temporary file in artifacts/: {p.name}")
    if actives > 1:
        problems.append(f"{actives} active models")
    if unfinished:
        problems.append(f"unfinished jobs: {unfinished}")
    return problems


def ServiceProcess(data_dir: Path, default_model: Path, **env: str) -> testing.ServiceProcess:  # noqa: N802
    """``server.testing.ServiceProcess`` with this package's token, the loop off and info-level logs."""
    return testing.ServiceProcess(data_dir, default_model, token=TOKEN, log_level="info",
                                  env={"RDMP_SIM_ENABLED": "false", **env})


def alive(pid: int) -> bool:
    """Whether a process exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_job(c: httpx.Client, job_id: int, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = c.get(f"{API}/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish: {job}")


@pytest.fixture(scope="session")
def tiny_demos():
    """Three obstacle-free and three sphere demos from the synthetic demonstrator (fast to train on)."""
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting

    return generate_baseline(0, 3), generate_setting("sphere", 2, 0, 3)


def upload_files(demos) -> list:  # noqa: ANN001
    return [("files", (f"{d.name}.npz", npz_bytes(d), "application/octet-stream")) for d in demos]
