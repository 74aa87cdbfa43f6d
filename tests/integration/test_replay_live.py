"""``egcvmap replay --publish`` puts a golden recording's trip payloads again over real zenoh."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from egcvmap_stream.recording import read_messages
from egcvmap_stream.replay.runner import republish
from egcvmap_stream.transport.session import SessionConfig, open_session

pytestmark = pytest.mark.integration

GOLDEN = sorted((Path(__file__).resolve().parents[2] / "replay" / "golden").glob("*.mcap"))


def test_republish_puts_every_recorded_trip_payload(router_endpoint: str) -> None:
    path = GOLDEN[0]
    expected = [m.payload for m in read_messages([path], kinds=["trip_batch"]) if "/trips/" in m.topic]
    received: list[bytes] = []
    done = threading.Event()

    def on_sample(sample: object) -> None:
        received.append(sample.payload.to_bytes())  # type: ignore[attr-defined]
        if len(received) == len(expected):
            done.set()

    with open_session(SessionConfig.client([router_endpoint])) as session:
        subscriber = session.declare_subscriber("egcvmap/v1/trips/**", on_sample)
        try:
            sent = republish([path], [router_endpoint], speed=None, match_timeout_s=5.0)
            assert done.wait(20.0), (len(received), len(expected))
        finally:
            subscriber.undeclare()
    assert sent == len(expected)
    assert received == expected  # same bytes, same order
