"""Core library speed: one coupled control step, and batched coupled unrolls.

Run: .venv/bin/python bench/bench_core.py [--repeats N], or as part of the suite: python -m bench --only core
Targets (issue 2 / 7): coupled step <= 50 us median and <= 200 us p99 on one core; the 63-setting
batched coupled unroll <= 0.1 s; >= 1 M coupled steps/s batched (the compiled kernel, over all cores;
its one-thread figure and the numpy reference path, ``rollout(backend="numpy")``, measured beside it).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the targets say

import numba  # noqa: E402
import numpy as np  # noqa: E402

from reactive_dmp.coupling import NeuralCoupling, load_authors_network  # noqa: E402
from reactive_dmp.dmp import load_authors_primitive  # noqa: E402
from reactive_dmp.experiments.unseen import run_unseen  # noqa: E402
from reactive_dmp.obstacles import reference_sphere_points  # noqa: E402
from reactive_dmp.planning import DMPController, PlanCheck, rollout  # noqa: E402
from reactive_dmp.postprocess import PostProcessing  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "gsutanto_dmp_learn_obs_avoid" / "static_obs"
PRIM = DATA / "learned_prims_params" / "position" / "prim1"
NET = DATA / "data_multi_demo_vicon_static" / "trained_NN_params" / "cyl_multi_settings"


TARGETS: dict[str, tuple[str, float]] = {
    "coupled_step_median_us": ("<=", 50.0),
    "coupled_step_p99_us": ("<=", 200.0),
    "unseen63_s_median": ("<=", 0.1),
    "coupled_steps_per_s": (">=", 1e6),
}


def percentiles(samples_s: list[float]) -> tuple[float, float]:
    a = np.asarray(samples_s) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def _step_times(ctl: DMPController, n: int) -> list[float]:
    """Seconds per ``ctl.step()`` over n steps, starting a new movement whenever one finishes."""
    times = []
    ctl.reset()
    for _ in range(n):
        if ctl.finished:
            ctl.reset()
        t0 = time.perf_counter()
        ctl.step()
        times.append(time.perf_counter() - t0)
    return times


def bench_step(prim, net, n: int = 20000) -> dict:
    coupled = DMPController(prim, model=net)
    coupled.set_obstacles([reference_sphere_points(0.5 * (prim.start + prim.goal), 0.05)])
    med, p99 = percentiles(_step_times(coupled, n))
    dmed, dp99 = percentiles(_step_times(DMPController(prim), n))
    return {"coupled_step_median_us": med, "coupled_step_p99_us": p99,
            "dmp_step_median_us": dmed, "dmp_step_p99_us": dp99}


def bench_unseen(prim, net, repeats: int) -> dict:
    """The 63 unseen settings, batched; beside it the same without the post-processing's return pull
    (what the pull costs), and with the plan check (which unrolls the plans that come too close again:
    one of the 63 for the authors' net)."""
    out = {}
    for name, check, post in (("unseen63", None, None), ("unseen63_no_pull", None, PostProcessing.paper()),
                              ("unseen63_checked", PlanCheck(), None)):
        result = run_unseen(prim, net, check=check, post=post)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            run_unseen(prim, net, check=check, post=post)
            times.append(time.perf_counter() - t0)
        out.update({f"{name}_s_median": float(np.median(times)), f"{name}_s_min": float(np.min(times))})
        if check is not None:
            out["unseen63_checked_scaled_plans"] = float(result.summary()["scaled_plans"])
    return out


def bench_random_scenes(prim, net, n_scenes: int = 1000, repeats: int = 3) -> dict:
    rng = np.random.default_rng(0)
    mid = 0.5 * (prim.start + prim.goal)
    centers = mid + rng.uniform([-0.4, -0.08, -0.08], [0.4, 0.08, 0.08], size=(n_scenes, 3))
    pts = np.stack([reference_sphere_points(c, 0.05) for c in centers])
    starts = np.broadcast_to(prim.start, (n_scenes, 3))

    def timed(backend: str, reps: int) -> tuple[float, int]:
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            ro = rollout(prim, starts=starts, obstacle_points=[pts], model=net, backend=backend)
            times.append(time.perf_counter() - t0)
        return float(np.median(times)), n_scenes * ro.positions.shape[1]

    best, steps = timed("compiled", repeats)
    out = {"random1000_s_median": best, "coupled_steps_per_s": steps / best}
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        one, _ = timed("compiled", repeats)
    finally:
        numba.set_num_threads(threads)
    numpy_s, _ = timed("numpy", 1)
    out.update({"coupled_steps_per_s_1_thread": steps / one, "compiled_threads": float(threads),
                "numpy_backend_random1000_s": numpy_s, "numpy_backend_coupled_steps_per_s": steps / numpy_s,
                "compiled_vs_numpy_speedup": numpy_s / best})
    return out


def run(quick: bool = False, repeats: int = 7) -> dict[str, float]:
    """All figures (suite convention): per-step us, unroll s, steps/s. ``quick``: a smoke run of seconds."""
    prim = load_authors_primitive(PRIM)
    net = NeuralCoupling(load_authors_network(NET))
    if quick:
        return {**bench_step(prim, net, n=2000), **bench_unseen(prim, net, 1),
                **bench_random_scenes(prim, net, n_scenes=1000, repeats=1)}
    return {**bench_step(prim, net), **bench_unseen(prim, net, repeats), **bench_random_scenes(prim, net)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"numpy {np.__version__}")
    results = run(repeats=args.repeats)
    for k, v in results.items():
        print(f"{k:28s} {v:14.3f}")


if __name__ == "__main__":
    main()
