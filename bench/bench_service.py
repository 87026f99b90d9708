"""Service benchmark: plan latency and throughput over REST, and the 300 Hz loop's deadline misses
while a training job runs.

By default it starts its own server (``python -m server`` in a subprocess, temporary data directory,
the authors' primitive + cylinder network as the default model, read in place from ../shared/data);
``--url`` and ``--token`` point it at a running server instead.

Figures printed:

* sequential plan latency (one client, one scene per request, a sphere moved every request): median, p99;
* throughput with ``--clients`` concurrent clients: requests/s and the latency median/p99 under load;
* the loop's deadline misses per real-time tick, idle and while a small training job runs;
* the WebSocket state stream's delivered rate (asked for 60 Hz) with 1 and with 4 clients;
* memory: resident set size of the service's process tree (server + plan and training workers) at
  idle, and its peak while the training job runs (sampled every 50 ms from /proc).

Targets: p50 <= 20 ms and >= 100 req/s on 2 cores.

Through the suite: ``python -m bench --only service`` (:func:`run` starts its own server and returns the
figures; quick: 20 requests, 2 s of concurrent load, no training window).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import default_model  # noqa: E402
from server.testing import ServiceProcess  # noqa: E402

MIB = 2.0**20
START = [-0.72515, 2.00150952, 0.94348619]
GOAL = [-0.06224167, 2.03832857, 0.94015429]


def scene(rng: np.random.Generator, every: int) -> dict:
    c = np.array(START) + rng.uniform(0.3, 0.7) * (np.array(GOAL) - np.array(START))
    c += rng.normal(0, 0.02, 3)
    return {"start": START, "goal": GOAL, "every": every,
            "obstacles": [{"kind": "sphere", "position": c.tolist(), "radius": 0.05}]}


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1000.0, q))


def sequential(url: str, n: int, every: int, seed: int = 0) -> list[float]:
    rng = np.random.default_rng(seed)
    out = []
    with httpx.Client(base_url=url, timeout=60) as c:
        for i in range(n + 5):
            body = scene(rng, every)
            t = time.perf_counter()
            r = c.post("/api/v1/plan", json=body)
            dt = time.perf_counter() - t
            r.raise_for_status()
            if i >= 5:  # warm-up
                out.append(dt)
    return out


def concurrent(url: str, clients: int, seconds: float, every: int) -> tuple[int, float, list[float]]:
    lat: list[float] = []
    lock = threading.Lock()
    stop = time.perf_counter() + seconds
    errors = [0]

    def worker(k: int) -> None:
        rng = np.random.default_rng(100 + k)
        with httpx.Client(base_url=url, timeout=60) as c:
            while time.perf_counter() < stop:
                t = time.perf_counter()
                r = c.post("/api/v1/plan", json=scene(rng, every))
                dt = time.perf_counter() - t
                with lock:
                    if r.status_code == 200:
                        lat.append(dt)
                    else:
                        errors[0] += 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return len(lat), time.perf_counter() - t0, lat


def ws_rates(url: str, clients: int, seconds: float, rate: float = 60.0) -> list[float]:
    """Messages per second each of ``clients`` WebSocket clients receives from /api/v1/sim/ws."""
    import asyncio

    import websockets

    ws_url = url.replace("http://", "ws://") + f"/api/v1/sim/ws?rate={rate:g}"

    async def one() -> float:
        async with websockets.connect(ws_url, max_size=None) as ws:
            await ws.recv()  # first state (connection set up)
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                await ws.recv()
                n += 1
            return n / (time.perf_counter() - t0)

    async def all_clients() -> list[float]:
        return list(await asyncio.gather(*(one() for _ in range(clients))))

    return asyncio.run(all_clients())


def loop_counts(c: httpx.Client) -> tuple[int, int]:
    loop = c.get("/healthz").json()["loop"]
    return int(loop.get("deadline_misses", 0)), int(loop.get("realtime_ticks", 0))


def training_window(url: str, token: str, max_epochs: int, svc: ServiceProcess | None = None) -> dict:
    from reactive_dmp.demos.io import write_npz
    from reactive_dmp.demos.synthetic import generate_baseline, generate_setting

    auth = {"Authorization": f"Bearer {token}"}
    demos = generate_baseline(0, 5) + generate_setting("sphere", 2, 0, 5)
    files = []
    for d in demos:
        buf = io.BytesIO()
        write_npz(d, buf)
        files.append(("files", (f"{d.name}.npz", buf.getvalue(), "application/octet-stream")))
    with httpx.Client(base_url=url, timeout=60, headers=auth) as c:
        c.post("/api/v1/demonstrations", files=files).raise_for_status()
        c.post("/api/v1/sim/obstacles", json={"kind": "sphere", "position": [-0.39, 2.02, 1.0], "radius": 0.05})
        c.post("/api/v1/sim/start")
        m0, t0 = loop_counts(c)
        time.sleep(3.0)
        m1, t1 = loop_counts(c)
        job = c.post("/api/v1/jobs", json={"shapes": ["sphere"], "max_epochs": max_epochs, "restarts": 2,
                                           "name": "bench"}).json()
        w0 = time.perf_counter()
        peak_rss, last_poll = 0.0, 0.0
        while job["status"] in ("queued", "running"):
            time.sleep(0.05)
            if svc is not None:
                peak_rss = max(peak_rss, svc.rss_bytes() / MIB)
            if time.perf_counter() - last_poll < 0.2:
                continue
            last_poll = time.perf_counter()
            job = c.get(f"/api/v1/jobs/{job['id']}").json()
            st = c.get("/api/v1/sim/state").json()
            if st["status"] in ("finished", "stopped", "safety_stop"):
                c.post("/api/v1/sim/start")  # keep the arm moving during the whole window
        m2, t2 = loop_counts(c)
        return {"idle_misses": m1 - m0, "idle_ticks": t1 - t0, "train_misses": m2 - m1, "train_ticks": t2 - t1,
                "train_seconds": time.perf_counter() - w0, "job_status": job["status"], "job_error": job["error"],
                "peak_rss_mib": peak_rss}


TARGETS: dict[str, tuple[str, float]] = {
    "plan_seq_median_ms": ("<=", 20.0),
    "plan_throughput_rps": (">=", 100.0),
}


def run(quick: bool = False, requests: int = 100, clients: int = 16, seconds: float = 8.0, every: int = 1,
        max_epochs: int = 100) -> dict[str, float]:
    """Suite entry: the measurements of :func:`main` on a server of its own, as figures."""
    if quick:
        requests, seconds = 20, 2.0
    token = "bench-token-0123456789"
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="rdmp-bench-") as tmp:
        svc = _start(Path(tmp), token)
        url = svc.base_url
        try:
            seq = sequential(url, requests, every)
            figures["plan_seq_median_ms"] = pct(seq, 50)
            figures["plan_seq_p99_ms"] = pct(seq, 99)
            n, dt, lat = concurrent(url, clients, seconds, every)
            figures["plan_throughput_rps"] = n / dt
            figures["plan_concurrent_median_ms"] = pct(lat, 50)
            figures["plan_concurrent_p99_ms"] = pct(lat, 99)
            ws_seconds = 1.0 if quick else 3.0
            figures["ws_state_hz_1_client"] = float(np.median(ws_rates(url, 1, ws_seconds)))
            four = ws_rates(url, 4, ws_seconds)
            figures["ws_state_hz_4_clients_min"] = float(min(four))
            figures["ws_state_hz_4_clients_median"] = float(np.median(four))
            figures["service_rss_idle_mib"] = svc.rss_bytes() / MIB
            if not quick:
                w = training_window(url, token, max_epochs, svc)
                figures["service_rss_training_peak_mib"] = w["peak_rss_mib"]
                figures["loop_idle_miss_pct"] = 100 * w["idle_misses"] / max(w["idle_ticks"], 1)
                figures["loop_training_miss_pct"] = 100 * w["train_misses"] / max(w["train_ticks"], 1)
                figures["training_window_s"] = w["train_seconds"]
        finally:
            svc.stop()
    return figures


def _start(tmp: Path, token: str) -> ServiceProcess:
    """The service on a free port with a fresh data directory and the authors' model active."""
    data = tmp / "data"
    data.mkdir()
    return ServiceProcess(data, default_model(tmp / "default-model.json"), token=token)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url")
    p.add_argument("--token", default=os.environ.get("RDMP_TOKEN"))
    p.add_argument("--requests", type=int, default=100)
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--every", type=int, default=1, help="return every k-th sample")
    p.add_argument("--max-epochs", type=int, default=100)
    p.add_argument("--skip-training", action="store_true")
    args = p.parse_args(argv)

    import fastapi
    import uvicorn

    print(f"# host: {platform.node()} {platform.machine()} {os.cpu_count()} cpus; python {platform.python_version()}, "
          f"numpy {np.__version__}, fastapi {fastapi.__version__}, uvicorn {uvicorn.__version__}")
    svc = None
    tmp = None
    token = args.token
    url = args.url
    if url is None:
        tmp = tempfile.TemporaryDirectory(prefix="rdmp-bench-")
        token = token or "bench-token-0123456789"
        svc = _start(Path(tmp.name), token)
        url = svc.base_url
        print(f"# started server {url} (pid {svc.proc.pid}, data {tmp.name})")
    try:
        probe = httpx.Client(base_url=url, timeout=30)
        m0, t0 = loop_counts(probe)
        seq = sequential(url, args.requests, args.every)
        m1, t1 = loop_counts(probe)
        print(f"plan latency, sequential, {len(seq)} requests: median {pct(seq, 50):.1f} ms, "
              f"p99 {pct(seq, 99):.1f} ms   (target median <= 20 ms); loop misses {m1 - m0} of {t1 - t0} ticks")
        n, dt, lat = concurrent(url, args.clients, args.seconds, args.every)
        m2, t2 = loop_counts(probe)
        print(f"plan throughput, {args.clients} clients, {dt:.1f} s: {n / dt:.1f} req/s, latency median "
              f"{pct(lat, 50):.1f} ms, p99 {pct(lat, 99):.1f} ms   (target >= 100 req/s); "
              f"loop misses {m2 - m1} of {t2 - t1} ticks")
        probe.close()
        one, four = ws_rates(url, 1, 3.0), ws_rates(url, 4, 3.0)
        print(f"WebSocket state stream at 60 Hz: 1 client {one[0]:.1f} Hz; "
              f"4 clients {min(four):.1f}-{max(four):.1f} Hz")
        if svc is not None:
            print(f"service RSS (server + workers), idle: {svc.rss_bytes() / MIB:.0f} MiB")
        if not args.skip_training:
            if not token:
                print("loop during training: skipped (no token)")
            else:
                w = training_window(url, token, args.max_epochs, svc)
                if svc is not None:
                    print(f"service RSS peak while training: {w['peak_rss_mib']:.0f} MiB")
                print(f"loop deadline misses, idle: {w['idle_misses']} of {w['idle_ticks']} ticks; while training "
                      f"({w['train_seconds']:.1f} s, job {w['job_status']}): {w['train_misses']} of "
                      f"{w['train_ticks']} ticks ({100 * w['train_misses'] / max(w['train_ticks'], 1):.2f} %)")
                if w["job_error"]:
                    print(f"  job error: {w['job_error']}")
        print(json.dumps({"seq_median_ms": pct(seq, 50), "seq_p99_ms": pct(seq, 99), "throughput_rps": n / dt}))
    finally:
        if svc is not None:
            svc.stop()
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
