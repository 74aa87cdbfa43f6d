"""``egcvmap record`` against a real zenoh router on loopback, stopped by SIGINT or --duration."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest

from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import read_messages, read_metadata
from egcvmap_stream.recording.recovery import scan_file
from egcvmap_stream.transport.publishers import declare_reliable_publisher, wait_matching
from egcvmap_stream.transport.session import (
    ANY_LOOPBACK_PORT,
    SessionConfig,
    listen_port,
    loopback_endpoint,
    open_session,
)

pytestmark = pytest.mark.integration

TILE = "1202102332221212210"
TRIPS = f"egcvmap/v1/trips/{TILE[:12]}/{TILE}"
UPDATE = f"egcvmap/v1/tiles/{TILE[:12]}/{TILE}/update"
TIMEOUT_S = 60.0


@pytest.fixture()
def router_endpoint() -> Iterator[str]:
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        yield loopback_endpoint(listen_port(router))


class Recorder:
    """An ``egcvmap record`` subprocess whose stderr lines are collected as they come."""

    def __init__(self, *args: str) -> None:
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "egcvmap_stream.cli", "record", *args],
            stderr=subprocess.PIPE,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            with self._changed:
                self.lines.append(line)
                self._changed.notify_all()

    def wait_for_line(self, text: str, timeout_s: float = TIMEOUT_S) -> None:
        with self._changed:
            found = self._changed.wait_for(
                lambda: any(text in line for line in self.lines) or self.process.poll() is not None,
                timeout=timeout_s,
            )
        assert found and any(text in line for line in self.lines), "".join(self.lines)

    def finish(self, timeout_s: float = TIMEOUT_S) -> int:
        try:
            code = self.process.wait(timeout=timeout_s)
        finally:
            if self.process.poll() is None:
                self.process.kill()
                self.process.wait(timeout=timeout_s)
        self._reader.join(timeout=timeout_s)
        return code


def _wait_until(condition: object, timeout_s: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.05)


def test_record_until_sigint(router_endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "live.mcap"
    recorder = Recorder("--connect", router_endpoint, "--out", str(out), "--stats-every", "0.5")
    try:
        recorder.wait_for_line("recording egcvmap/v1/**")
        stamped = SessionConfig.client(connect=[router_endpoint], timestamping=True)
        plain = SessionConfig.client(connect=[router_endpoint])
        with open_session(stamped) as vehicle, open_session(plain) as worker:
            trips = declare_reliable_publisher(vehicle, TRIPS)
            updates = declare_reliable_publisher(worker, UPDATE)
            assert wait_matching(trips, TIMEOUT_S) and wait_matching(updates, TIMEOUT_S)
            sent_before = time.time_ns()
            for i in range(50):
                trips.put(msgpack.packb({"i": i, "sent_at_ns": 1_000 + i}))
            for i in range(20):
                updates.put(msgpack.packb({"i": i, "created_at_ns": 5_000 + i}))
            updates.put(b"\xc1 malformed")
            _wait_until(lambda: len(scan_file(out).messages) >= 71)  # flushed within about a second
            recorder.process.send_signal(signal.SIGINT)
            assert recorder.finish() == 0, "".join(recorder.lines)
    finally:
        if recorder.process.poll() is None:
            recorder.process.kill()
            recorder.finish()
    assert any("messages (" in line for line in recorder.lines)  # progress line
    got = list(read_messages([out], recover=False))
    trips_got = [m for m in got if m.topic == TRIPS]
    updates_got = [m for m in got if m.topic == UPDATE]
    assert [msgpack.unpackb(m.payload)["i"] for m in trips_got] == list(range(50))
    assert [m.sequence for m in trips_got] == list(range(1, 51))
    assert all(m.kind == MessageKind.TRIP_BATCH for m in trips_got)
    # the vehicle's session stamps samples: publish time is the zenoh timestamp, not sent_at_ns
    assert all(sent_before - 1_000_000_000 < m.publish_time_ns <= m.log_time_ns for m in trips_got)
    # no zenoh timestamp: publish time is the message's own created_at_ns
    assert [m.publish_time_ns for m in updates_got[:20]] == [5_000 + i for i in range(20)]
    assert updates_got[20].payload == b"\xc1 malformed"
    assert updates_got[20].publish_time_ns == updates_got[20].log_time_ns
    assert all(m.log_time_ns >= sent_before for m in got)
    assert read_metadata([out])["egcvmap.recorder"]["connect"] == router_endpoint


def test_record_stops_after_duration_with_a_finished_file(router_endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "short.mcap"
    recorder = Recorder("--connect", router_endpoint, "--out", str(out), "--duration", "1",
                        "--keys", "egcvmap/v1/trips/**")
    assert recorder.finish() == 0, "".join(recorder.lines)
    assert any("wrote 0 messages" in line for line in recorder.lines), "".join(recorder.lines)
    assert list(read_messages([out], recover=False)) == []


def test_record_fails_cleanly_without_a_router(tmp_path: Path) -> None:
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        endpoint = loopback_endpoint(listen_port(router))
    recorder = Recorder("--connect", endpoint, "--out", str(tmp_path / "none.mcap"))
    assert recorder.finish() == 1
    assert any("cannot open" in line for line in recorder.lines), "".join(recorder.lines)
