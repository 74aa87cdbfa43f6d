"""kill -9 a worker process at several points of a stream, restart it on the same state (a SQLite
state directory, or a PostgreSQL store where the restart first waits out the dead one's lease).

No acknowledged trip is lost, versions stay strictly increasing and are never reused, and
every version (window, stable ids, content hash) equals the one an uncrashed updater makes
from the same stream: the crashes are invisible in the map.
"""

from __future__ import annotations

import os
import signal
import threading

import pytest

from egcvmap_stream import codec
from egcvmap_stream.domain import TileUpdate, TripBatch
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import state_key
from egcvmap_stream.protocol import IngestStatus, MessageKind
from egcvmap_stream.services import ChildService
from egcvmap_stream.tiles import region_of, split_trip
from egcvmap_stream.transport.ingest import IngestAck
from egcvmap_stream.transport.queries import get_replies
from egcvmap_stream.updater import TriggerConfig, WindowConfig
from egcvmap_stream.updater.config import SECOND_NS
from egcvmap_stream.updater.tile_updater import UpdaterConfig
from egcvmap_stream.vehicle import VehiclePublisher

from .conftest import accepted_once, row_of_tiles, synthetic_trip, wait_for
from .worker_stores import WorkerStore

pytestmark = [pytest.mark.integration, pytest.mark.slow]

WINDOW = 6
DEBOUNCE_MS = 20
TRIPS = 12
#: After which trip's acknowledgement the worker is killed, and how:
#: "acked" at once, "published" once its version is visible, "in_flight" while the next
#: trip's ingest query is on its way (its reply may be lost: the vehicle retries).
KILLS = {2: "acked", 5: "published", 8: "in_flight"}


def _worker_args(endpoint: str) -> list[str]:
    return ["--connect", endpoint, "--fuser", "classical", "--window-trips", str(WINDOW),
            "--debounce-ms", str(DEBOUNCE_MS), "--max-pending-trips", "1", "--metrics-interval", "0"]


def _reference_config() -> UpdaterConfig:
    """What ``egcvmap worker`` builds from the options above."""
    return UpdaterConfig(
        window=WindowConfig(max_trips=WINDOW),
        triggers=TriggerConfig(debounce_ns=DEBOUNCE_MS * 1_000_000, max_pending_trips=1,
                               max_staleness_ns=5 * SECOND_NS),
    )


def _reference_versions(batches: list[TripBatch]) -> list[TileUpdate]:
    """An uncrashed updater fed the same batches, fusing after each (as the worker does)."""
    fuser = ClassicalFuser()
    updater = _reference_config().build(batches[0].tile)
    versions = []
    for batch in batches:
        now = batch.captured_at_ns + SECOND_NS
        assert updater.on_batch(batch, now).accepted
        request = updater.poll(now + DEBOUNCE_MS * 1_000_000)
        assert request is not None
        publication = updater.on_fused(request, fuser.fuse(request.trips, request.extent), now,
                                       fuser.name, fuser.model_id)
        assert publication is not None
        versions.append(publication.update)
    return versions


def _state(session, tile: str) -> TileUpdate | None:
    result = get_replies(session, state_key(tile), timeout_s=2.0)
    updates = [codec.decode_tile_update(r.payload) for r in result.replies
               if r.kind == MessageKind.TILE_UPDATE]
    return updates[0] if updates else None


def _start(endpoint: str, store: WorkerStore, region: str) -> ChildService:
    worker = store.start("crashy", region, _worker_args(endpoint))
    worker.wait_line(r"egcvmap worker crashy .* serving", 60.0)
    return worker


def _kill(worker: ChildService) -> None:
    os.kill(worker.proc.pid, signal.SIGKILL)
    worker.proc.wait(timeout=30)


def test_kill_9_at_several_points_loses_nothing_and_changes_nothing(
        router_endpoint: str, client_session, worker_store: WorkerStore) -> None:
    tile = row_of_tiles(1)[0]
    batches = [next(b for b in split_trip(synthetic_trip([tile], i, seed=21)) if b.tile == tile)
               for i in range(TRIPS)]
    region = region_of(tile)
    checker = client_session()
    seen: list[TileUpdate] = []  # every version observed on the state queryable, in order
    acknowledged: list[IngestAck] = []
    worker = _start(router_endpoint, worker_store, region)
    try:
        with VehiclePublisher(client_session()) as vehicle:
            for i, batch in enumerate(batches):
                mode = KILLS.get(i - 1)
                if mode == "in_flight":  # kill while this trip's query is on its way
                    result: list[IngestAck] = []
                    sender = threading.Thread(target=lambda b=batch, out=result: out.append(
                        vehicle.publish_batch_acked(b, retries=20, timeout_s=1.0)))
                    sender.start()
                    _kill(worker)
                    worker = _start(router_endpoint, worker_store, region)
                    sender.join(timeout=120)
                    ack = result[0]
                    assert ack.status in (IngestStatus.ACCEPTED, IngestStatus.DUPLICATE), ack
                else:
                    ack = vehicle.publish_batch_acked(batch, retries=20, timeout_s=1.0)
                    assert accepted_once(ack), ack
                acknowledged.append(ack)
                if KILLS.get(i) == "acked":
                    _kill(worker)
                    worker = _start(router_endpoint, worker_store, region)

                def fused(trip_id: str = batch.trip_id) -> bool:
                    latest = _state(checker, tile)
                    if latest is not None and (not seen or seen[-1].version != latest.version):
                        seen.append(latest)
                    return latest is not None and trip_id in latest.trip_ids

                assert wait_for(fused, 60.0), (i, [u.version for u in seen])
                if KILLS.get(i) == "published":
                    _kill(worker)
                    worker = _start(router_endpoint, worker_store, region)
    finally:
        worker.stop()

    reference = _reference_versions([a.batch for a in acknowledged])
    by_version = {u.version: u for u in seen}
    assert [u.version for u in seen] == sorted(by_version), "a version went backwards or repeated"
    for version, update in by_version.items():
        expected = reference[version - 1]
        assert update.trip_ids == expected.trip_ids, version
        assert update.content_hash == expected.content_hash, version
        assert [e.element_id for e in update.elements] == [e.element_id for e in expected.elements]
    final = seen[-1]
    assert final.version == TRIPS  # one version per trip: no version lost, reused or added
    assert final.trip_ids == tuple(b.trip_id for b in batches[-WINDOW:])
    # Nothing acknowledged was lost: every trip is remembered by the stored state.
    with worker_store.open() as store:
        stored = store.load_tile(tile)
    assert stored is not None and stored.version == TRIPS
    assert {a.batch.key for a in acknowledged} <= set(stored.seen)
    assert [t.key for t in stored.trips] == [b.key for b in batches[-WINDOW:]]
