"""Soak benchmark: the service under a steady mixed load for a given duration.

Starts ``python -m server`` in a subprocess (temporary data directory, the simulated 300 Hz WAM loop
running, the authors' primitive + cylinder network as the default model, read in place from
../shared/data), then for ``duration`` seconds:

* 4 WebSocket clients stream the loop state at 30 Hz; one of them is authorised and moves the goal
  and restarts the movement every 2 s (so the arm keeps moving);
* one client sends a plan request every 0.2 s (5 req/s; a sphere moved every request, so nothing is
  served from a cache).

Every second it samples the service's resident memory (the server process and its children, from
/proc) and the loop's tick counters (``/healthz``). Reported (JSON on stdout):

* ``errors``: failed plan requests, error messages on the streams, streams that ended early;
* ``rss_growth``: (RSS at the end - RSS after the warm-up) / RSS after the warm-up (warm-up: the first
  ``warmup`` seconds, where caches and worker processes fill);
* ``miss_rate`` (whole run) and ``miss_rate_max_window`` (the worst ``window``-second window) of the
  loop's deadline misses per real-time tick; ``plan_p50_s`` / ``plan_p99_s``; messages per stream.

The reliability test ``tests/reliability/test_soak.py`` runs it for exactly 60 s and checks: no
errors, memory growth < 10 %, no deadline-miss spike. Longer: ``python -m bench.bench_soak 600``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._common import default_model  # noqa: E402
from server.testing import ServiceProcess  # noqa: E402

START = [-0.72515, 2.00150952, 0.94348619]
GOAL = [-0.06217012, 2.03829895, 0.94018577]
API = "/api/v1"
WS_CLIENTS = 4
WS_RATE_HZ = 30.0
PLAN_PERIOD_S = 0.2


def _stream(url: str, token: str | None, stop: threading.Event, out: dict[str, Any]) -> None:
    """One WebSocket client; with ``token`` it also moves the goal and restarts the movement every 2 s."""
    from websockets.sync.client import connect

    out.update(states=0, errors=[], acks=0)
    goals = [GOAL, [GOAL[0], GOAL[1] + 0.05, GOAL[2] + 0.05]]
    next_cmd, k = time.monotonic() + 2.0, 0
    try:
        with connect(url + (f"&token={token}" if token else ""), open_timeout=30) as ws:
            while not stop.is_set():
                if token and time.monotonic() >= next_cmd:
                    ws.send(json.dumps({"type": "set_goal", "position": goals[k % 2]}))
                    ws.send(json.dumps({"type": "run"}))
                    next_cmd, k = next_cmd + 2.0, k + 1
                msg = json.loads(ws.recv(timeout=10))
                if msg["type"] == "state":
                    out["states"] += 1
                elif msg["type"] == "ack":
                    out["acks"] += 1
                else:
                    out["errors"].append(msg)
    except Exception as exc:  # noqa: BLE001 - a stream that ends early is an error to report
        if not stop.is_set():
            out["errors"].append(f"stream ended: {type(exc).__name__}: {exc}")


def _planner(base: str, stop: threading.Event, out: dict[str, Any]) -> None:
    out.update(latencies=[], errors=[])
    rng = np.random.default_rng(0)
    with httpx.Client(base_url=base, timeout=30) as c:
        next_t = time.monotonic()
        while not stop.is_set():
            centre = [-0.4 + rng.uniform(-0.1, 0.1), 2.02 + rng.uniform(-0.05, 0.05), 0.94]
            body = {"start": START, "goal": GOAL, "every": 10,
                    "obstacles": [{"kind": "sphere", "position": centre, "radius": 0.05}]}
            t0 = time.perf_counter()
            try:
                r = c.post(f"{API}/plan", json=body)
                if r.status_code != 200:
                    out["errors"].append(f"{r.status_code}: {r.text[:200]}")
            except httpx.HTTPError as exc:
                out["errors"].append(f"{type(exc).__name__}: {exc}")
            out["latencies"].append(time.perf_counter() - t0)
            next_t += PLAN_PERIOD_S
            time.sleep(max(0.0, next_t - time.monotonic()))


def soak(duration: float, *, warmup: float = 10.0, window: float = 5.0, data_dir: Path | None = None,
         model: Path | None = None) -> dict[str, Any]:
    """Run the soak for ``duration`` s (after starting the service) and return its figures."""
    token = "soak-token-0123456789abcdef"
    with tempfile.TemporaryDirectory(prefix="rdmp-soak-") as tmp:
        data_dir = data_dir or Path(tmp) / "data"
        data_dir.mkdir(parents=True, exist_ok=True)
        model = model or default_model(Path(tmp) / "default.json")
        svc = ServiceProcess(data_dir, model, token=token, log_path=data_dir / "service.log",
                             env={"RDMP_SIM_ENABLED": "true", "RDMP_SIM_AUTOSTART": "true"})
        try:
            return _load(svc, token, duration, warmup, window)
        finally:
            svc.stop()


def _load(svc: ServiceProcess, token: str, duration: float, warmup: float, window: float) -> dict[str, Any]:
    stop = threading.Event()
    ws_url = svc.base_url.replace("http://", "ws://") + f"{API}/sim/ws?rate={WS_RATE_HZ}"
    streams: list[dict[str, Any]] = [{} for _ in range(WS_CLIENTS)]
    plans: dict[str, Any] = {}
    threads = [threading.Thread(target=_stream, args=(ws_url, token if i == 0 else None, stop, streams[i]),
                                daemon=True) for i in range(WS_CLIENTS)]
    threads.append(threading.Thread(target=_planner, args=(svc.base_url, stop, plans), daemon=True))
    samples: list[dict[str, float]] = []
    t0 = time.monotonic()
    for t in threads:
        t.start()
    with httpx.Client(base_url=svc.base_url, timeout=10) as c:
        while True:
            now = time.monotonic() - t0
            loop = c.get("/healthz").json()["loop"]
            samples.append({"t": now, "rss": float(svc.rss_bytes()),
                            "misses": float(loop.get("deadline_misses", 0)),
                            "ticks": float(loop.get("realtime_ticks", 0))})
            if now >= duration:
                break
            time.sleep(min(1.0, max(0.0, duration - now)))
    stop.set()
    for t in threads:
        t.join(15)
    elapsed = samples[-1]["t"]
    after_warmup = next(s for s in samples if s["t"] >= min(warmup, elapsed / 2))
    rss_end = samples[-1]["rss"]
    windows = []
    start = samples[0]
    for s in samples[1:]:
        if s["t"] - start["t"] >= window:
            dt = s["ticks"] - start["ticks"]
            windows.append((s["misses"] - start["misses"]) / dt if dt > 0 else 0.0)
            start = s
    total_ticks = samples[-1]["ticks"] - samples[0]["ticks"]
    lat = np.asarray(plans.get("latencies") or [np.nan])
    errors = list(plans.get("errors", []))
    for i, s in enumerate(streams):
        errors += [f"stream {i}: {e}" for e in s.get("errors", [])]
    return {
        "duration_s": round(elapsed, 2),
        "errors": errors,
        "plan_requests": int(len(plans.get("latencies", []))),
        "plan_p50_s": float(np.percentile(lat, 50)), "plan_p99_s": float(np.percentile(lat, 99)),
        "ws_states": [s.get("states", 0) for s in streams], "ws_acks": streams[0].get("acks", 0),
        "rss_after_warmup_mb": round(after_warmup["rss"] / 2**20, 1), "rss_end_mb": round(rss_end / 2**20, 1),
        "rss_max_mb": round(max(s["rss"] for s in samples) / 2**20, 1),
        "rss_growth": (rss_end - after_warmup["rss"]) / after_warmup["rss"],
        "realtime_ticks": int(total_ticks),
        "deadline_misses": int(samples[-1]["misses"] - samples[0]["misses"]),
        "miss_rate": (samples[-1]["misses"] - samples[0]["misses"]) / total_ticks if total_ticks else 0.0,
        "miss_rate_windows": [round(w, 5) for w in windows],
        "miss_rate_max_window": max(windows, default=0.0),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_soak", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("duration", nargs="?", type=float, default=600.0, help="seconds of load (default 600)")
    parser.add_argument("--warmup", type=float, default=10.0, help="seconds before the memory baseline")
    parser.add_argument("--window", type=float, default=5.0, help="deadline-miss window, s")
    args = parser.parse_args(argv)
    result = soak(args.duration, warmup=args.warmup, window=args.window)
    print(json.dumps(result, indent=1))
    return 0 if not result["errors"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
