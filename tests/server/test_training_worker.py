"""The training service against workers that die: the job fails, and the queue moves on.

These run the service's real dispatcher and monitor with stand-in worker processes (spawned like the
real one), so that how a worker dies is exactly what the test says.
"""

from __future__ import annotations

import os
import signal
import struct
import time
from pathlib import Path
from typing import Any

import pytest

from server.services.models import ModelRegistry
from server.services.training import TrainingService
from server.storage import Storage


def dies_in_the_middle_of_a_message(db_path: str, job_id: int, params: dict[str, Any], conn: Any, cancel: Any,
                                    primitive_json: Any = None, parent_pid: int | None = None) -> None:
    """Stand-in worker: says it started, writes the head of a long message, then is killed (kill -9)."""
    conn.send(("started", {"pid": os.getpid()}))
    os.write(conn.fileno(), struct.pack("!i", 1_000_000) + b"\x80" * 100)  # 100 of the 1,000,000 bytes
    os.kill(os.getpid(), signal.SIGKILL)


def finishes_with_an_error(db_path: str, job_id: int, params: dict[str, Any], conn: Any, cancel: Any,
                           primitive_json: Any = None, parent_pid: int | None = None) -> None:
    """Stand-in worker that reports an error, as the real one does for a job it cannot train."""
    conn.send(("error", f"job {job_id} reached its worker", ""))


def wait_final(service: TrainingService, job_id: int, timeout: float) -> Any:
    job = service.wait(job_id, timeout=timeout)
    assert job.status in ("failed", "succeeded", "cancelled"), (job.status, job.info, service.running_job())
    return job


@pytest.fixture
def service(tmp_path: Path) -> Any:
    storage = Storage(tmp_path / "service.db")
    svc = TrainingService(storage, ModelRegistry(storage, tmp_path / "artifacts"))
    svc.start()
    yield svc
    svc.close()
    storage.close()


def test_a_worker_killed_in_the_middle_of_a_message_fails_its_job_and_the_next_job_runs(
        service: TrainingService, monkeypatch: pytest.MonkeyPatch) -> None:
    import server.worker

    monkeypatch.setattr(server.worker, "run_job", dies_in_the_middle_of_a_message)
    first = service.storage.insert_job({"primitive": "fit"})
    service._wake.set()
    job = wait_final(service, first, timeout=60)
    assert job.status == "failed" and "exited with code -9" in (job.error or ""), job.error

    # the monitor let go of the dead worker: the queue moves on to the next job
    monkeypatch.setattr(server.worker, "run_job", finishes_with_an_error)
    second = service.storage.insert_job({"primitive": "fit"})
    service._wake.set()
    job = wait_final(service, second, timeout=60)
    assert job.status == "failed" and job.error == f"job {second} reached its worker", job.error
    deadline = time.monotonic() + 10
    while service.running_job() is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert service.running_job() is None
