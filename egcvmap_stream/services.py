"""Child processes of the ``egcvmap`` CLI whose output lines can be awaited (edge).

Used by the demo to run its router and tile workers as real, separate processes (and by
the tests for their router). Children are started
with ``subprocess`` (never ``fork`` after a zenoh session exists) and stopped with SIGTERM,
which the CLI services handle by closing their sessions and finishing their recordings.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path


class ChildService:
    """``python -m MODULE ARGS`` (the CLI by default), its stdout and stderr collected line by line."""

    def __init__(self, args: Sequence[str], module: str = "egcvmap_stream.cli", cwd: Path | None = None,
                 env: dict[str, str] | None = None) -> None:
        child_env = dict(os.environ if env is None else env, PYTHONUNBUFFERED="1")
        self.args = list(args)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=cwd, env=child_env,
        )
        self.lines: list[str] = []
        self.killed = False
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, name="child-output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_line(self, pattern: str, timeout_s: float) -> re.Match[str]:
        """The first output line matching ``pattern``; raises on timeout or if the child exits."""
        regex = re.compile(pattern)
        for line in list(self.lines):
            if (m := regex.search(line)) is not None:
                return m
        while True:
            try:
                item = self._queue.get(timeout=timeout_s)
            except queue.Empty:
                raise TimeoutError(f"no line matching {pattern!r}; last output: {self.lines[-10:]}") from None
            if item is None:
                code = self.proc.wait()
                raise RuntimeError(f"exited with {code} before {pattern!r}; last output: {self.lines[-10:]}")
            if (m := regex.search(item)) is not None:
                return m

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM, wait, SIGKILL if it does not end in time; returns the exit code.

        Before a kill, SIGUSR1 has the CLI print every thread's stack into :attr:`lines`
        (where it hung), and :attr:`killed` is set."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            if hasattr(signal, "SIGUSR1"):
                self.proc.send_signal(signal.SIGUSR1)
                with contextlib.suppress(subprocess.TimeoutExpired):  # still hung: the stacks are out
                    self.proc.wait(timeout=2.0)
            self.killed = True
            self.proc.kill()
            code = self.proc.wait()
        self._reader.join(timeout=5.0)
        return code


class RouterProcess:
    """``egcvmap router`` on a free loopback port (or on ``listen``: the same one again, to
    restart a router), as a child process: ``with RouterProcess() as endpoint: ...``.

    A router must not share a process with client sessions of its own under load: zenoh runs
    every session's receiving tasks on one small per-process pool, a router task that waits
    for room toward a slow client holds a pool thread, and once all of them wait, nothing
    reads for that client any more; after ``wait_before_close`` zenoh closes the client's
    transport and what was queued for it is lost. A router of its own is what production runs.
    """

    def __init__(self, extra_args: Sequence[str] = (), timeout_s: float = 30.0,
                 listen: str = "tcp/127.0.0.1:0") -> None:
        self._args = ["router", "--listen", listen, *extra_args]
        self._timeout_s = timeout_s
        self.child: ChildService | None = None

    def start(self) -> str:
        """Start the child; its endpoint once it listens."""
        self.child = ChildService(self._args)
        try:
            ready = self.child.wait_line(r"listening on (\S+)", self._timeout_s)
        except BaseException:
            self.child.stop()
            raise
        return ready.group(1)

    def stop(self) -> None:
        if self.child is not None:
            self.child.stop()

    def __enter__(self) -> str:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
