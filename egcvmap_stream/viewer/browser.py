"""Headless chromium for the view's browser tests and benchmarks (Python Playwright).

Uses the system chromium (Debian's ``/usr/bin/chromium``, or ``$EGCVMAP_CHROMIUM``); the
Playwright wheel brings its own driver, so nothing is downloaded. ``playwright`` is a test
dependency and is imported only here.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

#: Keep the browser off the network and off the GPU (headless CI machines).
CHROMIUM_ARGS: tuple[str, ...] = (
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync",
)


def find_chromium() -> Path | None:
    """The chromium executable to drive, or ``None`` when there is none."""
    for candidate in (os.environ.get("EGCVMAP_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium")):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return Path(candidate)
    return None


def launch(playwright: Any, executable: Path | None = None) -> Any:
    """A headless chromium ``Browser`` from a started ``sync_playwright()``."""
    path = executable or find_chromium()
    if path is None:
        raise FileNotFoundError("no chromium executable (install Debian's chromium or set EGCVMAP_CHROMIUM)")
    return playwright.chromium.launch(executable_path=str(path), headless=True, args=list(CHROMIUM_ARGS))
