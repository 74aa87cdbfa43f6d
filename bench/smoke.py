"""``--smoke`` for the scripts in bench/: a seconds-long run through every code path.

A smoke run prints figures of no meaning; it exists so that a script that no longer runs
fails the test suite (``tests/test_bench_smoke.py`` runs every script with ``--smoke``)
instead of rotting until someone needs its figures. Each script names the option values
its smoke run uses, and they are shown in its ``--help``.
"""

from __future__ import annotations

import argparse
import atexit
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

SCRATCH = "<scratch>"
"""A smoke value standing for a fresh temporary directory (for options naming output places)."""


def add_smoke_flag(parser: argparse.ArgumentParser, **values: Any) -> None:
    """Add ``--smoke``, which sets each named option (its ``dest``) to the given value."""
    shown = ", ".join(f"{name}={value}" for name, value in values.items())
    parser.add_argument(
        "--smoke",
        action="store_true",
        help=f"a seconds-long run through every code path, figures meaningless ({shown})",
    )
    parser.set_defaults(smoke_values=values)


def parse_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> argparse.Namespace:
    """``parser.parse_args``, then the smoke values when ``--smoke`` was given."""
    args = parser.parse_args(argv)
    if args.smoke:
        for name, value in args.smoke_values.items():
            if value == SCRATCH:
                value = Path(tempfile.mkdtemp(prefix="egcvmap-smoke-"))
                atexit.register(shutil.rmtree, value, True)
            setattr(args, name, value)
    return args
