"""Fixtures: a real uvicorn server on loopback with a temporary data directory."""

from __future__ import annotations

import io
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import uvicorn

from tests.conftest import AUTHORS_NETWORK_DIR, AUTHORS_PRIMITIVE_DIR

TOKEN = "test-token-0123456789abcdef"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def thread_stacks(prefix: str = "rdmp-") -> str:
    """Where this process's threads named ``prefix...`` (the services' background threads: the training
    dispatcher and monitors, the loop) are now: for the message of a test that waited on them in vain."""
    frames = sys._current_frames()
    return "\n".join(f"--- {t.name}\n" + "".join(traceback.format_stack(frames[t.ident]))
                     for t in threading.enumerate() if t.name.startswith(prefix) and t.ident in frames)


@dataclass
class RunningServer:
    base_url: str
    token: str
    data_dir: Path
    server: uvicorn.Server
    thread: threading.Thread

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def client(self, **kw) -> httpx.Client:  # noqa: ANN003
        return httpx.Client(base_url=self.base_url, timeout=60.0, **kw)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)
        assert not self.thread.is_alive(), "server did not stop"


def start_server(data_dir: Path, default_model: Path | None, **overrides) -> RunningServer:  # noqa: ANN003
    from server.app import create_app
    from server.settings import Settings

    port = free_port()
    settings = Settings(data_dir=data_dir, port=port, token=TOKEN,
                        default_model_path=default_model or data_dir / "no-default-model.json", **overrides)
    app = create_app(settings)
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on",
                            ws="websockets-sansio")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    return RunningServer(f"http://127.0.0.1:{port}", TOKEN, data_dir, server, thread)


@pytest.fixture(scope="session")
def authors_artifact_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A project artifact built from the authors' primitive and cylinder network (read in place)."""
    from reactive_dmp.artifacts import ModelArtifact
    from reactive_dmp.coupling import NeuralCoupling, load_authors_network
    from reactive_dmp.dmp import load_authors_primitive

    art = ModelArtifact.from_model("authors-cyl-multi", NeuralCoupling(load_authors_network(AUTHORS_NETWORK_DIR)),
                                   load_authors_primitive(AUTHORS_PRIMITIVE_DIR),
                                   training={"source": "authors' cyl_multi_settings network"})
    path = tmp_path_factory.mktemp("models") / "default.json"
    art.save(path)
    return path


@pytest.fixture(scope="module")
def server_factory(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[..., RunningServer]]:
    started: list[RunningServer] = []

    def make(data_dir: Path | None = None, default_model: Path | None = None, **overrides) -> RunningServer:  # noqa: ANN003
        srv = start_server(data_dir or tmp_path_factory.mktemp("data"), default_model, **overrides)
        started.append(srv)
        return srv

    yield make
    for srv in started:
        if srv.thread.is_alive():
            srv.stop()


def npz_bytes(demo) -> bytes:  # noqa: ANN001
    from reactive_dmp.demos.io import write_npz

    buf = io.BytesIO()
    write_npz(demo, buf)
    return buf.getvalue()


def csv_bytes(demo) -> bytes:  # noqa: ANN001
    lines = ["t,x,y,z"] + [f"{t:.6f},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}" for t, p in zip(demo.t, demo.positions,
                                                                                      strict=True)]
    return ("\n".join(lines) + "\n").encode()
