"""A map change reaches the published map within a few trips; steady-state diffs stay small.

Runs the tile updater core with the classical fuser on a simulated clock (no zenoh): the
worker loop drives exactly these calls. A straight road's truth changes at once: the
middle divider moves 1.2 m, its crosswalk is removed, a new crosswalk is painted.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
from road_trips import AFTER, BEFORE, SECOND_NS, TILE, RoadTruth, reflects, road_batch

from egcvmap_stream.domain import MapElement, TileUpdate
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import TriggerConfig, WindowConfig
from egcvmap_stream.updater.diff import apply_diff, empty_update
from egcvmap_stream.updater.tile_updater import UpdaterConfig

WINDOW = 10
STEADY_TRIPS = 60


class Run:
    """Feed trips one by one; each is fused at once (debounce 0), as a worker would."""

    def __init__(self) -> None:
        config = UpdaterConfig(window=WindowConfig(max_trips=WINDOW, max_future_skew_ns=10**18),
                               triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))
        self.updater = config.build(TILE)
        self.fuser = ClassicalFuser()
        self.now_ns = 0
        self.replica: TileUpdate = empty_update(TILE)
        self.touched: list[tuple[int, int]] = []  # (elements touched, elements) per version

    def trip(self, truth: RoadTruth, index: int) -> None:
        batch = road_batch(TILE, truth, index, seed=11)
        self.now_ns = max(self.now_ns + SECOND_NS, batch.captured_at_ns)
        assert self.updater.on_batch(batch, self.now_ns).accepted
        request = self.updater.poll(self.now_ns)
        assert request is not None
        elements = self.fuser.fuse(request.trips, request.extent)
        publication = self.updater.on_fused(request, elements, self.now_ns, self.fuser.name,
                                            self.fuser.model_id)
        if publication is None:
            return
        diff = publication.diff
        self.replica = apply_diff(self.replica, diff)
        assert self.replica.content_hash == publication.update.content_hash
        self.touched.append((len(diff.added) + len(diff.removed) + len(diff.modified),
                             len(publication.update.elements)))

    def local_elements(self) -> list[MapElement]:
        frame = TileFrame(TILE)
        return [e.with_points(frame.to_local(e.points)) for e in self.replica.elements]


@dataclass(frozen=True)
class Outcome:
    steady_touched: int
    steady_held: int
    steady_worst: float
    reflected_after: dict[str, int]


@pytest.fixture(scope="module")
def outcome() -> Outcome:
    run = Run()
    index = 0
    for _ in range(2 * WINDOW):  # fill the window, then renew it once with settled trips
        run.trip(BEFORE, index)
        index += 1
    warm = len(run.touched)
    for _ in range(STEADY_TRIPS):
        run.trip(BEFORE, index)
        index += 1
    steady = run.touched[warm:]
    assert all(reflects(run.local_elements(), BEFORE, AFTER).values())
    reflected_after: dict[str, int] = {}
    for new_trips in range(1, WINDOW + 1):
        run.trip(AFTER, index)
        index += 1
        for kind, ok in reflects(run.local_elements(), AFTER, BEFORE).items():
            if ok:
                reflected_after.setdefault(kind, new_trips)
            else:
                reflected_after.pop(kind, None)  # must stay reflected once it is
    result = Outcome(sum(t for t, _ in steady), sum(n for _, n in steady),
                     max((t / max(n, 1) for t, n in steady), default=0.0), reflected_after)
    share = result.steady_touched / max(result.steady_held, 1)
    print(f"\nsteady state: {len(steady)} versions, {result.steady_touched} element changes over "
          f"{result.steady_held} element-versions = {100 * share:.2f} "
          f"% per version (worst version {100 * result.steady_worst:.1f} %); "
          f"map change reflected after new trips: {reflected_after}")
    return result


def test_steady_state_diffs_touch_under_two_percent_of_elements(outcome: Outcome) -> None:
    assert outcome.steady_touched / max(outcome.steady_held, 1) < 0.02


def test_map_change_is_reflected_within_the_window_and_stays(outcome: Outcome) -> None:
    assert set(outcome.reflected_after) == {"divider_shifted", "crosswalk_added", "crosswalk_removed"}
    assert max(outcome.reflected_after.values()) <= WINDOW


def test_map_change_is_reflected_within_five_new_trips(outcome: Outcome) -> None:
    assert max(outcome.reflected_after.values()) <= 5, outcome.reflected_after
