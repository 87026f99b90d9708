"""Subcommands that belong to other parts of the project (demos, experiments, simulation, service).

Each registers lazily so ``reactive-dmp --help`` stays fast and the core works without them.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # noqa: SLF001
    """Add the optional subcommands to the parser."""
