"""Stream a simulated fleet: ``python -m workers.fleet --connect EP --seed S [egcvmap fleet options]``."""

from __future__ import annotations

import sys

from egcvmap_stream.cli import main as cli_main


def main() -> int:
    return cli_main(["fleet", *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
