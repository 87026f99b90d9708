"""``python -m bench``: run the benchmark suite (see :mod:`bench.suite`)."""

from __future__ import annotations

import sys

from bench.suite import main as _suite_main


def main(argv: list[str] | None = None) -> int:
    """Entry point for ``python -m bench`` and ``reactive-dmp bench``; returns the exit status."""
    return _suite_main(argv)


if __name__ == "__main__":
    sys.exit(main())
