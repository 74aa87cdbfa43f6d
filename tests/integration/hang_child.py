"""A CLI child that ignores SIGTERM and never ends: what a service hung at shutdown looks like."""

from __future__ import annotations

import argparse
import signal
import sys
import time

from egcvmap_stream import cli


def _hang(args: argparse.Namespace) -> int:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print("hanging", flush=True)
    while True:
        time.sleep(0.05)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    parser.add_argument("-v", "--verbose", action="count", default=0)
    parser.set_defaults(func=_hang)
    return parser


if __name__ == "__main__":
    cli.build_parser = _parser  # the real entry point, with a command that hangs
    sys.exit(cli.main([]))
