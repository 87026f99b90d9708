"""``reactive-dmp experiment per-setting|multi-setting|unseen|all --out DIR``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from .paper import ExperimentConfig, run_experiments

    cfg = ExperimentConfig(seed=args.seed, shapes=tuple(args.shapes), n_settings=args.settings,
                           n_demos=args.demos, n_baseline=args.baseline, rai2014=not args.no_rai2014)
    if args.max_epochs:
        cfg.train_options["max_epochs"] = args.max_epochs
    for key in ("augment", "candidates", "row_stride", "closed_loop_rounds"):
        if getattr(args, key) is not None:
            cfg.train_options[key] = getattr(args, key)
    real = Path(args.real_data) if args.real_data else None
    command = " ".join(["reactive-dmp", *sys.argv[1:]])
    results = run_experiments(args.which, args.out, cfg, real_data_dir=real, command=command)
    print((Path(args.out) / "report.md").read_text())
    print(f"wrote {args.out}/report.md, results.json and figures in {results['elapsed_s']:.0f} s")
    return 0


def register_cli(sub: argparse._SubParsersAction) -> None:
    exp = sub.add_parser("experiment", help="the paper's experiments on the synthetic dataset")
    exp.add_argument("which", choices=["per-setting", "multi-setting", "unseen", "all"])
    exp.add_argument("--out", required=True, help="output directory for report.md, results.json, figures")
    exp.add_argument("--seed", type=int, default=0)
    exp.add_argument("--settings", type=int, default=40, help="settings per shape")
    exp.add_argument("--demos", type=int, default=15, help="demonstrations per setting")
    exp.add_argument("--baseline", type=int, default=21)
    exp.add_argument("--shapes", nargs="+", default=["sphere", "cube", "cylinder"])
    exp.add_argument("--max-epochs", type=int, default=0, help="cap LM epochs (0 = the paper's 1000)")
    exp.add_argument("--no-rai2014", action="store_true", help="skip the Rai-2014 baseline")
    exp.add_argument("--augment", type=int, help="input-noise copies of the training rows (learning default 0)")
    exp.add_argument("--candidates", type=int,
                     help="closed-loop model selection: seeds at most, for every model (default 3 for the "
                          "per-setting models, 2 for the multi-setting ones)")
    exp.add_argument("--row-stride", type=int, help="train on every k-th sample (default: auto, 3 per setting)")
    exp.add_argument("--closed-loop-rounds", type=int,
                     help="closed-loop (DAgger) rounds at most, 0 = the paper's training (default 3)")
    exp.add_argument("--real-data", metavar="DIR",
                     help="authors' data folder gsutanto_dmp_learn_obs_avoid (the one holding static_obs/) for "
                          "the 823 real samples; checked before anything runs")
    exp.set_defaults(func=_run)
