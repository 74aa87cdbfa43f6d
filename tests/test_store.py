"""The tile stores, each test on SQLite and on PostgreSQL: round trips, idempotency, snapshots,
restore of versions and stable ids."""

from __future__ import annotations

import contextlib
from dataclasses import fields, replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from postgres_cluster import StoreOpener
from store_writes import TileWindow
from updater_scenes import SECOND, MedianFuser, TripMaker, ground_truth, tile_at

from egcvmap_stream import codec
from egcvmap_stream.domain import TileExtent, TripKey
from egcvmap_stream.errors import StateError
from egcvmap_stream.store import StoredDiff, TileStore
from egcvmap_stream.store.database import StateLocked
from egcvmap_stream.store.records import decode_counters, decode_pending, decode_published, encode_published
from egcvmap_stream.updater import PublishedState, TileUpdater, TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.updater.remembered import CHUNK

TILE = tile_at(48.137)
T0 = 1_767_225_600 * SECOND
CONFIG = UpdaterConfig(window=WindowConfig(max_trips=4, seen_capacity=8),
                       triggers=TriggerConfig(debounce_ns=SECOND, max_pending_trips=100))


def batches(n: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    truth = ground_truth(TileExtent(), rng)
    maker = TripMaker(TILE, rng)
    return [maker.batch(truth, T0 + i * SECOND) for i in range(n)]


def test_saved_payloads_round_trip_bit_exact_and_are_written_once(open_store: StoreOpener) -> None:
    batch = batches(1)[0]
    payload = codec.encode_trip_batch(batch)
    updater = CONFIG.build(TILE)
    with open_store() as store:
        assert store.created
        assert updater.on_batch(batch, T0 + 5).accepted
        store.save(TILE, updater.snapshot(), T0 + 5, payloads={batch.key: (payload, T0 + 5)})
        assert not updater.on_batch(batch, T0 + 6).accepted  # a resend
        # A trip already stored keeps the bytes and receive time it was first saved with.
        store.save(TILE, updater.snapshot(), T0 + 6, payloads={batch.key: (b"resent", T0 + 6)})
        store_id = store.store_id
    with open_store() as store:
        assert not store.created and store.store_id == store_id
        assert store.tiles() == [TILE]
        stored = store.load_tile(TILE)
        assert stored is not None
        (trip,) = stored.trips
        assert trip.payload == payload and trip.received_at_ns == T0 + 5
        assert stored.seen == (batch.key,)
        state = store.load(TILE)
        assert state is not None and state.window[0].key == batch.key
        assert codec.encode_trip_batch(state.window[0]) == payload
        assert store.load_tile(tile_at(48.2)) is None


def test_a_trip_evicted_from_the_window_stays_a_duplicate_until_forgotten(open_store: StoreOpener) -> None:
    config = UpdaterConfig(window=WindowConfig(max_trips=2, seen_capacity=3))
    stream = batches(4, seed=5)
    keys = [b.key for b in stream]
    now = T0 + 10 * SECOND
    updater = config.build(TILE)
    with open_store() as store:
        for batch in stream:
            assert updater.on_batch(batch, now).accepted
            store.save(TILE, updater.snapshot(), now)
        stored = store.load_tile(TILE)
        assert stored is not None
        assert stored.seen == tuple(keys[1:])  # the window's seen_capacity 3: the oldest is forgotten
        assert [t.key for t in stored.trips] == keys[2:]  # max_trips 2: the oldest two evicted
    with open_store() as store:
        resumed = config.build(TILE, resume=store.load(TILE))
        assert resumed.on_batch(stream[1], now).reason == "duplicate_trip"  # evicted, still remembered
        assert resumed.on_batch(stream[0], now).reason == "stale_trip"  # forgotten: judged anew


def test_a_second_worker_on_the_same_state_is_refused(tmp_path: Path) -> None:
    with TileStore.in_dir(tmp_path), pytest.raises(StateLocked, match="held by another process"):
        TileStore.in_dir(tmp_path, lock_timeout_s=0.1)
    with TileStore.in_dir(tmp_path):  # released at close
        pass


def _run(updater: TileUpdater, fuser: MedianFuser, store: TileStore, stream: list, start: int,
         payloads: dict) -> list:
    """Feed ``stream``, fuse when due, save before every publication; returns publications."""
    published = []
    for i, batch in enumerate(stream):
        now = T0 + (start + i) * 2 * SECOND
        outcome = updater.on_batch(batch, now)
        if outcome.accepted:
            store.save(TILE, updater.snapshot(), now, payloads={batch.key: (payloads[batch.key], now)})
        request = updater.poll(now + SECOND)
        if request is not None:
            pub = updater.on_fused(request, fuser.fuse(request.trips, request.extent), now + SECOND,
                                   fuser.name, fuser.model_id)
            if pub is not None:
                d = pub.diff
                diff = StoredDiff(d.from_version, d.to_version, codec.encode_tile_diff(d))
                store.save(TILE, updater.snapshot(), now + SECOND,
                           update_payload=codec.encode_tile_update(pub.update), diff=diff)
                published.append(pub)
            else:
                store.save(TILE, updater.snapshot(), now + SECOND)
    return published


def test_restore_continues_versions_ids_and_window_exactly(open_store: StoreOpener) -> None:
    stream = batches(10, seed=4)
    payloads = {b.key: codec.encode_trip_batch(b) for b in stream}
    fuser = MedianFuser()
    # Reference: one updater over the whole stream.
    with open_store("ref") as ref_store:
        reference = CONFIG.build(TILE)
        ref_pubs = _run(reference, fuser, ref_store, stream, 0, payloads)
    # Interrupted: the first half, close, restore from the store, the second half.
    with open_store() as store:
        first = CONFIG.build(TILE)
        pubs = _run(first, fuser, store, stream[:5], 0, payloads)
        before = first.snapshot()
    with open_store() as store:
        state = store.load(TILE)
        assert state == before  # bit-exact: window, seen, latest (ids, hash), pending, counters
        assert state.latest is not None and before.latest is not None
        # Each element's existence test, the trips it took in, and the held elements too.
        assert state.latest.existence == before.latest.existence
        assert any(x.passes > 0 for x in state.latest.existence)
        assert state.latest.tested_trips == before.latest.tested_trips
        assert len(state.latest.held_m) == len(before.latest.held_m)
        assert state.latest.held_existence == before.latest.held_existence
        resumed = CONFIG.build(TILE, resume=state)
        stored = store.load_tile(TILE)
        assert stored is not None and stored.update_payload == codec.encode_tile_update(pubs[-1].update)
        assert [(d.from_version, d.to_version) for d in stored.diffs] == [
            (p.diff.from_version, p.diff.to_version) for p in pubs]
        pubs += _run(resumed, fuser, store, stream[5:], 5, payloads)
        final = store.load(TILE)
    versions = [p.update.version for p in pubs]
    assert len(pubs) >= 6 and any(p.update.version > 5 for p in pubs)
    assert versions == sorted(set(versions)) and versions[0] == 1
    assert [p.update for p in pubs] == [p.update for p in ref_pubs]
    assert final == reference.snapshot()
    # Stable ids survived the restart: elements kept their ids across it.
    ids_before = {e.element_id for e in pubs[len(pubs) // 2 - 1].update.elements}
    assert ids_before & {e.element_id for e in pubs[-1].update.elements}


def test_a_published_state_stored_before_the_existence_tests_restores_accepted() -> None:
    stream = batches(4, seed=3)
    updater = CONFIG.build(TILE)
    fuser = MedianFuser()
    for batch in stream:
        now = batch.captured_at_ns + SECOND
        updater.on_batch(batch, now)
        request = updater.poll(now + 10 * SECOND)
        if request is not None:
            updater.on_fused(request, fuser.fuse(request.trips, request.extent), now, fuser.name, "")
    latest = updater.snapshot().latest
    assert latest is not None and latest.elements_m
    record = msgpack.unpackb(encode_published(latest), raw=False)
    for name in ("existence", "tested_trips", "held_m", "held_existence"):
        del record[name]  # the record as written before these fields existed
    old = decode_published(msgpack.packb(record, use_bin_type=True), "old")
    assert (old.existence, old.tested_trips, old.held_m) == ((), (), ())
    assert old.content_hash == latest.content_hash
    resumed = CONFIG.build(TILE, resume=replace(updater.snapshot(), latest=old))
    assert resumed.latest_update() == updater.latest_update()


def test_versions_are_never_reused(open_store: StoreOpener) -> None:
    stream = batches(6, seed=2)
    payloads = {b.key: codec.encode_trip_batch(b) for b in stream}
    with open_store() as store:
        updater = CONFIG.build(TILE)
        pubs = _run(updater, MedianFuser(), store, stream, 0, payloads)
        assert pubs
        latest = updater.snapshot().latest
        assert latest is not None
        stale = updater.snapshot()
    with open_store() as store:
        restored = CONFIG.build(TILE, resume=store.load(TILE))
        assert restored.version == latest.version
        older = replace(stale, latest=replace(latest, version=1))
        with pytest.raises(StateError, match="would replace"):
            store.save(TILE, older, T0)


def test_snapshot_without_payloads_encodes_the_batches_again(open_store: StoreOpener) -> None:
    updater = CONFIG.build(TILE)
    for i, batch in enumerate(batches(6, seed=1)):
        updater.on_batch(batch, T0 + i * SECOND)
    snapshot = updater.snapshot()
    assert len(snapshot.window) == 4 and len(snapshot.seen) == 6
    with open_store() as store:
        store.save(TILE, snapshot, T0 + 10 * SECOND)
    with open_store() as store:
        assert store.load(TILE) == snapshot


def test_a_transaction_groups_writes_and_rolls_back_together(open_store: StoreOpener) -> None:
    keys = [TripKey("v", f"t{i}", TILE) for i in range(3)]
    with open_store() as store:
        with pytest.raises(RuntimeError), store.transaction():
            TileWindow(TILE).add(store, keys[0], b"a", T0, T0)
            raise RuntimeError("crash before commit")
        assert store.load_tile(TILE) is None
        window = TileWindow(TILE)
        with store.transaction():
            for i, key in enumerate(keys):
                window.add(store, key, b"a", T0 + i, T0 + i)
        stored = store.load_tile(TILE)
        assert stored is not None and [t.key for t in stored.trips] == keys and stored.seen == tuple(keys)


def test_a_closed_store_refuses_use(open_store: StoreOpener) -> None:
    store = open_store()
    store.close()
    store.close()
    with pytest.raises(StateError, match="closed"):
        store.tiles()


def test_remembered_keys_beyond_one_packed_chunk_follow_every_snapshot(open_store: StoreOpener) -> None:
    config = UpdaterConfig(window=WindowConfig(max_trips=3, seen_capacity=2 * CHUNK + 5))
    base = batches(4, seed=3)
    rng = np.random.default_rng(2)
    updater = config.build(TILE)
    with open_store() as store:
        for step in range(5 * CHUNK):
            k = step if rng.random() < 0.8 else int(rng.integers(0, step + 1))  # some sent again
            batch = replace(base[k % 4], vehicle_id=f"veh{k % 3}", trip_id=f"trip-{k}",
                            captured_at_ns=T0 + k * SECOND)
            updater.on_batch(batch, T0 + step * SECOND + 1)
            store.save(TILE, updater.snapshot(), T0 + step)
            if step % 37 == 0 or step == 5 * CHUNK - 1:
                stored = store.load_tile(TILE)
                assert stored is not None and stored.seen == updater.snapshot().seen
        assert len(updater.snapshot().seen) == 2 * CHUNK + 5
    with open_store() as store:
        restored = config.build(TILE, resume=store.load(TILE))
        assert restored.snapshot().seen == updater.snapshot().seen


def test_remembered_keys_follow_every_snapshot_exactly(open_store: StoreOpener) -> None:
    config = UpdaterConfig(window=WindowConfig(max_trips=3, seen_capacity=5))
    stream = batches(12, seed=9)
    rng = np.random.default_rng(1)
    updater = config.build(TILE)
    with open_store() as store:
        for step in range(40):
            batch = stream[int(rng.integers(0, len(stream)))]  # repeats are duplicates
            updater.on_batch(batch, T0 + step)
            store.save(TILE, updater.snapshot(), T0 + step)
            if step % 7 == 0:  # another snapshot saved and rolled back, then the updater's again
                with pytest.raises(RuntimeError), store.transaction():
                    store.save(TILE, replace(updater.snapshot(), seen=()), T0 + step)
                    raise RuntimeError("crash before commit")
                store.save(TILE, updater.snapshot(), T0 + step)
            stored = store.load_tile(TILE)
            assert stored is not None and stored.seen == updater.snapshot().seen
    with open_store() as store:
        assert store.load(TILE) == updater.snapshot()


@given(st.binary(max_size=400))
def test_damaged_records_raise_only_state_errors(blob: bytes) -> None:
    for decode in (decode_published, decode_pending, decode_counters):
        with contextlib.suppress(StateError):
            decode(blob, "record")


_LEAVES = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
           | st.text(max_size=8) | st.binary(max_size=40))
_KEYS = st.sampled_from([*(f.name for f in fields(PublishedState)), "other"]) | st.text(max_size=8)


@given(st.recursive(_LEAVES, lambda inner: st.lists(inner, max_size=6)
                    | st.dictionaries(_KEYS, inner, max_size=10), max_leaves=30))
def test_well_formed_msgpack_of_the_wrong_shape_raises_only_state_errors(value: object) -> None:
    blob = msgpack.packb(value, use_bin_type=True)
    for decode in (decode_published, decode_pending, decode_counters):
        with contextlib.suppress(StateError):
            decode(blob, "record")


def test_the_stored_window_follows_snapshots_whatever_their_batch_objects(open_store: StoreOpener) -> None:
    """Windows drawn at random, each batch handed as the object saved last time or as an equal
    copy, some saves rolled back: the store holds exactly the window, each trip with the
    payload it was first saved with since it last entered."""
    from egcvmap_stream.domain import TripBatch

    rng = np.random.default_rng(3)
    made = {i: TripBatch("v", f"t{i}", TILE, T0 + i, ()) for i in range(8)}
    expected: dict[TripKey, bytes] = {}
    with open_store() as store:
        for step in range(120):
            names = sorted(rng.choice(8, size=int(rng.integers(0, 6)), replace=False).tolist())
            window = tuple(made[i] if rng.random() < 0.7 else replace(made[i]) for i in names)
            payloads = {b.key: (f"{b.trip_id}@{step}".encode(), T0 + step) for b in window}
            snapshot = TileWindow(TILE, list(window), [b.key for b in window]).snapshot()
            if rng.random() < 0.15:
                with pytest.raises(RuntimeError), store.transaction():
                    store.save(TILE, snapshot, T0 + step, payloads=payloads)
                    raise RuntimeError("crash before commit")
            else:
                store.save(TILE, snapshot, T0 + step, payloads=payloads)
                expected = {b.key: expected.get(b.key, payloads[b.key][0]) for b in window}
                made.update({int(b.trip_id[1:]): b for b in window})
            stored = store.load_tile(TILE)
            assert stored is not None or not expected
            assert {t.key: t.payload for t in (stored.trips if stored else ())} == expected
