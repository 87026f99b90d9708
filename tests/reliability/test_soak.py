"""Soak, bounded: the service (its own process, the 300 Hz loop running) with 4 WebSocket clients and
5 plan requests/s for exactly 60 s (``bench/bench_soak.py``; run it longer as a benchmark). No errors,
resident memory growth after the warm-up < 10 %, and no deadline-miss spike: no 5 s window misses
more than twice the run's overall share plus 5 points, and the run as a whole stays under 25 %.

The absolute real-time figures belong to ``bench/bench_loop.py``: here the loop shares 2 cores with
the test's own clients and the plan worker, and its overall miss share varied between runs on the
2-core VM from about 3 % to 13 % (worst 5 s window 5.6 % to 19.7 %)."""

from __future__ import annotations

from pathlib import Path

from bench.bench_soak import WS_CLIENTS, WS_RATE_HZ, soak

DURATION_S = 60.0
MAX_RSS_GROWTH = 0.10
MAX_MISS_RATE = 0.25


def test_soak_60s(tmp_path: Path, authors_artifact_path: Path) -> None:
    result = soak(DURATION_S, data_dir=tmp_path / "data", model=authors_artifact_path)
    print(f"\nsoak: {result}")
    assert result["duration_s"] >= DURATION_S
    assert result["errors"] == []
    # a steady plan load: the 5/s generator kept going (fewer when plans are slow on a busy machine)
    assert result["plan_requests"] >= 0.5 * DURATION_S / 0.2, result["plan_requests"]
    assert len(result["ws_states"]) == WS_CLIENTS
    # every stream kept flowing (a busy 2-core machine delivers less than the nominal rate)
    assert min(result["ws_states"]) >= 0.6 * WS_RATE_HZ * DURATION_S, result["ws_states"]
    assert result["ws_acks"] > 0  # the authorised client's control messages were applied
    assert result["rss_growth"] < MAX_RSS_GROWTH, result
    assert result["realtime_ticks"] >= 0.6 * 300 * DURATION_S, result["realtime_ticks"]  # the loop kept running
    assert result["miss_rate"] < MAX_MISS_RATE, result
    spike_limit = 2.0 * result["miss_rate"] + 0.05
    assert result["miss_rate_max_window"] <= spike_limit, result["miss_rate_windows"]
