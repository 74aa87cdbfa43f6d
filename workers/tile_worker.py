"""Run a tile worker: ``python -m workers.tile_worker [egcvmap worker options]``."""

from __future__ import annotations

import sys

from egcvmap_stream.cli import main as cli_main


def main() -> int:
    return cli_main(["worker", *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
