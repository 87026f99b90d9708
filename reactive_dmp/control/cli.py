"""``reactive-dmp sim``: run the simulated control loop headless and print a summary.

Wire it into the main parser with ``register_cli(subparsers)``; ``sim_main(argv)`` runs it alone.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_MODEL_PATH", "cmd_sim", "format_summary", "register_cli", "sim_main"]

DEFAULT_MODEL_PATH = Path(__file__).resolve().parents[2] / "models" / "default.json"
"""The project's default model artifact (primitive + coupling + post-processing)."""


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", choices=("wam", "panda"), default="wam", help="simulated arm (default wam)")
    p.add_argument("--scene", default="unseen:25", help="'none' or 'unseen:N' (N = 1..63, default unseen:25)")
    p.add_argument("--seconds", type=float, default=5.0, help="simulated (or real) time to run, s")
    p.add_argument("--rate", type=float, default=300.0, help="control rate, Hz (default 300)")
    p.add_argument("--primitive", help="primitive directory in the authors' format (prim1/); without --network it "
                                       "runs with no coupling term (the model artifact's network is not used)")
    p.add_argument("--network", help="network directory in the authors' export format (with --primitive, or with "
                                     "the model artifact's primitive)")
    p.add_argument("--model", help=f"model artifact JSON (default {DEFAULT_MODEL_PATH.name} in models/)")
    p.add_argument("--latency", type=float, default=0.0, help="tracker latency, s")
    p.add_argument("--noise", type=float, default=0.0, help="tracker position noise (std), m")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock instead of simulated time")


def register_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``sim`` command to an ``argparse`` subparsers object; returns its parser."""
    p = subparsers.add_parser("sim", help="run the simulated control loop headless and print a summary")
    _add_arguments(p)
    p.set_defaults(func=cmd_sim)
    return p


def _load_models(args: argparse.Namespace) -> tuple[Any, Any, Any, str]:
    """(primitive, coupling model, post-processing, label) from the flags or the default artifact."""
    from ..artifacts import ModelArtifact
    from ..coupling import NeuralCoupling, load_authors_network
    from ..dmp import load_authors_primitive

    artifact = None
    model_path = Path(args.model) if args.model else DEFAULT_MODEL_PATH
    if args.model or not (args.primitive and args.network):
        if model_path.is_file():
            artifact = ModelArtifact.load(model_path)
        elif args.model or not (args.primitive or args.network):
            raise ValueError(f"no model: {model_path} does not exist; pass --model PATH, or --primitive DIR "
                             "and --network DIR (authors' format)")
    if args.primitive:
        primitive = load_authors_primitive(args.primitive)
    elif artifact is not None:
        primitive = artifact.primitive
    else:
        raise ValueError("--network needs a primitive: pass --primitive DIR (or provide models/default.json)")
    if args.network:
        model, post, label = NeuralCoupling(load_authors_network(args.network)), None, f"NN {Path(args.network).name}"
    elif artifact is not None and not args.primitive:
        model, post, label = artifact.coupling_model(), artifact.post_processing, f"artifact {artifact.name}"
    else:
        model, post, label = None, None, "no coupling"
    return primitive, model, post, label


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines for ``ControlLoop.summary()``."""
    def mm(v: float) -> str:
        return "inf" if not math.isfinite(v) else f"{1e3 * v:.1f} mm"

    def us(v: float) -> str:
        return "n/a" if not math.isfinite(v) else f"{1e6 * v:.0f} us"

    lines = [
        f"status             {summary['status']}" + (f" ({summary['reason']})" if summary["reason"] else ""),
        f"hits               ee {summary['ee_hits']}, whole arm {summary['arm_hits']}",
        f"min clearance      ee {mm(summary['min_ee_clearance_m'])}, whole arm {mm(summary['min_arm_clearance_m'])}"
        + (f" ({summary['min_arm_clearance_link']})" if summary["min_arm_clearance_link"] else ""),
        f"max tracking error {mm(summary['max_tracking_error_m'])}",
        f"goal distance      {mm(summary['goal_distance_m'])}",
        f"ticks              {summary['ticks']} at {summary['rate_hz']:g} Hz; median {us(summary['tick_median_s'])},"
        f" p99 {us(summary['tick_p99_s'])}, max {us(summary['tick_max_s'])}",
    ]
    if summary["realtime_ticks"]:
        lines.append(f"deadline misses    {summary['deadline_misses']} of {summary['realtime_ticks']}"
                     f" ({100 * summary['miss_rate']:.2f} %), max wake-up latency"
                     f" {us(summary['max_wake_latency_s'])}")
    return "\n".join(lines)


def cmd_sim(args: argparse.Namespace) -> int:
    """Run the ``sim`` command; returns the exit code (1 on a safety stop)."""
    from ..robot import RobotModel
    from .loop import ControlLoop, LoopConfig, LoopStatus
    from .scenes import scene_obstacles
    from .tracker import ObstacleTracker

    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    primitive, model, post, label = _load_models(args)
    robot = RobotModel.wam() if args.robot == "wam" else RobotModel.panda()
    tracker = ObstacleTracker(latency_s=args.latency, noise_std_m=args.noise,
                              obstacles=scene_obstacles(args.scene, primitive))
    loop = ControlLoop(robot, primitive, model=model, post=post, tracker=tracker,
                       config=LoopConfig(rate_hz=args.rate))
    loop.run()
    loop.run_for(args.seconds, realtime=args.realtime)
    summary = loop.summary()
    mode = "real time" if args.realtime else "simulated time"
    print(f"sim: {robot.name}, scene {args.scene}, coupling {label}, {args.seconds:g} s {mode}")
    print(format_summary(summary))
    return 1 if summary["status"] == LoopStatus.SAFETY_STOP.value else 0


def sim_main(argv: list[str] | None = None) -> int:
    """Standalone entry point: ``python -m reactive_dmp.control.cli --robot wam ...``."""
    parser = argparse.ArgumentParser(prog="reactive-dmp sim", description=__doc__)
    _add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return cmd_sim(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(sim_main())
