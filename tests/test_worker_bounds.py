"""What a worker holds for senders is bounded: tiles, stored bytes per batch and in all, queued
bytes, waiting refusal reports; and it never publishes a version on another tile's keys."""

from __future__ import annotations

import dataclasses

import msgpack
import pytest
from road_trips import BEFORE, SECOND_NS, TILE, road_batch

from egcvmap_stream import codec
from egcvmap_stream.admission.cut import cut_to_tile
from egcvmap_stream.errors import StateError
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import diff_key, errors_key, trips_key, update_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.worker.bounds import OVERFLOW_KEY
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import check_own_tile, list_outbox, worker_errors_key

CONFIG = UpdaterConfig(window=WindowConfig(max_trips=2, max_age_ns=10**18, max_future_skew_ns=10**18),
                       triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))
NEIGHBOUR = TileFrame(TILE).quadkey[:-1] + str((int(TILE[-1]) + 1) % 4)


def _loop(**bounds: int) -> tuple[WorkerLoop, list[tuple[str, bytes, str]], FakeClock]:
    outbox, sent = list_outbox()
    clock = FakeClock(road_batch(TILE, BEFORE, 0).captured_at_ns)
    worker = WorkerConfig("bounds-1", metrics_interval_s=0, **bounds)  # type: ignore[arg-type]
    return WorkerLoop(worker, CONFIG, ClassicalFuser(), outbox, clock=clock, inline_fusion=True), sent, clock


def _offer(loop: WorkerLoop, clock: FakeClock, payload: bytes, tile: str = TILE) -> bool:
    clock.advance(SECOND_NS)
    return loop.offer(Received(trips_key(tile), payload, None, clock.now_ns()))


def _reports(sent: list[tuple[str, bytes, str]]) -> list[tuple[str, str | None, str]]:
    return [(r.reason, r.trip_id, r.detail) for r in
            (codec.decode_error_report(p) for _, p, kind in sent if kind == MessageKind.ERROR_REPORT)]


def _tile_batch(tile: str, index: int):  # type: ignore[no-untyped-def]
    return road_batch(tile, BEFORE, index)


def test_a_batch_for_a_tile_beyond_max_tiles_is_refused_and_held_tiles_go_on() -> None:
    loop, sent, clock = _loop(max_tiles=1)
    assert _offer(loop, clock, codec.encode_trip_batch(_tile_batch(TILE, 0)))
    assert _offer(loop, clock, codec.encode_trip_batch(_tile_batch(NEIGHBOUR, 1)), NEIGHBOUR)
    assert _offer(loop, clock, codec.encode_trip_batch(_tile_batch(TILE, 2)))
    loop.step()
    assert loop.tiles() == [TILE]
    assert [(reason, trip) for reason, trip, _ in _reports(sent)] == [("overloaded", "t0-1")]
    assert "maximum of 1 tiles" in _reports(sent)[0][2]
    assert loop.metrics.counter("accepted") == 2


def test_padding_is_not_stored_and_a_batch_too_large_to_store_is_refused() -> None:
    batch = cut_to_tile(road_batch(TILE, BEFORE, 0), CONFIG.window.margin_m)
    canonical = codec.encode_trip_batch(batch)
    padded = msgpack.unpackb(canonical)
    padded["padding"] = "x" * 60_000
    padded_payload = msgpack.packb(padded)
    loop, sent, clock = _loop(max_stored_batch_bytes=len(canonical))
    assert _offer(loop, clock, padded_payload)
    loop.step()
    assert loop.metrics.counter("accepted") == 1
    assert loop.metrics.snapshot()["gauges"]["held_trip_bytes"] == len(canonical)  # not len(padded_payload)
    bigger = dataclasses.replace(batch, trip_id="big", elements=batch.elements * 2)
    assert _offer(loop, clock, codec.encode_trip_batch(bigger))
    loop.step()
    assert [(reason, trip) for reason, trip, _ in _reports(sent)] == [("payload_too_large", "big")]


def test_held_bytes_follow_the_windows_and_refuse_beyond_their_bound() -> None:
    batches = [cut_to_tile(road_batch(TILE, BEFORE, i), CONFIG.window.margin_m) for i in range(4)]
    sizes = [len(codec.encode_trip_batch(b)) for b in batches]
    loop, sent, clock = _loop(max_held_bytes=sizes[0] + sizes[1] + sizes[2] - 1)
    for b in batches[:2]:
        assert _offer(loop, clock, codec.encode_trip_batch(b))
        loop.step()
    assert loop.metrics.snapshot()["gauges"]["held_trip_bytes"] == sizes[0] + sizes[1]
    assert _offer(loop, clock, codec.encode_trip_batch(batches[2]))  # would evict, but is counted first
    loop.step()
    assert [(reason, trip) for reason, trip, _ in _reports(sent)] == [("overloaded", "t0-2")]
    assert loop.metrics.snapshot()["gauges"]["held_trip_bytes"] == sizes[0] + sizes[1]


def _refusal_reports(sent: list[tuple[str, bytes, str]]
                     ) -> list[tuple[str, str, str | None, str | None, int]]:
    return [(key, r.key, r.vehicle_id, r.trip_id, r.count) for key, r in
            ((key, codec.decode_error_report(p)) for key, p, kind in sent
             if kind == MessageKind.ERROR_REPORT)]


def test_refusals_are_reported_once_per_key_and_sender_with_their_count() -> None:
    loop, sent, clock = _loop(queue_capacity=1)

    def batch(index: int, tile: str = TILE, vehicle: str = "veh0"):  # type: ignore[no-untyped-def]
        return dataclasses.replace(road_batch(TILE, BEFORE, index), tile=tile, vehicle_id=vehicle)

    payloads = [(TILE, batch(i)) for i in range(5)] + [(NEIGHBOUR, batch(i, NEIGHBOUR)) for i in range(2)] + \
        [(TILE, batch(9, vehicle="other"))]
    offered = [_offer(loop, clock, codec.encode_trip_batch(b), tile) for tile, b in payloads]
    assert offered == [True] + [False] * 7
    loop.step()
    vehicle = "veh0"
    assert sorted(_refusal_reports(sent)) == sorted([
        (errors_key(TILE), trips_key(TILE), vehicle, "t0-1", 4),  # the first refused, and how many
        (errors_key(NEIGHBOUR), trips_key(NEIGHBOUR), vehicle, "t0-0", 2),
        (errors_key(TILE), trips_key(TILE), "other", "t0-9", 1)])
    assert loop.metrics.counter("rejected.overloaded") == 7
    sent.clear()
    assert _offer(loop, clock, codec.encode_trip_batch(batch(20)))
    assert not _offer(loop, clock, codec.encode_trip_batch(payloads[1][1]))
    loop.step()  # a later turn reports what came since the last one
    assert _refusal_reports(sent) == [(errors_key(TILE), trips_key(TILE), vehicle, "t0-1", 1)]


def test_refusals_beyond_max_refusal_reports_keys_are_counted_on_one_report() -> None:
    loop, sent, clock = _loop(queue_capacity=1, max_refusal_reports=2)
    assert _offer(loop, clock, codec.encode_trip_batch(road_batch(TILE, BEFORE, 0)))
    senders = [dataclasses.replace(road_batch(TILE, BEFORE, 1 + i), vehicle_id=f"v{i}") for i in range(5)]
    for b in senders * 2:
        assert not _offer(loop, clock, codec.encode_trip_batch(b))
    loop.step()
    reports = _refusal_reports(sent)
    assert sorted(reports) == sorted([
        (errors_key(TILE), trips_key(TILE), "v0", senders[0].trip_id, 2),
        (errors_key(TILE), trips_key(TILE), "v1", senders[1].trip_id, 2),
        (worker_errors_key("bounds-1"), OVERFLOW_KEY, None, None, 6)])  # v2..v4, twice each
    assert sum(count for *_, count in reports) == loop.metrics.counter("rejected.overloaded") == 10


def test_the_inbox_refuses_beyond_its_queued_bytes() -> None:
    payload = codec.encode_trip_batch(road_batch(TILE, BEFORE, 0))
    loop, _, clock = _loop(queue_max_bytes=2 * len(payload))
    tiles = [TILE, NEIGHBOUR, NEIGHBOUR[:-1] + str((int(NEIGHBOUR[-1]) + 1) % 4)]  # each within its share
    assert [_offer(loop, clock, payload, tile) for tile in tiles] == [True, True, False]


def test_a_version_is_never_published_on_another_tiles_keys() -> None:
    loop, sent, clock = _loop()
    assert _offer(loop, clock, codec.encode_trip_batch(road_batch(TILE, BEFORE, 0)))
    loop.step()
    update = next(p for _, p, kind in sent if kind == MessageKind.TILE_UPDATE)
    diff = next(p for _, p, kind in sent if kind == MessageKind.TILE_DIFF)
    check_own_tile(update_key(TILE), update, MessageKind.TILE_UPDATE)
    check_own_tile(diff_key(TILE), diff, MessageKind.TILE_DIFF)
    check_own_tile(errors_key(NEIGHBOUR), update, MessageKind.ERROR_REPORT)  # other kinds are not versions
    with pytest.raises(StateError, match=f"tile {TILE} refused on the keys of tile {NEIGHBOUR}"):
        check_own_tile(update_key(NEIGHBOUR), update, MessageKind.TILE_UPDATE)
    with pytest.raises(StateError, match="refused"):
        check_own_tile(diff_key(NEIGHBOUR), diff, MessageKind.TILE_DIFF)
    with pytest.raises(StateError, match="refused"):
        check_own_tile(update_key(TILE), diff, MessageKind.TILE_DIFF)  # a diff on an update key


def test_held_bytes_sync_equals_a_by_key_reference_whatever_objects_the_keys_are() -> None:
    """Random windows over a few keys, handed as the same objects, as equal copies, or new
    with sizes: the held bytes are always those of a plain by-key recomputation."""
    import random

    from egcvmap_stream.domain import TripKey
    from egcvmap_stream.worker.bounds import HeldTrips

    rng = random.Random(7)
    held = HeldTrips(WorkerConfig("held-1"))
    reference: dict[str, dict[TripKey, int]] = {}
    objects: dict[str, dict[TripKey, TripKey]] = {}  # the key objects a tile's window hands now
    for _ in range(2000):
        tile = rng.choice(("0", "1"))
        names = rng.sample(range(8), rng.randint(0, 5))
        window = []
        for name in names:
            key = TripKey("v", f"t{name}", tile)
            known = objects.setdefault(tile, {}).get(key)
            fresh = TripKey("v", f"t{name}", tile)
            window.append(known if known is not None and rng.random() < 0.8 else fresh)
        added = {TripKey("v", k.trip_id, tile): rng.randint(1, 1000) for k in window
                 if rng.random() < 0.3 and k not in reference.get(tile, {})}
        old = reference.get(tile, {})
        sizes = {**old, **added}
        reference[tile] = {k: sizes[k] for k in window if k in sizes}
        objects[tile] = {k: k for k in window}
        held.sync(tile, window, added)
        assert held.total_bytes == sum(sum(v.values()) for v in reference.values())
