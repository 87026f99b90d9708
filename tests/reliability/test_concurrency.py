"""Concurrency: 50 uploads at once are all stored, once each; a plan request that runs while the active
model is switched back and forth uses one model from its start to its end."""

from __future__ import annotations

import io
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from tests.conftest import AUTHORS_NETWORK_DIR, min_jerk_demo

from .conftest import API, integrity

S, G = [-0.725, 2.0015, 0.9435], [-0.0622, 2.0383, 0.9402]
SPHERE = {"kind": "sphere", "position": [-0.39, 2.02, 0.94], "radius": 0.05}


def _csv(k: int) -> bytes:
    traj = min_jerk_demo(bump=0.02 + 0.001 * k)  # a different demonstration each
    rows = [f"{t:.6f},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for t, p in zip(traj.t, traj.positions, strict=True)]
    return ("t,x,y,z\n" + "\n".join(rows) + "\n").encode()


def test_50_concurrent_uploads_are_all_stored_once(server_factory, authors_artifact_path) -> None:  # noqa: ANN001
    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False, plan_workers=0)
    n = 50
    payloads = {f"demo-{k:02d}": _csv(k) for k in range(n)}
    barrier = threading.Barrier(n)

    def upload(name: str) -> tuple[int, dict]:
        with srv.client(headers=srv.auth) as c:
            barrier.wait(30)
            r = c.post(f"{API}/demonstrations", files=[("files", (f"{name}.csv", payloads[name], "text/csv"))])
            return r.status_code, r.json()

    with ThreadPoolExecutor(n) as pool:
        results = list(pool.map(upload, payloads))
    assert [s for s, _ in results] == [201] * n, [b for s, b in results if s != 201][:3]
    created = [b["created"][0] for _, b in results]
    with srv.client() as c:
        listing = c.get(f"{API}/demonstrations", params={"limit": 1000}).json()
    assert listing["total"] == n
    assert sorted(d["name"] for d in listing["items"]) == sorted(payloads)  # none lost, none duplicated
    assert len({d["id"] for d in listing["items"]}) == n and len({d["sha256"] for d in listing["items"]}) == n
    assert {d["id"] for d in created} == {d["id"] for d in listing["items"]}
    assert integrity(srv.data_dir) == []


def _scaled_network() -> list:
    """The authors' network with its output bias shifted: a second model whose plans differ visibly."""
    files = []
    for p in sorted(AUTHORS_NETWORK_DIR.glob("*.txt")):
        data = p.read_bytes()
        if p.name == "b3.txt":
            buf = io.BytesIO()
            np.savetxt(buf, np.atleast_1d(np.loadtxt(p)) + 30.0)
            data = buf.getvalue()
        files.append(("files", (p.name, data, "text/plain")))
    return files


def test_activation_during_plans_uses_one_model_per_request(server_factory, authors_artifact_path) -> None:  # noqa: ANN001
    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False)
    scene = {"start": S, "goal": G, "obstacles": [SPHERE], "include_uncoupled": False}
    with srv.client(headers=srv.auth) as c:
        a = c.get(f"{API}/models").json()["active_id"]
        r = c.post(f"{API}/models/import", files=_scaled_network(), data={"name": "shifted"})
        assert r.status_code == 201, r.text
        b = r.json()["id"]
        ref = {m: np.asarray(c.post(f"{API}/plan", json={**scene, "model_id": m}).json()["scenes"][0]["coupled"]
                             ["positions"]) for m in (a, b)}
    assert np.abs(ref[a] - ref[b]).max() > 1e-3  # the two models are told apart by their paths

    stop = threading.Event()
    switches = [0]

    def activator() -> None:
        with srv.client(headers=srv.auth) as c:
            while not stop.is_set():
                for m in (a, b):
                    assert c.post(f"{API}/models/{m}/activate").status_code == 200
                    switches[0] += 1

    def planner(_: int) -> list[tuple[int, float]]:
        out = []
        with srv.client() as c:
            for _ in range(8):
                r = c.post(f"{API}/plan", json=scene)
                assert r.status_code == 200, r.text
                body = r.json()
                mid = body["model"]["id"]
                got = np.asarray(body["scenes"][0]["coupled"]["positions"])
                out.append((mid, float(np.abs(got - ref[mid]).max())))
        return out

    t = threading.Thread(target=activator, daemon=True)
    t.start()
    try:
        with ThreadPoolExecutor(6) as pool:
            results = [x for chunk in pool.map(planner, range(6)) for x in chunk]
    finally:
        stop.set()
        t.join(30)
    assert switches[0] >= 4, switches
    assert {m for m, _ in results} <= {a, b} and len({m for m, _ in results}) == 2, results
    worst = max(err for _, err in results)
    assert worst < 1e-5, worst  # each response is exactly one model's plan (batched or single path)
