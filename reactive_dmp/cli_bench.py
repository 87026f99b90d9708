"""``reactive-dmp bench``: the benchmark suite (``bench/`` in a source checkout)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def _bench(args: argparse.Namespace) -> int:
    if not (PROJECT_ROOT / "bench" / "__main__.py").is_file():
        raise ValueError("the benchmark suite lives in bench/ of a source checkout, which this install lacks")
    return subprocess.call([sys.executable, "-m", "bench", *args.bench_args], cwd=PROJECT_ROOT)


def register_cli(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("bench", help="run the benchmark suite (python -m bench); extra arguments pass through")
    b.add_argument("bench_args", nargs=argparse.REMAINDER, help="e.g. --quick, --only core")
    b.set_defaults(func=_bench)
