"""Subcommands that belong to other parts of the project (demos, training, experiments, simulation, benchmarks).

Each imports its implementation only when run, so ``reactive-dmp --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys


def _demonstrator_config(items: list[str]):  # noqa: ANN202 - DemonstratorConfig, imported late
    """The DemonstratorConfig of ``--set OPTION=VALUE`` items; SystemExit(2) naming a bad one."""
    from .demos.synthetic import DemonstratorConfig
    from .jsonio import parse_assignments

    try:
        return DemonstratorConfig.from_options(parse_assignments(items))
    except ValueError as e:
        print(f"reactive-dmp demos: --set: {e}", file=sys.stderr)
    raise SystemExit(2)


def _demos_generate(args: argparse.Namespace) -> int:
    from .demos import demos_generate_main

    config = _demonstrator_config(args.set)
    demos_generate_main(args.out, seed=args.seed, n_settings=args.settings, n_demos=args.demos,
                        n_baseline=args.baseline, shapes=tuple(args.shapes), config=config)
    return 0


def _demos_directions(args: argparse.Namespace) -> int:
    from .demos.synthetic import direction_map_text

    config = _demonstrator_config(args.set)
    if not (args.step > 0 and args.half_width >= 0 and args.half_width / args.step <= 40):
        print("reactive-dmp demos directions: --step must be > 0 and --half-width at most 40 steps",
              file=sys.stderr)
        return 2
    for shape in args.shapes:
        print(direction_map_text(shape, half_width=args.half_width, step=args.step, x_fraction=args.x,
                                 config=config))
    return 0


def _compile(args: argparse.Namespace) -> int:  # noqa: ARG001
    import time

    from .control import ControlLoop
    from .planning import warm_up_kernels
    from .robot import RobotModel
    from .training.unroll_tuning import warm_up_training_kernels

    t0 = time.perf_counter()
    warm_up_kernels()
    warm_up_training_kernels()
    for robot in (RobotModel.wam(), RobotModel.panda()):
        prim = _toy_primitive(robot)
        ControlLoop(robot, prim)  # builds and warms the IK, kinematics and clearance kernels
    print(f"compiled kernels ready in numba's cache ({time.perf_counter() - t0:.1f} s)")
    return 0


def _toy_primitive(robot):  # noqa: ANN001, ANN202 - a primitive from the robot's reachable home pose
    import numpy as np

    from .dmp import DMPConfig, Primitive

    start = robot.ee_position(robot.home)
    return Primitive(np.zeros((3, DMPConfig().n_basis)), 0.5, start, start + np.array([0.05, 0.0, 0.0]))


def _optional(module: str, sub: argparse._SubParsersAction) -> None:
    """Let a package add its own subcommand through ``register_cli(subparsers)``, if it has one."""
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return
    register = getattr(mod, "register_cli", None)
    if register is not None:
        register(sub)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the optional subcommands to the parser."""
    demos = sub.add_parser("demos", help="demonstration datasets")
    demos_sub = demos.add_subparsers(dest="what", required=True)
    gen = demos_sub.add_parser("generate", help="write the synthetic human-like dataset")
    gen.add_argument("--out", required=True, help="output directory")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--settings", type=int, default=40, help="settings per shape")
    gen.add_argument("--demos", type=int, default=15, help="demonstrations per setting")
    gen.add_argument("--baseline", type=int, default=21, help="baseline (obstacle-free) demonstrations")
    gen.add_argument("--shapes", nargs="+", default=["sphere", "cube", "cylinder"])
    gen.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE",
                     help="a demonstrator option (DemonstratorConfig), e.g. sideways_cost=0.3 (repeatable)")
    gen.set_defaults(func=_demos_generate)
    dirs = demos_sub.add_parser("directions", help="print the side the demonstrator passes an obstacle on, "
                                                   "over a grid of positions around the path")
    dirs.add_argument("--shapes", nargs="+", default=["sphere", "cube", "cylinder"])
    dirs.add_argument("--x", type=float, default=0.5, help="where along the reach (0 start, 1 goal)")
    dirs.add_argument("--half-width", type=float, default=0.06, help="grid half-width (m)")
    dirs.add_argument("--step", type=float, default=0.015, help="grid spacing (m)")
    dirs.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE",
                      help="a demonstrator option (DemonstratorConfig), e.g. sideways_cost=0.3 (repeatable)")
    dirs.set_defaults(func=_demos_directions)
    from . import cli_train

    cli_train.register_cli(sub)
    comp = sub.add_parser("compile", help="compile the numba kernels into their cache now (else on first use)")
    comp.set_defaults(func=_compile)
    _optional("reactive_dmp.experiments.cli", sub)
    _optional("reactive_dmp.control.cli", sub)
    _optional("reactive_dmp.cli_bench", sub)
    _optional("reactive_dmp.default_model", sub)
