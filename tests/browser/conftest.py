"""Fixtures: the real service + viser scene on free loopback ports, and headless Chromium pages.

The service runs in-process under uvicorn (``tests.server.conftest.start_server``) with
``scene_enabled=True``, a temporary data directory and a model artifact built from the authors'
primitive and network (``../shared``, read in place). Chromium is Debian's ``/usr/bin/chromium``
driven by Playwright; tests are skipped when it is missing.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.server.conftest import RunningServer, free_port, start_server

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1280, "height": 800}


def wait_until(predicate: Callable[[], Any], timeout: float = 10.0, interval: float = 0.02,
               context: Callable[[], Any] | None = None) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned) or fail after ``timeout`` s
    (with ``context()`` in the message, if given)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            extra = f": {context()}" if context is not None else ""
            raise AssertionError(f"condition not met within {timeout} s{extra}")
        time.sleep(interval)


def screenshot_array(page: Any) -> np.ndarray:
    """The page as an (H, W, 3) uint8 array."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB"))


@pytest.fixture(scope="session")
def scene_model_path(tmp_path_factory: pytest.TempPathFactory, authors_primitive: Any,
                     authors_network: Any) -> Path:
    from reactive_dmp.artifacts import ModelArtifact

    art = ModelArtifact.from_model("authors-cyl-multi", authors_network, authors_primitive,
                                   training={"source": "authors' cyl_multi_settings network"})
    path = tmp_path_factory.mktemp("scene-model") / "default.json"
    art.save(path)
    return path


# Module scope, not session: an open page keeps chromium's software WebGL rendering at ~80% of a
# core, which slowed every test after the browser module (and loaded the real-time loop tests).
@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory, scene_model_path: Path) -> Iterator[RunningServer]:
    """The service with the scene enabled; ``live.scene`` is the running ``ReactiveScene``."""
    srv = start_server(tmp_path_factory.mktemp("scene-data"), scene_model_path, scene_enabled=True,
                       scene_port=free_port(), training_max_epochs=1)
    services = srv.server.config.app.state.services
    handle = services.extras.get("scene")
    assert handle is not None, f"scene did not start: {services.startup_notes}"
    srv.services = services  # type: ignore[attr-defined]
    srv.scene = handle.scene  # type: ignore[attr-defined]
    srv.scene_url = handle.url  # type: ignore[attr-defined]
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not CHROMIUM.is_file():
        pytest.skip("Debian's chromium is not installed (apt-get install -y chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_FLAGS, headless=True)
        yield b
        b.close()


@pytest.fixture(scope="module")
def page(browser: Any, live: RunningServer) -> Iterator[Any]:
    """One page on the scene, connected and rendered (the canvas is there)."""
    pg = browser.new_page(viewport=VIEWPORT)
    open_scene(pg, live)
    yield pg
    pg.close()


def open_scene(pg: Any, live: RunningServer) -> None:
    n = len(live.scene.server.get_clients())
    pg.goto(live.scene_url, wait_until="domcontentloaded")
    pg.wait_for_selector("canvas", state="attached", timeout=30_000)
    wait_until(lambda: len(live.scene.server.get_clients()) > n, timeout=30)
    pg.wait_for_timeout(1500)  # first frames (software WebGL)
