"""Benchmark ``reactive_dmp.robot.ik_step``: median and p99 time per call (us), 300 Hz style.

Each robot tracks a target moving on a 5 cm circle around the paper's start (one tick per call,
dt = 1/300 s), with and without the held-orientation secondary task. Prints hardware and versions.

Run: ``python bench/bench_ik.py [--ticks N]``, or through the suite: ``python -m bench --only ik``
(:func:`run` returns the figures; no target is set for IK alone).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import pinocchio as pin

from reactive_dmp.robot import PAPER_START, IKConfig, RobotModel, ik_step


def bench(
    robot: RobotModel, config: IKConfig, ticks: int, dt: float = 1.0 / 300.0
) -> tuple[float, float, float]:
    """Return (median us, p99 us, worst tracking error m) of ``ticks`` calls after a warm-up."""
    q = robot.home.copy()
    phase = np.linspace(0.0, 4.0 * np.pi, ticks)
    targets = PAPER_START + 0.05 * np.stack([np.cos(phase) - 1.0, np.sin(phase), 0.0 * phase], axis=1)
    for t in targets[:300]:  # warm-up (caches, branch predictors)
        q = ik_step(robot, q, t, dt, config=config)
    q = robot.home.copy()
    times = np.empty(ticks)
    err = 0.0
    clock = time.perf_counter
    for k, t in enumerate(targets):
        t0 = clock()
        q = ik_step(robot, q, t, dt, config=config)
        times[k] = clock() - t0
        if k > 30:
            err = max(err, float(np.linalg.norm(robot.ee_position(q) - t)))
    us = times * 1e6
    return float(np.median(us)), float(np.percentile(us, 99)), err


TARGETS: dict[str, tuple[str, float]] = {}


def run(quick: bool = False, ticks: int = 6000) -> dict[str, float]:
    """Suite entry: per robot and orientation mode, median / p99 us per call and worst error (mm)."""
    ticks = 600 if quick else ticks
    figures: dict[str, float] = {}
    for robot in (RobotModel.wam(), RobotModel.panda()):
        for hold in (True, False):
            med, p99, err = bench(robot, IKConfig(hold_orientation=hold), ticks)
            key = f"{robot.name}_{'held' if hold else 'free'}"
            figures[f"{key}_median_us"] = med
            figures[f"{key}_p99_us"] = p99
            figures[f"{key}_max_err_mm"] = err * 1e3
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=6000, help="timed calls per case")
    args = parser.parse_args()
    print(f"python {platform.python_version()}, numpy {np.__version__}, pinocchio {pin.__version__}")
    print(f"{platform.machine()} {platform.processor() or platform.platform()}, {os.cpu_count()} CPUs")
    print(f"{'robot':<14}{'orientation':<13}{'median us':>10}{'p99 us':>10}{'max err mm':>12}")
    for robot in (RobotModel.wam(), RobotModel.panda()):
        for hold in (True, False):
            med, p99, err = bench(robot, IKConfig(hold_orientation=hold), args.ticks)
            print(
                f"{robot.name:<14}{'held' if hold else 'free':<13}{med:>10.1f}{p99:>10.1f}{err * 1e3:>12.3f}"
            )


if __name__ == "__main__":
    main()
