"""The worker loop with a tile store of each kind, no zenoh: stored before published, restored
with its history."""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
from postgres_cluster import ScratchCluster, StoreOpener
from updater_scenes import SECOND, MedianFuser, TripMaker, ground_truth, tile_at

from egcvmap_stream import codec
from egcvmap_stream.admission.cut import CUT_SLACK_M
from egcvmap_stream.domain import TileExtent, TripBatch
from egcvmap_stream.geometry import clip_element
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.store import TileStore
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.ingest import IngestRequest, Verdict
from egcvmap_stream.worker.loop import WorkerLoop

TILE = tile_at(48.137)
T0 = 1_767_225_600 * SECOND
CONFIG = UpdaterConfig(window=WindowConfig(max_trips=4),
                       triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))


class CheckingOutbox:
    """Records outputs; at each update, checks the store already holds that version."""

    def __init__(self, store: TileStore) -> None:
        self.store = store
        self.versions: list[int] = []

    def publish(self, key: str, payload: bytes, kind: str) -> None:
        if kind == MessageKind.TILE_UPDATE:
            update = codec.decode_tile_update(payload)
            stored = self.store.load_tile(update.tile)
            assert stored is not None and stored.version == update.version
            assert stored.update_payload == payload
            self.versions.append(update.version)


def _cut(batch: TripBatch) -> TripBatch:
    frame = TileFrame(batch.tile)
    bounds = frame.context_bounds_m(CONFIG.window.margin_m + CUT_SLACK_M)
    pieces = []
    for e in batch.elements:
        local = frame.to_local(e.points)
        if shapely.contains_xy(shapely.box(*bounds), local[:, 0], local[:, 1]).all():
            pieces.append(e)  # inside: kept exactly as sent
        else:
            clipped = clip_element(local, e.cls.is_closed, bounds)
            pieces.extend(e.with_points(frame.to_lonlat(p)) for p in clipped)
    return dataclasses.replace(batch, elements=tuple(pieces))


def _loop(store: TileStore, clock: FakeClock) -> tuple[WorkerLoop, CheckingOutbox]:
    outbox = CheckingOutbox(store)
    loop = WorkerLoop(WorkerConfig(worker_id="w"), CONFIG, MedianFuser(), outbox, clock=clock, store=store,
                      inline_fusion=True)
    return loop, outbox


def test_versions_are_stored_before_they_are_published_and_restored_with_their_diffs(
        open_store: StoreOpener) -> None:
    rng = np.random.default_rng(3)
    maker = TripMaker(TILE, rng)
    truth = ground_truth(TileExtent(), rng)
    batches = [maker.batch(truth, T0 + i * SECOND) for i in range(8)]
    clock = FakeClock(T0 + 10 * SECOND)
    answers: list[Verdict] = []
    with open_store() as store:
        loop, outbox = _loop(store, clock)
        for batch in batches[:5]:
            payload = codec.encode_trip_batch(batch)
            loop.offer(IngestRequest(trips_key(TILE), payload, None, clock.now_ns(), answers.append))
            loop.step()
            clock.advance(SECOND)
            loop.step()
        loop.close()
        assert outbox.versions == [1, 2, 3, 4, 5]
        assert [v.status.value for v in answers] == ["accepted"] * 5
        stored = store.load_tile(TILE)
        assert stored is not None
        # Stored as admitted: each element cut to the tile and its margin, in the codec's form.
        assert [t.payload for t in stored.trips] == [codec.encode_trip_batch(_cut(b)) for b in batches[1:5]]
    with open_store() as store:
        loop, outbox = _loop(store, clock)
        assert loop.restore() == 1
        kinds = [kind for kind, _ in loop.history.answer(TILE, since=2)]
        assert kinds == [MessageKind.TILE_DIFF] * 3  # 2 -> 3 -> 4 -> 5 from the stored diffs
        assert loop.history.latest_version(TILE) == 5
        # A retried batch is still a duplicate; new ones continue at version 6.
        loop.offer(IngestRequest(trips_key(TILE), codec.encode_trip_batch(batches[2]), None, clock.now_ns(),
                                 answers.append))
        for batch in batches[5:]:
            loop.offer(Received(trips_key(TILE), codec.encode_trip_batch(batch), None, clock.now_ns()))
        loop.step()
        clock.advance(SECOND)
        loop.step()
        loop.close()
        assert answers[-1].status.value == "duplicate"
        assert outbox.versions and outbox.versions[0] == 6


class RecordingOutbox:
    def __init__(self) -> None:
        self.published: list[tuple[str, bytes, str]] = []

    def publish(self, key: str, payload: bytes, kind: str) -> None:
        self.published.append((key, payload, kind))


def test_a_warm_standby_that_followed_the_holder_serves_on_as_a_cold_restore_would(
        postgres_server: ScratchCluster) -> None:
    """Two identical runs: in one a standby follows the holder's writes tile by tile
    (``refresh``, ``restore(tiles)``), in the other a worker restores cold at the end; both
    then take the same next trips: the same publications, byte for byte, and the same history."""
    from egcvmap_stream.store.postgres import PostgresTileStore

    tiles = (TILE, tile_at(48.138), tile_at(48.139))
    rng = np.random.default_rng(5)
    makers = {tile: TripMaker(tile, rng) for tile in tiles}
    truths = {tile: ground_truth(TileExtent(), rng) for tile in tiles}
    stream = [makers[tile].batch(truths[tile], T0 + i * SECOND)
              for i in range(14) for tile in [tiles[int(rng.integers(0, len(tiles)))]]]
    config = WorkerConfig(worker_id="w")

    def loop_on(store: PostgresTileStore, clock: FakeClock, outbox: RecordingOutbox) -> WorkerLoop:
        return WorkerLoop(config, CONFIG, MedianFuser(), outbox, clock=clock, store=store, inline_fusion=True)

    def feed(loop: WorkerLoop, clock: FakeClock, batches: list[TripBatch]) -> None:
        for batch in batches:
            loop.offer(Received(trips_key(batch.tile), codec.encode_trip_batch(batch), None, clock.now_ns()))
            loop.step()
            clock.advance(SECOND)
            loop.step()

    outcomes = []
    for warm in (True, False):
        dsn = postgres_server.create_database()
        clock = FakeClock(T0 + 20 * SECOND)
        with PostgresTileStore(dsn) as holder_store:
            holder = loop_on(holder_store, clock, RecordingOutbox())
            standby_store = PostgresTileStore(dsn, restorable=True)
            standby_outbox = RecordingOutbox()
            standby = loop_on(standby_store, clock, standby_outbox)
            standby.restore()
            followed = set()
            for start in range(0, 10, 3):  # the holder's turns, the standby looking in between
                feed(holder, clock, stream[start:start + 3])
                if warm:
                    written = standby_store.refresh()
                    followed.update(written)
                    standby.restore(written)
            holder.close()
        if warm:
            assert followed == {b.tile for b in stream[:12]}
            standby.restore(standby_store.refresh())
            taker, store, outbox = standby, standby_store, standby_outbox
        else:
            standby.close()
            standby_store.close()
            store, outbox = PostgresTileStore(dsn, restorable=True), RecordingOutbox()
            taker = loop_on(store, clock, outbox)
            taker.restore()
        assert outbox.published == []  # restoring publishes nothing
        assert taker.tiles() == sorted({b.tile for b in stream[:12]})
        answers = {(tile, since): taker.history.answer(tile, since) for tile in tiles for since in range(8)}
        feed(taker, clock, stream[12:])
        taker.close()
        store.close()
        outcomes.append((answers, outbox.published))
    assert outcomes[0][1], "the next trips published nothing: the comparison would be empty"
    assert outcomes[0] == outcomes[1]
