"""Every script in bench/, experiments/ and tools/ still runs: each one's ``--smoke`` run exits 0.

A smoke run is a seconds-long pass through the script's code paths with tiny sizes (the
values each script names in its ``--help``); its figures mean nothing. Scripts are found by
listing the folder, so a new script without ``--smoke`` fails here.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("bench", "experiments", "tools")
SCRIPTS = sorted(
    p for f in FOLDERS for p in (ROOT / f).glob("*.py") if "__main__" in p.read_text()  # not the helpers
)


def test_the_folder_holds_scripts() -> None:
    assert len(SCRIPTS) >= 20


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_smoke_run_exits_zero(script: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    done = subprocess.run(
        [sys.executable, str(script), "--smoke"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, f"{script.name} --smoke exited {done.returncode}:\n{done.stderr[-3000:]}"
    assert done.stdout.strip(), f"{script.name} --smoke printed nothing"
