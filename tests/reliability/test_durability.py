"""Durability: the active model in memory and in the database agree through races of activate, delete
and register; a finished job and its model commit together; the start-up sweep deletes only the
service's own temporary files; a moved data directory keeps its models; one service per data
directory; a clean stop reports a running job interrupted; changed or damaged artifacts are refused
and said so; a damaged database or a blank token at start."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from .conftest import API, TOKEN, ServiceProcess, npz_bytes, upload_files

S, G = [-0.725, 2.0015, 0.9435], [-0.0622, 2.0383, 0.9402]


@pytest.fixture
def services(tmp_path: Path, authors_artifact_path: Path) -> Iterator[Any]:
    """The service in-process on a fresh data directory (no loop, no planning workers)."""
    from server.services import build_services
    from server.settings import Settings

    svc = build_services(Settings(data_dir=tmp_path / "data", default_model_path=authors_artifact_path, token=TOKEN,
                                  sim_enabled=False, plan_workers=0))
    svc.start()
    try:
        yield svc
    finally:
        svc.close()


def active_rows(services: Any) -> list[int]:
    return [r.id for r in services.storage.list_models() if r.active]


def in_thread_meanwhile(fn: Callable[[], Any], results: list[Any]) -> threading.Thread:
    """Run ``fn`` in a thread and give it a second: enough to finish unless it waits for a lock."""

    def run() -> None:
        try:
            results.append(fn())
        except Exception as exc:
            results.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(1.0)
    return thread


def test_activate_racing_a_delete_leaves_one_active_model_that_exists(services: Any) -> None:
    """An activation that has the artifact in hand while the model is deleted: before, the delete ran in
    between and the activation's ``SET active = (id = ?)`` then cleared every flag (memory: the deleted
    model, database: none). Now delete waits for the activation and is refused (the model is active)."""
    from server.services.errors import Conflict, NotFound

    reg = services.models
    first = reg.active().id
    copy = reg.register(reg.artifact(first), origin="test:copy").id
    original = reg.artifact
    deleted: list[Any] = []
    threads: list[threading.Thread] = []

    def artifact_then_delete(model_id: int):  # noqa: ANN202 - the delete lands inside the activation
        art = original(model_id)
        if not threads:
            threads.append(in_thread_meanwhile(lambda: reg.delete(model_id), deleted))
        return art

    reg.artifact = artifact_then_delete
    try:
        reg.activate(copy)
    finally:
        reg.artifact = original
    threads[0].join(10)
    assert isinstance(deleted[0], Conflict), deleted  # activated first, so the delete is refused
    assert reg.active().id == copy and active_rows(services) == [copy]

    # a model deleted while its artifact is still cached: activating it is a 404 that changes nothing
    reg.activate(first)
    reg.artifact(copy)
    assert services.storage.delete_model(copy)  # the row goes, the cache entry stays
    with pytest.raises(NotFound, match=f"model {copy} does not exist"):
        reg.activate(copy)
    assert reg.active().id == first and active_rows(services) == [first]


def test_register_with_activate_racing_an_activation_agrees_with_the_database(services: Any) -> None:
    """An import with activate=true commits the new model's flag; before, the swap in memory came later
    and outside the registry lock, so an activation of another model in between left the database
    saying one model and memory (the plans, the loop) another."""
    reg = services.models
    first = reg.active().id
    art = reg.artifact(first)
    storage = services.storage
    original = storage.insert_model
    activated: list[Any] = []
    threads: list[threading.Thread] = []

    def insert_then_activate_other(**kw: Any) -> int:
        model_id = original(**kw)
        threads.append(in_thread_meanwhile(lambda: reg.activate(first), activated))
        return model_id

    storage.insert_model = insert_then_activate_other
    try:
        new = reg.register(art, origin="test:import", activate=True).id
    finally:
        storage.insert_model = original
    threads[0].join(10)
    assert not isinstance(activated[0], Exception), activated
    assert new != first
    assert active_rows(services) == [reg.active().id] == [first]  # the activation came last, in both


def test_a_finished_job_and_its_model_are_committed_together(services: Any, tiny_demos) -> None:  # noqa: ANN001
    """The job's model row and its 'succeeded' row are one transaction: before, a kill -9 between the two
    commits left the model registered (and, with activate 'always', active) while the next start read
    the job as interrupted. Here the separate job write fails as the crash would have cut it off. A
    succeeded job also drops an error text it was given while it ran (another service on the same data
    marking it interrupted, before the data-dir lock)."""
    from server.services import UploadedFile
    from server.services.training import JobParams

    baseline, demos = tiny_demos
    services.demonstrations.upload([UploadedFile(f"d{k}.npz", npz_bytes(d)) for k, d in enumerate(baseline + demos)])
    storage, training = services.storage, services.training
    original = storage.update_job

    def no_separate_success_write(job_id: int, **fields: Any) -> None:
        if fields.get("status") == "succeeded":
            raise RuntimeError("the process died here")
        original(job_id, **fields)

    storage.update_job = no_separate_success_write
    try:
        job = training.submit(JobParams(shapes=["sphere"], max_epochs=3, restarts=1, candidates=1,
                                        closed_loop_rounds=0, activate="always"))
        while training.get(job.id).status == "queued":
            time.sleep(0.05)
        original(job.id, error="interrupted: the server stopped while the job was queued or running")
        final = training.wait(job.id, timeout=180)
    finally:
        storage.update_job = original
    made = [r for r in storage.list_models() if r.origin == f"job:{job.id}"]
    assert len(made) == 1
    assert (final.status, final.model_id, final.activated, final.error) == ("succeeded", made[0].id, True, None), final
    assert services.models.active().id == made[0].id and active_rows(services) == [made[0].id]


def start_services(data_dir: Path, default_model: Path, **settings: Any) -> Any:
    from server.services import build_services
    from server.settings import Settings

    svc = build_services(Settings(data_dir=data_dir, default_model_path=default_model, token=TOKEN, sim_enabled=False,
                                  plan_workers=0, **settings))
    svc.start()
    return svc


def test_a_start_on_another_database_keeps_the_artifacts_it_does_not_know(tmp_path: Path,
                                                                          authors_artifact_path: Path) -> None:
    """One start with RDMP_DATABASE_URL at another database on the same data directory deleted every
    artifact of the real database (the sweep removed each *.json its own database did not reference).
    Now only the service's own unfinished temporary files are removed; the rest is kept and logged."""
    data = tmp_path / "data"
    svc = start_services(data, authors_artifact_path)
    svc.close()
    artifacts = data / "artifacts"
    (artifacts / "copied-by-hand.json").write_text("{}")
    (artifacts / ".abc.json.x1y2.tmp").write_text('{"half": ')
    before = sorted(p.name for p in artifacts.iterdir() if not p.name.endswith(".tmp"))
    svc = start_services(data, authors_artifact_path, database_url=f"sqlite:///{tmp_path / 'scratch.sqlite3'}")
    svc.close()
    after = sorted(p.name for p in artifacts.iterdir())
    assert set(before) <= set(after) and not [n for n in after if n.endswith(".tmp")], (before, after)
    svc = start_services(data, authors_artifact_path)
    try:
        assert svc.models.active() is not None and svc.models.active().artifact.name == "authors-cyl-multi"
    finally:
        svc.close()


def test_a_moved_data_directory_keeps_its_models(tmp_path: Path, authors_artifact_path: Path) -> None:
    """Rows stored absolute artifact paths: after ``mv data moved`` no model could be loaded and
    downloading one was a 500. New rows store the name relative to ``artifacts/``; an old absolute row
    is read from the same name in the current ``artifacts/`` when its path is gone; a missing file is a
    409 naming it."""
    import shutil

    old, new = tmp_path / "old", tmp_path / "moved"
    svc = start_services(old, authors_artifact_path)
    try:
        first = svc.models.active().id
        copy = svc.models.register(svc.models.artifact(first), origin="test:copy").id
        assert not Path(svc.models.record(copy).artifact_path).is_absolute()
        # a row as older versions wrote it: the absolute path of its file
        absolute = str(old / "artifacts" / svc.models.record(first).artifact_path)
        with svc.storage.transaction() as c:
            c.execute("UPDATE models SET artifact_path = ? WHERE id = ?", (absolute, first))
    finally:
        svc.close()
    shutil.move(old, new)
    svc = start_services(new, authors_artifact_path)
    try:
        assert svc.models.active() is not None and svc.models.active().id == first
        svc.models.activate(copy)
        assert svc.models.artifact_bytes(first) == (new / "artifacts" / Path(absolute).name).read_bytes()
        (new / "artifacts" / Path(absolute).name).unlink()
        from server.services.errors import Conflict

        with pytest.raises(Conflict, match=f"model {first}: its artifact file {Path(absolute).name} cannot be read"):
            svc.models.artifact_bytes(first)
    finally:
        svc.close()


def test_downloading_a_missing_artifact_is_a_409_with_a_message(server_factory, authors_artifact_path) -> None:  # noqa: ANN001
    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False, plan_workers=0)
    with srv.client() as c:
        model_id = c.get(f"{API}/models").json()["active_id"]
        assert c.get(f"{API}/models/{model_id}/artifact").status_code == 200
        for path in (srv.data_dir / "artifacts").glob("*.json"):
            path.unlink()
        r = c.get(f"{API}/models/{model_id}/artifact")
        assert r.status_code == 409 and "artifact file" in r.json()["detail"], r.text


def test_a_second_service_on_the_same_data_directory_is_refused(tmp_path: Path, authors_artifact_path: Path) -> None:
    """Nothing stopped a second ``python -m server`` on the same data: at its start it marked the first
    one's running job failed, then both wrote the database. Now the data directory's lock refuses it
    (exit code 2, naming the holder); the OS drops the lock with its holder, kill -9 included."""
    data = tmp_path / "data"
    first = ServiceProcess(data, authors_artifact_path)
    try:
        r = refusal(data)
        assert r.returncode == 2, r.stderr
        assert f"refusing to start: data dir {str(data)!r} is in use by another service (pid {first.proc.pid})" \
            in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
        first.kill9()
    finally:
        first.stop()
    second = ServiceProcess(data, authors_artifact_path)  # starts: the lock went with the killed process
    second.stop()


def test_a_clean_stop_during_training_reports_the_job_interrupted_not_cancelled(server_factory, authors_artifact_path,
                                                                               tiny_demos) -> None:  # noqa: ANN001
    """SIGTERM (a clean shutdown) during training marked the job 'cancelled' ('training cancelled before
    restart 0'), as if a user had cancelled it; now it is failed as interrupted, as after a kill -9."""
    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False, plan_workers=0)
    baseline, demos = tiny_demos
    with srv.client(headers=srv.auth) as c:
        assert c.post(f"{API}/demonstrations", files=upload_files(baseline + demos)).status_code == 201
        job = c.post(f"{API}/jobs", json={"shapes": ["sphere"], "max_epochs": 5000, "restarts": 5}).json()
        deadline = time.monotonic() + 60
        while c.get(f"{API}/jobs/{job['id']}").json()["info"].get("stage") != "training":
            assert time.monotonic() < deadline, "the job never started training"
            time.sleep(0.05)
    srv.stop()  # the lifespan's shutdown, as SIGTERM/SIGINT give
    again = server_factory(data_dir=srv.data_dir, default_model=authors_artifact_path, sim_enabled=False,
                           plan_workers=0)
    with again.client() as c:
        stopped = c.get(f"{API}/jobs/{job['id']}").json()
    assert stopped["status"] == "failed" and stopped["error"].startswith("interrupted: the server stopped"), stopped


def _two_models_then(server_factory, authors_artifact_path, damage: Callable[[Path], None]) -> Any:  # noqa: ANN001
    """A data directory with model 1 (active) and an inactive copy, model 2; ``damage(file of model 1)``
    while stopped; returns the service started again on it."""
    first = server_factory(default_model=authors_artifact_path, sim_enabled=False, plan_workers=0)
    with first.client(headers=first.auth) as c:
        art = c.get(f"{API}/models/1/artifact").content
        r = c.post(f"{API}/models/import", files=[("files", ("m.json", art, "application/json"))],
                   data={"name": "copy"})
        assert r.status_code == 201 and r.json()["id"] == 2, r.text
    first.stop()
    conn = sqlite3.connect(first.data_dir / "rdmp.sqlite3")
    try:
        (name,) = conn.execute("SELECT artifact_path FROM models WHERE id = 1").fetchone()
    finally:
        conn.close()
    damage(first.data_dir / "artifacts" / name)
    return server_factory(data_dir=first.data_dir, default_model=authors_artifact_path, sim_enabled=False,
                          plan_workers=0)


def test_a_changed_artifact_is_refused_by_its_sha256(server_factory, authors_artifact_path) -> None:  # noqa: ANN001
    """The stored sha256 was never checked: a replaced artifact file was used under the old model's name.
    Now loading checks it: at start the model is not loaded (/healthz says why), activating or planning
    with it is a 422 naming the change, downloading it too; the other models work."""
    def replace_by_another_model(path: Path) -> None:
        art = json.loads(path.read_text())
        path.write_text(json.dumps({**art, "name": "SOMETHING-ELSE"}))

    srv = _two_models_then(server_factory, authors_artifact_path, replace_by_another_model)
    with srv.client(headers=srv.auth) as c:
        health = c.get("/healthz")
        assert health.status_code == 503 and health.json()["model"] is None
        assert any("active model 1" in n and "has changed since it was registered" in n
                   for n in health.json()["notes"]), health.json()
        for r in (c.post(f"{API}/models/1/activate"), c.get(f"{API}/models/1/artifact"),
                  c.post(f"{API}/plan", json={"start": S, "goal": G, "model_id": 1})):
            assert r.status_code == 422 and "has changed since it was registered" in r.json()["detail"], r.text
        assert c.post(f"{API}/models/2/activate").status_code == 200
        assert c.get("/healthz").json()["model"]["id"] == 2


def test_an_unloadable_active_model_is_named_in_healthz_and_not_listed_active(server_factory,
                                                                             authors_artifact_path) -> None:  # noqa: ANN001
    """A truncated artifact of the active model at start was reported only in the log: /healthz notes
    were empty and GET /models said active_id None while the row said active."""
    def truncate(path: Path) -> None:
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])

    srv = _two_models_then(server_factory, authors_artifact_path, truncate)
    with srv.client() as c:
        notes = c.get("/healthz").json()["notes"]
        assert any(n.startswith("active model 1 (authors-cyl-multi) could not be loaded") for n in notes), notes
        listing = c.get(f"{API}/models").json()
        assert listing["active_id"] is None and [m["active"] for m in listing["items"]] == [False, False]
        assert c.get(f"{API}/models/1").json()["active"] is False
    with srv.client(headers=srv.auth) as c:  # kept, and the refusal says why, though it is listed inactive
        r = c.delete(f"{API}/models/1")
        assert r.status_code == 409 and "flagged active in the database but could not be loaded" in r.text, r.text


def refusal(data: Path, **env: str) -> subprocess.CompletedProcess:
    """``python -m server`` on ``data``, expected to refuse to start (a server that starts times out)."""
    root = Path(__file__).resolve().parents[2]
    return subprocess.run([sys.executable, "-m", "server", "--port", "0", "--data-dir", str(data)], cwd=root,
                          env={**os.environ, "PYTHONPATH": str(root), "RDMP_TOKEN": TOKEN, **env},
                          capture_output=True, text=True, timeout=60)


def test_a_damaged_database_file_is_refused_at_start(tmp_path: Path, authors_artifact_path: Path) -> None:
    """A garbage or truncated database file gave a raw lifespan traceback after 'API on http://...'."""
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "rdmp.sqlite3").write_bytes(b"this is not a database" * 100)
    truncated = tmp_path / "truncated"
    svc = start_services(truncated, authors_artifact_path)
    svc.close()
    db = truncated / "rdmp.sqlite3"
    raw = db.read_bytes()
    db.write_bytes(raw[: len(raw) // 2])
    for data in (garbage, truncated):
        r = refusal(data)
        assert r.returncode == 2, (data, r.stdout, r.stderr)
        assert f"refusing to start: database {data / 'rdmp.sqlite3'} is not a usable SQLite database (" in r.stderr
        assert "Traceback" not in r.stderr and "API on" not in r.stdout


@pytest.mark.parametrize("blank", ["", "   "])
def test_a_blank_token_counts_as_not_set(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, blank: str) -> None:
    """RDMP_TOKEN='' (or blank) started a service no write could ever reach; now the token file is
    used (or generated), and production still refuses to start without a real token."""
    from server.settings import Settings

    (tmp_path / "token").write_text("from-the-file-0123456789\n")
    monkeypatch.setenv("RDMP_TOKEN", blank)
    assert Settings(data_dir=tmp_path).token is None
    assert Settings(data_dir=tmp_path).resolve_token() == "from-the-file-0123456789"
    with pytest.raises(ValueError, match="RDMP_TOKEN must be set explicitly"):
        Settings(data_dir=tmp_path, environment="production")


def test_two_data_directories_sharing_one_database_are_refused(tmp_path: Path, authors_artifact_path: Path) -> None:
    """The data directory's lock did not cover a database outside it: a second service with another data
    directory and the same RDMP_DATABASE_URL started and marked the first one's running job failed."""
    db = tmp_path / "shared.sqlite3"
    url = {"RDMP_DATABASE_URL": f"sqlite:///{db}"}
    first = ServiceProcess(tmp_path / "a", authors_artifact_path, **url)
    try:
        r = refusal(tmp_path / "b", **url)
        assert r.returncode == 2, r.stderr
        assert f"database {str(db)!r} is in use by another service (pid {first.proc.pid})" in r.stderr, r.stderr
    finally:
        first.stop()


def test_a_refused_setting_does_not_echo_the_token(tmp_path: Path) -> None:
    r = refusal(tmp_path / "d", RDMP_ENVIRONMENT="production", RDMP_TOKEN="mysecret-short")
    assert r.returncode == 2 and "at least 16 characters" in r.stderr, r.stderr
    assert "mysecret-short" not in r.stderr + r.stdout
