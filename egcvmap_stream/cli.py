"""The ``egcvmap`` command line: one subcommand per module under ``egcvmap_stream.commands``.

Each command module exposes ``register(subparsers)``, which adds its parser and sets
``func`` (taking the parsed namespace, returning an exit code). Imports stay lazy inside
each command so ``egcvmap --help`` is fast. Errors a user causes while a command runs (a
session that cannot open, Ctrl-C) end it with one line (``commands.options.failure_line``),
not a traceback: exit 1, or 130 for Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import importlib
import io
import logging
import signal
import sys
from collections.abc import Sequence

from egcvmap_stream import __version__
from egcvmap_stream.commands.options import INTERRUPTED_EXIT, DefaultsHelpFormatter, failure_line

#: Command modules, in the order ``--help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "demo",
    "router",
    "record",
    "eval",
    "fuse_dataset",
    "worker",
    "fleet",
    "replay",
    "simulate",
    "plot_scene",
    "train",
    "view",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="egcvmap",
        description="Streaming, incremental fusion of crowdsourced vectorized maps.",
    )
    parser.add_argument("--version", action="version", version=f"egcvmap-stream {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"egcvmap_stream.commands.{name}")
        module.register(subparsers)
    for command in subparsers.choices.values():
        command.formatter_class = DefaultsHelpFormatter
    return parser


def _stacks_on_sigusr1() -> None:
    """SIGUSR1 prints every thread's stack to the process's standard error: what a hung
    service waits on (``ChildService.stop`` sends it before a kill)."""
    stream = sys.__stderr__
    if not hasattr(signal, "SIGUSR1") or stream is None:
        return
    # without a real file descriptor to write to (a captured stream), there is nothing to do
    with contextlib.suppress(OSError, ValueError, io.UnsupportedOperation):
        faulthandler.register(signal.SIGUSR1, file=stream, all_threads=True)


#: zenoh's receive pool for this process (its default is 2 threads, for every link together).
#: A receive task that waits (BLOCK) for room toward a slow destination holds its thread, so
#: under a flood two flooding links took both and the other links' samples, queries and
#: replies waited, whatever their priority (``bench/bench_flood.py``: acknowledged batches
#: and the metrics query timed out at 2, all got through at 8). ``ZENOH_RUNTIME`` overrides it.
ZENOH_RUNTIME = "(rx: (worker_threads: 8))"


def _zenoh_process_settings() -> None:
    """Before any session opens: zenoh's receive pool (``ZENOH_RUNTIME``), and its own errors
    (a transport it closes, a listener it cannot open) printed on standard error, which it
    otherwise drops unseen; ``RUST_LOG`` sets another level (``warn``, ``zenoh=debug``). Plain
    text unless standard error is a terminal."""
    import os

    import zenoh

    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)  # read when zenoh's runtime starts
    if not sys.stderr.isatty():
        os.environ.setdefault("NO_COLOR", "1")  # read by zenoh's log formatter
    zenoh.init_log_from_env_or("error")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _stacks_on_sigusr1()
    _zenoh_process_settings()
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (KeyboardInterrupt, Exception) as exc:
        line = failure_line(exc, args)
        if line is None:
            raise
        print(f"egcvmap {args.command}: {line}", file=sys.stderr, flush=True)
        return INTERRUPTED_EXIT if isinstance(exc, KeyboardInterrupt) else 1


if __name__ == "__main__":
    sys.exit(main())
