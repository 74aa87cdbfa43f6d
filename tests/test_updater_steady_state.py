"""Whole-window behaviour with noisy trips and a median fuser: no churn when nothing changes,
and real changes come through."""

from __future__ import annotations

import numpy as np
import pytest
from updater_scenes import SECOND, MedianFuser, TripMaker, ground_truth, tile_at

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import Publication, TileUpdater, UpdaterConfig

TILE = tile_at(48.14, 11.58)
T0 = 1_780_000_000 * SECOND


class Stream:
    """One noisy trip per minute over a tile, each fused at its debounce deadline."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.truth = ground_truth(TileFrame(TILE).extent(5.0), rng)
        self.maker = TripMaker(TILE, rng)
        self.updater: TileUpdater = UpdaterConfig().build(TILE)
        self.fuser = MedianFuser()
        self.now = T0

    def trip(self) -> Publication | None:
        self.now += 60 * SECOND
        assert self.updater.on_batch(self.maker.batch(self.truth, self.now), self.now).accepted
        deadline = self.updater.next_deadline_ns()
        assert deadline == self.now + 500_000_000
        request = self.updater.poll(deadline)
        assert request is not None
        fused = self.fuser.fuse(request.trips, request.extent)
        return self.updater.on_fused(request, fused, deadline, self.fuser.name, self.fuser.model_id)

    def published_local(self) -> list[MapElement]:
        update = self.updater.latest_update()
        assert update is not None
        frame = TileFrame(TILE)
        return [MapElement(e.cls, frame.to_local(e.points), e.score, e.element_id) for e in update.elements]


@pytest.mark.slow
def test_steady_state_touches_under_two_percent_of_elements_per_version() -> None:
    touched = held = versions = 0
    for seed in (300, 301):  # not the seeds the defaults were chosen on
        stream = Stream(seed)
        for _ in range(25):  # fill the window and settle
            stream.trip()
        for _ in range(50):
            pub = stream.trip()
            assert pub is not None  # every new trip changes the window: a version, usually empty
            touched += len(pub.diff.added) + len(pub.diff.removed) + len(pub.diff.modified)
            held += len(pub.update.elements)
            versions += 1
    share = touched / held
    assert share < 0.02, f"{share:.2%} of elements touched per version over {versions} versions"


def _mid_y(element: MapElement) -> float:
    return float(np.interp(0.0, element.points[:, 0], element.points[:, 1]))


def test_map_changes_come_through() -> None:
    stream = Stream(302)
    for _ in range(15):
        stream.trip()
    dividers = sorted((e for e in stream.truth if e.cls is ElementClass.LANE_DIVIDER), key=_mid_y)
    target = dividers[2]
    crosswalks = [e for e in stream.truth if e.cls is ElementClass.CROSSWALK]
    gone, new_cw = crosswalks[0], crosswalks[0].with_points(crosswalks[0].points + np.array([8.0, 0.0]))
    truth = [e for e in stream.truth if e is not target and e is not gone]
    stream.truth = [*truth, target.with_points(target.points + np.array([0.0, 1.2])), new_cw]
    before = {e.element_id: e for e in stream.published_local()}
    div_id = next(i for i, e in before.items() if e.cls is ElementClass.LANE_DIVIDER
                  and abs(_mid_y(e) - _mid_y(target)) < 0.6)
    cw_id = next(i for i, e in before.items() if e.cls is ElementClass.CROSSWALK
                 and np.abs(e.points.mean(axis=0) - gone.points.mean(axis=0)).max() < 1.0)
    shifted = removed = added = None
    for n in range(1, 11):
        stream.trip()
        now = {e.element_id: e for e in stream.published_local()}
        if shifted is None and div_id in now and _mid_y(now[div_id]) - _mid_y(before[div_id]) > 0.6:
            shifted = n
        if removed is None and cw_id not in now:
            removed = n
        if added is None and any(e.cls is ElementClass.CROSSWALK and
                                 np.abs(e.points.mean(axis=0) - new_cw.points.mean(axis=0)).max() < 1.0
                                 for e in now.values()):
            added = n
    # Moves follow the most recent covering trips: the divider keeps its id and moves once
    # shift_trips new trips saw it displaced. Existence follows each element's sequential
    # test: markings seen on 95 % of passes (p1 >= 0.8) go and come within 5 new trips.
    assert shifted == UpdaterConfig().publication.shift_trips
    assert removed is not None and added is not None and removed <= 5 and added <= 5, (removed, added)
