"""Hostile inputs through the upload, import and plan endpoints: each one gets a 4xx with a message that
names the problem, and the stored data (database rows and the artifact folder) is unchanged, byte for
byte (``data_state``: row counts, a digest of every row, sha256 of every artifact file)."""

from __future__ import annotations

import copy
import io
import json
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import AUTHORS_NETWORK_DIR

from .conftest import API, csv_bytes, data_state, npz_bytes, upload_files

S, G = [-0.725, 2.0015, 0.9435], [-0.0622, 2.0383, 0.9402]
SPHERE = {"kind": "sphere", "position": [-0.39, 2.02, 0.94], "radius": 0.05}
MARKER = Path("/tmp/rdmp-hostile-pickle-ran")  # created only if an uploaded pickle were ever executed
MAX_UPLOAD = 512 * 1024


def _csv(rows: np.ndarray) -> bytes:
    return ("t,x,y,z\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n").encode()


def _reach(n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) / 300.0
    p = np.c_[np.linspace(-0.7, -0.06, n), np.full(n, 2.0), np.full(n, 0.94)]
    return t, p


def _npz(**arrays: Any) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npz_header_bomb() -> bytes:
    """An NPZ whose ``t.npy`` header declares 10^12 float64 (8 TB) but holds 1 kB."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("t.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
            fh.write(b"\0" * 1000)
        zf.writestr("positions.npy", b"")
    return buf.getvalue()


def _npz_deflate_bomb() -> bytes:
    """An NPZ of 200 MB of zeros that deflates to about 200 kB."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("positions.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False,
                                                      "shape": (8_400_000, 3)})
            chunk = b"\0" * (1 << 20)
            for _ in range(8_400_000 * 24 // len(chunk)):
                fh.write(chunk)
    return buf.getvalue()


def _zip_bomb_network() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("IW1_1.txt", b"0 " * 10_000_000)
    return buf.getvalue()


def _zip_many_members() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i in range(100):
            zf.writestr(f"m{i}.txt", b"0")
    return buf.getvalue()


def _zip_traversal_network() -> bytes:
    """Network files under '../../' names, one missing: refused, and nothing written anywhere."""
    files = sorted(AUTHORS_NETWORK_DIR.glob("*.txt"))[:-1]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in files:
            zf.writestr(f"../../../tmp/rdmp-evil/{p.name}", p.read_bytes())
    return buf.getvalue()


def _pickle_payload() -> bytes:
    """A pickle that runs ``touch MARKER`` if anyone ever unpickles it (hand-written opcodes)."""
    return b"cos\nsystem\n(S'touch " + str(MARKER).encode() + b"'\ntR."


def _artifact_with_code(base: dict) -> bytes:
    art = json.loads(json.dumps(base))
    art["kind"] = "python"
    art["coupling"] = {"code": f"__import__('os').system('touch {MARKER}')", "__reduce__": ["os.system", "id"]}
    return json.dumps(art).encode()


def _artifact_nan_weights(base: dict) -> bytes:
    art = json.loads(json.dumps(base))
    art["coupling"]["weights"][0][0][0] = float("nan")
    return json.dumps(art).encode()  # Python writes the NaN literal


def _torch_checkpoint_like() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("archive/data.pkl", _pickle_payload())
        zf.writestr("archive/version", b"3\n")
    return buf.getvalue()


@dataclass
class Case:
    id: str
    method: str
    path: str
    request: Callable[[dict], dict]  # context -> httpx request kwargs
    status: tuple[int, ...]
    message: str  # a fragment the error message must contain (case-insensitive)


def up(name: str, data: bytes | Callable[[], bytes], ctype: str = "application/octet-stream") -> Callable:
    return lambda ctx: {"files": [("files", (name, data() if callable(data) else data, ctype))]}


def plan(body: dict | str) -> Callable:
    if isinstance(body, str):
        return lambda ctx: {"content": body.encode(), "headers": {"Content-Type": "application/json"}}
    return lambda ctx: {"json": body}


t, p = _reach()
CASES = [
    # --- demonstration uploads ---------------------------------------------------------------------
    Case("csv-nan", "POST", "/demonstrations", up("nan.csv", _csv(np.c_[t, np.where(t[:, None] > 0.5, np.nan, p)])),
         (422,), "nan"),
    Case("csv-inf", "POST", "/demonstrations", up("inf.csv", _csv(np.c_[t, np.where(t[:, None] > 0.5, np.inf, p)])),
         (422,), "inf"),
    Case("csv-huge-positions", "POST", "/demonstrations", up("huge.csv", _csv(np.c_[t, p * 1e300])), (422,),
         "exceed"),
    Case("csv-huge-time", "POST", "/demonstrations", up("huge_t.csv", _csv(np.c_[t * 1e305, p])), (422,),
         "huge_t.csv"),
    Case("csv-time-backwards", "POST", "/demonstrations", up("back.csv", _csv(np.c_[t[::-1], p])), (422,),
         "not strictly increasing"),
    Case("csv-time-repeated", "POST", "/demonstrations", up("rep.csv", _csv(np.c_[np.zeros_like(t), p])), (422,),
         "not strictly increasing"),
    Case("csv-two-columns", "POST", "/demonstrations", up("two.csv", _csv(np.c_[t, p[:, 0]])), (422,), "columns"),
    Case("csv-text-values", "POST", "/demonstrations", up("abc.csv", b"t,x,y,z\n0,a,b,c\n0.1,d,e,f\n"), (422,),
         "not numeric"),
    Case("csv-one-sample", "POST", "/demonstrations", up("one.csv", _csv(np.c_[t, p][:1])), (422,), "samples"),
    Case("binary-as-csv", "POST", "/demonstrations", up("bin.csv", bytes(range(256)) * 8), (422,), "utf-8"),
    Case("empty-file", "POST", "/demonstrations", up("empty.csv", b""), (422,), "empty"),
    Case("oversized-file", "POST", "/demonstrations", up("big.csv", b"t,x,y,z\n" + b"0,0,0,0\n" * 80_000), (413,),
         "larger than"),
    Case("too-many-files", "POST", "/demonstrations",
         lambda ctx: {"files": [("files", (f"f{i}.csv", b"t,x,y,z\n", "text/csv")) for i in range(5)]}, (413,),
         "at most 4"),
    Case("no-files", "POST", "/demonstrations", lambda ctx: {"data": {"setting": "x"}}, (422,), "files"),
    Case("json-instead-of-multipart", "POST", "/demonstrations", lambda ctx: {"json": {"t": [0, 1]}}, (422,),
         "files"),
    Case("broken-multipart", "POST", "/demonstrations",
         lambda ctx: {"content": b"--abc\r\nContent-Disposition: form-data; name=\"files\"; filename=\"a.csv\"\r\n"
                                 b"\r\nt,x,y,z\n",
                      "headers": {"Content-Type": "multipart/form-data; boundary=abc"}}, (400, 422), ""),
    Case("json-file-broken", "POST", "/demonstrations", up("d.json", b'{"t": [0, 0.1], "positions": [[0,0,0],'),
         (422,), "not valid json"),
    Case("json-file-nan", "POST", "/demonstrations",
         up("d.json", b'{"t": [0, 0.1, 0.2], "positions": [[0,0,0],[NaN,0,0],[1,1,1]]}'), (422,), "nan"),
    Case("npz-pickled-object", "POST", "/demonstrations",
         up("obj.npz", _npz(t=np.array([0.0, 0.1], dtype=object), positions=np.zeros((2, 3)))), (422,),
         "object array"),
    Case("npz-wrong-shape", "POST", "/demonstrations", up("shape.npz", _npz(t=t, positions=p[:, :2])), (422,),
         "positions"),
    Case("npz-missing-array", "POST", "/demonstrations", up("miss.npz", _npz(positions=p)), (422,), "'t'"),
    Case("npz-header-bomb", "POST", "/demonstrations", up("hdr.npz", _npz_header_bomb), (413,), "declares"),
    Case("npz-deflate-bomb", "POST", "/demonstrations", up("bomb.npz", _npz_deflate_bomb), (413,), "uncompressed"),
    Case("npz-garbage-zip", "POST", "/demonstrations", up("x.npz", b"PK\x03\x04" + b"\xff" * 100), (422,), "x.npz"),
    Case("path-traversal-name", "POST", "/demonstrations", up("../../etc/passwd.csv", _csv(np.c_[t, p])), (422,),
         "plain file name"),
    Case("path-traversal-backslash", "POST", "/demonstrations", up("..\\..\\win.csv", _csv(np.c_[t, p])), (422,),
         "plain file name"),
    Case("shape-mismatch", "POST", "/demonstrations",
         lambda ctx: {**up("g.csv", _csv(np.c_[t, p]))(ctx), "data": {"shape": "cube"}}, (422,), "shape"),
    Case("obstacles-broken-json", "POST", "/demonstrations",
         lambda ctx: {**up("g.csv", _csv(np.c_[t, p]))(ctx), "data": {"obstacles": "[{"}}, (422,), "obstacles"),
    Case("json-demo-length-mismatch", "POST", "/demonstrations/json",
         lambda ctx: {"json": {"t": [0, 0.1, 0.2], "positions": [[0, 0, 0]] * 2}}, (422,), "positions"),
    Case("json-demo-wrong-type", "POST", "/demonstrations/json",
         lambda ctx: {"json": {"t": "soon", "positions": [[0, 0, 0]]}}, (422,), "t"),
    Case("json-demo-text-plain", "POST", "/demonstrations/json",
         lambda ctx: {"content": b'{"t": [0], "positions": [[0,0,0]]}', "headers": {"Content-Type": "text/plain"}},
         (415, 422), ""),
    # --- model imports -------------------------------------------------------------------------------
    Case("model-pickle", "POST", "/models/import", up("model.pkl", _pickle_payload), (422,), "expected a model"),
    Case("model-artifact-with-code", "POST", "/models/import",
         lambda ctx: up("m.json", _artifact_with_code(ctx["artifact"]), "application/json")(ctx), (422,),
         "kind"),
    Case("model-artifact-nan-weights", "POST", "/models/import",
         lambda ctx: up("m.json", _artifact_nan_weights(ctx["artifact"]), "application/json")(ctx), (422,), ""),
    Case("model-torch-checkpoint", "POST", "/models/import", up("m.pt", _torch_checkpoint_like), (422,),
         "needs the files"),
    Case("model-zip-bomb", "POST", "/models/import", up("net.zip", _zip_bomb_network), (413,), "uncompressed"),
    Case("model-zip-many-members", "POST", "/models/import", up("net.zip", _zip_many_members), (413,), "members"),
    Case("model-zip-traversal", "POST", "/models/import", up("net.zip", _zip_traversal_network), (422,),
         "lacks y1_step1_ymin.txt"),
    Case("model-broken-json", "POST", "/models/import", up("m.json", b'{"format": "reactive_dmp.model/1", '),
         (422,), "not valid json"),
    # --- planning --------------------------------------------------------------------------------------
    Case("plan-nan-start", "POST", "/plan", plan('{"start": [NaN, 2.0, 0.9], "goal": [0, 2, 0.9]}'), (422,),
         "finite"),
    Case("plan-inf-goal", "POST", "/plan", plan('{"start": [-0.7, 2.0, 0.9], "goal": [Infinity, 2, 0.9]}'),
         (422,), "finite"),
    Case("plan-overflow-literal", "POST", "/plan", plan('{"start": [-0.7, 2.0, 0.9], "goal": [1e400, 2, 0.9]}'),
         (422,), "finite"),
    Case("plan-huge-start", "POST", "/plan", plan({"start": [1e300, 0, 0], "goal": G}), (422,), "within 100 m"),
    Case("plan-wrong-shape", "POST", "/plan", plan({"start": [0, 0], "goal": G}), (422,), "start"),
    Case("plan-wrong-type", "POST", "/plan", plan({"start": "home", "goal": G}), (422,), "start"),
    Case("plan-obstacles-not-list", "POST", "/plan", plan({"start": S, "goal": G, "obstacles": {"kind": "sphere"}}),
         (422,), "obstacles"),
    Case("plan-radius-nan", "POST", "/plan",
         plan('{"start": [-0.7, 2, 0.9], "goal": [0, 2, 0.9], "obstacles": [{"kind": "sphere", '
              '"position": [-0.4, 2, 0.9], "radius": NaN}]}'), (422,), "radius"),
    Case("plan-too-many-points", "POST", "/plan",
         plan({"start": S, "goal": G, "obstacles": [{"kind": "points", "points": [[0, 0, 0]] * 5000}]}), (422,),
         "at most"),
    Case("plan-duration-huge", "POST", "/plan", plan({"start": S, "goal": G, "duration": 1e9}), (422,), "duration"),
    Case("plan-duration-negative", "POST", "/plan", plan({"start": S, "goal": G, "duration": -1}), (422,),
         "duration"),
    Case("plan-too-many-scenes", "POST", "/plan", plan({"scenes": [{"start": S, "goal": G}] * 9}), (422,),
         "at most"),
    Case("plan-every-zero", "POST", "/plan", plan({"start": S, "goal": G, "every": 0}), (422,), "every"),
    Case("plan-broken-json", "POST", "/plan", plan('{"start": [0, 0, 0], "goal": '), (400, 422), "json"),
    Case("plan-deep-nesting", "POST", "/plan", plan("[" * 100_000 + "]" * 100_000), (400, 422), ""),
    Case("plan-form-encoded", "POST", "/plan", lambda ctx: {"data": {"start": "0,0,0"}}, (422,), ""),
    Case("plan-unknown-model", "POST", "/plan", plan({"start": S, "goal": G, "model_id": 987654}), (404,), "987654"),
    Case("plan-huge-model-id", "POST", "/plan", plan({"start": S, "goal": G, "model_id": 10**30}), (422,),
         "model_id"),
]


@pytest.fixture(scope="module")
def hostile_server(server_factory, authors_artifact_path, tiny_demos):  # noqa: ANN001
    srv = server_factory(default_model=authors_artifact_path, sim_enabled=False, plan_workers=0,
                         max_upload_bytes=MAX_UPLOAD, max_upload_files=4, max_plan_scenes=8)
    baseline, demos = tiny_demos
    with srv.client(headers=srv.auth) as c:
        r = c.post(f"{API}/demonstrations", files=upload_files(baseline[:2] + demos[:2]))
        assert r.status_code == 201, r.text
        artifact = c.get(f"{API}/models/{c.get(f'{API}/models').json()['active_id']}/artifact").json()
    return srv, {"artifact": artifact}


def test_corpus_is_large_enough() -> None:
    assert len(CASES) >= 30 and len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_input_is_refused_and_nothing_changes(hostile_server, case: Case) -> None:  # noqa: ANN001
    srv, ctx = hostile_server
    before = data_state(srv.data_dir)
    with srv.client(headers=srv.auth) as c:
        r = c.request(case.method, API + case.path, **case.request(ctx))
    assert r.status_code in case.status, (r.status_code, r.text[:500])
    body = r.json()
    assert isinstance(body.get("detail"), str) and body["detail"], body
    assert case.message.lower() in body["detail"].lower(), body["detail"]
    assert data_state(srv.data_dir) == before
    assert not MARKER.exists(), "an uploaded pickle was executed"
    assert not Path("/tmp/rdmp-evil").exists()


def test_valid_inputs_still_work(hostile_server, tiny_demos) -> None:  # noqa: ANN001
    """The same endpoints accept good data (the refusals above are not a service that refuses everything)."""
    srv, _ = hostile_server
    baseline, _ = tiny_demos
    fresh = copy.deepcopy(baseline[1])
    fresh.name = "valid-inputs-copy"
    fresh.t = fresh.t + 7.0  # another recording than the ones stored before (its own time stamps)
    with srv.client(headers=srv.auth) as c:
        r = c.post(f"{API}/demonstrations", files=[("files", ("ok.csv", csv_bytes(baseline[2]), "text/csv")),
                                                  ("files", ("ok.npz", npz_bytes(fresh), "application/zip"))])
        assert r.status_code == 201, r.text
        r = c.post(f"{API}/plan", json={"start": S, "goal": G, "obstacles": [SPHERE]})
        assert r.status_code == 200 and r.json()["scenes"][0]["coupled"]["metrics"]["hit"] is False
