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
    return subprocess.call([sys.executable, "-m", "bench", *argv], cwd=PROJECT_ROOT)


def _bench(args: argparse.Namespace) -> int:
    return run_suite(args.bench_args)


def register_cli(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help="run the benchmark suite (python -m bench); extra arguments pass through. "
                       "A full run publishes BENCHMARKS.md and bench/results.json; --quick writes bench-local/")
    b.add_argument("bench_args", nargs=argparse.REMAINDER,
                   help="e.g. --quick, --only core, --out DIR (see python -m bench --help)")
    b.set_defaults(func=_bench)
