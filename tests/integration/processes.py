"""Running ``egcvmap`` subcommands as real processes and reading their ready lines."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class Service:
    """A child ``python -m <module> ...`` (the CLI by default) whose output lines are collected."""

    def __init__(self, args: Sequence[str], module: str = "egcvmap_stream.cli") -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env,
        )
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """The first (new) output line matching ``pattern``; raises on timeout or exit."""
        regex = re.compile(pattern)
        for line in self.lines:
            if (m := regex.search(line)) is not None:
                return m
        while True:
            try:
                line = self._queue.get(timeout=timeout_s)
            except queue.Empty:
                raise TimeoutError(f"no line matching {pattern!r}; output: {self.lines[-20:]}") from None
            if line is None:
                code = self.proc.wait()
                raise RuntimeError(f"exited {code} before {pattern!r}; output: {self.lines[-20:]}")
            if (m := regex.search(line)) is not None:
                return m

    def stop(self, timeout_s: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait()
        self._reader.join(timeout=5.0)
        return code


def endpoint_from(line_match: re.Match[str]) -> str:
    return line_match.group(1).split()[0]
