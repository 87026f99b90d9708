"""Fixtures and helpers of the reliability tests.

The in-process server (``start_server`` / ``server_factory`` / ``authors_artifact_path``) is the one
of ``tests/server/conftest.py``, imported here; a service in its own process (for ``kill -9``) is
``ServiceProcess``. ``data_state(data_dir)`` fingerprints what a service has stored (table counts,
a digest of every row, and the sha256 of every file under ``artifacts/``), so a test can say
"nothing changed" precisely.
"""

from __future__ import annotations

import hashlib
import os
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.conftest import PROJECT_ROOT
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
    referenced = set()
    for model_id, path, sha in rows:
        p = Path(path)
        referenced.add(p.name)
        if not p.is_file():
            problems.append(f"model {model_id}: artifact {p} missing")
        elif hashlib.sha256(p.read_bytes()).hexdigest() != sha:
            problems.append(f"model {model_id}: artifact checksum mismatch")
    art_dir = data_dir / "artifacts"
    for p in art_dir.iterdir() if art_dir.is_dir() else []:
        if p.name not in referenced:
            problems.append(f"unreferenced file in artifacts/: {p.name}")
    if actives > 1:
        problems.append(f"{actives} active models")
    if unfinished:
        problems.append(f"unfinished jobs: {unfinished}")
    return problems


class ServiceProcess:
    """``python -m server`` in its own process group (so ``kill -9`` hits it like a crash would)."""

    def __init__(self, data_dir: Path, default_model: Path, **env: str) -> None:
        self.data_dir = data_dir
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.log_path = data_dir.parent / f"{data_dir.name}-service-{self.port}.log"
        environ = {**os.environ, "RDMP_TOKEN": TOKEN, "RDMP_DATA_DIR": str(data_dir), "RDMP_PORT": str(self.port),
                   "RDMP_DEFAULT_MODEL_PATH": str(default_model), "RDMP_SIM_ENABLED": "false",
                   "PYTHONPATH": str(PROJECT_ROOT), **env}
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in wait()/kill()
        self.proc = subprocess.Popen([sys.executable, "-m", "server", "--log-level", "info"], cwd=PROJECT_ROOT,
                                     env=environ, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(self.base_url + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"service did not start: {self.log()}")
            time.sleep(0.1)

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {TOKEN}"}

    def client(self, **kw) -> httpx.Client:  # noqa: ANN003
        return httpx.Client(base_url=self.base_url, timeout=60.0, **kw)

    def children(self) -> list[int]:
        """PIDs of the service's child processes (training worker, planning worker)."""
        out: list[int] = []
        for task in Path(f"/proc/{self.proc.pid}/task").iterdir():
            try:
                out += [int(x) for x in (task / "children").read_text().split()]
            except OSError:
                pass
        return out

    def kill9(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(30)
        self._log.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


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
