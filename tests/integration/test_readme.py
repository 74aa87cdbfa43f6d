"""Every Python snippet in the README runs, against a real embedded worker on loopback."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from egcvmap_stream.services import ChildService

pytestmark = pytest.mark.integration

README = Path(__file__).resolve().parents[2] / "README.md"
#: The endpoint the README's snippets name; replaced by the test worker's real one.
DOC_ENDPOINT = "tcp/127.0.0.1:7447"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_has_the_two_setup_commands() -> None:
    text = README.read_text(encoding="utf-8")
    quick = text.split("## Quick start", 1)[1].split("##", 1)[0]
    commands = re.findall(r"^make \w+", quick, flags=re.M)
    assert commands == ["make demo", "make test"]


def test_readme_snippets_run_against_a_live_worker() -> None:
    blocks = python_blocks(README.read_text(encoding="utf-8"))
    assert len(blocks) >= 2 and all(DOC_ENDPOINT in b for b in blocks)
    worker = ChildService(["worker", "--listen", "tcp/127.0.0.1:0", "--fuser", "classical",
                           "--debounce-ms", "50", "--metrics-interval", "0"])
    try:
        endpoint = worker.wait_line(r"router listening on (\S+)", timeout_s=60.0).group(1)
        worker.wait_line(r"serving", timeout_s=60.0)
        namespace: dict[str, object] = {"__name__": "readme"}
        for block in blocks:
            exec(compile(block.replace(DOC_ENDPOINT, endpoint), str(README), "exec"), namespace)
    finally:
        assert worker.stop() == 0
