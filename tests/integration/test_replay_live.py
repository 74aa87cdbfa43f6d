"""Replay against live runs over real zenoh: a live worker's recording replays exactly, and
``replay --publish`` puts a recording's trip payloads again."""

from __future__ import annotations

import json
import threading
from collections import Counter
from pathlib import Path

import pytest

from egcvmap_stream import codec
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import KeyKind, ingest_key, tile_key, trips_key
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import RecordingWriter, read_messages, read_metadata
from egcvmap_stream.recording.recovery import scan_file
from egcvmap_stream.replay.recorder import FUSER, UPDATER, WORKER, WorkerRecording, run_metadata
from egcvmap_stream.replay.runner import check_recording, republish
from egcvmap_stream.transport.publishers import declare_reliable_publisher
from egcvmap_stream.transport.queries import wait_queryable
from egcvmap_stream.transport.session import SessionConfig, open_session
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import all_accepted_once, fast_updater_config, row_of_tiles, synthetic_trip, wait_for
from .processes import Service, endpoint_from

pytestmark = pytest.mark.integration

UPDATE_KEY = tile_key(row_of_tiles(1)[0], KeyKind.UPDATE)
GOLDEN = sorted((Path(__file__).resolve().parents[2] / "replay" / "golden").glob("*.mcap"))


def test_live_worker_recording_replays_exactly(client_session, tmp_path: Path) -> None:
    """Two fusion threads, three tiles, a late planner: the recording still replays exactly."""
    tiles = row_of_tiles(3)
    config = WorkerConfig(worker_id="live", fusion_threads=2, metrics_interval_s=0.0)
    updater_config = fast_updater_config(window_trips=4)
    fuser = ClassicalFuser()
    path = tmp_path / "live.mcap"
    metadata = run_metadata(config.to_metadata(), updater_config, "classical", {}, fuser, None)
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


#: Not a trip key the recording uses: probes it until the router routes trips to the subscriber.
PROBE_KEY = "egcvmap/v1/trips/probe"


def _routed_to(subscribed: threading.Event, router_endpoint: str) -> bool:
    """Put probes from another session until ``subscribed`` is set (the router knows the
    subscriber). A publisher's matching status alone does not tell: a subscriber of an
    earlier test on the same router may still match while this one is being declared."""
    with open_session(SessionConfig.client([router_endpoint])) as session:
        probe = declare_reliable_publisher(session, PROBE_KEY)
        try:
            return wait_for(lambda: probe.put(b"probe") is None and subscribed.wait(0.05), 10.0)
        finally:
            probe.undeclare()


def test_republish_puts_every_recorded_trip_payload(router_endpoint: str) -> None:
    path = GOLDEN[0]
    expected = [m.payload for m in read_messages([path], kinds=[MessageKind.TRIP_BATCH])
                if "/trips/" in m.topic]
    received: list[bytes] = []
    done = threading.Event()
    subscribed = threading.Event()

    def on_sample(sample: object) -> None:
        if str(sample.key_expr) == PROBE_KEY:  # type: ignore[attr-defined]
            subscribed.set()
            return
        received.append(sample.payload.to_bytes())  # type: ignore[attr-defined]
        if len(received) == len(expected):
            done.set()

    with open_session(SessionConfig.client([router_endpoint])) as session:
        subscriber = session.declare_subscriber("egcvmap/v1/trips/**", on_sample)
        try:
            assert _routed_to(subscribed, router_endpoint)
            sent = republish([path], [router_endpoint], speed=None, match_timeout_s=5.0)
            if not done.wait(20.0):
                missing = [i for i, payload in enumerate(expected) if payload not in received]
                raise AssertionError(f"{len(received)} of {len(expected)} received; missing {missing}")
        finally:
            subscriber.undeclare()
    assert sent == len(expected)
    assert received == expected  # same bytes, same order


def test_worker_process_records_and_replay_publishes_through_the_cli(tmp_path: Path) -> None:
    """``egcvmap worker --record`` as a process; its recording replays exactly, and
    ``egcvmap replay --publish`` feeds it to a second worker process."""
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    worker = Service(["worker", "--listen", "tcp/127.0.0.1:0", "--worker-id", "rec-w1", "--metrics-interval",
                      "0", "--debounce-ms", "50", "--record", str(first)])
    try:
        endpoint = endpoint_from(worker.wait_line(r"listening on (tcp/\S+)", 30.0))
        worker.wait_line("serving", 30.0)
        tiles = row_of_tiles(2)
        with open_session(SessionConfig.client([endpoint])) as session, VehiclePublisher(session) as vehicle:
            sent = sum(len(vehicle.publish_trip(synthetic_trip(tiles, i, seed=8))) for i in range(4))
            with TileSubscriber(session, tiles=tiles) as planner:
                assert planner.wait_until(lambda p: all(p.replica(t) is not None for t in tiles), 20.0)
    finally:
        assert worker.stop() == 0
    metadata = read_metadata([first])
    assert metadata[WORKER]["worker_id"] == "rec-w1" and metadata[FUSER]["name"] == "classical"
    assert json.loads(metadata[UPDATER]["triggers.debounce_ns"]) == 50_000_000
    result = check_recording([first]).result
    assert result.identical and result.inputs == sent and result.updates >= 2

    replayer = Service(["worker", "--listen", "tcp/127.0.0.1:0", "--worker-id", "rec-w2",
                        "--metrics-interval", "0", "--record", str(second)])
    try:
        endpoint = endpoint_from(replayer.wait_line(r"listening on (tcp/\S+)", 30.0))
        replayer.wait_line("serving", 30.0)
        publish = Service(["replay", "--publish", str(first), "--connect", endpoint, "--fast",
                           "--no-progress"])
        publish.wait_line(rf"republished {sent} trip payloads", 30.0)
        assert publish.proc.wait(timeout=30) == 0
    finally:
        assert replayer.stop() == 0
    again = check_recording([second]).result
    assert again.identical and again.inputs == sent


def test_a_learned_worker_records_the_checkpoint_it_runs_even_by_default(tmp_path: Path) -> None:
    """``--fuser learned`` without ``--checkpoint``: the recording names the default shipped
    checkpoint, so it replays with those weights whatever the default is later."""
    from egcvmap_stream.weights import DEFAULT_CHECKPOINT, PACKAGE_PREFIX, read_checkpoint

    path = tmp_path / "learned.mcap"
    worker = Service(["worker", "--listen", "tcp/127.0.0.1:0", "--worker-id", "rec-learned", "--fuser",
                      "learned", "--metrics-interval", "0", "--debounce-ms", "50", "--record", str(path)])
    try:
        endpoint = endpoint_from(worker.wait_line(r"listening on (tcp/\S+)", 60.0))
        worker.wait_line("serving", 120.0)
        tiles = row_of_tiles(1)
        with open_session(SessionConfig.client([endpoint])) as session, VehiclePublisher(session) as vehicle:
            for i in range(3):
                vehicle.publish_trip(synthetic_trip(tiles, i, seed=9))
            with TileSubscriber(session, tiles=tiles) as planner:
                assert planner.wait_until(lambda p: all(p.replica(t) is not None for t in tiles), 60.0)
    finally:
        assert worker.stop() == 0
    fuser = read_metadata([path])[FUSER]
    assert json.loads(fuser["options"]) == {"checkpoint_path": PACKAGE_PREFIX + DEFAULT_CHECKPOINT}
    assert fuser["weights_sha256"] == read_checkpoint(None)[0]["card"]["weights_hash"]
    result = check_recording([path]).result
    assert result.identical and result.fusions > 0


def ingest_messages(path: Path) -> int:
    """Messages on ingest keys flushed to the (unfinished) recording so far."""
    scanned = scan_file(path)
    return sum("/ingest/" in scanned.channels[m.channel_id].topic for m in scanned.messages)


def test_record_keeps_acknowledged_batches_and_replay_publishes_them(client_session, router_endpoint: str,
                                                                     tmp_path: Path) -> None:
    """Acknowledged batches travel as ingest queries: ``egcvmap record`` keeps each one's
    payload as a ``trip_batch`` on the tile's ingest key; ``replay --publish`` puts them again
    on the trips keys."""
    tiles = row_of_tiles(2)
    out = tmp_path / "wire.mcap"
    recorder = Service(["record", "--connect", router_endpoint, "--out", str(out), "--stats-every", "0"])
    tries: Counter[bytes] = Counter()  # per batch sent, its tries
    try:
        recorder.wait_line("recording egcvmap/v1/", 30.0)
        vehicle_session = client_session()
        assert wait_for(lambda: wait_queryable(vehicle_session, ingest_key(tiles[0]), 0.1), 20.0)
        config = WorkerConfig(worker_id="acked", metrics_interval_s=0.0)
        with TileWorker(client_session(), config, fast_updater_config(), ClassicalFuser()) as worker, \
                VehiclePublisher(vehicle_session) as vehicle:
            for i in range(3):
                acks = vehicle.publish_trip(synthetic_trip(tiles, i, seed=4), ack=True)
                assert all_accepted_once(acks), acks
                # every try is a query on the wire, recorded: a retry (the worker's queryable not
                # known yet, or its answer late) records the batch again
                tries.update({f"{ack.batch.trip_id}@{ack.batch.tile}".encode(): ack.attempts for ack in acks})
            assert wait_for(lambda: worker.metrics.counter("accepted") == len(tries), 20.0)
        assert wait_for(lambda: ingest_messages(out) >= sum(tries.values()), 20.0)
    finally:
        assert recorder.stop() == 0, recorder.lines[-10:]
    recorded = [m for m in read_messages([out]) if "/ingest/" in m.topic]
    assert all(m.kind == MessageKind.TRIP_BATCH for m in recorded)
    batches = [codec.decode_trip_batch(m.payload) for m in recorded]
    assert Counter(f"{b.trip_id}@{b.tile}".encode() for b in batches) == tries
    assert all(m.topic == ingest_key(b.tile) for m, b in zip(recorded, batches, strict=True))

    received: list[str] = []
    with open_session(SessionConfig.client([router_endpoint])) as session:
        subscriber = session.declare_subscriber(
            "egcvmap/v1/trips/**", lambda sample: received.append(str(sample.key_expr)))
        try:
            publish = Service(["replay", "--publish", str(out), "--connect", router_endpoint, "--fast",
                               "--no-progress"])
            publish.wait_line(rf"republished {len(batches)} trip payloads", 30.0)  # every try recorded
            assert publish.proc.wait(timeout=30) == 0
            assert wait_for(lambda: len(received) >= len(batches), 10.0)
        finally:
            subscriber.undeclare()
    assert sorted(received) == sorted(trips_key(b.tile) for b in batches)


def test_publishing_a_recording_without_trips_is_an_error(router_endpoint: str, tmp_path: Path) -> None:
    path = tmp_path / "no-trips.mcap"
    with RecordingWriter(path, fsync=False) as writer:
        writer.record(UPDATE_KEY, MessageKind.TILE_UPDATE, b"\x80", 1_000, None)
    publish = Service(["replay", "--publish", str(path), "--connect", router_endpoint, "--fast",
                       "--no-progress"])
    assert publish.proc.wait(timeout=60) == 1
    publish.stop()
    assert len(publish.lines) == 1 and "no trip batches" in publish.lines[0], publish.lines
