"""Benchmark of the viser scene (``frontend``), bound in-process to the services.

1. Re-plan latency: time from an obstacle move (what a gizmo drag does: ``ReactiveScene.drag_obstacle``,
   i.e. the tracker update) to the updated predicted path being handed to viser; isolated moves and a
   continuous 30 Hz drag (moves arriving while a plan runs are coalesced: the newest scene wins).
   Target: p95 <= 50 ms. The plan itself is ``services.plan`` (``reactive_dmp.planning.rollout``,
   coupled + cached uncoupled unroll of the authors' primitive with their cylinder network).
2. Update rate: the scene thread's frame rate with 0 and with 4 connected browsers (4 Playwright
   pages in Debian's headless Chromium), and the frames per second each page draws
   (``requestAnimationFrame``; viser's WebSocket lives in a worker that Playwright does not see),
   while the arm moves (the movement is restarted whenever it ends).

Run: ``.venv/bin/python bench/bench_scene.py [--quick]``. Prints the machine, load and versions.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import threading
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data" / "gsutanto_dmp_learn_obs_avoid" / "static_obs"
PRIMITIVE_DIR = DATA / "learned_prims_params" / "position" / "prim1"
NETWORK_DIR = DATA / "data_multi_demo_vicon_static" / "trained_NN_params" / "cyl_multi_settings"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ON_PATH = np.array([-0.39, 2.02, 0.94])

TARGETS = {"replan_latency_p95_ms": ("<=", 50.0), "update_hz_4_browsers": (">=", 25.0)}
SKIPPED: dict[str, str] = {}
NOTES: list[str] = []


def _services(root: Path) -> Any:
    from reactive_dmp.artifacts import ModelArtifact
    from reactive_dmp.coupling import NeuralCoupling, load_authors_network
    from reactive_dmp.dmp import load_authors_primitive
    from server.services import build_services
    from server.settings import Settings

    art = ModelArtifact.from_model("authors-cyl-multi", NeuralCoupling(load_authors_network(NETWORK_DIR)),
                                   load_authors_primitive(PRIMITIVE_DIR))
    art.save(root / "model.json")
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = Settings(data_dir=root / "data", token="bench-token-0123456789", default_model_path=root / "model.json",
                        scene_port=port)
    svc = build_services(settings)
    svc.start()
    return svc


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(a), q)) if a else float("nan")


def _latency(scene: Any, svc: Any, n_isolated: int, drag_s: float) -> dict[str, float]:
    key, _ = svc.simulation.add_obstacle({"kind": "sphere", "position": ON_PATH.tolist(), "radius": 0.05})
    tracker = svc.simulation.tracker
    scene.wait_for_plan(lambda r: r.obstacles_version >= tracker.version, timeout=30)
    rng = np.random.default_rng(0)
    isolated, plan_s = [], []
    for _ in range(n_isolated):
        t0 = time.perf_counter()
        scene.drag_obstacle(key, ON_PATH + rng.uniform(-0.04, 0.04, 3))
        v = tracker.version
        rec = scene.wait_for_plan(lambda r, v=v: r.obstacles_version >= v, timeout=10)
        if rec is not None:
            isolated.append(1e3 * (rec.drawn_at - t0))
            plan_s.append(1e3 * rec.plan_s)
        time.sleep(0.03)
    # continuous drag at 30 Hz: latency of every drawn path from the move it reflects
    moved_at: dict[int, float] = {}
    drawn: list[float] = []
    lock = threading.Lock()

    def listener(rec: Any) -> None:
        with lock:
            t = moved_at.get(rec.obstacles_version)
        if t is not None:
            drawn.append(1e3 * (rec.drawn_at - t))

    scene._plan_listeners.append(listener)
    t_end = time.perf_counter() + drag_s
    k = 0
    while time.perf_counter() < t_end:
        phase = 2 * np.pi * k / 60
        t0 = time.perf_counter()
        scene.drag_obstacle(key, ON_PATH + 0.05 * np.array([np.cos(phase), 0.0, np.sin(phase)]))
        with lock:
            moved_at[tracker.version] = t0
        k += 1
        time.sleep(max(0.0, 1 / 30 - (time.perf_counter() - t0)))
    time.sleep(0.5)
    scene._plan_listeners.remove(listener)
    svc.simulation.remove_obstacle(key)
    return {"replan_latency_p50_ms": _pct(isolated, 50), "replan_latency_p95_ms": _pct(isolated, 95),
            "plan_service_p50_ms": _pct(plan_s, 50), "plan_service_p95_ms": _pct(plan_s, 95),
            "drag_latency_p50_ms": _pct(drawn, 50), "drag_latency_p95_ms": _pct(drawn, 95),
            "drag_moves": float(k), "drag_paths_drawn": float(len(drawn))}


def _keep_moving(svc: Any, stop: threading.Event) -> None:
    while not stop.is_set():
        s = svc.simulation.summary()
        if s.get("status") in ("finished", "stopped", "safety_stop"):
            svc.simulation.run()
        stop.wait(0.2)


def _rate(scene: Any, seconds: float) -> tuple[float, float]:
    f0, t0 = scene.stats.frames, time.perf_counter()
    time.sleep(seconds)
    hz = (scene.stats.frames - f0) / (time.perf_counter() - t0)
    return hz, 1e3 * _pct(list(scene.stats.frame_times), 95)


_RAF_FPS = """() => new Promise(done => { let n = 0; const t0 = performance.now();
  const f = () => { n++; const dt = performance.now() - t0;
    if (dt < 2000) requestAnimationFrame(f); else done(n / (dt / 1000)); };
  requestAnimationFrame(f); })"""


def _browsers(scene: Any, n_pages: int, seconds: float) -> dict[str, float]:
    from playwright.sync_api import sync_playwright

    out: dict[str, float] = {}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_FLAGS, headless=True)
        pages = []
        for _ in range(n_pages):
            page = browser.new_page(viewport={"width": 960, "height": 600})
            page.goto(scene.url, wait_until="domcontentloaded")
            page.wait_for_selector("canvas", state="attached", timeout=60_000)
            pages.append(page)
        deadline = time.monotonic() + 60
        while len(scene.server.get_clients()) < n_pages and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(2.0)  # initial scene replay
        hz, p95 = _rate(scene, seconds)
        # frames each page draws per second (requestAnimationFrame, software WebGL), one page at a time
        per_page = [float(p.evaluate(_RAF_FPS)) for p in pages]
        out.update({"update_hz_4_browsers": hz, "frame_p95_ms_4_browsers": p95,
                    "browser_fps_min": min(per_page), "browser_fps_mean": float(np.mean(per_page)),
                    "clients": float(len(scene.server.get_clients()))})
        browser.close()
    return out


def run(quick: bool = False) -> dict[str, float]:
    from frontend import start_scene

    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="rdmp-bench-scene-") as tmp:
        svc = _services(Path(tmp))
        handle = start_scene(svc, svc.settings)
        scene = handle.scene
        try:
            figures.update(_latency(scene, svc, 20 if quick else 60, 2.0 if quick else 5.0))
            stop = threading.Event()
            mover = threading.Thread(target=_keep_moving, args=(svc, stop), daemon=True)
            svc.simulation.run()
            mover.start()
            try:
                hz0, p95_0 = _rate(scene, 2.0 if quick else 4.0)
                figures.update({"update_hz_0_browsers": hz0, "frame_p95_ms_0_browsers": p95_0})
                if CHROMIUM.is_file():
                    figures.update(_browsers(scene, 4, 4.0 if quick else 8.0))
                else:
                    SKIPPED["update_hz_4_browsers"] = "no /usr/bin/chromium (apt-get install -y chromium)"
            finally:
                stop.set()
                mover.join(2.0)
        finally:
            handle.stop()
            svc.close()
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    versions = {p: metadata.version(p) for p in ("viser", "numpy", "playwright") if _has(p)}
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.2f}; Python {platform.python_version()}; "
          + ", ".join(f"{k} {v}" for k, v in versions.items()))
    figures = run(quick=args.quick)
    for name, value in figures.items():
        target = TARGETS.get(name)
        mark = ""
        if target is not None:
            ok = value <= target[1] if target[0] == "<=" else value >= target[1]
            mark = f"   (target {target[0]} {target[1]:g}: {'pass' if ok else 'MISS'})"
        print(f"{name:>28s}: {value:9.2f}{mark}")
    for k, why in SKIPPED.items():
        print(f"skipped {k}: {why}")
    print(f"load after: {os.getloadavg()[0]:.2f}")
    return 0


def _has(pkg: str) -> bool:
    try:
        metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return False
    return True


if __name__ == "__main__":
    raise SystemExit(main())
