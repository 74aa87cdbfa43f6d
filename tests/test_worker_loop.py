"""The worker loop and its history without zenoh: outputs, overflow policy, state answers."""

from __future__ import annotations

import logging

import pytest
from road_trips import BEFORE, SECOND_NS, TILE, road_batch

from egcvmap_stream import codec
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import diff_key, errors_key, trips_key, update_key
from egcvmap_stream.limits import wire_model_id
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import TriggerConfig, WindowConfig
from egcvmap_stream.updater.diff import apply_diff, empty_update
from egcvmap_stream.updater.tile_updater import UpdaterConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.history import PublishedHistory
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import list_outbox


def _loop(clock: FakeClock, capacity: int = 100) -> tuple[WorkerLoop, list[tuple[str, bytes, str]]]:
    outbox, sent = list_outbox()
    config = UpdaterConfig(window=WindowConfig(max_trips=10, max_age_ns=10**18, max_future_skew_ns=10**18),
                           triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))
    worker = WorkerConfig("core-1", queue_capacity=capacity, metrics_interval_s=0)
    loop = WorkerLoop(worker, config, ClassicalFuser(), outbox, clock=clock, inline_fusion=True)
    return loop, sent


def _received(index: int, clock: FakeClock) -> Received:
    payload = codec.encode_trip_batch(road_batch(TILE, BEFORE, index))
    return Received(trips_key(TILE), payload, None, clock.now_ns())


def test_each_trip_gives_an_update_and_a_diff_that_chain() -> None:
    clock = FakeClock(road_batch(TILE, BEFORE, 0).captured_at_ns)
    loop, sent = _loop(clock)
    for i in range(4):
        clock.advance(SECOND_NS)
        assert loop.offer(_received(i, clock))
        loop.step()
    assert loop.idle()
    kinds = [(key, kind) for key, _, kind in sent]
    assert kinds == [(update_key(TILE), MessageKind.TILE_UPDATE), (diff_key(TILE), MessageKind.TILE_DIFF)] * 4
    replica = empty_update(TILE)
    for _, payload, kind in sent:
        if kind == MessageKind.TILE_DIFF:
            replica = apply_diff(replica, codec.decode_tile_diff(payload))
    latest = codec.decode_tile_update(sent[-2][1])
    assert latest.version == 4
    assert (replica.version, replica.content_hash) == (latest.version, latest.content_hash)
    assert loop.metrics.counter("published") == 4
    assert loop.metrics.snapshot()["histograms"]["trip_to_update_ms"]["count"] == 4


def test_a_full_queue_rejects_with_overloaded_reports() -> None:
    clock = FakeClock(road_batch(TILE, BEFORE, 0).captured_at_ns)
    loop, sent = _loop(clock, capacity=4)  # one tile's fair share of it: 4 // (1 + 1)
    results = [loop.offer(_received(i, clock)) for i in range(5)]
    assert results == [True, True, False, False, False]
    loop.step()
    reports = [codec.decode_error_report(p) for key, p, kind in sent if kind == MessageKind.ERROR_REPORT]
    # three senders (veh2, veh3, veh4): one report each, each for one payload
    assert [(r.reason, r.vehicle_id, r.trip_id, r.count) for r in reports] == [
        ("overloaded", f"veh{i}", f"t0-{i}", 1) for i in (2, 3, 4)]
    assert {key for key, _, kind in sent if kind == MessageKind.ERROR_REPORT} == {errors_key(TILE)}
    assert loop.metrics.counter("rejected.overloaded") == 3
    assert loop.metrics.counter("accepted") == 2


def test_history_holds_at_most_its_bytes_of_diffs_the_oldest_going_first() -> None:
    other = TILE[:-1] + str((int(TILE[-1]) + 1) % 4)
    history = PublishedHistory(max_diffs=3, max_diff_bytes=10)
    u, o = b"u" * 64, b"o" * 64  # updates larger than any diffs held: their bound is not reached
    for v in (1, 2):
        history.record(TILE, v, u, (v - 1, v, b"aaaa"))  # 4 bytes each
    history.record(other, 1, o, (0, 1, b"bbbb"))  # 12 bytes: TILE's 0->1 goes
    assert history.diff_bytes == 8
    assert history.answer(TILE, 0) == [(MessageKind.TILE_UPDATE, u)]
    assert history.answer(TILE, 1) == [(MessageKind.TILE_DIFF, b"aaaa")]
    assert history.answer(other, 0) == [(MessageKind.TILE_DIFF, b"bbbb")]
    for v in range(3, 200):  # one tile churning: its own oldest go, memory stays bounded
        history.record(TILE, v, u, (v - 1, v, b"cc"))
        assert history.diff_bytes <= 10
    assert history.answer(TILE, 196) == [(MessageKind.TILE_DIFF, b"cc")] * 3  # max_diffs: the last 3 held
    assert history.answer(other, 0) == [(MessageKind.TILE_DIFF, b"bbbb")] and history.diff_bytes == 10
    assert len(history._order) <= 2 * 4 + 64  # what max_diffs dropped is forgotten too
    history.record(TILE, 200, u, (199, 200, b"eeeeee"))  # 14 bytes: the oldest held, other's, goes
    assert history.answer(other, 0) == [(MessageKind.TILE_UPDATE, o)]
    assert history.answer(TILE, 198) == [(MessageKind.TILE_DIFF, b"cc"), (MessageKind.TILE_DIFF, b"eeeeee")]
    assert history.diff_bytes == 10
    history.record(TILE, 300, u, (250, 300, b"dd"))  # a broken chain: only the new diff is held
    assert history.answer(TILE, 199) == [(MessageKind.TILE_UPDATE, u)] and history.diff_bytes == 2


def test_history_answers_with_the_diff_chain_or_the_full_state() -> None:
    history = PublishedHistory(max_diffs=2)
    assert history.answer(TILE, None) == []
    for v in (1, 2, 3):
        history.record(TILE, v, f"update {v}".encode(), (v - 1, v, f"d{v}".encode()))
    assert history.answer(TILE, None) == [(MessageKind.TILE_UPDATE, b"update 3")]
    assert history.answer(TILE, 1) == [(MessageKind.TILE_DIFF, b"d2"), (MessageKind.TILE_DIFF, b"d3")]
    assert history.answer(TILE, 0) == [(MessageKind.TILE_UPDATE, b"update 3")]  # d1 no longer held
    assert history.answer(TILE, 3) == [(MessageKind.TILE_UPDATE, b"update 3")]
    assert history.answer(TILE, 9) == [(MessageKind.TILE_UPDATE, b"update 3")]


def test_history_holds_no_more_bytes_of_a_tiles_diffs_than_its_update() -> None:
    """A longer chain would resync a planner in more bytes than the update: the oldest go."""
    history = PublishedHistory(max_diffs=32)
    for v in range(1, 6):
        history.record(TILE, v, b"u" * 10, (v - 1, v, b"ddd"))  # 3 bytes each: 3 of them fit in 10
    assert history.diff_bytes == 9
    assert history.answer(TILE, 2) == [(MessageKind.TILE_DIFF, b"ddd")] * 3
    assert history.answer(TILE, 1) == [(MessageKind.TILE_UPDATE, b"u" * 10)]
    history.record(TILE, 6, b"u" * 4, (5, 6, b"ddd"))  # a smaller update: one diff fits
    assert history.answer(TILE, 5) == [(MessageKind.TILE_DIFF, b"ddd")] and history.diff_bytes == 3
    assert history.answer(TILE, 4) == [(MessageKind.TILE_UPDATE, b"u" * 4)]
    history.record(TILE, 7, b"uu", (6, 7, b"ddd"))  # a diff larger than its update is not held
    assert history.answer(TILE, 6) == [(MessageKind.TILE_UPDATE, b"uu")] and history.diff_bytes == 0
    # a restore records the stored diffs before their update (empty payloads): bounded by it then
    history.forget(TILE)
    for v in range(8, 12):
        history.record(TILE, v, b"", (v - 1, v, b"ddd"))
    assert history.diff_bytes == 12
    history.record(TILE, 11, b"u" * 7, None)
    assert history.answer(TILE, 9) == [(MessageKind.TILE_DIFF, b"ddd")] * 2 and history.diff_bytes == 6
    assert history.answer(TILE, 8) == [(MessageKind.TILE_UPDATE, b"u" * 7)]



def test_long_model_ids_become_wire_safe_digests() -> None:
    assert wire_model_id("classical/1(k=1)") == "classical/1(k=1)"
    long_id = "classical/1(" + "x=1," * 60 + ")"
    safe = wire_model_id(long_id)
    assert len(safe) <= 128 and safe.startswith("classical/1#sha256:") and safe == wire_model_id(long_id)


def test_a_worker_serves_the_tiles_of_its_shards_only() -> None:
    region, tile = "120210233222", "1202102332221212121"
    assert WorkerConfig("w").serves(tile)  # no shards: every region
    assert WorkerConfig("w", regions=(region,)).serves(tile)
    assert WorkerConfig("w", regions=("0" * 12, tile[:15])).serves(tile)
    assert WorkerConfig("w", regions=(tile,)).serves(tile)
    assert not WorkerConfig("w", regions=(tile[:14] + "3" * 5,)).serves(tile)
    assert not WorkerConfig("w", regions=(tile[:15] + "3",)).serves(tile)
    for bad in ("12021023322", tile + "0", "12021023322x", "*"):
        with pytest.raises(InvalidMessage, match="regions"):
            WorkerConfig("w", regions=(bad,))
    for nested in ((region, tile[:14]), (tile[:14], tile), (region, region)):
        with pytest.raises(InvalidMessage, match="disjoint"):  # it would receive every batch twice
            WorkerConfig("w", regions=nested)


def test_re_sent_trips_are_logged_once_per_interval_with_a_count(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock(road_batch(TILE, BEFORE, 0).captured_at_ns)
    loop, sent = _loop(clock)
    assert loop.offer(_received(0, clock))
    loop.step()
    with caplog.at_level(logging.WARNING, logger="egcvmap_stream.worker"):
        for _ in range(4):
            clock.advance(SECOND_NS)
            assert loop.offer(_received(0, clock))  # the same trip again
            loop.step()
        assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []
        clock.advance(10 * SECOND_NS)
        loop.step()
        warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
        assert len(warnings) == 1, warnings
        assert warnings[0].startswith("refused 4 re-sent trip batch(es) as duplicates"), warnings
        assert f"vehicle {road_batch(TILE, BEFORE, 0).vehicle_id}" in warnings[0]
        clock.advance(SECOND_NS)
        assert loop.offer(_received(0, clock))
        loop.step()
        loop.close()  # what is still counted is logged on the way out
        warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 2 and warnings[1].startswith("refused 1 re-sent"), warnings
    # every duplicate still gets its error report: that is how the vehicle learns of it
    reports = [codec.decode_error_report(p) for _, p, kind in sent if kind == MessageKind.ERROR_REPORT]
    assert [r.reason for r in reports] == ["duplicate_trip"] * 5
