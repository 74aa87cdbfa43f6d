"""Replay against live runs over real zenoh: a live worker's recording replays exactly, and
``replay --publish`` puts a recording's trip payloads again."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.recording import RecordingWriter, read_messages
from egcvmap_stream.replay.recorder import WorkerRecording, run_metadata
from egcvmap_stream.replay.runner import check_recording, republish
from egcvmap_stream.transport.session import SessionConfig, open_session
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import fast_updater_config, row_of_tiles, synthetic_trip, wait_for

pytestmark = pytest.mark.integration

GOLDEN = sorted((Path(__file__).resolve().parents[2] / "replay" / "golden").glob("*.mcap"))


def test_live_worker_recording_replays_exactly(client_session, tmp_path: Path) -> None:
    """Two fusion threads, three tiles, a late planner: the recording still replays exactly."""
    tiles = row_of_tiles(3)
    config = WorkerConfig(worker_id="live", fusion_threads=2, metrics_interval_s=0.0)
    updater_config = fast_updater_config(window_trips=4)
    fuser = ClassicalFuser()
    path = tmp_path / "live.mcap"
    metadata = run_metadata(config, updater_config, "classical", {}, fuser, None)
    recording = WorkerRecording(RecordingWriter(path, metadata=metadata, fsync=False))
    worker = TileWorker(client_session(), config, updater_config, fuser, recorder=recording)
    with recording, worker, VehiclePublisher(client_session()) as vehicle:
        sent = 0
        for i in range(10):
            sent += len(vehicle.publish_trip(synthetic_trip(tiles, i, seed=5)))
            if i == 5:
                assert wait_for(lambda: worker.metrics.counter("published") >= 3, 20.0)
                with TileSubscriber(client_session(), tiles=tiles[:1]) as late:
                    assert late.wait_until(lambda p: p.replica(tiles[0]) is not None, 10.0)
        assert wait_for(lambda: worker.loop.idle() and worker.metrics.counter("accepted") == sent, 30.0)
    result = check_recording([path]).result
    assert result.identical, result.divergence.describe(result.first_ns) if result.divergence else ""
    assert result.inputs == sent and result.updates >= 3 and result.state_replies >= 1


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
