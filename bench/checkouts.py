"""Running one of the bench scripts' ``--measure`` passes in another checkout of the package.

A comparison imports each checkout in a subprocess of its own (``PYTHONPATH`` set to it), so
that the two builds' modules and compiled kernels never meet in one process; the pass prints
its figures as one JSON line, the last of its output.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def measure_in(tree: Path, script: Path, args: Sequence[str]) -> dict[str, Any]:
    """``script --measure *args`` with ``tree`` first on the import path; its JSON line."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, str(script), "--measure", *args], env=env, capture_output=True,
                         text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"error: measuring {tree} failed:\n{out.stderr.strip()}")
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def add_comparison_options(parser: argparse.ArgumentParser, rounds: int) -> None:
    """``--base`` and the simulated scenes both checkouts stream (``bench_hotpaths.scene_batches``)."""
    parser.add_argument("--base", type=Path, help="a checkout of the commit to compare with")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--trips", type=int, default=24)
    parser.add_argument("--seed", type=int, default=1_000_000)
    parser.add_argument("--rounds", type=int, default=rounds, help="alternating runs of each checkout")


def base_checkout(args: argparse.Namespace) -> Path:
    """``--base``, resolved; exits with a one-line error unless it holds the package."""
    if args.base is None or not (args.base / "egcvmap_stream").is_dir():
        raise SystemExit("error: --base: a checkout holding egcvmap_stream/ is required")
    base: Path = args.base.resolve()
    return base
