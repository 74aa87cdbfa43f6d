"""Acknowledged ingestion over real zenoh: durable before acked, idempotent, restored after a restart."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from egcvmap_stream import codec
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import PREFIX, ingest_key, state_key
from egcvmap_stream.protocol import IngestStatus, MessageKind, Reason
from egcvmap_stream.ratelimit import RateLimitConfig
from egcvmap_stream.store import TileStore
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.transport.queries import get_replies, wait_queryable
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import (
    accepted_once,
    all_accepted_once,
    fast_updater_config,
    row_of_tiles,
    synthetic_trip,
    wait_for,
)

pytestmark = pytest.mark.integration


def _worker(session, store: TileStore | None, **kwargs) -> TileWorker:
    config = WorkerConfig(worker_id="w1", metrics_interval_s=0.0)
    return TileWorker(session, config, fast_updater_config(), ClassicalFuser(), store=store, **kwargs)


def _ingest_raw(session, key: str, payload: bytes) -> codec.IngestReply:
    result = get_replies(session, key, timeout_s=5.0, payload=payload)
    assert len(result.replies) == 1, result
    assert result.replies[0].kind == MessageKind.INGEST_REPLY
    return codec.decode_ingest_reply(result.replies[0].payload)


def _latest_trip_ids(worker: TileWorker, tile: str) -> tuple[str, ...]:
    answers = worker.loop.history.answer(tile, None)
    return codec.decode_tile_update(answers[0][1]).trip_ids if answers else ()


def _state_version(session, tile: str) -> int | None:
    result = get_replies(session, state_key(tile), timeout_s=5.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies
               if r.kind == MessageKind.TILE_UPDATE]
    return updates[0].version if updates else None


def test_acknowledged_ingestion_is_durable_idempotent_and_survives_a_restart(
        client_session, tmp_path: Path) -> None:
    tiles = row_of_tiles(1)
    tile = tiles[0]
    trips = [synthetic_trip(tiles, i, seed=11) for i in range(6)]
    store = TileStore.in_dir(tmp_path)
    try:
        with _worker(client_session(), store) as worker, VehiclePublisher(client_session()) as vehicle:
            assert wait_queryable(vehicle._session, ingest_key(tile), 5.0)
            for trip in trips[:4]:
                acks = vehicle.publish_trip(trip, ack=True)
                assert {a.tile for a in (ack.batch for ack in acks)} >= {tile}
                assert all_accepted_once(acks), acks
                # Durable when acknowledged: the store already holds the trip.
                stored = store.load_tile(tile)
                assert stored is not None
                assert (trip.vehicle_id, trip.trip_id) in {
                    (t.key.vehicle_id, t.key.trip_id) for t in stored.trips}
            repeat = vehicle.publish_trip(trips[0], ack=True)
            assert {a.status for a in repeat} == {IngestStatus.DUPLICATE}
            assert {a.reason for a in repeat} == {"duplicate_trip"}

            session = client_session()
            garbage = _ingest_raw(session, ingest_key(tile), b"\xc1\x00garbage")
            assert (garbage.status, garbage.reason) == (IngestStatus.REJECTED, "invalid_message")
            other = row_of_tiles(2)[1]
            batch = split_trip(trips[5])[0]
            wrong = _ingest_raw(session, ingest_key(other), codec.encode_trip_batch(batch))
            assert (wrong.status, wrong.reason) == (IngestStatus.REJECTED, "wrong_tile")
            bad_key = _ingest_raw(session, f"{PREFIX}/ingest/{tile[:12]}/{tile[:12]}0", b"")
            assert (bad_key.status, bad_key.reason) == (IngestStatus.REJECTED, "invalid_key")
            # Every refusal is also an error report (the duplicate, garbage, wrong tile, bad key).
            assert worker.metrics.counter("error_reports") >= 4

            assert wait_for(lambda: trips[3].trip_id in _latest_trip_ids(worker, tile), 30.0)
            version_before = worker.loop.history.latest_version(tile)
            assert worker.metrics.counter("ingest_accepted") >= 4
    finally:
        store.close()

    store = TileStore.in_dir(tmp_path)
    try:
        with _worker(client_session(), store) as worker, VehiclePublisher(client_session()) as vehicle:
            checker = client_session()
            assert _state_version(checker, tile) == version_before  # restored before any input
            assert {a.status for a in vehicle.publish_trip(trips[1], ack=True)} == {IngestStatus.DUPLICATE}
            assert all_accepted_once(vehicle.publish_trip(trips[4], ack=True))
            assert wait_for(lambda: (worker.loop.history.latest_version(tile) or 0) > version_before, 30.0)
    finally:
        store.close()


def test_the_rate_limit_refuses_a_vehicle_flooding_a_tile(client_session) -> None:
    tiles = row_of_tiles(1)
    limiter = RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=1, burst=2).build()
    with _worker(client_session(), None, rate_limiter=limiter), VehiclePublisher(client_session()) as vehicle:
        statuses = []
        for i in range(4):
            trip = dataclasses.replace(synthetic_trip(tiles, i, seed=5), vehicle_id="flooder")
            statuses.append([a for a in vehicle.publish_trip(trip, ack=True) if a.batch.tile == tiles[0]])
        assert [len(s) for s in statuses] == [1] * 4
        assert all(accepted_once(s[0]) and s[0].reason is None for s in statuses[:2]), statuses
        refused = [(s[0].status, s[0].reason) for s in statuses[2:]]
        assert refused == [(IngestStatus.REJECTED, "rate_limited")] * 2
        other = dataclasses.replace(synthetic_trip(tiles, 9, seed=5), vehicle_id="someone-else")
        assert all_accepted_once(vehicle.publish_trip(other, ack=True))


def test_no_worker_means_no_acknowledgement_after_the_retries(client_session) -> None:
    tiles = row_of_tiles(1)
    with VehiclePublisher(client_session()) as vehicle:
        acks = vehicle.publish_trip(synthetic_trip(tiles, 0), ack=True, retries=1, timeout_s=0.2)
    assert acks and all(a.status is None and a.reason == "no_reply" and a.attempts == 2 for a in acks)
    assert not any(a.delivered for a in acks)


def test_hostile_payloads_through_the_ingest_queryable_are_each_answered_rejected(client_session) -> None:
    import numpy as np


    tiles = row_of_tiles(1)
    tile = tiles[0]
    rng = np.random.default_rng(17)
    good = codec.encode_trip_batch(next(b for b in split_trip(synthetic_trip(tiles, 0, seed=2))
                                        if b.tile == tile))
    payloads = [bytes(rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8)) for _ in range(200)]
    payloads += [good[: int(rng.integers(0, len(good)))] for _ in range(100)]  # truncated
    flipped = []
    for _ in range(100):
        data = bytearray(good)
        data[int(rng.integers(0, len(data)))] ^= 1 << int(rng.integers(0, 8))
        flipped.append(bytes(data))
    with _worker(client_session(), None) as worker:
        session = client_session()
        assert wait_queryable(session, ingest_key(tile), 5.0)
        for payload in payloads:
            reply = _ingest_raw(session, ingest_key(tile), payload)
            assert reply.status is IngestStatus.REJECTED and reply.reason in list(Reason), reply
        for payload in flipped:  # a flipped bit may still be a valid batch
            reply = _ingest_raw(session, ingest_key(tile), payload)
            assert reply.reason is None or reply.reason in list(Reason), reply
        assert _ingest_raw(session, ingest_key(tile), good).status in (IngestStatus.ACCEPTED,
                                                                       IngestStatus.DUPLICATE)
        assert worker.metrics.counter("ingest_rejected") >= len(payloads)
