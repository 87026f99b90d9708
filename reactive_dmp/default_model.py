"""The recipe of the shipped default model (``models/default.json``), so anyone can rebuild it.

``reactive-dmp models build-default --out models/default.json`` trains the neural coupling term on
the synthetic demonstrator's dataset (seed 0: baseline primitive from its 21 baseline reaches; the
avoidance demonstrations of every shape's settings), scores it on the paper's 63 unseen spheres
and writes the artifact with those numbers on its card.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from .artifacts import ModelArtifact
from .demos.synthetic import DemonstratorConfig, generate_baseline, generate_setting
from .learning import baseline_primitive, evaluate_unseen, train_from_demonstrations

DEFAULT_RECIPE: dict[str, Any] = {
    "seed": 0, "shapes": ("sphere", "cube", "cylinder"), "n_settings": 40, "n_demos": 15, "row_stride": "auto",
    "augment": 0, "candidates": 1, "closed_loop_rounds": 3, "max_epochs": 300, "restarts": 1,
    # the shipped model predates the unroll tuning (reactive_dmp.training.unroll_tuning): off, so that this
    # recipe rebuilds it
    "unroll_tuning": False,
    # and the demonstrations it was trained on: synthetic/4's detour preference (the defaults since
    # synthetic/5 pass more obstacles over the top)
    "demonstrator": {"sideways_cost": 0.15, "under_cost": 0.6},
}


def build_default_model(out: str | Path, *, progress: bool = True, **overrides: Any) -> ModelArtifact:
    """Train, evaluate and write the default model; ``overrides`` change :data:`DEFAULT_RECIPE`."""
    recipe = {**DEFAULT_RECIPE, **overrides}
    t0 = time.perf_counter()
    config = DemonstratorConfig.from_options(recipe["demonstrator"])
    base = generate_baseline(seed=recipe["seed"], config=config)
    primitive = baseline_primitive(base)
    demos = [d for shape in recipe["shapes"] for i in range(recipe["n_settings"])
             for d in generate_setting(shape, i, seed=recipe["seed"], n_demos=recipe["n_demos"], config=config)]
    art = train_from_demonstrations(base, demos, seed=recipe["seed"], primitive=primitive, progress=progress,
                                    name="default-synthetic-nn", row_stride=recipe["row_stride"],
                                    augment=recipe["augment"], candidates=recipe["candidates"],
                                    closed_loop_rounds=recipe["closed_loop_rounds"],
                                    max_epochs=recipe["max_epochs"], restarts=recipe["restarts"],
                                    unroll_tuning=recipe["unroll_tuning"])
    art.metrics["unseen"] = evaluate_unseen(art)
    art.training["recipe"] = {k: list(v) if isinstance(v, tuple) else v for k, v in recipe.items()}
    art.training["build_seconds"] = time.perf_counter() - t0
    art.save(out)
    return art


def _cmd(args: argparse.Namespace) -> int:
    art = build_default_model(args.out, n_demos=args.demos, n_settings=args.settings)
    u = art.metrics["unseen"]
    print(f"wrote {args.out}: unseen spheres hits {u['hits']}/63, min d_n {u['obstacle_distance_min']:.3f}, "
          f"goal max {u['goal_distance_max']:.3f} m; closed loop on training settings "
          f"{art.metrics.get('closed_loop', {})}; {art.training['build_seconds']:.0f} s")
    return 0


def register_cli(sub: argparse._SubParsersAction) -> None:
    models = sub.add_parser("models", help="model artifacts")
    msub = models.add_subparsers(dest="what", required=True)
    b = msub.add_parser("build-default", help="train the shipped default model from the synthetic dataset")
    b.add_argument("--out", default="models/default.json")
    b.add_argument("--demos", type=int, default=DEFAULT_RECIPE["n_demos"], help="demonstrations per setting")
    b.add_argument("--settings", type=int, default=DEFAULT_RECIPE["n_settings"], help="settings per shape")
    b.set_defaults(func=_cmd)
