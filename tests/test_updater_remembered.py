"""The packed remembered keys against a reference made of Python objects (an ordered dict with
the window's rules: the oldest forgotten first, a key listed again on restore the newest),
over random keys across chunk boundaries, with the real hash and with every key colliding."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import pytest

from egcvmap_stream.domain import TripKey
from egcvmap_stream.updater import remembered
from egcvmap_stream.updater.remembered import CHUNK, KeyMemory, RememberedKeys

TILE = "1202300022311030010"


class Reference:
    """The remembered keys as one ordered dict (what the window held before they were packed)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.keys: OrderedDict[TripKey, None] = OrderedDict()

    def remember(self, key: TripKey) -> None:
        self.keys.pop(key, None)
        self.keys[key] = None
        while len(self.keys) > self.capacity:
            self.keys.popitem(last=False)


def _key(rng: np.random.Generator, n_trips: int) -> TripKey:
    # few vehicles and trip ids that repeat, some of them not ASCII (one a lone surrogate)
    trip = int(rng.integers(n_trips))
    names = {0: "trip-é-0", 1: "trip-\ud800", 2: "旅程-2"}
    return TripKey(f"veh{int(rng.integers(4))}", names.get(trip, f"trip-{trip:06d}"), TILE)


def _run(seed: int, capacity: int, steps: int) -> None:
    rng = np.random.default_rng(seed)
    memory, reference = KeyMemory(TILE, capacity), Reference(capacity)
    snapshots: list[tuple[RememberedKeys, tuple[TripKey, ...]]] = []
    for step in range(steps):
        key = _key(rng, 3 * capacity + 5)
        assert (key in memory) == (key in reference.keys), (seed, step)
        if key not in reference.keys:
            memory.remember(key)
            reference.remember(key)
        if rng.random() < 0.1:
            snapshots.append((memory.snapshot(), tuple(reference.keys)))
    final = memory.snapshot()
    assert tuple(final) == tuple(reference.keys) and final == tuple(reference.keys)
    assert len(final) == len(reference.keys) == len(memory)
    expected = tuple(reference.keys)
    for at in (0, 1, -1, len(expected) // 2, -len(expected)):
        if -len(expected) <= at < len(expected):
            assert final[at] == expected[at]
    assert final[3:-2] == expected[3:-2] and final[::5] == expected[::5] and final[::-1] == expected[::-1]
    with pytest.raises(IndexError):
        final[len(expected)]
    for snapshot, then in snapshots:  # a snapshot never changes afterwards
        assert tuple(snapshot) == then
        forgotten, added = final.changes_since(snapshot)  # type: ignore[misc]
        # the oldest forgotten, the newest added (a key may be forgotten and taken again)
        assert forgotten == list(then[: len(forgotten)])
        assert (*then[len(forgotten) :], *added) == expected


@pytest.mark.parametrize(("seed", "capacity"), [(0, 1), (1, 3), (2, CHUNK - 1), (3, CHUNK), (4, CHUNK + 1),
                                                (5, 3 * CHUNK + 7), (6, 500)])
def test_lookups_and_the_kept_keys_match_the_reference(seed: int, capacity: int) -> None:
    _run(seed, capacity, 6 * capacity + 40)


@pytest.mark.parametrize("capacity", [3, CHUNK + 1, 2 * CHUNK + 3])
def test_keys_that_all_share_one_hash_are_still_told_apart(
        monkeypatch: pytest.MonkeyPatch, capacity: int) -> None:
    monkeypatch.setattr(remembered, "key_hash", lambda vehicle_id, trip_id: 7)
    _run(10 + capacity, capacity, 4 * capacity + 20)


def test_a_key_of_another_tile_is_not_remembered() -> None:
    memory = KeyMemory(TILE, 8)
    memory.remember(TripKey("v", "t", TILE))
    assert TripKey("v", "t", TILE) in memory and TripKey("v", "t", TILE[:-1] + "1") not in memory
    with pytest.raises(ValueError, match="another tile"):
        memory.restore([TripKey("v", "u", TILE[:-1] + "1")])


@pytest.mark.parametrize("seed", range(6))
def test_restoring_remembers_each_listed_key_where_it_was_listed_last(seed: int) -> None:
    rng = np.random.default_rng(seed)
    capacity = int(rng.choice([2, CHUNK, CHUNK + 9]))
    before = [_key(rng, 2 * capacity) for _ in range(int(rng.integers(0, 2 * capacity)))]
    listed = [_key(rng, 2 * capacity) for _ in range(int(rng.integers(0, 3 * capacity)))]
    memory, reference = KeyMemory(TILE, capacity), Reference(capacity)
    for key in before:  # offered: a known key is a duplicate, not remembered again
        if key not in reference.keys:
            memory.remember(key)
            reference.remember(key)
    memory.restore(listed)
    for key in listed:
        reference.remember(key)
    assert tuple(memory.snapshot()) == tuple(reference.keys)
    assert all((k in memory) == (k in reference.keys) for k in before + listed)


def test_snapshots_of_other_tables_or_out_of_order_give_no_changes() -> None:
    a, b = KeyMemory(TILE, 10), KeyMemory(TILE, 10)
    for memory in (a, b):
        memory.remember(TripKey("v", "t", TILE))
    older = a.snapshot()
    a.remember(TripKey("v", "u", TILE))
    assert a.snapshot().changes_since(older) == ([], [TripKey("v", "u", TILE)])
    assert a.snapshot().changes_since(b.snapshot()) is None
    assert older.changes_since(a.snapshot()) is None  # newer than the one asked


def test_packed_keys_share_the_vehicle_string_and_come_back_with_the_tile() -> None:
    memory = KeyMemory(TILE, 4 * CHUNK)
    for k in range(2 * CHUNK):
        memory.remember(TripKey("".join(["veh", "1"]), f"t{k}", TILE))
    keys = list(memory.snapshot())
    assert len({id(k.vehicle_id) for k in keys}) == 1 and all(k.tile == TILE for k in keys)
    assert [k.trip_id for k in keys] == [f"t{k}" for k in range(2 * CHUNK)]
