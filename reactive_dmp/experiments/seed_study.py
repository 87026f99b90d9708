"""Seed study: the multi-setting and unseen-settings results of one dataset over several training seeds.

The network training is chaotic. Two trainings that differ only in floating-point rounding (the same
Levenberg-Marquardt system solved by Cholesky instead of LU) end in different nets, and the nets'
hits on the 63 unseen spheres differ as much as those of two seeds do. One seed's Table III is then
one draw. This study trains each shape's multi-setting model (:func:`.paper.multi_setting`, the
experiment's options) once per training seed on the same demonstrations, scores it as Tables II and
III do (Table III also with the plan check, :func:`reactive_dmp.planning.checked_rollout`), and prints
one row per shape and seed plus the median and range over the seeds.

Run: ``python -m reactive_dmp.experiments.seed_study --seeds 0,1,2,3 [--data-seed 0] [--settings 40]
[--demos 15] [--shapes sphere cube cylinder] [--set OPTION=VALUE ...] [--demonstrator OPTION=VALUE ...]
[--json FILE] [--save-models DIR]``; ``--set`` passes a training option of
:func:`reactive_dmp.learning.train_from_demonstrations` to the multi-setting models and ``--demonstrator``
an option of :class:`reactive_dmp.demos.synthetic.DemonstratorConfig` to the dataset (values are read as JSON where
they parse, else as strings), to compare a variant over the same seeds. ``--save-models`` keeps every
trained model as an artifact ``DIR/{shape}-seed{seed}.json``, to study the seeds' nets further (their
unrolls, ensembles) without training them again.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..demos.synthetic import DemonstratorConfig, generate_dataset
from ..jsonio import parse_assignments
from ..learning import baseline_primitive
from ..planning import PlanCheck
from .paper import ExperimentConfig, Progress, multi_setting
from .unseen import run_unseen

#: Per shape and seed: what the study reports (Table II's training-setting row, Table III's row).
COLUMNS = ("multi_hits", "multi_goal_max_m", "unseen_hits", "unseen_d_n_min", "unseen_goal_max_m", "train_s",
           "checked_unseen_hits", "checked_unseen_goal_max_m", "multi_true_shape_hits", "multi_clearance_min_m",
           "unseen_hits_without_pull", "unseen_goal_max_without_pull_m")


def seed_study(seeds: list[int], cfg: ExperimentConfig | None = None, progress: Progress | None = print, *,
               demonstrator: dict[str, Any] | None = None, models_dir: str | Path | None = None) -> dict[str, Any]:
    """Train and score every shape's multi-setting model for each training seed on one dataset
    (generated with ``cfg.seed`` and the :class:`DemonstratorConfig` options ``demonstrator``); with
    ``models_dir``, each model is also saved there as ``{shape}-seed{seed}.json``.
    Returns ``{"rows": [...], "summary": {shape: {column: {median, min, max}}}, ...}``; a row holds the
    shape, the seed and :data:`COLUMNS`."""
    if not seeds:
        raise ValueError("need at least one training seed")
    cfg = cfg or ExperimentConfig()
    demonstrator = dict(demonstrator or {})
    dataset = generate_dataset(seed=cfg.seed, shapes=cfg.shapes, n_settings=cfg.n_settings, n_demos=cfg.n_demos,
                               n_baseline=cfg.n_baseline, config=DemonstratorConfig(**demonstrator))
    primitive = baseline_primitive(dataset.baseline())
    if models_dir is not None:
        Path(models_dir).mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for seed in seeds:
        ms = multi_setting(dataset, primitive, replace(cfg, seed=int(seed)))
        for shape, table in ms["shapes"].items():
            ours, art = table["Unrolled"], ms["models"][shape]
            if models_dir is not None:
                art.save(Path(models_dir) / f"{shape}-seed{int(seed)}.json")
            model = art.coupling_model()
            result = run_unseen(primitive, model)
            u = result.summary()
            c = run_unseen(primitive, model, check=cfg.plan_check or PlanCheck()).summary()
            # the same net without the post-processing's return pull (the training never uses it)
            bare = run_unseen(primitive, model, post=replace(art.post_processing, return_past_obstacle=False)).summary()
            rows.append({"shape": shape, "seed": int(seed), "multi_hits": ours["hits"],
                         # by the true shapes (not the paper's measure): a tall cylinder's ends lie
                         # outside its virtual sphere
                         "multi_true_shape_hits": ours["true_shape_hits"],
                         "multi_clearance_min_m": ours["clearance_min_m"],
                         "multi_goal_max_m": ours["goal_distance_max"], "unseen_hits": u["hits"],
                         "unseen_d_n_min": u["obstacle_distance_min"], "unseen_goal_max_m": u["goal_distance_max"],
                         "train_s": table["train_s"], "checked_unseen_hits": c["hits"],
                         "checked_unseen_goal_max_m": c["goal_distance_max"],
                         "unseen_hits_without_pull": bare["hits"],
                         "unseen_goal_max_without_pull_m": bare["goal_distance_max"],
                         # which of the 63 (counting from 1, as the reference) were hit: where a variant fails
                         "unseen_hit_settings": (np.flatnonzero(result.hits) + 1).tolist()})
            if progress:
                progress(f"seed {seed} {shape}: training-setting hits {ours['hits']}, unseen hits {u['hits']} "
                         f"({c['hits']} with the plan check), "
                         f"{table['train_s']:.1f} s")
    summary = {}
    for shape in dict.fromkeys(r["shape"] for r in rows):
        mine = [r for r in rows if r["shape"] == shape]
        summary[shape] = {c: {"median": float(np.median([r[c] for r in mine])), "min": float(min(r[c] for r in mine)),
                              "max": float(max(r[c] for r in mine))} for c in COLUMNS if all(c in r for r in mine)}
    return {"data_seed": cfg.seed, "seeds": [int(s) for s in seeds], "multi_setting_options": cfg.multi_setting_options,
            "demonstrator_options": demonstrator, "rows": rows, "summary": summary}


def _m(value: float | None) -> str:
    return "—" if value is None else f"{value:.3f}"


def study_markdown(study: dict[str, Any]) -> str:
    """The rows and the per-shape median [min, max] as a Markdown table, after the training options."""
    options = study.get("multi_setting_options")
    demonstrator = study.get("demonstrator_options")
    head = ("| shape | seed | hits, own training settings | goal max (m) | unseen hits | unseen d_n min "
            "| unseen goal max (m) | training (s) | unseen hits, plan check | unseen goal max, plan check (m) "
            "| true-shape hits, own training settings | true-shape clearance min there (m) "
            "| unseen hits, no return pull | unseen goal max, no return pull (m) |")
    if options:
        head = f"Multi-setting training options: `{json.dumps(options, sort_keys=True)}`\n\n" + head
    if demonstrator:
        head = f"Demonstrator options: `{json.dumps(demonstrator, sort_keys=True)}`\n\n" + head
    lines = [head, "|" + "---|" * 14]
    for r in study["rows"]:
        # a study written before the true-shape columns has none: a dash
        clear = r.get("multi_clearance_min_m")
        lines.append(f"| {r['shape']} | {r['seed']} | {r['multi_hits']} | {r['multi_goal_max_m']:.3f} | "
                     f"{r['unseen_hits']} | {r['unseen_d_n_min']:.3f} | {r['unseen_goal_max_m']:.3f} | "
                     f"{r['train_s']:.1f} | {r['checked_unseen_hits']} | {r['checked_unseen_goal_max_m']:.3f} | "
                     f"{r.get('multi_true_shape_hits', '—')} | {'—' if clear is None else f'{clear:.3f}'} | "
                     f"{r.get('unseen_hits_without_pull', '—')} | {_m(r.get('unseen_goal_max_without_pull_m'))} |")
    for shape, s in study["summary"].items():
        cells = [f"{s[c]['median']:.3g} [{s[c]['min']:.3g}, {s[c]['max']:.3g}]" if c in s else "—" for c in COLUMNS]
        lines.append(f"| {shape} | median [min, max] | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0,1,2,3", help="comma-separated training seeds")
    ap.add_argument("--data-seed", type=int, default=0, help="the synthetic dataset's seed")
    ap.add_argument("--settings", type=int, default=40)
    ap.add_argument("--demos", type=int, default=15)
    ap.add_argument("--shapes", nargs="+", default=["sphere", "cube", "cylinder"])
    ap.add_argument("--set", action="append", default=[], metavar="OPTION=VALUE",
                    help="a training option for the multi-setting models, e.g. closed_loop_stiffness=2 (repeatable)")
    ap.add_argument("--demonstrator", action="append", default=[], metavar="OPTION=VALUE",
                    help="a DemonstratorConfig option for the dataset, e.g. detour_profile=submovement (repeatable)")
    ap.add_argument("--json", help="also write the study to this file")
    ap.add_argument("--save-models", metavar="DIR",
                    help="also save every trained model in DIR ({shape}-seed{seed}.json)")
    args = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")

    def parse(items: list[str], flag: str) -> dict[str, Any]:
        try:
            return parse_assignments(items)
        except ValueError as e:
            ap.error(f"{flag} {e}")

    options = parse(args.set, "--set")
    demonstrator = parse(args.demonstrator, "--demonstrator")
    try:
        DemonstratorConfig.from_options(demonstrator)
    except ValueError as e:
        ap.error(f"--demonstrator: {e}")
    defaults = ExperimentConfig().multi_setting_options
    cfg = ExperimentConfig(seed=args.data_seed, shapes=tuple(args.shapes), n_settings=args.settings,
                           n_demos=args.demos, multi_setting_options={**defaults, **options})
    t0 = time.perf_counter()
    study = seed_study(seeds, cfg, demonstrator=demonstrator, models_dir=args.save_models)
    print(study_markdown(study))
    print(f"\n{len(seeds)} seeds in {time.perf_counter() - t0:.0f} s" + (f", options {options}" if options else ""))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(study, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
