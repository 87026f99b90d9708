"""The service against a real uvicorn server on loopback (temporary data directory, httpx client)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import AUTHORS_NETWORK_DIR, PROJECT_ROOT

from .conftest import TOKEN, RunningServer, csv_bytes, npz_bytes, thread_stacks

API = "/api/v1"


@pytest.fixture(scope="module")
def synthetic():
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting

    return generate_baseline(0, 3), generate_setting("sphere", 2, 0, 3)  # obstacle above the path


@pytest.fixture(scope="module")
def srv(server_factory, authors_artifact_path) -> RunningServer:
    return server_factory(default_model=authors_artifact_path)


def wait_job(c: httpx.Client, job_id: int, timeout: float = 90.0) -> list[dict]:
    seen = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = c.get(f"{API}/jobs/{job_id}").json()
        seen.append(job)
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return seen
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish: {seen[-1]}")


def sphere_scene(obstacle: dict, start, goal) -> dict:  # noqa: ANN001
    return {"start": list(start), "goal": list(goal), "obstacles": [obstacle]}


def test_health_reports_default_model(srv: RunningServer) -> None:
    with srv.client() as c:
        h = c.get("/healthz").json()
        assert h["database"]["ok"] is True
        assert h["model"]["name"] == "authors-cyl-multi"
        models = c.get(f"{API}/models").json()
        assert models["active_id"] == h["model"]["id"]
        assert c.get("/docs").status_code == 200
        assert "/api/v1/plan" in c.get("/openapi.json").json()["paths"]


def test_mutations_need_the_token(srv: RunningServer) -> None:
    with srv.client() as c:
        r = c.post(f"{API}/jobs", json={})
        assert r.status_code == 401 and "Bearer" in r.json()["detail"]
        r = c.post(f"{API}/jobs", json={}, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 403 and r.json() == {"detail": "invalid token"}
        r = c.delete(f"{API}/models/1", headers={"Authorization": "Basic abc"})
        assert r.status_code == 401
        for r in (c.post(f"{API}/sim/pause"), c.post(f"{API}/models/1/activate")):
            assert r.status_code == 401
            assert TOKEN not in r.text
        # a body that is not JSON: still 401/403 without a valid token (FastAPI reads bodies first)
        broken = {"content": b"{not json", "headers": {"Content-Type": "application/json"}}
        r = c.post(f"{API}/jobs", **broken)
        assert r.status_code == 401 and "Bearer" in r.json()["detail"], r.text
        wrong = {**broken["headers"], "Authorization": "Bearer no"}
        r = c.post(f"{API}/jobs", content=broken["content"], headers=wrong)
        assert r.status_code == 403, r.text
        r = c.post(f"{API}/jobs", content=broken["content"], headers={**broken["headers"], **srv.auth})
        assert r.status_code == 400 and "JSON" in r.json()["detail"], r.text
        assert c.post(f"{API}/plan", **broken).status_code == 400  # public: the body's error


def test_upload_train_activate_plan(srv: RunningServer, synthetic) -> None:  # noqa: ANN001
    baseline, demos = synthetic
    with srv.client(headers=srv.auth) as c:
        n0 = c.get(f"{API}/demonstrations").json()["total"]
        files = [("files", (f"{d.name}.npz", npz_bytes(d), "application/octet-stream")) for d in baseline + demos]
        r = c.post(f"{API}/demonstrations", files=files)
        assert r.status_code == 201, r.text
        created = r.json()["created"]
        assert [d["shape"] for d in created] == ["none"] * 3 + ["sphere"] * 3
        listing = c.get(f"{API}/demonstrations", params={"shape": "sphere"}).json()
        assert listing["total"] == 3 and all(d["setting"] == demos[0].setting for d in listing["items"])
        assert c.get(f"{API}/demonstrations").json()["total"] == n0 + 6
        page = c.get(f"{API}/demonstrations", params={"limit": 2, "offset": 1}).json()
        assert len(page["items"]) == 2 and page["offset"] == 1
        one = c.get(f"{API}/demonstrations/{created[3]['id']}").json()
        assert len(one["data"]["positions"]) == demos[0].n_samples and one["data"]["obstacles"][0]["kind"] == "sphere"

        n_models = len(c.get(f"{API}/models").json()["items"])
        r = c.post(f"{API}/jobs", json={"shapes": ["sphere"], "algorithm": "nn", "seed": 0, "activate": "always",
                                        "max_epochs": 40, "restarts": 1, "name": "test-sphere"})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        history = wait_job(c, job_id)
        final = history[-1]
        assert final["status"] == "succeeded", final
        assert {"queued", "running"} & {h["status"] for h in history}
        progress = [h["progress"] for h in history]
        assert progress == sorted(progress) and progress[-1] == 1.0
        assert len(final["loss_curve"]) > 0 and "train_mse" in final["loss_curve"][0]
        assert final["activated"] is True and final["model_id"] is not None
        models = c.get(f"{API}/models").json()
        assert len(models["items"]) == n_models + 1 and models["active_id"] == final["model_id"]
        card = c.get(f"{API}/models/{final['model_id']}").json()
        assert card["name"] == "test-sphere" and "unseen" in card["metrics"] and "hits" in card["metrics"]["unseen"]
        art = c.get(f"{API}/models/{final['model_id']}/artifact")
        assert art.status_code == 200 and art.json()["format"] == "reactive_dmp.model/1"

        # activate explicitly too (idempotent), then plan around the training obstacle
        assert c.post(f"{API}/models/{final['model_id']}/activate").json()["active"] is True
        obstacle = demos[0].obstacles[0].to_dict()
        primitive = art.json()["primitive"]
        scene = sphere_scene(obstacle, baseline[0].start, baseline[0].goal)
        r = c.post(f"{API}/plan", json=scene)
        assert r.status_code == 200, r.text
        plan = r.json()
        assert plan["model"]["id"] == final["model_id"]
        s = plan["scenes"][0]
        cm, um = s["coupled"]["metrics"], s["uncoupled"]["metrics"]
        assert cm["min_clearance"] > um["min_clearance"], (cm, um)
        assert cm["min_normalized_distance"] > um["min_normalized_distance"]
        assert cm["hit"] is False
        assert len(s["coupled"]["positions"]) == len(s["t"]) == len(s["coupling"])
        assert primitive is not None

        # batched form, with a second scene and subsampling
        batch = {"scenes": [scene, sphere_scene(obstacle, baseline[1].start, baseline[1].goal)], "every": 10}
        r = c.post(f"{API}/plan", json=batch)
        assert r.status_code == 200 and len(r.json()["scenes"]) == 2
        assert len(r.json()["scenes"][0]["t"]) < len(s["t"])
        # a top-level obstacle or duration beside scenes would be dropped: refused, naming them
        for extra in ({"obstacles": scene["obstacles"]}, {"duration": 3.0}, {"obstacles": [], "duration": 2.0}):
            r = c.post(f"{API}/plan", json={**batch, **extra})
            assert r.status_code == 422, r.text
            assert f"put {', '.join(k for k, v in extra.items() if v != [])} in each scene" in r.text, r.text
        r = c.post(f"{API}/plan", json={**batch, "start": None, "obstacles": [], "duration": None})
        assert r.status_code == 200, r.text  # explicit nulls and empty lists drop nothing


def test_demonstrations_among_several_obstacles_are_kept_but_not_trained_on(server_factory, authors_artifact_path,
                                                                            synthetic) -> None:  # noqa: ANN001
    import copy

    from reactive_dmp.obstacles import Box

    baseline, demos = synthetic
    crowded = copy.deepcopy(demos[0])  # e.g. recorded by teleoperation in a scene with two obstacles
    crowded.name, crowded.setting = "two-obstacles", "crowded"
    crowded.obstacles = [crowded.obstacles[0], Box(position=np.array([0.3, 1.7, 1.3]), size=np.array([0.05] * 3))]
    srv = server_factory(default_model=authors_artifact_path)
    with srv.client(headers=srv.auth) as c:
        files = [("files", (f"{d.name}.npz", npz_bytes(d), "application/octet-stream"))
                 for d in [*baseline, *demos, crowded]]
        r = c.post(f"{API}/demonstrations", files=files)
        assert r.status_code == 201, r.text
        assert r.json()["created"][-1]["shape"] == "mixed"
        r = c.post(f"{API}/jobs", json={"shapes": ["mixed"]})
        assert r.status_code == 422 and "several obstacles" in r.json()["detail"], r.text
        assert c.get(f"{API}/jobs").json()["total"] == 0
        # the default job (every shape) trains on the single-obstacle ones and says what it left out
        r = c.post(f"{API}/jobs", json={"max_epochs": 20, "restarts": 1, "candidates": 1, "closed_loop_rounds": 0})
        assert r.status_code == 202, r.text
        final = wait_job(c, r.json()["id"])[-1]
        assert final["status"] == "succeeded", final
        card = c.get(f"{API}/models/{final['model_id']}").json()["card"]
        assert card["training"]["skipped_multi_obstacle_demos"] == 1
        assert card["training"]["data"]["n_demos"] == len(demos)
        assert c.get(f"{API}/demonstrations").json()["total"] == len(baseline) + len(demos) + 1


def test_a_job_selects_its_baseline_and_warns_about_demos_of_another_task(server_factory, authors_artifact_path,
                                                                          synthetic) -> None:  # noqa: ANN001
    import copy

    baseline, demos = synthetic
    other = []
    for d in baseline:  # another task's baseline reaches, stored beside this one's (50 cm higher)
        o = copy.deepcopy(d)
        o.positions = o.positions + np.array([0.0, 0.0, 0.5])
        o.name, o.setting = f"high-{d.name}", "high-baseline"
        other.append(o)
    srv = server_factory(default_model=authors_artifact_path)
    job = {"max_epochs": 5, "restarts": 1, "candidates": 1, "closed_loop_rounds": 0}
    with srv.client(headers=srv.auth) as c:
        files = [("files", (f"{d.name}.npz", npz_bytes(d), "application/octet-stream"))
                 for d in [*baseline, *other, *demos]]
        assert c.post(f"{API}/demonstrations", files=files).status_code == 201
        mixed = wait_job(c, c.post(f"{API}/jobs", json=job).json()["id"])[-1]
        assert mixed["status"] == "succeeded", mixed
        warned = mixed["info"]["warnings"]
        assert any(w.startswith("6 of 6 baseline demonstrations start or end more than 5 cm") for w in warned), warned
        assert any(w.startswith("3 of 3 avoidance demonstrations") for w in warned), warned
        chosen = wait_job(c, c.post(f"{API}/jobs", json={**job, "baseline_settings": ["baseline"]}).json()["id"])[-1]
        assert chosen["status"] == "succeeded", chosen
        assert not any("from the baseline primitive's start" in w for w in chosen["info"]["warnings"]), chosen["info"]
        card = c.get(f"{API}/models/{chosen['model_id']}").json()["card"]
        assert card["training"]["data"]["n_baseline_demos"] == len(baseline), card["training"]["data"]
        for primitive in ("fit", "auto"):  # auto would have taken the active model's primitive
            r = c.post(f"{API}/jobs", json={**job, "baseline_settings": ["nope"], "primitive": primitive})
            assert r.status_code == 422, r.text
            assert "['nope'] match no stored obstacle-free" in r.json()["detail"], r.text
            assert "'baseline', 'high-baseline'" in r.json()["detail"], r.text
        r = c.post(f"{API}/jobs", json={**job, "shapes": ["sphere", "banana"]})
        assert r.status_code == 422 and "['banana'] is not an obstacle shape; the shapes are sphere, cube" in \
            r.json()["detail"] and "mixed" not in r.json()["detail"], r.text
        r = c.post(f"{API}/jobs", json={**job, "shapes": ["mixed"]})
        assert r.status_code == 422 and "never trained on" in r.json()["detail"], r.text
        for empty in ("baseline_settings", "shapes", "settings"):  # selects nothing: not read as "all"
            r = c.post(f"{API}/jobs", json={**job, empty: []})
            assert r.status_code == 422 and empty in r.text and "at least 1 item" in r.text, r.text
        # a JSON body may carry a raw-points obstacle as a JSON demo file may
        body = {"t": demos[0].t.tolist(), "positions": demos[0].positions.tolist(), "setting": "cloud",
                "obstacle_points": demos[0].obstacles[0].points().tolist()}
        r = c.post(f"{API}/demonstrations/json", json=body)
        assert r.status_code == 201 and r.json()["created"][0]["shape"] == "points", r.text


def test_malformed_upload_stores_nothing(srv: RunningServer, synthetic) -> None:  # noqa: ANN001
    baseline, avoid = synthetic
    with srv.client(headers=srv.auth) as c:
        before = c.get(f"{API}/demonstrations").json()["total"]
        bad = b"t,x,y,z\n0,0,0,0\n0.1,0,nan,0\n0.2,0,0,0\n"
        files = [("files", ("good.csv", csv_bytes(baseline[0]), "text/csv")),
                 ("files", ("broken.csv", bad, "text/csv"))]
        r = c.post(f"{API}/demonstrations", files=files)
        assert r.status_code == 422, r.text
        assert "broken.csv" in r.json()["detail"]
        r = c.post(f"{API}/demonstrations", files=[("files", ("x.npz", b"PK\x03\x04garbage", "application/zip"))])
        assert r.status_code == 422 and "x.npz" in r.json()["detail"]
        r = c.post(f"{API}/demonstrations/json", json={"t": [0, 0.1], "positions": [[0, 0]]})
        assert r.status_code == 422 and "positions" in r.json()["detail"]
        r = c.post(f"{API}/demonstrations", files=[("files", ("g.csv", csv_bytes(baseline[0]), "text/csv"))],
                   data={"shape": "sphere"})
        assert r.status_code == 422 and "shape" in r.json()["detail"]
        # an avoidance demo without its setting would be listed and trained as a baseline reach
        sphere = [{"kind": "sphere", "position": baseline[0].positions[len(baseline[0].t) // 2].tolist(),
                   "radius": 0.03}]
        r = c.post(f"{API}/demonstrations", files=[("files", ("a.csv", csv_bytes(baseline[0]), "text/csv"))],
                   data={"obstacles": json.dumps(sphere)})
        assert r.status_code == 422 and "a.csv: setting: has obstacles but the setting 'baseline'" in \
            r.json()["detail"], r.text
        body = {"t": baseline[0].t.tolist(), "positions": baseline[0].positions.tolist(), "obstacles": sphere}
        r = c.post(f"{API}/demonstrations/json", json=body)
        assert r.status_code == 422 and "has obstacles but the setting 'baseline'" in r.json()["detail"], r.text
        assert c.get(f"{API}/demonstrations").json()["total"] == before
        r = c.post(f"{API}/demonstrations/json", json={**body, "setting": "7"})
        assert r.status_code == 201, r.text
        r = c.get(f"{API}/demonstrations", params={"shape": "torus"})  # as uploads and jobs: named, not empty
        assert r.status_code == 422 and "shape: must be one of" in r.json()["detail"], r.text
        assert c.get(f"{API}/demonstrations", params={"shape": "sphere"}).status_code == 200
        # an NPZ carries its obstacles: the form field (for formats that carry none) must not replace them
        total = c.get(f"{API}/demonstrations").json()["total"]
        detour = avoid[0]
        for field in ("[]", json.dumps(sphere)):
            r = c.post(f"{API}/demonstrations", files=[("files", ("own.npz", npz_bytes(detour), "application/zip"))],
                       data={"obstacles": field})
            assert r.status_code == 422 and "own.npz: obstacles: carries its own obstacles (1)" in \
                r.json()["detail"], r.text
        assert c.get(f"{API}/demonstrations").json()["total"] == total


def test_a_demonstration_uploaded_again_is_refused(srv: RunningServer, synthetic) -> None:  # noqa: ANN001
    """The same demonstration (motion and obstacles, whatever its name, labels or file format) again, or
    twice in a batch: 409 naming the stored one, nothing stored; it would weigh twice in training."""
    import copy

    baseline, _ = synthetic
    demo = copy.deepcopy(baseline[0])
    demo.name = "uploaded-twice"
    demo.t = demo.t + 3.0  # not the recording other tests stored: its own time stamps
    data = npz_bytes(demo)
    with srv.client(headers=srv.auth) as c:
        first = c.post(f"{API}/demonstrations", files=[("files", ("twice.npz", data, "application/zip"))])
        assert first.status_code == 201, first.text
        stored_id = first.json()["created"][0]["id"]
        total = c.get(f"{API}/demonstrations").json()["total"]
        again = c.post(f"{API}/demonstrations", files=[("files", ("twice.npz", data, "application/zip"))])
        assert again.status_code == 409 and f"stored already as demonstration #{stored_id}" in again.json()["detail"]
        # a renamed copy, with other labels and metadata, is the same demonstration
        renamed = copy.deepcopy(demo)
        renamed.name, renamed.source, renamed.meta = "renamed-copy", "teleop", {"note": "again"}
        r = c.post(f"{API}/demonstrations", files=[("files", ("copy.npz", npz_bytes(renamed), "application/zip"))])
        assert r.status_code == 409 and f"#{stored_id}" in r.json()["detail"], r.text
        exact = "\n".join(["t,x,y,z"] + [",".join(repr(float(v)) for v in (t, *p))
                                         for t, p in zip(demo.t, demo.positions, strict=True)]).encode()
        r = c.post(f"{API}/demonstrations", files=[("files", ("twice.csv", exact, "text/csv"))])
        assert r.status_code == 409 and f"#{stored_id}" in r.json()["detail"], r.text  # as CSV, another name
        other = copy.deepcopy(demo)
        other.t = other.t + 0.5  # another recording: its time stamps differ
        batch = [("files", (f"{k}.npz", npz_bytes(other), "application/zip")) for k in range(2)]
        r = c.post(f"{API}/demonstrations", files=batch)
        assert r.status_code == 409 and "the batch holds the same demonstration twice" in r.json()["detail"], r.text
        assert c.get(f"{API}/demonstrations").json()["total"] == total
        r = c.post(f"{API}/demonstrations", files=batch[:1])
        assert r.status_code == 201, r.text


def test_two_uploads_of_one_demonstration_at_once_store_it_once(tmp_path: Path, synthetic) -> None:  # noqa: ANN001
    """The duplicate check and the insert are one transaction: two requests storing the same
    demonstration at the same moment cannot both pass the check (one gets the 409)."""
    import copy
    import threading

    from server.services.demonstrations import DemonstrationService
    from server.services.errors import Conflict
    from server.storage import Storage

    storage = Storage(tmp_path / "db.sqlite")
    service = DemonstrationService(storage, max_file_bytes=1 << 20, max_files=4)
    looked, second_looks = storage.demo_blobs_like, threading.Event()
    arrivals: list[str] = []

    def slow_lookup(*args, **kw):  # noqa: ANN002, ANN003, ANN202
        # the first request to look waits (up to 1 s) for the second to look too: without the
        # transaction both then find nothing stored and both insert
        arrivals.append(threading.current_thread().name)
        if len(arrivals) == 1:
            second_looks.wait(1.0)
        else:
            second_looks.set()
        return looked(*args, **kw)

    storage.demo_blobs_like = slow_lookup
    outcomes: dict[str, str] = {}

    def upload(name: str) -> None:
        demo = copy.deepcopy(synthetic[0][1])
        try:
            service.store([demo])
            outcomes[name] = "stored"
        except Conflict as exc:
            outcomes[name] = f"409 {exc}"

    try:
        threads = [threading.Thread(target=upload, args=(f"req{k}",), name=f"req{k}") for k in range(2)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(10)
        assert sorted(v.split(" ")[0] for v in outcomes.values()) == ["409", "stored"], outcomes
        assert "stored already as demonstration #1" in next(v for v in outcomes.values() if v.startswith("409"))
        assert storage.count_demos() == 1
    finally:
        storage.close()


def test_limits_and_validation_messages(server_factory, authors_artifact_path) -> None:  # noqa: ANN001
    small = server_factory(default_model=authors_artifact_path, max_upload_bytes=2000, max_upload_files=2,
                           sim_enabled=False)
    with small.client(headers=small.auth) as c:
        r = c.post(f"{API}/demonstrations", files=[("files", ("big.csv", b"t,x,y,z\n" + b"0,0,0,0\n" * 400,
                                                              "text/csv"))])
        assert r.status_code == 413 and "big.csv" in r.json()["detail"]
        r = c.post(f"{API}/demonstrations", files=[("files", (f"{i}.csv", b"t,x,y,z\n", "text/csv")) for i in range(3)])
        assert r.status_code == 413 and "at most 2" in r.json()["detail"]
        r = c.post(f"{API}/demonstrations", content=b"x" * 2_000_000,
                   headers={"Content-Type": "multipart/form-data; boundary=abc"})
        assert r.status_code == 413

        def chunks():  # noqa: ANN202 - no Content-Length: the limit is enforced while streaming
            yield (b'--abc\r\nContent-Disposition: form-data; name="files"; filename="a.csv"\r\n'
                   b"Content-Type: text/csv\r\n\r\n")
            for _ in range(50):
                yield b"x" * 100_000

        r = c.post(f"{API}/demonstrations", content=chunks(),
                   headers={"Content-Type": "multipart/form-data; boundary=abc"})
        assert r.status_code == 413 and "exceeds" in r.json()["detail"]
        r = c.post(f"{API}/plan", json={"start": [0, 0], "goal": [1, 0, 0]})
        assert r.status_code == 422 and "start" in r.json()["detail"]
        r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [1, 0, 0], "obstacles": [{"kind": "torus"}]})
        assert r.status_code == 422 and "obstacles[0]" in r.json()["detail"] and "torus" in r.json()["detail"]
        r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [1, 0, 0],
                                        "obstacles": [{"kind": "sphere", "position": [0.5, 0, 0], "radius": -1}]})
        assert r.status_code == 422 and "radius" in r.json()["detail"]
        r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [0, 0, 0]})
        assert r.status_code == 422 and "apart" in r.json()["detail"]
        for start in (["0.1", 0, 0], [True, 0, 0], [10**400, 0, 0]):  # numbers only, and not too large
            r = c.post(f"{API}/plan", json={"start": start, "goal": [1, 0, 0]})
            assert r.status_code == 422 and "start" in r.json()["detail"], r.text
        for radius in ("0.05", True):
            sphere = {"kind": "sphere", "position": [0.5, 0, 0], "radius": radius}
            r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [1, 0, 0], "obstacles": [sphere]})
            assert r.status_code == 422 and "radius" in r.json()["detail"], r.text
        r = c.post(f"{API}/plan", content=b'{"start": [0, 0, 0], "goal": [1, 0, 0], "duration": 1' + b"0" * 400 + b"}",
                   headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and "duration" in r.json()["detail"], r.text
        for extra in ({"duration": True}, {"duration": "2"}, {"post_processing": {"fade_gain": "1"}},
                      {"plan_check": {"gains": [1, True]}}):
            r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [1, 0, 0], **extra})
            assert r.status_code == 422 and next(iter(extra)) in r.json()["detail"], (extra, r.text)
        r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [1, 0, 0],
                                        "obstacles": [{"kind": "sphere", "position": [1e4, 0, 0], "radius": 0.1}]})
        assert r.status_code == 422 and "obstacles[0]" in r.json()["detail"] and "100 m" in r.json()["detail"]
        # the same obstacle twice would push twice as hard (the terms add up): named, not summed
        ball = {"kind": "sphere", "position": [0.5, 0, 0], "radius": 0.05}
        r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [1, 0, 0],
                                        "obstacles": [ball, {**ball, "position": [0.5, 0.2, 0]}, dict(ball)]})
        assert r.status_code == 422 and "obstacles[2] repeats obstacles[0]" in r.json()["detail"], r.text
        # what the coupling sees decides, not the kind or the order of the points
        from reactive_dmp.obstacles import Sphere

        as_cloud = {"kind": "points", "points": Sphere(position=[0.5, 0, 0], radius=0.05).points()[::-1].tolist()}
        r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [1, 0, 0], "obstacles": [ball, as_cloud]})
        assert r.status_code == 422 and "obstacles[1] repeats obstacles[0]" in r.json()["detail"], r.text
        r = c.post(f"{API}/plan", json={"start": [0, 0, 0], "goal": [1, 0, 0], "model_id": 999})
        assert r.status_code == 404
        r = c.post(f"{API}/plan", content=b"{not json", headers={"Content-Type": "application/json"})
        assert r.status_code == 400 and "JSON" in r.json()["detail"], r.text  # malformed, as documented
        r = c.post(f"{API}/jobs", json={"algorithm": "svm"})
        assert r.status_code == 422 and "algorithm" in r.json()["detail"]
        r = c.post(f"{API}/jobs", json={"shapes": ["cube"]})
        assert r.status_code == 422 and "no stored single-obstacle avoidance demonstrations" in r.json()["detail"]
        assert c.get(f"{API}/jobs/12345").status_code == 404
        assert c.get(f"{API}/demonstrations/12345").status_code == 404
        assert c.get(f"{API}/sim/state").status_code == 503


def test_hostile_files_are_refused_with_their_reason_and_change_nothing(srv: RunningServer, synthetic) -> None:  # noqa: ANN001
    """Contents that parse but are not what they claim (JSON nested past Python's recursion limit, a meta
    that is not an object, wrongly typed post-processing, a non-finite scaling) get 422 naming the field,
    where they had given 500s, or been stored, or silently zeroed a network's term."""
    baseline, demos = synthetic
    deep = "[" * 100_000 + "]" * 100_000
    files = {p.name: p.read_bytes() for p in sorted(AUTHORS_NETWORK_DIR.glob("*.txt"))}
    with srv.client(headers=srv.auth) as c:
        n_demos = c.get(f"{API}/demonstrations").json()["total"]
        models_before = c.get(f"{API}/models").json()
        r = c.post(f"{API}/demonstrations", files=[("files", ("deep.json", deep.encode(), "application/json"))])
        assert r.status_code == 422 and "deep.json" in r.json()["detail"] and "nested" in r.json()["detail"], r.text
        r = c.post(f"{API}/demonstrations", files=[("files", ("g.csv", csv_bytes(baseline[0]), "text/csv"))],
                   data={"obstacles": deep})
        assert r.status_code == 422 and "obstacles" in r.json()["detail"], r.text
        # a padded label is refused as in a JSON body, not stored stripped
        r = c.post(f"{API}/demonstrations", files=[("files", ("g.csv", csv_bytes(baseline[0]), "text/csv"))],
                   data={"setting": " padded "})
        assert r.status_code == 422 and "setting" in r.text and "white space" in r.text, r.text
        arrays = dict(np.load(io.BytesIO(npz_bytes(baseline[0])), allow_pickle=False))
        for meta in ("[1, 2]", "null", deep, "[" * 900 + "]" * 900):  # 900: parsed, but not servable back
            buf = io.BytesIO()
            np.savez(buf, **{**arrays, "meta_json": np.array(meta)})
            r = c.post(f"{API}/demonstrations", files=[("files", ("m.npz", buf.getvalue(), "application/zip"))])
            assert r.status_code == 422 and "meta_json" in r.json()["detail"], (meta[:10], r.text)
        art = json.loads(c.get(f"{API}/models/{models_before['active_id']}/artifact").content)
        for field, value, named in (("post_processing", {"fade_gain": "abc"}, "fade_gain"),
                                    ("post_processing", {"zero_x": 3.5}, "zero_x"),
                                    ("training", [1, 2], "training"), ("created_at", None, "created_at")):
            bad = json.dumps({**art, field: value}).encode()
            r = c.post(f"{API}/models/import", files=[("files", ("m.json", bad, "application/json"))])
            assert r.status_code == 422 and named in r.json()["detail"], (field, value, r.text)
        deep_object = '{"format": ' * 100_000 + "1" + "}" * 100_000
        r = c.post(f"{API}/models/import", files=[("files", ("m.json", deep_object.encode(), "application/json"))])
        assert r.status_code == 422 and "nested" in r.json()["detail"], r.text
        for name, value in (("y1_step1_ymin.txt", b"inf\n"), ("x1_step1_ymin.txt", b"1e300\n")):
            r = c.post(f"{API}/models/import", files=[("files", (n, value if n == name else b, "text/plain"))
                                                      for n, b in files.items()])
            assert r.status_code == 422 and "ymin" in r.json()["detail"], (name, r.text)
        # a request body past Python's parser: a message naming the body, and 401 first without the token
        deep_body = ('{"start": ' + "[" * 100_000 + "]" * 100_000 + "}").encode()
        for route in ("/plan", "/demonstrations/json"):
            r = c.post(f"{API}{route}", content=deep_body, headers={"Content-Type": "application/json"})
            assert r.status_code == 400 and r.json()["detail"] == "body: JSON nested too deeply to parse", r.text
        r = httpx.post(f"{srv.base_url}{API}/demonstrations/json", content=deep_body,
                       headers={"Content-Type": "application/json"})
        assert r.status_code == 401, r.text
        body = json.loads(json.dumps({"t": baseline[0].t.tolist(), "positions": baseline[0].positions.tolist()}))
        stringly = {**body, "t": [str(v) for v in body["t"]]}  # pydantic would have coerced them
        r = c.post(f"{API}/demonstrations/json", json=stringly)
        assert r.status_code == 422 and "body.t.0" in r.json()["detail"], r.text
        for field, value, why in (("setting", {"a": 1}, "string"), ("setting", "x" * 101, "100 characters"),
                                  ("name", "n" * 201, "200 characters"), ("velocity", [[0, 0, 0]], "velocity")):
            r = c.post(f"{API}/demonstrations/json", json={**body, field: value})
            assert r.status_code == 422 and field in r.json()["detail"] and why in r.json()["detail"], r.text
        import copy

        from reactive_dmp.obstacles import PointCloud

        crowded = copy.deepcopy(demos[0])  # a scene /plan could not replay: more points than it takes
        cloud = np.random.default_rng(0).normal(demos[0].obstacles[0].center, 0.03, (4097, 3))
        crowded.obstacles = [PointCloud(cloud)]
        big = ("files", ("big.npz", npz_bytes(crowded), "application/octet-stream"))
        r = c.post(f"{API}/demonstrations", files=[big])
        assert r.status_code == 422 and "obstacles[0]: at most 4096 points, got 4097" in r.json()["detail"], r.text
        assert c.get(f"{API}/demonstrations").json()["total"] == n_demos
        assert c.get(f"{API}/models").json() == models_before
        # a model with a fine dt is fine, but a long plan with it would hold the shared planner
        fine = {**art, "primitive": {**art["primitive"], "config": {**art["primitive"]["config"], "dt": 1e-4}}}
        r = c.post(f"{API}/models/import", files=[("files", ("m.json", json.dumps(fine).encode(), "application/json"))])
        assert r.status_code == 201, r.text
        scene = {"start": [-0.725, 2.0015, 0.9435], "goal": [-0.0622, 2.0383, 0.9402], "model_id": r.json()["id"]}
        assert c.post(f"{API}/plan", json={**scene, "duration": 1.0}).status_code == 200
        r = c.post(f"{API}/plan", json={**scene, "duration": 20.0})
        assert r.status_code == 422 and "steps" in r.json()["detail"], r.text
        c.delete(f"{API}/models/{scene['model_id']}").raise_for_status()
        # the card tells the network's real layers, whatever a stored "layer_sizes" field claims
        fib = {**art, "coupling": {**art["coupling"], "layer_sizes": [17, 3]}}
        r = c.post(f"{API}/models/import", files=[("files", ("m.json", json.dumps(fib).encode(), "application/json"))])
        assert r.status_code == 201, r.text
        card = c.get(f"{API}/models/{r.json()['id']}").json()["card"]
        assert card["architecture"]["layer_sizes"] == [17, 20, 10, 3]
        c.delete(f"{API}/models/{r.json()['id']}").raise_for_status()
        # misspelt options are refused, not dropped
        r = c.post(f"{API}/plan", json={**scene, "model_id": None, "durration": 5})
        assert r.status_code == 422 and "durration" in r.json()["detail"], r.text
        typo = {"kind": "sphere", "position": [-0.39, 2.02, 0.94], "radus": 0.2}
        r = c.post(f"{API}/plan", json={**scene, "model_id": None, "obstacles": [typo]})
        assert r.status_code == 422 and "radus" in r.json()["detail"], r.text
        r = c.post(f"{API}/jobs", json={"max_epoch": 5})
        assert r.status_code == 422 and "max_epoch" in r.json()["detail"], r.text
        r = c.post(f"{API}/plan", json={**scene, "model_id": None, "post_processing": {"banana": True}})
        assert r.status_code == 422 and "banana" in r.json()["detail"], r.text


def test_import_authors_network_and_delete_rules(srv: RunningServer) -> None:
    files = {p.name: p.read_bytes() for p in sorted(AUTHORS_NETWORK_DIR.glob("*.txt"))}
    with srv.client(headers=srv.auth) as c:
        r = c.post(f"{API}/models/import", files=[("files", (n, b, "text/plain")) for n, b in files.items()],
                   data={"name": "imported-files"})
        assert r.status_code == 201, r.text
        imported = r.json()
        assert imported["kind"] == "nn" and imported["active"] is False
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for n, b in files.items():
                zf.writestr(f"../../evil/{n}", b)  # path traversal in names: only base names are used
        r = c.post(f"{API}/models/import", files=[("files", ("net.zip", buf.getvalue(), "application/zip"))])
        assert r.status_code == 201, r.text
        assert not (srv.data_dir.parent / "evil").exists()
        bomb = io.BytesIO()
        with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("IW1_1.txt", b"0 " * 5_000_000)
        r = c.post(f"{API}/models/import", files=[("files", ("bomb.zip", bomb.getvalue(), "application/zip"))])
        assert r.status_code == 413, r.text
        r = c.post(f"{API}/models/import", files=[("files", ("IW1_1.txt", files["IW1_1.txt"], "text/plain")),
                                                  ("files", ("b1.txt", files["b1.txt"], "text/plain"))])
        assert r.status_code == 422 and "lacks x1_step1_xoffset.txt, x1_step1_gain.txt" in r.json()["detail"]
        r = c.post(f"{API}/models/import", files=[("files", ("m.json", b'{"format": "nope"}', "application/json"))])
        assert r.status_code == 422 and "format" in r.json()["detail"]
        # artifact round trip: download one and import it back
        art = c.get(f"{API}/models/{imported['id']}/artifact").content
        n_files = len(list((srv.data_dir / "artifacts").iterdir()))
        r = c.post(f"{API}/models/import", files=[("files", ("m.json", art, "application/json"))])
        assert r.status_code == 409, r.text  # as it is: the same model again, refused, nothing written
        assert f"registered already, as model {imported['id']} ('imported-files')" in r.json()["detail"], r.text
        assert len(list((srv.data_dir / "artifacts").iterdir())) == n_files
        r = c.post(f"{API}/models/import", files=[("files", ("m.json", art, "application/json"))],
                   data={"name": "round-trip"})
        assert r.status_code == 201 and r.json()["name"] == "round-trip"
        # artifacts the planner could not use are refused, and nothing is registered
        count = len(c.get(f"{API}/models").json()["items"])
        doc = json.loads(art)
        slow = {**doc, "primitive": {**doc["primitive"], "duration": 1000.0}}
        wild = {**doc, "primitive": {**doc["primitive"], "weights": (np.asarray(doc["primitive"]["weights"]) *
                                                                     1e306).tolist()}}
        for bad, why in ((slow, "duration of 1000 s is longer than the 333.3 s a primitive may last"),
                         (wild, "uncoupled unroll from start to goal is not finite")):
            blob = json.dumps(bad).encode()
            r = c.post(f"{API}/models/import", files=[("files", ("m.json", blob, "application/json"))])
            assert r.status_code == 422 and why in r.json()["detail"], r.text
        assert len(c.get(f"{API}/models").json()["items"]) == count

        active = c.get(f"{API}/models").json()["active_id"]
        r = c.delete(f"{API}/models/{active}")
        assert r.status_code == 409 and "active" in r.json()["detail"]
        assert c.delete(f"{API}/models/{imported['id']}").status_code == 204
        assert c.get(f"{API}/models/{imported['id']}").status_code == 404


def test_import_authors_network_of_other_depth(srv: RunningServer, tmp_path: Path) -> None:
    from tests.core.test_coupling import _write_authors_network

    _write_authors_network(tmp_path, (30,), np.random.default_rng(3))  # one hidden layer: no LW3_2
    files = {p.name: p.read_bytes() for p in sorted(tmp_path.glob("*.txt"))}
    with srv.client(headers=srv.auth) as c:
        r = c.post(f"{API}/models/import", files=[("files", (n, b, "text/plain")) for n, b in files.items()],
                   data={"name": "one-hidden-layer"})
        assert r.status_code == 201, r.text
        card = c.get(f"{API}/models/{r.json()['id']}").json()["card"]
        assert card["architecture"]["layer_sizes"] == [17, 30, 3]
        scene = {"start": [-0.725, 2.0015, 0.9435], "goal": [-0.0622, 2.0383, 0.9402],
                 "obstacles": [{"kind": "sphere", "position": [-0.39, 2.02, 0.94], "radius": 0.05}]}
        r = c.post(f"{API}/plan", json={**scene, "model_id": r.json()["id"]})
        assert r.status_code == 200, r.text
        assert r.json()["scenes"][0]["coupled"]["metrics"]["goal_distance"] >= 0.0
        before = c.get(f"{API}/models").json()
        stray = {**files, "LW3_2.txt": b"1 2 3\n"}  # a further layer's weights without b3
        r = c.post(f"{API}/models/import", files=[("files", (n, b, "text/plain")) for n, b in stray.items()])
        assert r.status_code == 422 and "lacks b3.txt (for LW3_2.txt)" in r.json()["detail"], r.text
        assert "/tmp" not in r.json()["detail"]  # no server paths in the message
        short = {n: b for n, b in files.items() if n not in ("LW2_1.txt", "b2.txt")}
        r = c.post(f"{API}/models/import", files=[("files", (n, b, "text/plain")) for n, b in short.items()])
        assert r.status_code == 422 and "are LW2_1.txt and b2.txt missing?" in r.json()["detail"], r.text
        assert c.get(f"{API}/models").json() == before


def test_plan_far_gate_keeps_a_far_sphere_from_bending_the_plan(srv: RunningServer) -> None:
    start, goal = [-0.725, 2.0015, 0.9435], [-0.0622, 2.0383, 0.9402]
    far = {"kind": "sphere", "position": [-0.39, 2.02, -0.06], "radius": 0.05}  # a metre below the path
    with srv.client() as c:
        authors = next(m["id"] for m in c.get(f"{API}/models").json()["items"] if m["name"] == "authors-cyl-multi")
        body = {"start": start, "goal": goal, "obstacles": [far], "model_id": authors}
        gated = c.post(f"{API}/plan", json=body).json()
        ungated = c.post(f"{API}/plan", json={**body, "post_processing": {"far_gate": False}}).json()
        assert gated["post_processing"]["far_gate"] is True and ungated["post_processing"]["far_gate"] is False
        g, u = gated["scenes"][0], ungated["scenes"][0]
        assert g["coupled"]["positions"] == g["uncoupled"]["positions"]
        # the answer says the model did not react to it; an on-path sphere is not gated
        assert g["coupled"]["metrics"]["obstacles"][0]["far_gated"] is True
        assert "far_gated" not in u["coupled"]["metrics"]["obstacles"][0]  # gate off: nothing to report
        near = c.post(f"{API}/plan", json={**body, "obstacles": [{**far, "position": [-0.39, 2.02, 0.94]}]}).json()
        assert near["scenes"][0]["coupled"]["metrics"]["obstacles"][0]["far_gated"] is False
        bend = np.abs(np.asarray(u["coupled"]["positions"]) - np.asarray(u["uncoupled"]["positions"])).max()
        assert bend > 0.1, bend
        r = c.post(f"{API}/plan", json={**body, "post_processing": {"far_gate_margin": 0}})
        assert r.status_code == 422 and "far_gate_margin" in r.text


def test_plan_sums_the_obstacles_terms_unless_asked_for_the_strongest_push(srv: RunningServer) -> None:
    """Three touching spheres along the path, 6 cm above it: by default their terms add up; with
    ``combine_obstacles: "strongest"`` the plan still clears them and ends nearer the goal (the authors'
    network: 5.7 cm against 26.7 cm), both without the return pull; with it (the default) the summed plan
    comes back to the goal as well."""
    start, goal = np.array([-0.725, 2.0015, 0.9435]), np.array([-0.0622, 2.0383, 0.9402])
    mid = (start + goal) / 2
    chain = [{"kind": "sphere", "position": (mid + [dx, 0.0, 0.06]).tolist(), "radius": 0.05}
             for dx in (-0.09, 0.0, 0.09)]
    with srv.client() as c:  # the authors' model by id: tests before this one may activate others
        authors = next(m["id"] for m in c.get(f"{API}/models").json()["items"] if m["name"] == "authors-cyl-multi")
        body = {"start": start.tolist(), "goal": goal.tolist(), "obstacles": chain, "model_id": authors}
        no_pull = {"return_past_obstacle": False}
        summed = c.post(f"{API}/plan", json={**body, "post_processing": no_pull}).json()
        strongest = c.post(f"{API}/plan", json={**body, "post_processing": {**no_pull,
                                                                            "combine_obstacles": "strongest"}}).json()
        assert summed["post_processing"]["combine_obstacles"] == "sum"
        assert strongest["post_processing"]["combine_obstacles"] == "strongest"
        assert summed["post_processing"]["return_past_obstacle"] is False
        a, b = strongest["scenes"][0]["coupled"]["metrics"], summed["scenes"][0]["coupled"]["metrics"]
        assert a["hit"] is False and b["hit"] is False
        assert a["goal_distance"] + 0.02 < b["goal_distance"], (a["goal_distance"], b["goal_distance"])
        pulled = c.post(f"{API}/plan", json=body).json()
        assert pulled["post_processing"]["return_past_obstacle"] is True
        m = pulled["scenes"][0]["coupled"]["metrics"]
        assert m["hit"] is False and m["goal_distance"] < 0.02 < b["goal_distance"], m
        r = c.post(f"{API}/plan", json={**body, "post_processing": {"return_speedup": 0.5}})
        assert r.status_code == 422 and "return_speedup" in r.text, r.text
        r = c.post(f"{API}/plan", json={**body, "post_processing": {"combine_obstacles": "max"}})
        assert r.status_code == 422 and "combine_obstacles" in r.text, r.text


def test_cancel_a_job(srv: RunningServer) -> None:
    with srv.client(headers=srv.auth) as c:
        r = c.post(f"{API}/jobs", json={"shapes": ["sphere"], "max_epochs": 5000, "restarts": 5})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        r = c.post(f"{API}/jobs/{job_id}/cancel")
        assert r.status_code == 200
        final = wait_job(c, job_id, timeout=60)[-1]
        assert final["status"] == "cancelled", final
        assert c.post(f"{API}/jobs/{job_id}/cancel").status_code == 409
        assert any(j["id"] == job_id for j in c.get(f"{API}/jobs").json()["items"])


def test_health_is_503_while_the_enabled_loop_is_down(server_factory, authors_artifact_path) -> None:  # noqa: ANN001
    srv = server_factory(default_model=authors_artifact_path)
    with srv.client() as c:
        ok = c.get("/healthz")
        assert ok.status_code == 200 and ok.json()["status"] == "ok" and ok.json()["loop"]["ok"] is True
        srv.server.config.app.state.services.simulation.close()  # the loop gone, as when it cannot be built
        down = c.get("/healthz")
        assert down.status_code == 503 and down.json()["status"] == "degraded", down.text
        assert down.json()["loop"]["ok"] is False and down.json()["database"]["ok"] is True


def test_restart_keeps_demonstrations_and_models(server_factory, authors_artifact_path, synthetic) -> None:  # noqa: ANN001
    baseline, _ = synthetic
    first = server_factory(default_model=authors_artifact_path, sim_enabled=False)
    with first.client(headers=first.auth) as c:
        c.post(f"{API}/demonstrations", files=[("files", ("b.npz", npz_bytes(baseline[0]), "application/zip"))])
        files = {p.name: p.read_bytes() for p in sorted(AUTHORS_NETWORK_DIR.glob("*.txt"))}
        new = c.post(f"{API}/models/import", files=[("files", (n, b, "text/plain")) for n, b in files.items()],
                     data={"activate": "true", "name": "second"}).json()
        before = (c.get(f"{API}/demonstrations").json(), c.get(f"{API}/models").json())
    assert before[1]["active_id"] == new["id"]
    first.stop()
    second = server_factory(data_dir=first.data_dir, default_model=authors_artifact_path, sim_enabled=False)
    with second.client() as c:
        after = (c.get(f"{API}/demonstrations").json(), c.get(f"{API}/models").json())
        assert after == before  # same demos, same models (default not registered twice), same active one
        assert c.get("/healthz").json()["model"]["id"] == new["id"]


def test_token_generated_once_with_private_permissions(tmp_path: Path) -> None:
    from server.settings import Settings

    s = Settings(data_dir=tmp_path)
    first = s.resolve_token(announce=False)
    assert (tmp_path / "token").stat().st_mode & 0o777 == 0o600
    assert Settings(data_dir=tmp_path).resolve_token() == first
    with pytest.raises(ValueError, match="RDMP_TOKEN"):
        Settings(data_dir=tmp_path, environment="production")
    with pytest.raises(ValueError, match="RDMP_TOKEN"):
        Settings(data_dir=tmp_path, environment="production", host="0.0.0.0")
    assert Settings(data_dir=tmp_path, environment="production", token="x" * 32).token is not None


def test_example_client_runs(server_factory, authors_artifact_path, tmp_path: Path) -> None:  # noqa: ANN001
    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False)  # fresh data: repeatable training
    env = {**os.environ, "RDMP_URL": srv.base_url, "RDMP_TOKEN": srv.token, "PYTHONPATH": str(PROJECT_ROOT)}
    proc = subprocess.run([sys.executable, str(PROJECT_ROOT / "examples" / "rest_client.py"), "--max-epochs", "40",
                           "--demos", "3"], env=env, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["coupled_hit"] is False, summary
    assert TOKEN not in proc.stdout


def _next_non_state(ws) -> dict:  # noqa: ANN001
    for _ in range(500):
        msg = json.loads(ws.recv(timeout=10))
        if msg["type"] != "state":
            return msg
    raise AssertionError("no reply to the control message")


def test_sim_rest_and_websocket(srv: RunningServer) -> None:
    from websockets.sync.client import connect

    ws_url = srv.base_url.replace("http://", "ws://") + f"{API}/sim/ws"
    with srv.client(headers=srv.auth) as c:
        assert c.get(f"{API}/sim/state").json()["status"] in ("stopped", "running", "finished", "paused")
        r = c.post(f"{API}/sim/obstacles", json={"kind": "sphere", "position": [-0.39, 2.1, 1.2], "radius": 0.05})
        assert r.status_code == 201, r.text
        oid = r.json()["id"]
        r = c.put(f"{API}/sim/obstacles/{oid}", json={"position": [-0.4, 2.1, 1.25]})
        assert r.status_code == 200 and r.json()["obstacle"]["position"] == [-0.4, 2.1, 1.25]
        assert c.put(f"{API}/sim/obstacles/nope", json={"position": [0, 0, 0]}).status_code == 404
        r = c.put(f"{API}/sim/obstacles/{oid}", json={"postion": [0, 0, 0]})
        assert r.status_code == 422 and "postion" in r.json()["detail"], r.text
        assert c.post(f"{API}/sim/obstacles", json={"kind": "blob"}).status_code == 422
        # ids live in URL paths; an existing one is moved with PUT, not silently replaced by a POST
        r = c.post(f"{API}/sim/obstacles", json={"kind": "sphere", "position": [0, 0, 0], "radius": 0.05, "id": oid})
        assert r.status_code == 409 and "PUT" in r.json()["detail"], r.text
        for bad_id in ("a/b", ".", ".."):  # clients resolve "." and ".." away as path segments
            r = c.post(f"{API}/sim/obstacles", json={"kind": "sphere", "position": [0, 0, 0], "radius": 0.05,
                                                     "id": bad_id})
            assert r.status_code == 422, (bad_id, r.text)
        # at most /plan's 16 obstacles: the per-obstacle point cap alone would bound no tick
        n_before = len(c.get(f"{API}/sim/state").json()["obstacles"])
        assert n_before >= 1  # the sphere above
        extra = []
        for k in range(16 - n_before):  # each its own (a copy of another is refused)
            r = c.post(f"{API}/sim/obstacles", json={"kind": "sphere", "position": [0.5, 0.5, 0.5 + 0.03 * k],
                                                     "radius": 0.01})
            assert r.status_code == 201, r.text
            extra.append(r.json()["id"])
        r = c.post(f"{API}/sim/obstacles", json={"kind": "sphere", "position": [0.5, 0.5, 0.5], "radius": 0.01})
        assert r.status_code == 422 and "at most 16" in r.json()["detail"], r.text
        for key in extra:
            assert c.delete(f"{API}/sim/obstacles/{key}").status_code == 204
        # switches as 0/1 mean the same as on /plan
        r = c.put(f"{API}/sim/coupling", json={"post_processing": {"zero_x": 1}})
        assert r.status_code == 200 and r.json()["post_processing"]["zero_x"] is True, r.text
        # as many points as /plan takes, no more: 100,000 had made a third of the 300 Hz ticks miss
        cloud = np.random.default_rng(0).normal(size=(4097, 3)).round(4).tolist()
        r = c.post(f"{API}/sim/obstacles", json={"kind": "points", "points": cloud})
        assert r.status_code == 422 and "4096" in r.json()["detail"], r.text
        r = c.put(f"{API}/sim/goal", json={"position": [100.0, 2.0, 0.9]})
        assert r.status_code == 422 and "not reachable" in r.json()["detail"], r.text
        start_before = c.get(f"{API}/sim/state").json()
        r = c.put(f"{API}/sim/start", json={"position": [1e12, 2.0, 1.0]})  # far out of any arm's reach
        assert r.status_code == 422 and "not reachable" in r.json()["detail"]
        assert "reaches at most" in r.json()["detail"]
        assert c.get(f"{API}/sim/state").json()["status"] == start_before["status"]
        assert c.post(f"{API}/sim/reset").status_code == 200
        r = c.post(f"{API}/sim/start")
        assert r.status_code == 200, r.text
        deadline = time.monotonic() + 20  # on a loaded machine the loop thread may apply the command late
        while r.json()["status"] not in ("running", "finished") and time.monotonic() < deadline:
            time.sleep(0.05)
            r = c.get(f"{API}/sim/state")
        assert r.json()["status"] in ("running", "finished"), r.text

        with connect(ws_url + "?rate=30") as ws:
            states = [json.loads(ws.recv(timeout=10)) for _ in range(6)]
            assert all(s["type"] == "state" for s in states)
            ticks = [s["tick"] for s in states]
            assert ticks == sorted(ticks) and ticks[-1] > ticks[0], ticks  # the loop runs
            assert oid in states[-1]["obstacles"] and len(states[-1]["q"]) == 7
            ws.send(json.dumps({"type": "set_goal", "position": [-0.06, 2.04, 0.94]}))
            reply = _next_non_state(ws)
            assert reply["type"] == "error" and "token" in reply["detail"]
        with connect(ws_url + "?rate=60") as ws:
            ws.send(json.dumps({"type": "auth", "token": srv.token}))
            assert _next_non_state(ws) == {"type": "ack", "request": "auth"}
            ws.send(json.dumps({"type": "set_goal", "position": [-0.07, 2.04, 0.95]}))
            reply = _next_non_state(ws)
            assert reply["type"] == "ack" and reply["request"] == "set_goal", reply
            ws.send(json.dumps({"type": "move_obstacle", "id": oid, "position": [-0.41, 2.1, 1.25]}))
            assert _next_non_state(ws)["type"] == "ack"
            ws.send(json.dumps({"type": "move_obstacle", "id": oid, "wxyz": ["1", 0, 0, 0]}))  # as REST: numbers
            assert "wxyz must hold numbers only" in _next_non_state(ws)["detail"]
            # as REST's PUT: a field a move does not take is named, not dropped
            ws.send(json.dumps({"type": "move_obstacle", "id": oid, "position": [-0.41, 2.1, 1.2], "radius": 0.1}))
            assert "not ['radius']" in _next_non_state(ws)["detail"]
            ws.send(json.dumps({"type": "move_obstacle", "id": oid, "obstacle": [1, 2]}))
            assert "obstacle must be an object" in _next_non_state(ws)["detail"]
            ws.send(json.dumps({"type": "warp"}))
            assert "unknown message type" in _next_non_state(ws)["detail"]
            ws.send(json.dumps({"type": "move_obstacle", "id": 5, "position": [0, 0, 0]}))
            assert "obstacle id must be" in _next_non_state(ws)["detail"]
            ws.send(json.dumps({"type": "add_obstacle", "id": "x" * 65, "obstacle": {"kind": "sphere", "radius": 0.05,
                                                                                    "position": [0, 0, 0]}}))
            assert "obstacle id must be" in _next_non_state(ws)["detail"]
            ws.send("[" * 100_000 + "]" * 100_000)  # the receiver survives a message nested past the parser
            assert "nested" in _next_non_state(ws)["detail"]
            ws.send(json.dumps({"type": "pause"}))
            assert _next_non_state(ws)["type"] == "ack"
        with connect(ws_url + f"?rate=20&token={srv.token}") as ws:
            ws.send(json.dumps({"type": "pause"}))
            assert _next_non_state(ws)["type"] == "ack"
        with connect(ws_url + "?token=wrong") as ws:
            assert json.loads(ws.recv(timeout=10)) == {"type": "error", "detail": "invalid token"}
        with connect(ws_url + "?rate=500") as ws:
            assert "rate must lie" in json.loads(ws.recv(timeout=10))["detail"]
        with connect(ws_url + "?rate=abc") as ws:  # told why, not closed without a word
            assert "rate must lie" in json.loads(ws.recv(timeout=10))["detail"]

        assert c.put(f"{API}/sim/goal", json={"position": [-0.06, 2.04, 0.94]}).status_code == 200
        assert c.put(f"{API}/sim/duration", json={"duration": 2.0}).status_code == 200
        r = c.put(f"{API}/sim/coupling", json={"enabled": False, "post_processing": {"zero_x": False}})
        assert r.status_code == 200 and r.json() == {**r.json(), "enabled": False}
        assert r.json()["post_processing"]["zero_x"] is False
        assert c.put(f"{API}/sim/coupling", json={"post_processing": {"bogus": True}}).status_code == 422
        r = c.put(f"{API}/sim/coupling", json={"post_processing": {"combine_obstacles": "strongest"}})
        assert r.status_code == 200 and r.json()["post_processing"]["combine_obstacles"] == "strongest", r.text
        for bad in ({"fade_gain": -5}, {"zero_x": 3.5}, {"combine_obstacles": "max"}):  # as /plan, the loop refuses
            r = c.put(f"{API}/sim/coupling", json={"post_processing": bad})
            assert r.status_code == 422 and next(iter(bad)) in r.json()["detail"], r.text
        assert c.put(f"{API}/sim/coupling", json={"enabled": True, "post_processing": {"zero_x": True}}).json()[
            "enabled"] is True
        assert c.post(f"{API}/sim/pause").status_code == 200
        assert c.delete(f"{API}/sim/obstacles/{oid}").status_code == 204
        assert c.delete(f"{API}/sim/obstacles/{oid}").status_code == 404
        health = c.get("/healthz").json()
        assert health["loop"]["thread_alive"] is True and health["loop"]["rate_hz"] == 300.0
        # the loop thread asks for SCHED_FIFO (sim_realtime_priority) and says whether it got it
        assert health["loop"]["scheduler"] == "SCHED_FIFO 50" or health["loop"]["scheduler"].startswith("normal")


def test_the_simulation_refuses_a_copy_of_an_obstacle_as_plan_does(srv: RunningServer) -> None:
    """An obstacle the same as one in the simulation (kind, pose, size), added, replaced or moved onto it,
    is 409 naming the other, and nothing changes: the coupling terms add up, so it would double the push."""
    ball = {"kind": "sphere", "position": [-0.39, 2.1, 1.05], "radius": 0.04}
    with srv.client(headers=srv.auth) as c:
        a = c.post(f"{API}/sim/obstacles", json={**ball, "id": "copy-a"})
        assert a.status_code == 201, a.text
        try:
            r = c.post(f"{API}/sim/obstacles", json={**ball, "id": "copy-b"})
            assert r.status_code == 409 and "the same obstacle as 'copy-a'" in r.json()["detail"], r.text
            assert "copy-b" not in c.get(f"{API}/sim/state").json()["obstacles"]
            b = c.post(f"{API}/sim/obstacles", json={**ball, "radius": 0.05, "id": "copy-b"})
            assert b.status_code == 201, b.text  # another size: another obstacle
            r = c.put(f"{API}/sim/obstacles/copy-b", json={**ball})  # replaced by a copy of copy-a
            assert r.status_code == 409 and "'copy-a'" in r.json()["detail"], r.text
            moved = c.put(f"{API}/sim/obstacles/copy-b", json={"position": [-0.3, 2.1, 1.05]})
            assert moved.status_code == 200, moved.text
            a_as_b = c.put(f"{API}/sim/obstacles/copy-a", json={"position": [-0.3, 2.1, 1.05], "radius": 0.05,
                                                                 "kind": "sphere"})
            assert a_as_b.status_code == 409 and "'copy-b'" in a_as_b.json()["detail"], a_as_b.text
            state = c.get(f"{API}/sim/state").json()["obstacles"]
            assert state["copy-a"]["position"] == ball["position"] and state["copy-a"]["radius"] == 0.04
            assert c.put(f"{API}/sim/obstacles/copy-a", json={"position": [-0.39, 2.1, 1.0]}).status_code == 200
            cc = c.post(f"{API}/sim/obstacles", json={**ball, "radius": 0.05, "position": [-0.5, 2.1, 1.05],
                                                      "id": "copy-c"})
            assert cc.status_code == 201, cc.text
            r = c.put(f"{API}/sim/obstacles/copy-c", json={"position": [-0.3, 2.1, 1.05]})  # onto copy-b
            assert r.status_code == 409 and "'copy-b'" in r.json()["detail"], r.text
            assert c.get(f"{API}/sim/state").json()["obstacles"]["copy-c"]["position"] == [-0.5, 2.1, 1.05]
            # a cube turned half a turn lists its points in another order; a cloud moved onto its twin
            # differs in the last bits: both are the same obstacle to the coupling
            cube = {"kind": "box", "position": [-0.4, 1.9, 1.1], "size": [0.06, 0.06, 0.06], "id": "cube-a"}
            assert c.post(f"{API}/sim/obstacles", json=cube).status_code == 201
            r = c.post(f"{API}/sim/obstacles", json={**cube, "wxyz": [0.0, 0.0, 0.0, 1.0], "id": "cube-b"})
            assert r.status_code == 409 and "'cube-a'" in r.json()["detail"], r.text
            twin = np.random.default_rng(1).normal(0.0, 0.02, (20, 3)) + [-0.2, 1.9, 1.2]
            assert c.post(f"{API}/sim/obstacles", json={"kind": "points", "points": twin.tolist(),
                                                        "id": "cloud-a"}).status_code == 201
            assert c.post(f"{API}/sim/obstacles", json={"kind": "points", "points": (twin + 0.1).tolist(),
                                                        "id": "cloud-b"}).status_code == 201
            r = c.put(f"{API}/sim/obstacles/cloud-b", json={"position": twin.mean(axis=0).tolist()})
            assert r.status_code == 409 and "'cloud-a'" in r.json()["detail"], r.text
        finally:
            for key in ("copy-a", "copy-b", "copy-c", "cube-a", "cloud-a", "cloud-b"):
                c.delete(f"{API}/sim/obstacles/{key}")


def test_killed_worker_fails_the_job_and_if_better_keeps_a_better_model(srv: RunningServer) -> None:
    import signal

    with srv.client(headers=srv.auth) as c:
        job = c.post(f"{API}/jobs", json={"shapes": ["sphere"], "max_epochs": 5000, "restarts": 5}).json()
        # generous: on a fresh, loaded CI machine the previous (cancelled) job's worker and the first
        # compilations can hold this one in the queue for a while; what is tested is the kill below
        deadline = time.monotonic() + 180
        info = c.get(f"{API}/jobs/{job['id']}").json()
        while not (info["status"] == "running" and info["progress"] > 0) and time.monotonic() < deadline:
            time.sleep(0.05)
            info = c.get(f"{API}/jobs/{job['id']}").json()
        # The worker's pid stays in the job's info while it trains (progress updates replace the info).
        pid = info["info"].get("pid")
        # (a rare stall seen in CI: the job stayed queued; the other jobs' states and where the service's
        # threads are say what held the queue)
        if not (info["status"] == "running" and info["progress"] > 0 and pid is not None):
            others = [(j["id"], j["status"], j.get("info")) for j in c.get(f"{API}/jobs").json()["items"]]
            pytest.fail(f"{info}\nall jobs: {others}\n{thread_stacks()}")
        os.kill(pid, signal.SIGKILL)
        final = wait_job(c, job["id"], timeout=30)[-1]
        assert final["status"] == "failed" and "exited with code" in final["error"], final

        # the authors' network (0 hits on the 63 spheres) stays active against a tiny model
        authors = next(m for m in c.get(f"{API}/models").json()["items"] if m["name"] == "authors-cyl-multi")
        c.post(f"{API}/models/{authors['id']}/activate").raise_for_status()
        job = c.post(f"{API}/jobs", json={"shapes": ["sphere"], "max_epochs": 5, "restarts": 1,
                                          "activate": "if_better"}).json()
        final = wait_job(c, job["id"])[-1]
        assert final["status"] == "succeeded" and final["activated"] is False, final
        assert "if_better" in final["info"]["activation"]
        assert c.get(f"{API}/models").json()["active_id"] == authors["id"]
        assert "unseen" in c.get(f"{API}/models/{authors['id']}").json()["metrics"]  # evaluated for the comparison


def test_services_work_in_process_without_http(tmp_path: Path, authors_artifact_path: Path) -> None:
    from server.services import UploadedFile, build_services
    from server.settings import Settings

    services = build_services(Settings(data_dir=tmp_path, default_model_path=authors_artifact_path, token=TOKEN,
                                       sim_enabled=False))
    services.start()
    try:
        active = services.models.active()
        assert active is not None and active.artifact.name == "authors-cyl-multi"
        sphere = {"kind": "sphere", "position": [-0.39, 2.02, 0.94], "radius": 0.05}
        plan = services.plan.plan([{"start": [-0.725, 2.0015, 0.9435], "goal": [-0.0622, 2.0383, 0.9402],
                                    "obstacles": [sphere]}])
        assert plan["scenes"][0]["coupled"]["metrics"]["hit"] is False
        # a single scene takes the single-state path, a batch the batched rollout: the same samples
        scene = {"start": [-0.725, 2.0015, 0.9435], "goal": [-0.0622, 2.0383, 0.9402], "obstacles": [sphere]}
        batch = services.plan.plan([scene, {**scene, "start": [-0.72, 2.0, 0.95]}])
        for key in ("coupled", "uncoupled"):
            a = np.asarray(plan["scenes"][0][key]["positions"])
            b = np.asarray(batch["scenes"][0][key]["positions"])
            assert a.shape == b.shape and np.abs(a - b).max() <= 2e-6
        ct_single, ct_batch = plan["scenes"][0]["coupling"], batch["scenes"][0]["coupling"]
        assert np.abs(np.asarray(ct_single) - np.asarray(ct_batch)).max() < 1e-4
        # a killed planning worker: the service plans in-process from then on
        pool = services.plan._pool
        assert pool is not None
        for proc in list(pool._processes.values()):
            proc.kill()
            proc.join(10)
        again = services.plan.plan([scene])
        assert again["scenes"][0]["coupled"]["positions"] == plan["scenes"][0]["coupled"]["positions"]
        assert services.plan.workers == 0
        with pytest.raises(ValueError, match="broken.csv"):
            services.demonstrations.upload([UploadedFile("broken.csv", b"t,x\n0,1\n")])
        assert services.demonstrations.count() == 0
    finally:
        services.close()


def test_if_better_scores_the_active_model_anew_not_by_its_stored_card(tmp_path: Path,
                                                                        authors_artifact_path: Path) -> None:
    """A card's benchmark numbers can date from an older unroll or post-processing; ``if_better``
    compares a candidate against the active model scored now, and corrects the card."""
    from server.services import build_services
    from server.settings import Settings

    services = build_services(Settings(data_dir=tmp_path, default_model_path=authors_artifact_path, token=TOKEN,
                                       sim_enabled=False))
    services.start()
    try:
        active = services.models.active()
        assert active is not None
        stale = {"hits": 63, "obstacle_distance_min": -1.0, "n": 63}
        services.models.update_metrics(active.id, {"unseen": stale})
        summary = services.training._incumbent_summary(active.id)
        # the authors' net on the 63 spheres (REFERENCE §8): 0 hits, closest d_n 0.029
        assert summary["hits"] == 0 and summary["obstacle_distance_min"] == pytest.approx(0.029, abs=2e-3)
        assert services.models.record(active.id).card["metrics"]["unseen"] == summary
    finally:
        services.close()


def test_tokens_are_redacted_from_logs() -> None:
    import logging

    from server.security import RedactTokens

    record = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, '%s - "WebSocket %s" [accepted]',
                               ("127.0.0.1:5555", f"/api/v1/sim/ws?rate=30&token={TOKEN}"), None)
    RedactTokens().filter(record)
    assert TOKEN not in record.getMessage() and "token=***" in record.getMessage()
    record = logging.LogRecord("server", logging.INFO, __file__, 1, "header %s", (f"Bearer {TOKEN}",), None)
    RedactTokens().filter(record)
    assert TOKEN not in record.getMessage()


def test_sim_obstacle_moves_are_checked_like_new_obstacles(srv: RunningServer) -> None:
    """A move goes through the limits a new obstacle does, and a quaternion whose norm overflows is
    the rotation it means (it had been stored as [0, 0, 0, 0] and killed the control thread)."""
    with srv.client(headers=srv.auth) as c:
        r = c.post(f"{API}/sim/obstacles", json={"kind": "box", "position": [-0.4, 2.02, 0.94],
                                                 "size": [0.05, 0.05, 0.2], "id": "turned"})
        assert r.status_code == 201, r.text
        try:
            r = c.put(f"{API}/sim/obstacles/turned", json={"wxyz": [1e200, 0, 0, 0]})
            assert r.status_code == 200 and r.json()["obstacle"]["wxyz"] == [1.0, 0.0, 0.0, 0.0], r.text
            for bad in ({"position": [1e308, 1e308, 1e308]}, {"position": [150.0, 0.0, 0.0]}):
                r = c.put(f"{API}/sim/obstacles/turned", json=bad)
                assert r.status_code == 422 and "within 100 m" in r.json()["detail"], r.text
            r = c.put(f"{API}/sim/obstacles/turned", json={"wxyz": ["1", 0, 0, 0]})
            assert r.status_code == 422, r.text
            assert c.get(f"{API}/sim/state").json()["obstacles"]["turned"]["position"] == [-0.4, 2.02, 0.94]
            time.sleep(0.2)
            health = c.get("/healthz").json()
            assert health["status"] == "ok", health
        finally:
            c.delete(f"{API}/sim/obstacles/turned")


def test_redacted_access_line_is_still_formatted() -> None:
    """A REST call with ``?token=`` in its query: uvicorn's access formatter unpacks the line's five
    arguments, so the redaction must keep them (emptying them had turned the line into a logging error)."""
    import logging

    from uvicorn.logging import AccessFormatter

    from server.security import RedactTokens

    record = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                               ("127.0.0.1:5555", "POST", f"/api/v1/sim/pause?token={TOKEN}", "1.1", 200), None)
    assert RedactTokens().filter(record)
    line = AccessFormatter(fmt="%(client_addr)s - %(request_line)s %(status_code)s", use_colors=False).format(record)
    assert TOKEN not in line
    assert line.startswith("127.0.0.1:5555 - POST /api/v1/sim/pause?token=*** HTTP/1.1 200"), line


def test_degenerate_obstacles(srv: RunningServer) -> None:
    with srv.client() as c:
        # a point cloud of identical points has no virtual sphere: its normalised distance is null, not NaN
        r = c.post(f"{API}/plan", json={"start": [-0.725, 2.0015, 0.9435], "goal": [-0.0622, 2.0383, 0.9402],
                                        "obstacles": [{"kind": "points", "points": [[-0.4, 2.02, 1.3]] * 4}]})
        assert r.status_code == 200, r.text
        m = r.json()["scenes"][0]["coupled"]["metrics"]
        assert m["obstacles"][0]["min_normalized_distance"] is None and m["min_clearance"] > 0
        # equal points whose mean rounds off by ~1e-17 m: still no radius (d_n was 7e13)
        same = [[-0.7343, 2.1533, 0.9655]] * 3
        r = c.post(f"{API}/plan", json={"start": [-0.725, 2.0015, 0.9435], "goal": [-0.0622, 2.0383, 0.9402],
                                        "obstacles": [{"kind": "points", "points": same}]})
        assert r.json()["scenes"][0]["coupled"]["metrics"]["obstacles"][0]["min_normalized_distance"] is None


def test_a_path_through_a_point_cloud_is_a_hit(srv: RunningServer) -> None:
    """A cloud has no inside for its nearest-point distance: the uncoupled path through a sphere sampled
    by 34 markers passes centimetres from every marker, yet it goes through the object they sample."""
    from reactive_dmp.obstacles import reference_sphere_points

    start, goal = np.array([-0.725, 2.0015, 0.9435]), np.array([-0.0622, 2.0383, 0.9402])
    with srv.client() as c:
        # centred on the uncoupled path of whichever model earlier tests left active, so the path
        # passes through the middle of the sphere, between its markers
        r = c.post(f"{API}/plan", json={"start": start.tolist(), "goal": goal.tolist(), "obstacles": []})
        assert r.status_code == 200, r.text
        path = np.asarray(r.json()["scenes"][0]["uncoupled"]["positions"])
        centre = path[len(path) // 2]
        cloud = reference_sphere_points(centre, 0.06)
        cloud = cloud[np.linalg.norm(cloud - centre, axis=1) > 0.05]  # 34 markers on the surface
        r = c.post(f"{API}/plan", json={"start": start.tolist(), "goal": goal.tolist(),
                                        "obstacles": [{"kind": "points", "points": cloud.tolist()}]})
        assert r.status_code == 200, r.text
        m = r.json()["scenes"][0]["uncoupled"]["metrics"]
        assert m["min_clearance"] > 0.01, m  # nearest-marker distance alone says "clear"
        assert m["obstacles"][0]["hit"] and m["hit"], m
        beside = cloud + np.array([0.0, 0.0, 0.2])  # 20 cm above the path: no hit
        r = c.post(f"{API}/plan", json={"start": start.tolist(), "goal": goal.tolist(),
                                        "obstacles": [{"kind": "points", "points": beside.tolist()}]})
        assert not r.json()["scenes"][0]["uncoupled"]["metrics"]["hit"]


def test_a_job_cancelled_while_the_dispatcher_starts_it_is_not_started(tmp_path: Path,
                                                                      authors_artifact_path: Path) -> None:
    """The dispatcher lists a queued job, then a cancel lands before it launches the worker: the job
    stays cancelled, no worker trains it, and the next job is not held in the queue behind it."""
    from reactive_dmp.demos.synthetic import generate_setting
    from server.services import UploadedFile, build_services
    from server.services.training import JobParams
    from server.settings import Settings

    services = build_services(Settings(data_dir=tmp_path, default_model_path=authors_artifact_path, token=TOKEN,
                                       sim_enabled=False))
    services.start()
    try:
        demos = generate_setting("sphere", 0, seed=0, n_demos=2)
        services.demonstrations.upload([UploadedFile(f"d{k}.npz", npz_bytes(d)) for k, d in enumerate(demos)])
        training = services.training
        original = training._primitive_for
        cancelled: list[int] = []

        def cancel_first_then_continue(job):  # noqa: ANN001, ANN202 - runs inside _launch, before the claim
            if not cancelled:
                cancelled.append(job.id)
                training.cancel(job.id)
            return original(job)

        training._primitive_for = cancel_first_then_continue
        first = training.submit(JobParams(shapes=["sphere"], max_epochs=5000, restarts=5))
        deadline = time.monotonic() + 30
        while not cancelled and time.monotonic() < deadline:
            time.sleep(0.05)
        assert cancelled == [first.id]
        time.sleep(1.0)  # a dispatcher pass or two
        assert training.get(first.id).status == "cancelled"
        assert training.running_job() is None
        # The next job runs (not held behind the cancelled one), here with the paper's training:
        # no closed-loop rounds, targets without the fade compensation, no unroll tuning.
        second = training.submit(JobParams(shapes=["sphere"], max_epochs=3, restarts=1, candidates=1,
                                           closed_loop_rounds=0, fade_aware=False, unroll_tuning=False))
        final = training.wait(second.id, timeout=120)
        assert final.status == "succeeded", final
        trained = services.models.artifact(final.model_id).training
        assert trained["closed_loop_rounds"] == 0 and trained["fade_aware"] is False
        assert [c["round"] for c in trained["closed_loop_candidates"]] == [0]
        assert "unroll_tuning" not in trained
        with pytest.raises(ValueError, match="closed_loop_rounds"):
            training.submit(JobParams(shapes=["sphere"], closed_loop_rounds=-1))
    finally:
        services.close()


def test_plan_check_scales_only_a_plan_that_comes_too_close(srv: RunningServer, authors_primitive) -> None:  # noqa: ANN001
    """The authors' net passes unseen sphere 18 within d_n 0.1: with the plan check that plan is unrolled
    again with a larger coupling gain and clears the margin; a far sphere's plan stays as it is."""
    from reactive_dmp.experiments.unseen import SPHERE_RADIUS, unseen_sphere_centers

    start, goal = authors_primitive.start.tolist(), authors_primitive.goal.tolist()
    near = unseen_sphere_centers(authors_primitive.start, authors_primitive.goal)[17].tolist()
    far = (np.asarray(near) + [0.0, 0.0, 0.5]).tolist()
    scenes = [sphere_scene({"kind": "sphere", "position": c, "radius": SPHERE_RADIUS}, start, goal)
              for c in (near, far)]
    with srv.client() as c:
        # the authors' model by id: another test may have activated a model it trained
        authors = next(m["id"] for m in c.get(f"{API}/models").json()["items"] if m["name"] == "authors-cyl-multi")
        body = {"scenes": scenes, "model_id": authors}
        plain = c.post(f"{API}/plan", json={**body, "include_uncoupled": False})
        assert plain.status_code == 200, plain.text
        checked = c.post(f"{API}/plan", json={**body, "include_uncoupled": False, "plan_check": {}})
        assert checked.status_code == 200, checked.text
        p_near, p_far = plain.json()["scenes"]
        c_near, c_far = checked.json()["scenes"]
        assert "plan_check" not in p_near["coupled"]  # off unless asked for
        assert p_near["coupled"]["metrics"]["min_normalized_distance"] < 0.3  # within the default margin
        assert c_near["coupled"]["plan_check"]["coupling_gain"] > 1.0
        assert c_near["coupled"]["plan_check"]["passed"] is True
        assert c_near["coupled"]["metrics"]["min_normalized_distance"] > 0.3
        assert c_far["coupled"]["plan_check"] == {"coupling_gain": 1.0, "passed": True}
        assert c_far["coupled"]["positions"] == p_far["coupled"]["positions"]
        # a margin no gain can keep: the clearest plan is kept and reported as not passed
        one = {"scenes": scenes[:1], "model_id": authors}
        strict = c.post(f"{API}/plan", json={**one, "plan_check": {"margin": 9.0, "gains": [1, 2]}})
        assert strict.status_code == 200, strict.text
        assert strict.json()["scenes"][0]["coupled"]["plan_check"]["passed"] is False
        for bad in ({"gains": [-1.0]}, {"gains": []}, {"margin": "x"}, {"gains": [1.0] * 9}):
            r = c.post(f"{API}/plan", json={**one, "plan_check": bad})
            assert r.status_code == 422, (bad, r.text)
            assert "plan_check" in r.text


def test_a_model_is_found_by_its_artifact_hash_through_an_index(tmp_path: Path) -> None:
    """The import's duplicate check looks one hash up instead of reading every model's row; a database
    made before the index gets it when it is opened."""
    import sqlite3

    from server.storage import Storage

    path = tmp_path / "db.sqlite"
    storage = Storage(path)
    try:
        first = storage.insert_model(name="a", kind="nn", card={}, artifact_path="a.json", sha256="aa", origin="t")
        storage.insert_model(name="b", kind="nn", card={}, artifact_path="b.json", sha256="bb", origin="t")
        storage.insert_model(name="a2", kind="nn", card={}, artifact_path="c.json", sha256="aa", origin="t")
        found = storage.model_with_sha256("aa")
        assert found is not None and (found.id, found.name) == (first, "a")
        assert storage.model_with_sha256("cc") is None
    finally:
        storage.close()
    with sqlite3.connect(path) as conn:  # as an older version left it: no index
        conn.execute("DROP INDEX models_sha256")
    storage = Storage(path)
    try:
        plan = storage._query("EXPLAIN QUERY PLAN SELECT * FROM models WHERE sha256 = ?", ("aa",))
        assert any("models_sha256" in row["detail"] for row in plan), [row["detail"] for row in plan]
        assert storage.model_with_sha256("bb").name == "b"
    finally:
        storage.close()


def test_deleting_a_model_unlinks_the_jobs_that_made_it(tmp_path: Path) -> None:
    from server.storage import Storage

    storage = Storage(tmp_path / "db.sqlite")
    try:
        keep = storage.insert_model(name="a", kind="nn", card={}, artifact_path="a.json", sha256="0", origin="t",
                                    activate=True)
        gone = storage.insert_model(name="b", kind="nn", card={}, artifact_path="b.json", sha256="1", origin="t")
        jobs = [storage.insert_job({}), storage.insert_job({})]
        storage.update_job(jobs[0], model_id=gone)
        storage.update_job(jobs[1], model_id=keep)
        assert storage.delete_model(keep) is False  # the active one stays, and so does its job's link
        assert storage.delete_model(gone) is True
        assert [storage.get_job(j).model_id for j in jobs] == [None, keep]
    finally:
        storage.close()


def test_the_service_keeps_the_demonstrated_shape_on_a_shorter_reach(tmp_path: Path,
                                                                     authors_artifact_path: Path) -> None:
    """The service plans with the paper's amplitude term: at the primitive's own start and goal its
    plans are the library's reference rollout, and a reach of under half the length keeps the
    demonstrated shape, ending at the goal instead of overshooting it (the reference: 4 cm past it)."""
    from reactive_dmp.artifacts import ModelArtifact
    from reactive_dmp.planning import rollout
    from server.services import build_services
    from server.settings import Settings

    prim = ModelArtifact.load(authors_artifact_path).primitive
    services = build_services(Settings(data_dir=tmp_path, default_model_path=authors_artifact_path, token=TOKEN,
                                       sim_enabled=False, plan_workers=0))
    services.start()
    try:
        own = services.plan.plan([{"start": prim.start.tolist(), "goal": prim.goal.tolist()}], arrays=True)
        reference = rollout(prim).positions[0]
        np.testing.assert_allclose(own["scenes"][0]["uncoupled"]["positions"], reference, atol=2e-6)
        u = (prim.goal - prim.start) / np.linalg.norm(prim.goal - prim.start)
        goal = prim.start + 0.3 * u
        short = services.plan.plan([{"start": prim.start.tolist(), "goal": goal.tolist()}], arrays=True)
        path = np.asarray(short["scenes"][0]["uncoupled"]["positions"])
        assert np.linalg.norm(path[-1] - goal) < 0.005
        assert ((path - prim.start) @ u).max() < 0.3 + 0.005  # no overshoot past the goal
        plain = rollout(prim, starts=prim.start, goals=goal).positions[0]
        assert ((plain - prim.start) @ u).max() > 0.3 + 0.03  # what the reference formulation does
    finally:
        services.close()


def test_a_job_preprocesses_raw_captures_when_asked(server_factory, authors_artifact_path, synthetic) -> None:  # noqa: ANN001
    """Raw 1 kHz captures are stored as given; a job fits an unusable primitive from them and says so,
    naming "preprocess", and with "preprocess": true trains on them after the reference preprocessing."""
    baseline, demos = synthetic

    def raw_csv(d, i: int) -> bytes:  # noqa: ANN001
        t = np.arange(0.0, d.t[-1], 0.001)
        p = np.column_stack([np.interp(t, d.t, d.positions[:, k]) for k in range(3)])
        p += np.random.default_rng(i).normal(0, 0.0003, p.shape)
        return ("t,x,y,z\n" + "\n".join(",".join(repr(float(v)) for v in (a, *xyz))
                                        for a, xyz in zip(t, p, strict=True))).encode()

    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False)
    job = {"max_epochs": 3, "restarts": 1, "candidates": 1, "closed_loop_rounds": 0, "primitive": "fit"}
    with srv.client(headers=srv.auth) as c:
        files = [("files", (f"b{i}.csv", raw_csv(d, i), "text/csv")) for i, d in enumerate(baseline)]
        assert c.post(f"{API}/demonstrations", files=files).status_code == 201
        for i, d in enumerate(demos):
            r = c.post(f"{API}/demonstrations", files=[("files", (f"a{i}.csv", raw_csv(d, 100 + i), "text/csv"))],
                       data={"setting": d.setting, "obstacles": json.dumps([o.to_dict() for o in d.obstacles])})
            assert r.status_code == 201, r.text
        failed = wait_job(c, c.post(f"{API}/jobs", json=job).json()["id"])[-1]
        assert failed["status"] == "failed" and '"preprocess": true' in failed["error"], failed
        done = wait_job(c, c.post(f"{API}/jobs", json={**job, "preprocess": True}).json()["id"])[-1]
        assert done["status"] == "succeeded", done


def test_a_cube_is_a_box_to_the_shape_filters_and_checks(srv: RunningServer, synthetic) -> None:  # noqa: ANN001
    """A Box with equal sides is labelled "cube": ``shape=box`` accepts it on upload and lists it, and a
    training job for boxes takes it; ``shape=cube`` still refuses a box that is not one."""
    baseline, _ = synthetic
    reach = baseline[0]
    beside = (reach.positions[len(reach.t) // 2] + np.array([0.0, 0.3, 0.0])).tolist()  # 30 cm off the path
    body = {"t": reach.t.tolist(), "positions": reach.positions.tolist(), "setting": "cube-as-box"}
    cube = {"kind": "box", "position": beside, "size": [0.06, 0.06, 0.06]}
    brick = {"kind": "box", "position": beside, "size": [0.06, 0.1, 0.04]}
    with srv.client(headers=srv.auth) as c:
        r = c.post(f"{API}/demonstrations/json", json={**body, "obstacles": [cube], "shape": "box"})
        assert r.status_code == 201, r.text
        stored = r.json()["created"][0]
        assert stored["shape"] == "cube"
        r = c.post(f"{API}/demonstrations/json", json={**body, "name": "brick", "obstacles": [brick], "shape": "cube"})
        assert r.status_code == 422 and "obstacles are of shape 'box'" in r.json()["detail"], r.text
        for shape in ("box", "cube"):
            listed = c.get(f"{API}/demonstrations", params={"shape": shape, "setting": "cube-as-box"}).json()
            assert [d["id"] for d in listed["items"]] == [stored["id"]] and listed["total"] == 1, (shape, listed)
        # a job for boxes trains on it
        r = c.post(f"{API}/jobs", json={"shapes": ["box"], "settings": ["cube-as-box"], "max_epochs": 2,
                                        "restarts": 1, "candidates": 1, "closed_loop_rounds": 0})
        assert r.status_code == 202, r.text
        final = wait_job(c, r.json()["id"])[-1]
        assert final["status"] == "succeeded", final
        assert c.get(f"{API}/models/{final['model_id']}").json()["card"]["training"]["data"]["n_demos"] == 1


def test_a_demonstrations_warnings_are_its_own_validations(srv: RunningServer, synthetic) -> None:  # noqa: ANN001
    """``warnings`` (meta.warnings) are what validating this upload found: a client's or an old export's
    list under that key is replaced, and a clean demonstration has none; other metadata stays."""
    baseline, _ = synthetic
    reach = baseline[1]
    positions = reach.positions + np.array([0.0, 0.0, 0.002])  # not one stored by an earlier test
    body = {"t": reach.t.tolist(), "positions": positions.tolist(), "name": "clean",
            "meta": {"warnings": ["stale: from another validation"], "operator": "ana"}}
    with srv.client(headers=srv.auth) as c:
        r = c.post(f"{API}/demonstrations/json", json=body)
        assert r.status_code == 201, r.text
        clean = r.json()["created"][0]
        assert clean["warnings"] == [], clean
        data = c.get(f"{API}/demonstrations/{clean['id']}").json()["data"]
        assert data["meta"] == {"operator": "ana"}, data["meta"]
        keep = np.ones(reach.t.size, bool)
        keep[30:50:2] = False  # irregular sampling: a warning of its own
        r = c.post(f"{API}/demonstrations/json", json={**body, "name": "irregular", "t": reach.t[keep].tolist(),
                                                       "positions": positions[keep].tolist()})
        assert r.status_code == 201, r.text
        warned = r.json()["created"][0]["warnings"]
        assert len(warned) == 1 and "sampling is irregular" in warned[0] and "stale" not in warned[0], warned
