"""Snapshots: a restored updater continues versions, ids and decisions exactly."""

from __future__ import annotations

import numpy as np
import pytest
from updater_scenes import SECOND, MedianFuser, TripMaker, ground_truth, settle, tile_at

from egcvmap_stream.errors import StateError
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import (
    Publication,
    TileUpdater,
    TriggerConfig,
    UpdaterConfig,
    UpdaterState,
    WindowConfig,
)

TILE = tile_at(35.68, 139.69)
T0 = 1_770_000_000 * SECOND
CONFIG = UpdaterConfig(window=WindowConfig(max_trips=4, seen_capacity=6),
                       triggers=TriggerConfig(max_pending_trips=2))


def _stream(seed: int, n: int) -> list[tuple[int, object]]:
    rng = np.random.default_rng(seed)
    truth = ground_truth(TileFrame(TILE).extent(5.0), rng)
    maker = TripMaker(TILE, rng)
    out = []
    t = T0
    for i in range(n):
        t += int(rng.integers(100, 3000)) * 1_000_000
        out.append((t, maker.batch(truth[: 6 + i % 5], t - int(rng.integers(0, 5)) * SECOND)))
        if i % 4 == 3:  # a retried trip
            out.append((t + 1, out[-2][1]))
    return out


def _run(updater: TileUpdater, clock: FakeClock, events: list, fuser: MedianFuser) -> list[Publication]:
    pubs: list[Publication] = []
    for t, batch in events:
        pubs += settle(updater, fuser, clock, t)
        updater.on_batch(batch, clock.now_ns())
    return pubs + settle(updater, fuser, clock, clock.now_ns() + 60 * SECOND)


@pytest.mark.parametrize("cut", [3, 9, 14])
def test_restored_updater_continues_identically(cut: int) -> None:
    events = _stream(5, 16)
    fuser = MedianFuser()
    clock = FakeClock(T0)
    first = CONFIG.build(TILE)
    pubs = _run(first, clock, events[:cut], fuser)
    state = first.snapshot()
    assert isinstance(state, UpdaterState) and state.version == first.version
    resumed = CONFIG.build(TILE, resume=state)
    assert resumed.latest_update() == first.latest_update()
    assert resumed.counters == first.counters and resumed.window_keys == first.window_keys
    # The run without the restart, on the same inputs at the same times.
    rest = [(max(t, clock.now_ns()), b) for t, b in events[cut:]]
    ref_clock = FakeClock(T0)
    reference = CONFIG.build(TILE)
    ref_pubs = _run(reference, ref_clock, events[:cut], fuser) + _run(reference, ref_clock, rest, fuser)
    pubs += _run(resumed, clock, rest, fuser)
    assert [p.update for p in pubs] == [p.update for p in ref_pubs]
    assert [p.diff for p in pubs] == [p.diff for p in ref_pubs]
    assert resumed.snapshot() == reference.snapshot()
    assert pubs[-1].update.version >= 2
    versions = [p.update.version for p in pubs]
    assert versions == list(range(1, len(versions) + 1))


def test_snapshot_during_a_fusion_asks_for_it_again() -> None:
    up = CONFIG.build(TILE)
    events = _stream(8, 2)
    for t, batch in events[:2]:
        up.on_batch(batch, t)
    request = up.poll(up.next_deadline_ns() or 0)
    assert request is not None
    resumed = CONFIG.build(TILE, resume=up.snapshot())
    again = resumed.poll(request.requested_at_ns)
    assert again is not None and again.trip_keys == request.trip_keys
    assert again.request_id == request.request_id + 1  # request ids are not reused either


def test_restoring_another_tiles_state_is_refused() -> None:
    state = CONFIG.build(TILE).snapshot()
    with pytest.raises(StateError):
        CONFIG.build(tile_at(10.0), resume=state)


def test_duplicates_survive_a_restore() -> None:
    up = CONFIG.build(TILE)
    events = _stream(9, 8)
    for t, batch in events:
        up.on_batch(batch, t)
    resumed = CONFIG.build(TILE, resume=up.snapshot())
    for t, batch in events:
        assert resumed.on_batch(batch, t + SECOND).reason in {"duplicate_trip", "stale_trip"}
