"""Running ``egcvmap`` subcommands as real processes and reading their ready lines."""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

from egcvmap_stream.services import ChildService

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class Service(ChildService):
    """A child ``python -m <module> ...`` (the CLI by default) run from the repository root."""

    def __init__(self, args: Sequence[str], module: str = "egcvmap_stream.cli",
                 env: dict[str, str] | None = None) -> None:
        super().__init__(args, module=module, cwd=Path(ROOT), env=env)


def endpoint_from(line_match: re.Match[str]) -> str:
    return line_match.group(1).split()[0]
