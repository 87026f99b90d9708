"""The ``reactive-dmp`` command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .coupling import write_json_atomic


def _table(rows: list[tuple[str, dict]], columns: list[tuple[str, str, str]]) -> str:
    head = ["model".ljust(28)] + [title.rjust(12) for _, title, _ in columns]
    lines = [" ".join(head), "-" * len(" ".join(head))]
    for name, values in rows:
        cells = []
        for key, _, fmt in columns:
            v = values.get(key)
            cells.append(("—" if v is None else format(v, fmt)).rjust(12))
        lines.append(" ".join([name.ljust(28), *cells]))
    return "\n".join(lines)


UNSEEN_COLUMNS = [
    ("goal_distance_mean", "goal mean m", ".3f"),
    ("goal_distance_max", "goal max m", ".3f"),
    ("obstacle_distance_mean", "obst mean", ".3f"),
    ("obstacle_distance_min", "obst min", ".3f"),
    ("hits", "hits/63", "d"),
]


def cmd_reproduce_unseen(args: argparse.Namespace) -> int:
    from .coupling import NeuralCoupling, load_authors_network
    from .dmp import load_authors_primitive
    from .experiments.unseen import PAPER_TABLE_III, run_unseen
    from .paper_setup import is_authors_setup

    primitive = load_authors_primitive(args.primitive)
    from .postprocess import PostProcessing

    model = NeuralCoupling(load_authors_network(args.network)) if args.network else None
    paper_post = PostProcessing.paper()
    result = run_unseen(primitive, model, post=paper_post)
    summary = result.summary()
    label = f"ours: {'NN ' + Path(args.network).name if args.network else 'Initial (no coupling)'}"
    rows = [(label, summary)]
    if model is not None:  # this project's default post-processing adds the return pull past the obstacle
        rows.append(("ours + return pull", run_unseen(primitive, model).summary()))
    authors_reach = is_authors_setup(primitive.start, primitive.goal, primitive.duration)
    if authors_reach:
        paper = PAPER_TABLE_III["cylinder" if args.network else "initial"]
        rows.append(("paper: cylinder-trained NN" if args.network else "paper: Initial", paper))
    checked = check = None
    if args.plan_check:
        from .planning import PlanCheck

        check = PlanCheck()
        checked = run_unseen(primitive, model, check=check, post=paper_post)
        rows.append(("ours + plan check", checked.summary()))
    print("Unseen settings (63 spheres, r = 0.05 m), paper Table III columns")
    print(_table(rows, UNSEEN_COLUMNS))
    if not authors_reach:
        print("(no paper row: the paper's numbers are for the authors' reach, and this primitive's start, goal "
              "or duration differ from it)")
    worst = int(result.min_distance.argmin())
    print(f"closest approach: setting {worst + 1} (counting from 1), d_n = {result.min_distance[worst]:.3f}")
    if args.json:
        data = result.to_json_dict()
        if checked is not None:  # the checked run beside the plain one: its summary and per-setting rows
            data["plan_check"] = {"gains": list(check.gains), "margin": check.margin, **checked.to_json_dict()}
        write_json_atomic(args.json, data)
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reactive-dmp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    rep = sub.add_parser("reproduce", help="reproduce the paper's numbers from the authors' own models")
    rep_sub = rep.add_subparsers(dest="what", required=True)
    unseen = rep_sub.add_parser("unseen", help="the unseen-settings experiment (Table III)")
    unseen.add_argument("--primitive", required=True, help="authors' primitive directory (prim1/)")
    unseen.add_argument("--network", help="network directory in the authors' export format")
    unseen.add_argument("--json", help="write every number to this JSON file (summary, settings; with --plan-check "
                                       "also plan_check: the checked run's gains, margin, summary and settings)")
    unseen.add_argument("--plan-check", action="store_true",
                        help="add a row with the plan-time clearance check (reactive_dmp.planning.checked_rollout)")
    unseen.set_defaults(func=cmd_reproduce_unseen)

    from . import cli_extra

    cli_extra.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:  # every further argument belongs to the suite (python -m bench)
        from .cli_bench import run_suite

        return run_suite(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.filename is None:  # not about a path the user gave: a bug or the machine, keep the traceback
            raise
        print(f"error: {os_error_message(exc)}", file=sys.stderr)
        return 2


def os_error_message(exc: OSError) -> str:
    """``PATH: reason`` for an OS error about a path (e.g. ``out.json: Is a directory``)."""
    where = str(exc.filename) if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
    return f"{where}: {exc.strerror or exc}"


if __name__ == "__main__":
    raise SystemExit(main())
