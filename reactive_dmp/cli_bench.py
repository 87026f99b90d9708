"""``reactive-dmp bench``: the benchmark suite (``bench/`` in a source checkout)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def run_suite(argv: list[str]) -> int:
    """Run ``python -m bench ARGV`` in the source checkout."""
    if not (PROJECT_ROOT / "bench" / "__main__.py").is_file():
        print("error: the benchmark suite lives in bench/ of a source checkout, which this install lacks",
              file=sys.stderr)
        return 2
    return subprocess.call([sys.executable, "-m", "bench", *_absolute_out(argv)], cwd=PROJECT_ROOT)


def _absolute_out(argv: list[str]) -> list[str]:
    """``--out DIR`` / ``--out=DIR`` made absolute against the caller's directory: the suite runs in the
    project root, where a relative DIR would otherwise land."""
    out = list(argv)
    for i, arg in enumerate(out):
        if arg == "--out" and i + 1 < len(out):
            out[i + 1] = str(Path(out[i + 1]).expanduser().resolve())
        elif arg.startswith("--out="):
            out[i] = "--out=" + str(Path(arg.split("=", 1)[1]).expanduser().resolve())
    return out


def _bench(args: argparse.Namespace) -> int:
    return run_suite(args.bench_args)


def register_cli(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help="run the benchmark suite (python -m bench); extra arguments pass through. "
                       "A full run publishes BENCHMARKS.md and bench/results.json; --quick writes bench-local/")
    b.add_argument("bench_args", nargs=argparse.REMAINDER,
                   help="e.g. --quick, --only core, --out DIR (see python -m bench --help)")
    b.set_defaults(func=_bench)
