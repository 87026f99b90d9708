"""Faults: a killed training worker, a killed service (mid-upload, mid-training), a full disk and a
read-only database. After each: the job states are right, the database passes ``integrity_check``,
every model row has its artifact (and only those files exist), and nothing half-written is visible."""

from __future__ import annotations

import hashlib
import os
import signal
import sqlite3
import threading
import time
from pathlib import Path

import httpx

from .conftest import API, ServiceProcess, alive, data_state, integrity, upload_files, wait_job

LONG_JOB = {"shapes": ["sphere"], "max_epochs": 5000, "restarts": 5}
SHORT_JOB = {"shapes": ["sphere"], "max_epochs": 3, "restarts": 1}


def _running_pid(c: httpx.Client, job_id: int, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = c.get(f"{API}/jobs/{job_id}").json()
        pid = job["info"].get("pid") if job["status"] == "running" else None
        if pid:
            return int(pid)
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} never ran: {job}")


def test_killed_worker_fails_the_job_keeps_the_model_and_the_next_job_runs(server_factory, authors_artifact_path,
                                                                           tiny_demos) -> None:  # noqa: ANN001
    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False, plan_workers=0)
    baseline, demos = tiny_demos
    with srv.client(headers=srv.auth) as c:
        assert c.post(f"{API}/demonstrations", files=upload_files(baseline + demos)).status_code == 201
        active = c.get(f"{API}/models").json()["active_id"]
        job = c.post(f"{API}/jobs", json={**LONG_JOB, "activate": "always"}).json()
        pid = _running_pid(c, job["id"])
        os.kill(pid, signal.SIGKILL)
        final = wait_job(c, job["id"], timeout=30)
        assert final["status"] == "failed" and "exited with code -9" in final["error"], final
        assert c.get(f"{API}/models").json()["active_id"] == active  # the active model stays
        assert c.get("/healthz").json()["training"]["running_job"] is None
        nxt = wait_job(c, c.post(f"{API}/jobs", json=SHORT_JOB).json()["id"])
        assert nxt["status"] == "succeeded", nxt
        assert c.get(f"{API}/models").json()["active_id"] == active  # activate 'never' by default
    assert integrity(srv.data_dir) == []


def test_kill9_of_the_service_mid_upload_and_mid_training(tmp_path: Path, authors_artifact_path: Path,
                                                          tiny_demos) -> None:  # noqa: ANN001
    data = tmp_path / "data"
    baseline, demos = tiny_demos
    svc = ServiceProcess(data, authors_artifact_path)
    try:
        with svc.client(headers=svc.auth) as c:
            assert c.post(f"{API}/demonstrations", files=upload_files(baseline + demos)).status_code == 201
            active = c.get(f"{API}/models").json()["active_id"]
            job = c.post(f"{API}/jobs", json=LONG_JOB).json()
            worker = _running_pid(c, job["id"])
        before = data_state(data)
        children = svc.children()
        assert worker in children

        # an upload in flight: half of a multipart body has arrived when the service dies
        sent = threading.Event()

        def body():  # noqa: ANN202
            yield (b'--b\r\nContent-Disposition: form-data; name="files"; filename="a.csv"\r\n'
                   b"Content-Type: text/csv\r\n\r\nt,x,y,z\n")
            yield b"0,0,0,0\n" * 1000
            sent.set()
            time.sleep(30)
            yield b"\r\n--b--\r\n"

        def upload() -> None:
            try:
                httpx.post(svc.base_url + f"{API}/demonstrations", content=body(), timeout=60,
                           headers={**svc.auth, "Content-Type": "multipart/form-data; boundary=b"})
            except httpx.HTTPError:
                pass  # the connection dies with the service

        thread = threading.Thread(target=upload, daemon=True)
        thread.start()
        assert sent.wait(30)
        time.sleep(0.3)
        svc.kill9()
        thread.join(60)
    finally:
        svc.stop()

    # the service's children (training worker, planning worker) do not outlive it
    deadline = time.monotonic() + 15
    while any(alive(p) for p in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in children if alive(p)], "orphaned worker processes"

    # what kill -9 can leave: a half-written temporary file, an artifact file whose row never came
    (data / "artifacts" / ".0123.json.abc.tmp").write_text('{"half": ')
    (data / "artifacts" / "deadbeef.json").write_text("{}")
    problems = integrity(data)
    assert any("unfinished jobs" in p for p in problems), problems  # the dead job, until the restart

    svc = ServiceProcess(data, authors_artifact_path)
    try:
        assert integrity(data) == []  # the temporary file swept, the job marked failed, integrity ok
        after = data_state(data)
        # the unreferenced artifact is kept (and logged): it might be another database's model
        assert after.counts == before.counts
        assert after.artifacts == {**before.artifacts, "deadbeef.json": hashlib.sha256(b"{}").hexdigest()}
        assert "deadbeef.json" in svc.log() and "kept 1 file(s)" in svc.log()
        with svc.client(headers=svc.auth) as c:
            dead = c.get(f"{API}/jobs/{job['id']}").json()
            assert dead["status"] == "failed" and "interrupted" in dead["error"], dead
            assert c.get(f"{API}/models").json()["active_id"] == active
            assert c.get(f"{API}/demonstrations").json()["total"] == len(baseline + demos)
            nxt = wait_job(c, c.post(f"{API}/jobs", json=SHORT_JOB).json()["id"])
            assert nxt["status"] == "succeeded", nxt
    finally:
        svc.stop()
    assert integrity(data) == []


def _conn(srv) -> sqlite3.Connection:  # noqa: ANN001
    return srv.server.config.app.state.services.storage._conn  # fault injection on the live connection


def test_full_disk_and_read_only_database(server_factory, authors_artifact_path, tiny_demos) -> None:  # noqa: ANN001
    from tests.conftest import AUTHORS_NETWORK_DIR

    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False, plan_workers=0)
    baseline, demos = tiny_demos
    storage = srv.server.config.app.state.services.storage
    network = [("files", (p.name, p.read_bytes(), "text/plain")) for p in sorted(AUTHORS_NETWORK_DIR.glob("*.txt"))]
    with srv.client(headers=srv.auth) as c:
        assert c.post(f"{API}/demonstrations", files=upload_files(baseline[:1])).status_code == 201
        before = data_state(srv.data_dir)

        # a full disk: SQLite may not grow the file by a single page
        with storage._lock:
            pages = _conn(srv).execute("PRAGMA page_count").fetchone()[0]
            _conn(srv).execute(f"PRAGMA max_page_count = {pages}")
        try:
            r = c.post(f"{API}/demonstrations", files=upload_files(demos))
            assert r.status_code == 507, r.text
            assert "disk is full" in r.json()["detail"] and "nothing was stored" in r.json()["detail"]
            assert data_state(srv.data_dir) == before
            assert c.get("/healthz").status_code == 200 and c.get(f"{API}/demonstrations").status_code == 200
        finally:
            with storage._lock:
                _conn(srv).execute("PRAGMA max_page_count = 1073741823")

        # a read-only database: every write refused, reads go on
        ro = sqlite3.connect(f"file:{storage.path}?mode=ro", uri=True, check_same_thread=False)
        ro.row_factory = sqlite3.Row
        with storage._lock:
            rw, storage._conn = storage._conn, ro
        try:
            # (the import writes its artifact file first; the refused row makes it remove the file again)
            for r in (c.post(f"{API}/demonstrations", files=upload_files(demos)),
                      c.post(f"{API}/models/import", files=network),
                      c.delete(f"{API}/demonstrations/1")):
                assert r.status_code == 507, r.text
                assert "readonly" in r.json()["detail"] or "read-only" in r.json()["detail"], r.text
            assert c.get(f"{API}/demonstrations").json()["total"] == 1
            assert data_state(srv.data_dir) == before
        finally:
            with storage._lock:
                storage._conn = rw
            ro.close()

        # afterwards everything works again, and nothing was corrupted
        assert c.post(f"{API}/demonstrations", files=upload_files(demos)).status_code == 201
    assert integrity(srv.data_dir) == []


def test_an_unusable_data_directory_is_refused_with_a_message(tmp_path: Path) -> None:
    """A data directory that cannot be created or written (here: below a regular file, which no user,
    root included, can make a directory in) stops the service at start with exit code 2 and a message
    naming the directory, not a traceback."""
    import subprocess
    import sys

    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    bad = blocker / "data"
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    r = subprocess.run([sys.executable, "-m", "server", "--port", "0", "--data-dir", str(bad)], cwd=root, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "refusing to start" in r.stderr and str(bad) in r.stderr
    assert "Traceback" not in r.stderr
