"""``reactive-dmp train DATASET --out MODEL.json``: train a coupling model on your own demonstrations.

DATASET is a dataset folder (``manifest.json``, :func:`reactive_dmp.demos.load_dataset`) or a
reference-layout folder (``baseline/`` and numbered settings with ``endeff_trajs/*.txt``,
:func:`reactive_dmp.demos.read_reference_folder`); ``reactive-dmp demos generate --out DIR`` writes
the first to DIR and the second to DIR/reference. The obstacle-free demos fit the baseline primitive
(or ``--primitive`` takes it from a model artifact), the single-obstacle demos train the coupling term
(:func:`reactive_dmp.demos.select_training_demos`, the rule the REST training job applies), and the
model is scored on the paper's 63 unseen spheres before the artifact is written. The options are the
REST job's (``server/schemas/jobs.py``).
"""

from __future__ import annotations

import argparse
import errno
import sys
import time
from pathlib import Path
from typing import Any

from .artifacts import MAX_NAME_CHARS

ALGORITHMS = ("nn", "nn-adam", "rai2014")
#: validation warnings about the demonstrations printed before training; the rest are counted
MAX_DEMO_WARNINGS = 10


def _at_least(minimum: int):  # noqa: ANN202 - an argparse type: an integer >= minimum
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def _names(values: list[str] | None) -> str:
    return ", ".join(values) if values else "—"


def train_options(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of ``train_from_demonstrations`` the command's options give (as the REST
    job's worker maps its params: only the options given, the library's defaults otherwise)."""
    options: dict[str, Any] = {}
    for key in ("max_epochs", "restarts", "candidates", "closed_loop_rounds"):
        if getattr(args, key) is not None:
            options[key] = int(getattr(args, key))
    if args.no_fade_aware:
        options["fade_aware"] = False
    if args.no_unroll_tuning:
        options["unroll_tuning"] = False
    if args.unroll_tuning:
        if args.no_unroll_tuning:
            raise ValueError("give --no-unroll-tuning or --unroll-tuning OPTION=VALUE, not both")
        from .jsonio import parse_assignments

        try:  # the values' checks are the library's, before it trains
            options["unroll_tuning"] = parse_assignments(args.unroll_tuning)
        except ValueError as exc:
            raise ValueError(f"--unroll-tuning {exc}") from None
    return options


def cmd_train(args: argparse.Namespace) -> int:
    from .artifacts import ModelArtifact
    from .demos import read_dataset_folder, select_training_demos
    from .learning import evaluate_unseen, train_from_demonstrations

    t0 = time.perf_counter()
    out = Path(args.out)
    if out.is_dir():  # before the training, not after it
        raise IsADirectoryError(errno.EISDIR, "is a directory, not a file to write", str(out))
    for parent in out.absolute().parents:  # the first that exists must be a folder (it is created below it)
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "is not a folder to write the model into", str(parent))
            break
    primitive = None
    if args.primitive:
        try:
            primitive = ModelArtifact.load(args.primitive).primitive
        except ValueError as exc:
            raise ValueError(f"--primitive {args.primitive}: {exc}") from exc
    dataset, layout = read_dataset_folder(args.dataset)
    chosen = select_training_demos(dataset, shapes=args.shapes, settings=args.settings,
                                   baseline_settings=args.baseline_settings)
    if primitive is None and not chosen.baseline:
        free = sorted({d.setting for d in dataset.baseline()})
        which = (f" in settings {args.baseline_settings} (its obstacle-free demos are in {free})"
                 if args.baseline_settings and free else "")
        raise ValueError(f"{args.dataset}: no baseline (obstacle-free) demonstrations{which} and no --primitive "
                         "to take the baseline primitive from")
    if not chosen.demos:
        avoid = dataset.with_obstacles()
        have = (f"; it has shapes {sorted({d.shape for d in avoid})} in settings "
                f"{list(dict.fromkeys(d.setting for d in avoid))}") if avoid else "; it has none"
        several = (f"; {chosen.n_multi_obstacle} match but have several obstacles, and the coupling term is learned "
                   "from demonstrations with one obstacle each") if chosen.n_multi_obstacle else ""
        given = [f"--{key} {' '.join(values)}" for key, values in (("shapes", args.shapes), ("settings", args.settings))
                 if values]
        match = f" match {' '.join(given)}" if given else ""
        raise ValueError(f"{args.dataset}: no single-obstacle avoidance demonstrations{match}{several}{have}")
    baseline = [] if primitive is not None else chosen.baseline  # with --primitive none is used
    demos = chosen.demos
    # what validation found suspicious but usable (a REST upload answers with the same), before training
    found = [w for d in (*baseline, *demos) for w in d.meta.get("warnings", []) if isinstance(w, str)]
    for w in found[:MAX_DEMO_WARNINGS]:
        print(f"warning: {w}", file=sys.stderr)
    if len(found) > MAX_DEMO_WARNINGS:
        print(f"warning: and {len(found) - MAX_DEMO_WARNINGS} more about the demonstrations", file=sys.stderr)
    if args.preprocess:  # raw captures: the reference preprocessing first (trim, resample, low-pass), as a job's
        from .demos import preprocess

        baseline, demos = [preprocess(d) for d in baseline], [preprocess(d) for d in demos]
    suffix = f"-{args.algorithm}-seed{args.seed}"  # the folder's name shortened so the whole fits an artifact
    name = args.name or Path(args.dataset).resolve().name[:MAX_NAME_CHARS - len(suffix)] + suffix
    artifact = train_from_demonstrations(baseline, demos, algorithm=args.algorithm, seed=args.seed,
                                         name=name, progress=not args.no_progress, primitive=primitive,
                                         **train_options(args))
    unseen = evaluate_unseen(artifact)
    artifact.metrics = {**artifact.metrics, "unseen": unseen}
    artifact.training = {
        **artifact.training, "skipped_multi_obstacle_demos": chosen.n_multi_obstacle,
        "dataset": {"path": str(args.dataset), "layout": layout, "shapes": args.shapes, "settings": args.settings,
                    "baseline_settings": args.baseline_settings},
        "primitive_from": str(args.primitive) if args.primitive else "fit to the baseline demonstrations",
    }
    artifact.save(out)
    print(summary(artifact, layout=layout, n_baseline=len(baseline), n_demos=len(chosen.demos),
                  n_skipped=chosen.n_multi_obstacle, primitive_from=args.primitive, out=out,
                  seconds=time.perf_counter() - t0))
    return 0


def _vec(v: Any) -> str:
    return "[" + ", ".join(f"{float(x):.4f}" for x in v) + "]"


def summary(artifact: Any, *, layout: str, n_baseline: int, n_demos: int, n_skipped: int,
            primitive_from: str | None, out: Path, seconds: float) -> str:
    """The command's report of a trained artifact (a few lines)."""
    m, t, p = artifact.metrics, artifact.training, artifact.primitive
    data = t.get("data", {})
    lines = [f"trained {artifact.name!r} ({t.get('algorithm')}, seed {t.get('seed')}) from a {layout} folder "
             f"in {seconds:.1f} s",
             f"demos: {n_baseline} baseline, {n_demos} avoidance (settings {_names(data.get('settings'))}; "
             f"shapes {_names(data.get('shapes'))}), {n_skipped} skipped (several obstacles)"]
    source = f"from {primitive_from}" if primitive_from else f"fit to the {n_baseline} baseline demos"
    lines.append(f"primitive ({source}): start {_vec(p.start)} m, goal {_vec(p.goal)} m, "
                 f"duration {p.duration:.3f} s")
    nmse = [f"{part} {' '.join(f'{x:.4f}' for x in m[f'nmse_{part}'])}" for part in ("train", "test")
            if m.get(f"nmse_{part}") is not None]
    lines.append(f"NMSE (x y z): {'; '.join(nmse)}")
    check = m.get("closed_loop")
    if check is None:
        lines.append(f"closed loop on the training settings: not run ({t.get('algorithm')} has no closed-loop "
                     "selection)")
    elif check.get("passed"):
        lines.append(f"closed loop on the training settings: passed (clearance min {check['clearance_min']:.3f} m, "
                     f"goal max {check['goal_max']:.3f} m)")
    else:
        failed = check.get("failed_settings")
        n = int(check.get("n_failed", 0))
        lines.append(f"closed loop on the training settings: FAILED on {n} setting{'s' if n != 1 else ''}"
                     + (f" ({', '.join(failed)})" if failed else "")
                     + f", clearance min {check['clearance_min']:.3f} m, goal max {check['goal_max']:.3f} m")
    u = m["unseen"]
    lines.append(f"unseen spheres: {u['hits']}/63 hits, closest d_n {u['obstacle_distance_min']:.3f}, "
                 f"goal distance mean {u['goal_distance_mean']:.3f} m, max {u['goal_distance_max']:.3f} m")
    lines.append(f"wrote {out}")
    lines += [f"warning: {w}" for w in t.get("warnings", [])]
    from .learning import misses_goal

    miss = misses_goal({**u, "reach_m": p.amplitude})
    if miss is not None:  # the rule by which a REST job's if_better never activates such a model
        lines.append(f"warning: on the unseen spheres {miss}: the coupling term steers the plans away from the "
                     "goal; a job with activate 'if_better' would not activate this model")
    return "\n".join(lines)


def _model_name(value: str) -> str:
    if not value.strip() or len(value) > MAX_NAME_CHARS:
        raise argparse.ArgumentTypeError(f"must be 1 to {MAX_NAME_CHARS} characters, got {len(value)}")
    return value


def register_cli(sub: argparse._SubParsersAction) -> None:
    tr = sub.add_parser("train", help="train a coupling model on your own demonstrations",
                        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    tr.add_argument("dataset", metavar="DATASET",
                    help="dataset folder (manifest.json) or reference-layout folder (baseline/, 1/, 2/, ...)")
    tr.add_argument("--out", required=True, metavar="MODEL.json", help="the model artifact to write")
    tr.add_argument("--algorithm", choices=ALGORITHMS, default="nn",
                    help="nn: Levenberg-Marquardt (the paper's); nn-adam: first-order; rai2014 (default nn)")
    tr.add_argument("--seed", type=_at_least(0), default=0, help="makes the training repeatable (default 0)")
    tr.add_argument("--shapes", nargs="+", metavar="SHAPE",
                    help="avoidance demos' obstacle shapes to train on (sphere, cube, box, cylinder, points; "
                         "default all)")
    tr.add_argument("--settings", nargs="+", metavar="SETTING",
                    help="avoidance settings to train on (default all)")
    tr.add_argument("--baseline-settings", nargs="+", metavar="SETTING",
                    help="settings of the obstacle-free demos that form the baseline (default all)")
    tr.add_argument("--primitive", metavar="MODEL.json",
                    help="take the baseline primitive from this model artifact instead of fitting it")
    tr.add_argument("--max-epochs", type=_at_least(1), help="epochs per training at most (default: the library's)")
    tr.add_argument("--restarts", type=_at_least(1), help="trainings per seed at most (default: the library's)")
    tr.add_argument("--candidates", type=_at_least(1),
                    help="closed-loop selection: seeds tried at most (default: the library's, 2)")
    tr.add_argument("--closed-loop-rounds", type=_at_least(0),
                    help="closed-loop data aggregation (DAgger) rounds at most; 0 = the paper's training "
                         "(default: the library's, 3)")
    tr.add_argument("--no-fade-aware", action="store_true",
                    help="train on the paper's targets, not on ones compensated for the post-processing's fade")
    tr.add_argument("--no-unroll-tuning", action="store_true",
                    help="keep the fitted net as it is where it fails the closed-loop check (no gradient steps "
                         "through its own unroll)")
    tr.add_argument("--unroll-tuning", action="append", default=[], metavar="OPTION=VALUE",
                    help="an option of the unroll tuning (reactive_dmp.training.unroll_tuning.UnrollTuning), the "
                         "value as JSON, e.g. steps=100, patience=2, surface_margin=null (no true-surface term); "
                         "repeatable")
    tr.add_argument("--name", type=_model_name,
                    help=f"the model's name, at most {MAX_NAME_CHARS} characters (default DATASETNAME-ALGORITHM-seedN)")
    tr.add_argument("--preprocess", action="store_true",
                    help="apply the reference preprocessing to every demonstration first (trim the still ends, "
                         "resample to 300 Hz, zero-phase low-pass): for raw captures")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=cmd_train)
