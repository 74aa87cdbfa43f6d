"""The import contracts in pyproject.toml fail when the package breaks them.

Each case copies the package, breaks the copy on purpose and runs ``lint-imports`` on it: a
contract that stays KEPT for these would prove nothing.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "egcvmap_stream"
LAYERS = "Layers: the edge over the codec over the pure core"
PURE_CORE = "The pure core does no I/O"
UPDATER = "Updater: state machine over rules over parts"
REPLAY = "Replay re-runs the core, never the worker service"
SHARED = "The worker's decisions shared with replay do no I/O"

pytestmark = pytest.mark.integration  # spawns lint-imports


def copy_package(tmp_path: Path) -> Path:
    """The package and its pyproject.toml (the contracts) under ``tmp_path``."""
    shutil.copytree(PACKAGE, tmp_path / "egcvmap_stream",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pt", "static"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    """``lint-imports`` on the package under ``root`` (and only that one: PYTHONPATH is the copy)."""
    # wide enough that no contract name wraps in the report
    env = {**os.environ, "PYTHONPATH": str(root), "COLUMNS": "400"}
    return subprocess.run(
        [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
                               "sys.exit(lint_imports_command())", "--no-cache"],
        cwd=root, env=env, capture_output=True, text=True, timeout=120, check=False,
    )


def append_line(path: Path, line: str) -> None:
    path.write_text(path.read_text() + f"\n{line}\n")


def broken_contracts(result: subprocess.CompletedProcess[str]) -> set[str]:
    """The contracts the summary reports BROKEN."""
    return {name for name in (LAYERS, PURE_CORE, UPDATER, REPLAY, SHARED)
            for line in result.stdout.splitlines()
            if line.startswith(name) and line.endswith(" BROKEN")}


def test_the_unmodified_package_keeps_every_contract(tmp_path: Path) -> None:
    result = lint_imports(copy_package(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Contracts: 5 kept, 0 broken." in result.stdout


@pytest.mark.parametrize(
    ("module", "line", "broken", "reported"),
    [
        # the standard library's clock and environment: forbidden to the core, and to the
        # shared admission layer above it (an indirect import)
        ("updater/diff.py", "import time", {PURE_CORE, SHARED}, ["egcvmap_stream.updater.diff -> time"]),
        ("updater/diff.py", "import os", {PURE_CORE, SHARED}, ["egcvmap_stream.updater.diff -> os"]),
        ("geometry/points.py", "from pathlib import Path", {PURE_CORE},
         ["egcvmap_stream.geometry.points -> pathlib"]),
        # an edge module: above the updater, and zenoh through it (an indirect import); the
        # worker uses the updater's state machine, so this also reaches up inside the updater;
        # replay and the shared layer, which use the updater, would then import the worker too
        ("updater/diff.py", "import egcvmap_stream.worker.service",
         {LAYERS, PURE_CORE, UPDATER, REPLAY, SHARED},
         ["egcvmap_stream.updater is not allowed to import egcvmap_stream.worker",
          "egcvmap_stream.updater is not allowed to import zenoh",
          "egcvmap_stream.worker.service -> zenoh"]),
        # a lower layer reaching up inside the core, with no I/O involved (and a cycle through
        # the updater's parts that use tiles)
        ("tiles.py", "import egcvmap_stream.updater.diff", {LAYERS, UPDATER},
     ["egcvmap_stream.tiles is not allowed to import egcvmap_stream.updater"]),
        # two modules of one layer are independent
        ("sim/scene.py", "import egcvmap_stream.evaluation", {LAYERS},
     ["egcvmap_stream.sim is not allowed to import egcvmap_stream.evaluation"]),
        # the updater's shared configuration helpers import none of its parts back
        ("updater/config.py", "import egcvmap_stream.updater.state", {UPDATER},
         ["egcvmap_stream.updater.config is not allowed to import egcvmap_stream.updater.state"]),
        # replay takes admission and the decision format from the shared layer, not the worker
        ("replay/compare.py", "import egcvmap_stream.worker.outbox", {LAYERS, REPLAY},
         ["egcvmap_stream.replay.compare -> egcvmap_stream.worker.outbox"]),
        # the shared admission step reads no clock
        ("admission/step.py", "import time", {SHARED}, ["egcvmap_stream.admission.step -> time"]),
    ],
)
def test_a_forbidden_import_breaks_its_contract(
    tmp_path: Path, module: str, line: str, broken: set[str], reported: list[str]
) -> None:
    root = copy_package(tmp_path)
    append_line(root / "egcvmap_stream" / module, line)
    result = lint_imports(root)
    assert result.returncode == 1, result.stdout + result.stderr
    assert broken_contracts(result) == broken, result.stdout
    for text in reported:
        assert text in result.stdout, result.stdout


def test_a_module_outside_the_layers_breaks_the_contract(tmp_path: Path) -> None:
    root = copy_package(tmp_path)
    (root / "egcvmap_stream" / "unplaced.py").write_text('"""A module with no layer."""\n')
    result = lint_imports(root)
    assert result.returncode == 1, result.stdout + result.stderr
    assert broken_contracts(result) == {LAYERS}, result.stdout
    assert "egcvmap_stream.unplaced" in result.stdout


def test_every_package_directory_has_an_init() -> None:
    """The import graph skips a directory of modules without ``__init__.py``."""
    bare = [str(d.relative_to(ROOT)) for d in PACKAGE.rglob("*")
            if d.is_dir() and any(d.glob("*.py")) and not (d / "__init__.py").exists()]
    assert bare == []
