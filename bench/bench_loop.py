"""Benchmark of the simulated control loop (``reactive_dmp.control.ControlLoop``).

1. Tick cost in simulated time (as fast as possible) with the sampled whole-arm clearance
   (``LoopConfig(fast=False)``) against the exact one-pass sphere clearance (``fast=True``), at
   300 Hz: median and p99 tick time. Both use the library's compiled DMP/coupling step.
2. Real time, 10 s at 300 Hz and at 1 kHz on the monotonic clock: deadline misses (target <= 0.1 %),
   median / p99 tick time (target <= 100 us median, IK included), worst wake-up latency, in two
   configurations of ``LoopConfig``:

   * ``shared``: as the service runs it beside its request threads: sleep until 200 us before each
     release, then spin, under SCHED_FIFO priority 50 (where permitted);
   * ``dedicated``: the loop owns a core, as a robot's control thread does: it busy-waits between
     ticks (``spin_s`` = the period; normal scheduler, since a SCHED_FIFO thread that never sleeps is
     stopped for 50 ms a second by Linux's real-time throttling). On this VM a thread that sleeps,
     even for 50 us, comes back to cold caches and every call in the tick costs several times its
     warm time (a small numpy call: 0.9 us warm, 3 us after a 50 us sleep, 19 us after 3 ms).

Scene: the Barrett WAM (or ``--robot panda``), the authors' primitive and cylinder network, unseen
setting 25 (sphere on the path); the movement is restarted whenever it finishes. Section 1 also runs
the same sphere given as a cloud of 2000 surface points (``cloud2000``), a measured obstacle of the
size the API accepts: the sampled clearance is what the loop used for every point cloud before the
exact path took them as zero-radius balls.

Run: ``.venv/bin/python bench/bench_loop.py [--seconds 10] [--rates 300 1000] [--profile]``, or through
the suite: ``python -m bench --only loop`` (:func:`run` returns the figures, :data:`TARGETS` the goals).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data" / "gsutanto_dmp_learn_obs_avoid" / "static_obs"
PRIMITIVE_DIR = DATA / "learned_prims_params" / "position" / "prim1"
NETWORK_DIR = DATA / "data_multi_demo_vicon_static" / "trained_NN_params" / "cyl_multi_settings"


CLOUD_POINTS = 2000


def _scene(primitive, scene: str) -> dict:  # noqa: ANN001
    """``unseen:25``, or ``cloud2000``: that sphere as 2000 points spread evenly over its surface."""
    from reactive_dmp.control import scene_obstacles
    from reactive_dmp.obstacles import PointCloud

    obstacles = scene_obstacles("unseen:25", primitive)
    if scene == "unseen:25":
        return obstacles
    (key, sphere), = obstacles.items()
    k = np.arange(CLOUD_POINTS) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / CLOUD_POINTS), np.pi * (1 + 5 ** 0.5) * k  # a Fibonacci sphere
    unit = np.column_stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)])
    return {key: PointCloud(sphere.position + sphere.radius * unit)}


def _make(robot_name: str, scene: str = "unseen:25", **cfg):  # noqa: ANN003, ANN202
    from reactive_dmp.control import ControlLoop, LoopConfig, ObstacleTracker
    from reactive_dmp.coupling import NeuralCoupling, load_authors_network
    from reactive_dmp.dmp import load_authors_primitive
    from reactive_dmp.robot import RobotModel

    primitive = load_authors_primitive(PRIMITIVE_DIR)
    net = NeuralCoupling(load_authors_network(NETWORK_DIR))
    robot = RobotModel.wam() if robot_name == "wam" else RobotModel.panda()
    tracker = ObstacleTracker(obstacles=_scene(primitive, scene))
    loop = ControlLoop(robot, primitive, model=net, tracker=tracker, config=LoopConfig(**cfg))
    loop.run()
    return loop


def _header() -> None:
    import numpy
    import pinocchio

    print(f"python {platform.python_version()}, numpy {numpy.__version__}, pinocchio {pinocchio.__version__}")
    print(f"machine {platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}")
    try:
        print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}"
              " (other processes compete for the CPUs when this is above 0)")
    except OSError:
        pass


def _sim_ticks(robot: str, fast: bool, seconds: float, profile: bool, scene: str = "unseen:25") -> np.ndarray:
    loop = _make(robot, scene, fast=fast, history=int(seconds * 300) + 8)
    loop.run_for(0.2)  # warm-up
    if profile:
        import cProfile
        import pstats

        pr = cProfile.Profile()
        pr.enable()
    n = int(seconds * 300)
    done = 0
    while done < n:
        chunk = min(300, n - done)
        loop.run_for(chunk / 300)
        done += chunk
        if loop.status.value in ("finished", "stopped"):
            loop.reset(run=True)
    if profile:
        pr.disable()
        print(f"-- profile, fast={fast}")
        pstats.Stats(pr).sort_stats("tottime").print_stats(12)
    return loop.history()["duration"][-n:]


REALTIME_CONFIGS: dict[str, dict] = {
    "shared": {"realtime_priority": 50},
    "dedicated": {"spin_s": 1.0},
}


def _realtime(robot: str, rate: float, seconds: float, config: str = "shared") -> dict:
    loop = _make(robot, rate_hz=rate, history=int(seconds * rate) + 8, **REALTIME_CONFIGS[config])  # unseen:25
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end - 1e-3:
        loop.run_for(min(1.0, t_end - time.monotonic()), realtime=True)
        if loop.status.value in ("finished", "stopped"):
            loop.reset(run=True)
    return loop.summary()


TARGETS: dict[str, tuple[str, float]] = {
    **{f"realtime_{c}_{r}hz_miss_pct": ("<=", 0.1) for r in (300, 1000) for c in REALTIME_CONFIGS},
    **{f"realtime_{c}_{r}hz_tick_median_us": ("<=", 100.0) for r in (300, 1000) for c in REALTIME_CONFIGS},
}


def run(quick: bool = False, seconds: float = 10.0, sim_seconds: float = 5.0,
        rates: tuple[float, ...] = (300.0, 1000.0), robot: str = "wam") -> dict[str, float]:
    """Suite entry: the same two measurements as :func:`main` (quick: 1 s real time, 0.5 s simulated)."""
    if quick:
        seconds, sim_seconds = 1.0, 0.5
    figures: dict[str, float] = {}
    for scene, suffix in (("unseen:25", ""), ("cloud2000", "_cloud2000")):
        for fast, tag in ((False, "sampled"), (True, "exact")):
            d = _sim_ticks(robot, fast, sim_seconds, False, scene)
            figures[f"sim_tick_{tag}_clearance{suffix}_median_us"] = 1e6 * float(np.median(d))
            figures[f"sim_tick_{tag}_clearance{suffix}_p99_us"] = 1e6 * float(np.percentile(d, 99))
    for config in REALTIME_CONFIGS:
        for rate in rates:
            _realtime_figures(figures, config, rate, _realtime(robot, rate, seconds, config))
    return figures


def _realtime_figures(figures: dict[str, float], config: str, rate: float, s: dict) -> None:
    key = f"realtime_{config}_{rate:.0f}hz"
    figures[f"{key}_ticks"] = float(s["realtime_ticks"])
    figures[f"{key}_miss_pct"] = 100.0 * s["miss_rate"]
    figures[f"{key}_tick_median_us"] = 1e6 * s["tick_median_s"]
    figures[f"{key}_tick_p99_us"] = 1e6 * s["tick_p99_s"]
    figures[f"{key}_max_wake_latency_us"] = 1e6 * s["max_wake_latency_s"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="real-time run length per rate, s")
    ap.add_argument("--sim-seconds", type=float, default=5.0, help="simulated-time run length per path, s")
    ap.add_argument("--rates", type=float, nargs="+", default=[300.0, 1000.0])
    ap.add_argument("--robot", choices=("wam", "panda"), default="wam")
    ap.add_argument("--profile", action="store_true", help="print a cProfile of the simulated runs")
    ap.add_argument("--no-prewarm", action="store_true",
                    help="real-time runs without LoopConfig.prewarm (the comparison for its effect)")
    args = ap.parse_args(argv)
    if args.no_prewarm:
        for options in REALTIME_CONFIGS.values():
            options["prewarm"] = False
    _header()
    for scene in ("unseen:25", "cloud2000"):
        print(f"\n1) tick cost, simulated time, {args.sim_seconds:g} s at 300 Hz, {args.robot}, {scene}")
        for fast, label in ((False, "sampled arm clearance (fast=False)"), (True, "exact ball clearance (fast=True)")):
            d = _sim_ticks(args.robot, fast, args.sim_seconds, args.profile, scene)
            print(f"   {label}  median {1e6 * np.median(d):6.1f} us   p99 {1e6 * np.percentile(d, 99):7.1f} us"
                  f"   mean {1e6 * d.mean():6.1f} us   ({d.size} ticks)")
    print(f"\n2) real time, {args.seconds:g} s per rate and configuration (monotonic clock)")
    for config, rate in ((c, r) for c in REALTIME_CONFIGS for r in args.rates):
        s = _realtime(args.robot, rate, args.seconds, config)
        total = s["realtime_ticks"]
        print(f"   {config:9s} {rate:6.0f} Hz ({s['scheduler']}): ticks {total}, deadline misses {s['deadline_misses']}"
              f" ({100 * s['miss_rate']:.3f} %; target <= 0.1 %), tick median {1e6 * s['tick_median_s']:.1f} us"
              f" (target <= 100 us), p99 {1e6 * s['tick_p99_s']:.1f} us, max {1e6 * s['tick_max_s']:.0f} us,"
              f" worst wake-up latency {1e6 * s['max_wake_latency_s']:.0f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
