"""Authentication: every mutating operation refuses a missing, malformed or wrong token (401/403), over
HTTP and over the WebSocket's control messages; the token never appears in a response or a log line."""

from __future__ import annotations

import json
import logging
import re

import pytest

from .conftest import API, TOKEN

BAD_HEADERS = {
    "missing": ({}, 401),
    "not-bearer": ({"Authorization": f"Basic {TOKEN}"}, 401),
    "empty-bearer": ({"Authorization": "Bearer"}, 401),
    "wrong": ({"Authorization": "Bearer wrong-token-0000000000000000"}, 403),
    "prefix": ({"Authorization": f"Bearer {TOKEN[:-1]}"}, 403),
    "suffix": ({"Authorization": f"Bearer {TOKEN}x"}, 403),
}


SERVER_LOGGERS = ("uvicorn", "server", "fastapi", "starlette", "reactive_dmp", "root")


class _Capture(logging.Handler):
    """Every record logged by the service side (the test's own HTTP/WebSocket clients log too: ignored)."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.split(".")[0] in SERVER_LOGGERS:
            self.lines.append(f"{record.name}: {self.format(record)}")


@pytest.fixture(scope="module")
def auth_server(server_factory, authors_artifact_path):  # noqa: ANN001
    capture = _Capture()
    loggers = [logging.getLogger(n) for n in ("", "uvicorn", "uvicorn.access", "uvicorn.error", "server")]
    levels = [lg.level for lg in loggers]
    srv = server_factory(default_model=authors_artifact_path, plan_workers=0)
    for lg in loggers:  # uvicorn was configured at "warning": log everything while this module runs
        lg.setLevel(logging.DEBUG)
        lg.addHandler(capture)
    yield srv, capture
    for lg, level in zip(loggers, levels, strict=True):
        lg.removeHandler(capture)
        lg.setLevel(level)


def _mutating_operations(srv) -> list[tuple[str, str]]:  # noqa: ANN001
    with srv.client() as c:
        schema = c.get("/openapi.json").json()
    ops = []
    for path, methods in schema["paths"].items():
        for method, op in methods.items():
            if method.lower() != "get":
                ops.append((method.upper(), path, bool(op.get("security"))))
    return ops


def _concrete(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "1", path)


def test_every_mutating_operation_requires_the_token(auth_server) -> None:  # noqa: ANN001
    srv, _ = auth_server
    ops = _mutating_operations(srv)
    public = {(m, p) for m, p, secured in ops if not secured}
    assert public == {("POST", f"{API}/plan")}, public  # planning is a read: it computes, stores nothing
    secured = [(m, p) for m, p, s in ops if s]
    assert len(secured) >= 18, secured
    with srv.client() as c:
        state_before = c.get(f"{API}/models").json(), c.get(f"{API}/demonstrations").json()
        for method, path in secured:
            for label, (headers, status) in BAD_HEADERS.items():
                r = c.request(method, _concrete(path), headers=headers, json={})
                assert r.status_code == status, (method, path, label, r.status_code, r.text)
                assert TOKEN not in r.text and all(TOKEN not in v for v in r.headers.values())
                if status == 401:
                    assert r.headers.get("www-authenticate") == "Bearer"
        assert (c.get(f"{API}/models").json(), c.get(f"{API}/demonstrations").json()) == state_before


def _recv_non_state(ws) -> dict:  # noqa: ANN001
    for _ in range(1000):
        msg = json.loads(ws.recv(timeout=10))
        if msg["type"] != "state":
            return msg
    raise AssertionError("no reply")


CONTROL = [{"type": "run"}, {"type": "start"}, {"type": "pause"}, {"type": "reset"},
           {"type": "set_goal", "position": [-0.1, 2.0, 0.9]}, {"type": "set_start", "position": [-0.7, 2.0, 0.94]},
           {"type": "add_obstacle", "obstacle": {"kind": "sphere", "position": [0, 0, 0], "radius": 0.1}},
           {"type": "move_obstacle", "id": "x", "position": [0, 0, 0]},
           {"type": "update_obstacle", "id": "x", "position": [0, 0, 0]}, {"type": "remove_obstacle", "id": "x"}]


def test_websocket_control_needs_the_token(auth_server) -> None:  # noqa: ANN001
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    srv, _ = auth_server
    url = srv.base_url.replace("http://", "ws://") + f"{API}/sim/ws?rate=30"
    with srv.client() as c:
        before = c.get(f"{API}/sim/state").json()
    with connect(url) as ws:  # no token: every control message is refused, the stream goes on
        for msg in CONTROL:
            ws.send(json.dumps(msg))
            reply = _recv_non_state(ws)
            assert reply["type"] == "error" and "token" in reply["detail"], (msg, reply)
        # auth after other messages is refused too
        ws.send(json.dumps({"type": "auth", "token": TOKEN}))
        assert "first message" in _recv_non_state(ws)["detail"]
        ws.send(json.dumps({"type": "pause"}))
        assert _recv_non_state(ws)["type"] == "error"
    with connect(url) as ws:  # a wrong token in the auth message closes the socket
        ws.send(json.dumps({"type": "auth", "token": "wrong"}))
        assert _recv_non_state(ws) == {"type": "error", "detail": "invalid token"}
        with pytest.raises(ConnectionClosed) as info:
            for _ in range(100):
                ws.recv(timeout=5)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1008
    with connect(url + "&token=wrong") as ws:
        assert json.loads(ws.recv(timeout=10)) == {"type": "error", "detail": "invalid token"}
    for token in ("", None, 12345):
        with connect(url) as ws:
            ws.send(json.dumps({"type": "auth", "token": token}))
            assert _recv_non_state(ws)["detail"] == "invalid token"
    with srv.client() as c:
        after = c.get(f"{API}/sim/state").json()
    for key in ("goal", "start", "obstacles", "model_id"):
        assert after[key] == before[key], key
    # with the token (query parameter) the same messages are accepted
    with connect(url + f"&token={TOKEN}") as ws:
        ws.send(json.dumps({"type": "pause"}))
        assert _recv_non_state(ws)["type"] == "ack"


def test_token_never_in_logs_or_responses(auth_server) -> None:  # noqa: ANN001
    from websockets.sync.client import connect

    srv, capture = auth_server
    capture.lines.clear()
    with srv.client(headers=srv.auth) as c:
        bodies = [c.get("/healthz"), c.get(f"{API}/models"), c.post(f"{API}/sim/pause"),
                  c.get(f"{API}/sim/state", params={"token": TOKEN}),
                  c.post(f"{API}/jobs", json={"name": TOKEN[:50]}),  # 422: but must not echo the token
                  c.post(f"{API}/demonstrations/json", json={"t": TOKEN, "positions": []}),
                  c.get("/openapi.json")]
    for r in bodies:
        assert TOKEN not in r.text, r.request.url
    url = srv.base_url.replace("http://", "ws://") + f"{API}/sim/ws?rate=30&token={TOKEN}"
    with connect(url) as ws:
        ws.send(json.dumps({"type": "auth", "token": TOKEN}))
        for _ in range(5):
            assert TOKEN not in ws.recv(timeout=10)
    assert capture.lines, "nothing was logged: the capture is not wired"
    assert any("GET /api/v1/sim/state" in line for line in capture.lines), capture.lines[:5]
    leaked = [line for line in capture.lines if TOKEN in line]
    assert not leaked, leaked
