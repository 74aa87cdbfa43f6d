"""The demo's offline fusion of each tile's final window, against the tile updater that fused it.

Oracles: the window is the updater's own last ``FusionRequest`` (what a worker hands its
fuser), its fusion the result the updater was answered with, and the figures hand-known
maps (nothing scores 0, equal maps differ by 0; the difference is theirs).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from egcvmap_stream import codec
from egcvmap_stream.admission.step import AdmissionRules, Admitted, admit
from egcvmap_stream.demo.analysis import SentBatch, area_map
from egcvmap_stream.demo.offline import compare_with_offline, final_windows, fuse_windows
from egcvmap_stream.domain import LocalTrip, MapElement, TileUpdate
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.sim.district import District
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig, WindowConfig
from egcvmap_stream.updater.tile_updater import FusionRequest

CONFIG = UpdaterConfig(window=WindowConfig(max_trips=4, max_age_ns=10**18, max_future_skew_ns=10**18),
                       triggers=TriggerConfig(debounce_ns=0, max_pending_trips=1))
#: Batches split wider than the window's margin: the worker's admission cuts them, so a
#: window rebuilt from the batches as sent, uncut, would differ from the updater's.
SENT_MARGIN_M = 12.0

Run = tuple[list[SentBatch], dict[str, TileUpdate], dict[str, tuple[FusionRequest, list[MapElement]]]]


@pytest.fixture(scope="module")
def district() -> District:
    return simulate_district(11, DistrictConfig(tiles_x=2, tiles_y=1, n_trips=10, change_at_fraction=None))


@pytest.fixture(scope="module")
def run(district: District) -> Run:
    """Stream the district as a worker does (admission, then the tile's updater, each trip fused
    at once); keep what was sent, the last version per tile and the fusion behind it."""
    fuser = ClassicalFuser()
    rules = AdmissionRules((), CONFIG.window.margin_m)
    updaters = {tile: CONFIG.build(tile) for tile in district.tiles}
    sent: list[SentBatch] = []
    replicas: dict[str, TileUpdate] = {}
    fusions: dict[str, tuple[FusionRequest, list[MapElement]]] = {}
    for k, trip in enumerate(district.trips):
        now = trip.captured_at_ns
        for batch in split_trip(trip, SENT_MARGIN_M):
            if batch.tile not in updaters or not batch.elements:
                continue
            sent.append(SentBatch(k, now, now, batch))
            admitted = admit(trips_key(batch.tile), codec.encode_trip_batch(batch), now, rules)
            if not isinstance(admitted, Admitted):  # nothing within the window's margin: refused
                continue
            updater = updaters[batch.tile]
            if not updater.on_batch(admitted.batch, now).accepted or (request := updater.poll(now)) is None:
                continue
            fused = list(fuser.fuse(request.trips, request.extent))
            publication = updater.on_fused(request, fused, now, fuser.name, fuser.model_id)
            if publication is not None:
                replicas[batch.tile] = publication.update
                fusions[batch.tile] = (request, fused)
    assert set(replicas) == set(district.tiles)
    return sent, replicas, fusions


def _same_trip(a: LocalTrip, b: LocalTrip) -> bool:
    if (a.vehicle_id, a.trip_id, a.captured_at_ns, a.condition) != (b.vehicle_id, b.trip_id, b.captured_at_ns,
                                                                      b.condition):
        return False
    if (a.coverage_m is None) != (b.coverage_m is None):
        return False
    if a.coverage_m is not None and not np.array_equal(a.coverage_m, b.coverage_m):
        return False
    return _same_elements(a.elements, b.elements)


def _same_elements(a: Sequence[MapElement], b: Sequence[MapElement]) -> bool:
    return len(a) == len(b) and all(x.cls is y.cls and np.array_equal(x.points, y.points)
                                    for x, y in zip(a, b, strict=True))


def test_each_final_window_is_the_updaters_last_request_and_fuses_to_its_answer(run: Run) -> None:
    sent, replicas, fusions = run
    windows = final_windows(sent, replicas, CONFIG.window.margin_m)
    assert set(windows) == set(replicas)
    cut_somewhere = False
    for tile, window in windows.items():
        request, _ = fusions[tile]
        assert window.version == replicas[tile].version
        assert window.trip_ids == request.trip_ids and len(window.trip_ids) == CONFIG.window.max_trips
        assert window.extent == request.extent
        assert all(_same_trip(a, b) for a, b in zip(window.trips, request.trips, strict=True)), tile
        as_sent = {(s.batch.tile, s.batch.trip_id): s.batch for s in sent}
        cut_somewhere |= any(len(as_sent[(tile, t.trip_id)].elements) != len(t.elements)
                             or any(len(e.points) != len(s.points) for e, s in
                                    zip(t.elements, as_sent[(tile, t.trip_id)].elements, strict=False))
                             for t in window.trips)
    assert cut_somewhere  # the admission's cut was needed to match (the test can fail without it)

    offline = fuse_windows(windows, ClassicalFuser())
    for tile, elements in offline.items():
        assert _same_elements(elements, fusions[tile][1]), tile


def test_a_version_naming_a_trip_that_was_not_sent_is_refused(run: Run) -> None:
    sent, replicas, _ = run
    tile = sorted(replicas)[0]
    missing = replicas[tile].trip_ids[-1]
    kept = [s for s in sent if (s.batch.tile, s.batch.trip_id) != (tile, missing)]
    with pytest.raises(ValueError, match=f"tile {tile} version {replicas[tile].version}: trip {missing} was "
                                         "never sent"):
        final_windows(kept, replicas, CONFIG.window.margin_m)
    with pytest.raises(ValueError, match=f"trip {missing} was sent more than once"):
        again = [s for s in sent if (s.batch.tile, s.batch.trip_id) == (tile, missing)]
        final_windows(sent + again, replicas, CONFIG.window.margin_m)


def test_nothing_published_against_the_truth_offline_scores_0_and_minus_the_truth(
        run: Run, district: District) -> None:
    sent, replicas, _ = run
    windows = final_windows(sent, replicas, CONFIG.window.margin_m)
    at_ns = district.trips[-1].captured_at_ns
    truth = {tile: list(district.ground_truth_tile(tile, at_ns)) for tile in district.tiles}
    nothing: dict[str, list[MapElement]] = {tile: [] for tile in district.tiles}
    figures = compare_with_offline(district, at_ns, nothing, truth, windows)
    # The truth, offered as the map, is the perfect map: each tile is scored within its own
    # bounds (a z19 tile here is about 65 m across, not the simulator's 60 m scene).
    assert figures["published_mAP"] == 0.0 and figures["offline_mAP"] == 100.0
    assert figures["published_minus_offline_mAP"] == -figures["offline_mAP"]
    classes = sorted({e.cls.value for elements in truth.values() for e in elements})
    assert figures["published_AP"] == dict.fromkeys(classes, 0.0)
    offline_ap = figures["offline_AP"]
    assert isinstance(offline_ap, dict) and sorted(offline_ap) == classes
    assert figures["offline_mAP"] == pytest.approx(np.mean(list(offline_ap.values())), abs=0.01)
    assert figures["published_minus_offline_AP"] == {cls: -ap for cls, ap in offline_ap.items()}
    tiles = figures["tiles"]
    assert isinstance(tiles, dict) and set(tiles) == set(district.tiles)
    for tile, row in tiles.items():
        assert row["published_mAP"] == 0.0 and row["offline_mAP"] == 100.0, tile
        assert row["published_minus_offline_mAP"] == -row["offline_mAP"]
        assert row["truth_elements"] == row["offline_elements"] == len(truth[tile])
        assert row["published_elements"] == 0 and row["window_trips"] == CONFIG.window.max_trips
        assert row["version"] == replicas[tile].version


def test_the_difference_is_published_minus_offline(run: Run, district: District) -> None:
    sent, replicas, _ = run
    windows = final_windows(sent, replicas, CONFIG.window.margin_m)
    at_ns = district.trips[-1].captured_at_ns
    offline = fuse_windows(windows, ClassicalFuser())
    # the published map with one tile's elements dropped: that tile alone, and the area, lose
    published = {tile: list(offline[tile]) for tile in district.tiles}
    dropped = district.tiles[0]
    published[dropped] = []
    figures = compare_with_offline(district, at_ns, published, offline, windows)
    assert figures["offline_mAP"] == round(area_map(district, at_ns, offline), 2)
    assert figures["published_mAP"] == round(area_map(district, at_ns, published), 2)
    assert figures["published_minus_offline_mAP"] == pytest.approx(
        figures["published_mAP"] - figures["offline_mAP"], abs=0.011)
    assert figures["published_minus_offline_mAP"] < 0
    tiles = figures["tiles"]
    assert isinstance(tiles, dict)
    assert tiles[dropped]["published_mAP"] == 0.0 and tiles[dropped]["offline_mAP"] > 0
    assert tiles[dropped]["published_minus_offline_mAP"] == -tiles[dropped]["offline_mAP"]
    for tile in district.tiles[1:]:
        assert tiles[tile]["published_minus_offline_mAP"] == 0.0
