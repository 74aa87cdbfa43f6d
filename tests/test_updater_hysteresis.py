"""Stable ids, geometric hysteresis (the tolerance rule), and existence as the updater applies it."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from updater_scenes import SECOND, tile_at, to_batch

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import (
    EvidenceConfig,
    ExistenceConfig,
    Publication,
    PublicationConfig,
    TileUpdater,
    ToleranceConfig,
    UpdaterConfig,
)
from egcvmap_stream.updater.evidence import MISSED, OBSERVED, UNCOVERED, TripEvidence
from egcvmap_stream.updater.existence import ACCEPTED, Existence, thresholds
from egcvmap_stream.updater.hashing import quantise_score
from egcvmap_stream.updater.hysteresis import reconcile
from egcvmap_stream.updater.identity import polyline_chamfer
from egcvmap_stream.updater.inputs import quantise_fused, trip_observations
from egcvmap_stream.updater.publication import (
    Recent,
    observed_recently,
    recent_verdict,
    recent_verdicts,
)
from egcvmap_stream.updater.tolerance import positional_tolerance, standard_errors

TILE = tile_at(40.4, -3.7)
HALF = TileFrame(TILE).extent(5.0).size_m / 2
T0 = 1_760_000_000 * SECOND
DIV = ElementClass.LANE_DIVIDER


def _line(y: float, cls: ElementClass = DIV, score: float = 0.9, support: int | None = 5,
          x0: float = -HALF, x1: float = HALF) -> MapElement:
    return MapElement(cls, [[x0, y], [0.5 * (x0 + x1), y], [x1, y]], score, None, support)


#: Existence decided on one sighting (ln(0.85 / 0.05) = 2.83 >= ln(0.98 / 0.1) = 2.28; four
#: misses in a row reject), so these tests of ids and geometry publish from the first trip;
#: the test itself is in test_updater_existence.
ONE_SIGHTING = UpdaterConfig(existence=ExistenceConfig(existence_alpha=0.1, removal_rate=0.05,
                                                     min_detection_rate=0.85, max_detection_rate=0.85))


class Driver:
    """Feeds one observing trip per step and answers each fusion with a given result."""

    def __init__(self, config: UpdaterConfig | None = None) -> None:
        self.updater: TileUpdater = (config or ONE_SIGHTING).build(TILE)
        self.now = T0
        self.step = 0

    def refuse(self, fused: list[MapElement],
               trip_elements: list[MapElement] | None = None) -> Publication | None:
        self.step += 1
        self.now += 10 * SECOND
        trip = LocalTrip("veh", f"t{self.step:04d}", self.now, tuple(trip_elements or fused))
        assert self.updater.on_batch(to_batch(TILE, trip), self.now).accepted
        request = self.updater.poll(self.updater.next_deadline_ns() or self.now)
        assert request is not None
        self.now += SECOND
        return self.updater.on_fused(request, fused, self.now, "test", "test-1")

    def ids(self) -> dict[str, np.ndarray]:
        update = self.updater.latest_update()
        assert update is not None
        frame = TileFrame(TILE)
        return {e.element_id or "": frame.to_local(e.points) for e in update.elements}


def test_new_ids_are_deterministic_and_never_reused() -> None:
    d = Driver()
    pub = d.refuse([_line(-5.0), _line(5.0)])
    assert pub is not None
    assert [e.element_id for e in pub.update.elements] == [f"{TILE}-1-0", f"{TILE}-1-1"]
    # The line at 25 m is added at once (no trip looked there before), the one at 9 m too
    # (the first trip covered it and missed it, -1.85, the second saw it, +2.83: it leans
    # to exists). The line at 5 m is
    # covered (within coverage_dilate_m of the line at 9 m) and missed: removed once its
    # test rejects it.
    added: list[str] = []
    removed: list[str] = []
    for _ in range(8):
        pub = d.refuse([_line(-5.0), _line(25.0), _line(9.0)])
        assert pub is not None
        added += [e.element_id or "" for e in pub.diff.added]
        removed += pub.diff.removed
    assert added == [f"{TILE}-2-0", f"{TILE}-2-1"]
    assert removed == [f"{TILE}-1-1"]
    assert f"{TILE}-1-1" not in d.ids()


def test_ids_survive_small_and_moderate_moves() -> None:
    d = Driver(replace(ONE_SIGHTING, evidence=EvidenceConfig(align_min_points=10**6)))  # offsets not undone
    first = d.refuse([_line(-5.0), _line(0.0, ElementClass.STOP_LINE, x0=-3, x1=3)])
    assert first is not None
    before = d.ids()
    # 0.1 m: below the 0.15 m floor -> unchanged, the previous geometry is kept verbatim.
    pub = d.refuse([_line(-4.9), _line(0.1, ElementClass.STOP_LINE, x0=-3, x1=3)])
    assert pub is not None and pub.diff.is_empty and d.ids().keys() == before.keys()
    assert all(np.array_equal(d.ids()[k], before[k]) for k in before)
    # 1.0 m: beyond any tolerance (cap 0.7 m), within the 1.5 m match distance -> modified
    # once the recent trips see the new place more often than the old one.
    modified: set[str] = set()
    for _ in range(PublicationConfig().evidence_trips):
        pub = d.refuse([_line(-4.0), _line(1.0, ElementClass.STOP_LINE, x0=-3, x1=3)])
        assert pub is not None and not pub.diff.added and not pub.diff.removed
        modified |= {e.element_id or "" for e in pub.diff.modified}
    assert modified == set(before)
    assert np.allclose(d.ids()[f"{TILE}-1-0"][:, 1], -4.0, atol=1e-6)


def test_matching_is_one_to_one_and_by_class() -> None:
    # 2.4 m apart: beyond twice the observation distance, so two markings (closer, the second
    # would be a fragment of the first: the evidence could not tell them apart); the trips'
    # offsets not undone, as the fused line between them would pull every trip onto one
    d = Driver(replace(ONE_SIGHTING, evidence=EvidenceConfig(align_min_points=10**6)))
    d.refuse([_line(-1.2), _line(1.2)])
    added: list[MapElement] = []
    for _ in range(2):  # the first trip missed the stop line: two sightings accept it
        pub = d.refuse([_line(0.0), _line(0.0, ElementClass.STOP_LINE)])
        assert pub is not None and not pub.diff.removed
        added += pub.diff.added
    # One divider keeps an id (the nearer one; ties go to the first), the other is kept
    # unmatched (a miss or two is no rejection); the stop line at the same place does not
    # take the divider's id.
    assert [e.cls for e in added] == [ElementClass.STOP_LINE]
    assert len(d.ids()) == 3


def test_tolerance_follows_the_documented_rule() -> None:
    cfg = ToleranceConfig()
    n = UpdaterConfig().identity.resample_points
    extent = TileFrame(TILE).extent(5.0)
    offsets = [0.12, -0.31, 0.05, 0.4, -0.2, 0.0, 0.27]
    trips = [LocalTrip("v", f"t{i}", 0, (_line(y, x0=-HALF - 5, x1=HALF + 5),))
             for i, y in enumerate(offsets)]
    trips.append(LocalTrip("v", "far", 0, (_line(9.0),)))  # too far to observe it
    obs = [trip_observations(t, extent, n) for t in trips]
    m = len(offsets)
    sigma = math.sqrt(sum(o * o for o in offsets) / (m - 1))
    for support, k, cap, se_prev in [(7, 3.0, 0.5, 0.1), (3, 3.0, 0.5, 0.0), (7, 1.0, 0.5, 0.05),
                                     (None, 3.0, 2.0, 0.3)]:
        config = ToleranceConfig(tolerance_k=k, tolerance_cap_m=cap)
        fused = _line(0.0, support=support)
        se = sigma / math.sqrt(support or m)
        assert standard_errors([fused], obs, config, n) == [pytest.approx(se, abs=1e-12)]
        expected = min(max(k * math.hypot(se_prev, se), config.tolerance_floor_m), cap)
        assert positional_tolerance(fused, obs, config, n, se_prev) == pytest.approx(expected, abs=1e-12)
    # Seen by fewer than two trips: the spread is unknown, se is the cap.
    assert standard_errors([_line(20.0), _line(9.0)], obs, cfg, n) == [cfg.tolerance_cap_m] * 2


def _reconcile_move(spread: float, previous_se_m: float, move_m: float = 0.3) -> str:
    """What happens to an element at y = 0 when fused at ``move_m`` from trips scattered by ``spread``.

    Observations count within 0.1 m, trip offsets are not undone and six trips are too few
    for an evidence verdict (``evidence_trips`` 7), so the tolerance rule
    decides whenever the trips see the fused place more often than the published one.
    """
    cfg = UpdaterConfig(evidence=EvidenceConfig(align_min_points=10**6),
                        publication=PublicationConfig(move_distance_m=0.1, evidence_trips=7))
    extent = TileFrame(TILE).extent(5.0)
    previous = MapElement(DIV, _line(0.0).points, 0.9, "kept", 6)
    trips = [LocalTrip("v", f"t{i}", 0, (_line(move_m + s * spread),)) for i, s in enumerate([1, -1] * 3)]
    obs = [TripEvidence.of(trip_observations(t, extent, cfg.identity.resample_points), None) for t in trips]
    accepted = Existence(llr=thresholds(cfg.existence)[1], decision=ACCEPTED)
    result = reconcile([previous], [previous_se_m], [accepted], [_line(move_m, support=6)], obs, [True] * 6,
                       TILE, 2, cfg)
    assert len(result.elements) == 1 and result.elements[0].element_id == "kept"
    return "modified" if result.modified else "unchanged"


def test_noisy_window_widens_the_tolerance() -> None:
    """The same 0.3 m move is a change for a tightly observed element, noise for a scattered one."""
    assert _reconcile_move(0.05, previous_se_m=0.05) == "modified"  # tolerance at the floor
    assert _reconcile_move(0.5, previous_se_m=0.2) == "unchanged"  # tolerance at the cap
    assert _reconcile_move(0.05, previous_se_m=0.05, move_m=0.1) == "unchanged"  # under the floor


def test_markedly_better_evidence_refines_the_geometry() -> None:
    # Set from few trips (se 0.5 m): six tight trips refine it although 0.3 m < 0.5 m.
    assert _reconcile_move(0.05, previous_se_m=0.5) == "modified"
    # Scattered trips (se about 0.27 m) are better than one trip, but not by half of 0.5 m...
    assert _reconcile_move(0.6, previous_se_m=0.5) == "unchanged"
    # ...and moves under the floor are never refinements.
    assert _reconcile_move(0.05, previous_se_m=0.5, move_m=0.1) == "unchanged"


def test_an_element_its_trips_keep_seeing_stays_whatever_its_score() -> None:
    rng = np.random.default_rng(7)
    d = Driver()
    events = 0
    for s in rng.uniform(0.0, 1.0, 30):
        pub = d.refuse([_line(-5.0), _line(5.0, score=float(s))])
        assert pub is not None
        events += len(pub.diff.added) + len(pub.diff.removed)
    assert events == 2  # both dividers added once, never removed


def test_polyline_chamfer_ignores_resampling_and_direction() -> None:
    a = MapElement(DIV, [[0.0, 0.0], [10.0, 0.0]])
    b = MapElement(DIV, [[10.0, 0.3], [4.0, 0.3], [0.0, 0.3]])
    assert polyline_chamfer(a, b, 7) == pytest.approx(0.3, abs=1e-12)
    assert polyline_chamfer(a, b, 20) == pytest.approx(polyline_chamfer(b, a, 5), abs=1e-12)


def test_a_line_that_grew_keeps_its_id() -> None:
    d = Driver()
    d.refuse([_line(0.0, x0=-10.0, x1=5.0)])
    pub = d.refuse([_line(0.0, x0=-10.0, x1=HALF)])  # seen further: Chamfer >> 1.5 m, on the line
    assert pub is not None and not pub.diff.added and not pub.diff.removed
    assert [e.element_id for e in pub.diff.modified] == [f"{TILE}-1-0"]


def test_a_fused_line_that_takes_over_a_published_fragment_publishes_its_whole_extent() -> None:
    """Two published pieces of one line, then the fuser joins them: no paint leaves the map.

    By hand: ``k`` (x -40..22) and ``x`` (10..30) are published. The joined line (-40..30) is
    matched to ``k`` (the longer overlap) and grows it by 8 m, under the 10 m extent
    tolerance; ``x`` is left unmatched with 12 of its 20 m (x 10..23 within 1 m of ``k``)
    along ``k``, a merged fragment. Kept at its own geometry, ``k`` would end at 22 and leave
    x 22..30 unpublished though every trip and the fuser see it; taking the joined line over
    ``x``, ``k`` takes the joined line's geometry.
    """
    d = Driver()
    d.refuse([_line(0.0, x0=-40.0, x1=0.0), _line(0.0, x0=10.0, x1=30.0)])
    d.refuse([_line(0.0, x0=-40.0, x1=22.0), _line(0.0, x0=10.0, x1=30.0)])  # grown by 22 m: modified
    ids = d.ids()
    assert sorted(round(float(p[:, 0].max())) for p in ids.values()) == [22, 30]
    grown = next(i for i, p in ids.items() if round(float(p[:, 0].max())) == 22)
    joined = _line(0.0, x0=-40.0, x1=30.0)
    pub = d.refuse([joined])
    assert pub is not None
    ids = d.ids()
    assert list(ids) == [grown]  # the fragment merged, under the grown line's id
    assert np.allclose(ids[grown], joined.points, atol=1e-3)


def test_trips_that_saw_an_element_keep_it_when_the_fuser_drops_it() -> None:
    d = Driver()
    d.refuse([_line(0.0)])
    for _ in range(6):  # the fuser drops it, the trips still see it
        d.refuse([_line(8.0)], trip_elements=[_line(0.0), _line(8.0)])
        assert len(d.ids()) == 2
    # A trip that saw only a line 8 m away did not look there (its estimated coverage
    # reaches coverage_dilate_m): no evidence, the line stays.
    d = Driver()
    d.refuse([_line(0.0)])
    d.refuse([_line(8.0)])
    assert len(d.ids()) == 2


def test_a_repainted_line_follows_the_recent_trips_despite_faint_old_paint() -> None:
    """The fuser still gives the old line; trips see it 1.2 m aside, one also the old paint."""
    d = Driver()
    lanes = [_line(-8.0), _line(0.0), _line(8.0)]
    for _ in range(PublicationConfig().evidence_trips):
        d.refuse(lanes)
    (moving,) = [i for i, pts in d.ids().items() if abs(pts[:, 1].mean()) < 0.01]
    before = set(d.ids())
    # One trip sees it displaced, the others where it is: nothing moves.
    d.refuse(lanes, trip_elements=[_line(-8.0), _line(1.2), _line(8.0)])
    assert abs(d.ids()[moving][:, 1].mean()) < 0.01
    for k in range(PublicationConfig().shift_trips):
        seen = [_line(-8.0), _line(1.2), _line(8.0)] + ([_line(0.0)] if k == 0 else [])
        d.refuse(lanes, trip_elements=seen)
    ids = d.ids()
    assert set(ids) == before  # the same element, moved: no id churn
    assert ids[moving][:, 1].mean() == pytest.approx(1.2, abs=0.05)
    # The next trips see it where it now is: it stays there though the fuser lags.
    d.refuse(lanes, trip_elements=[_line(-8.0), _line(1.2), _line(8.0)])
    assert d.ids()[moving][:, 1].mean() == pytest.approx(1.2, abs=0.05)


def test_a_line_is_not_shifted_onto_another_published_line() -> None:
    # observed within 0.7 m, so lines 1.5 m apart are told apart (twice 0.7 is less) and both publish
    d = Driver(replace(ONE_SIGHTING, evidence=EvidenceConfig(observe_distance_m=0.7)))
    lanes = [_line(0.0), _line(1.5), _line(8.0)]
    for _ in range(PublicationConfig().evidence_trips):
        d.refuse(lanes)
    before = d.ids()
    assert len(before) == 3
    for _ in range(PublicationConfig().evidence_trips):  # trips see only the line at 1.5 m
        d.refuse(lanes, trip_elements=[_line(1.5), _line(8.0)])
    after = d.ids()
    for i, pts in after.items():
        if i in before:
            assert np.abs(pts - before[i]).max() < 1e-9, i


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 5),
       st.lists(st.lists(st.sampled_from([OBSERVED, MISSED, UNCOVERED]), min_size=6, max_size=6),
                min_size=1, max_size=8))
def test_recent_verdicts_are_each_rows_verdict(evidence_trips: int, rows: list[list[int]]) -> None:
    config = PublicationConfig(evidence_trips=evidence_trips, shift_trips=1)
    matrix = np.array(rows, dtype=np.int8)
    verdicts, seen = recent_verdicts(matrix, config)
    assert verdicts == [recent_verdict(row, config) for row in matrix]
    assert seen == [observed_recently(row, config) for row in matrix]


def test_recent_verdicts_of_hand_picked_rows() -> None:
    rows = np.array([[OBSERVED, UNCOVERED, OBSERVED, OBSERVED],  # three covering trips, all observed
                     [MISSED, OBSERVED, UNCOVERED, OBSERVED],  # the three covering: mixed
                     [MISSED, UNCOVERED, MISSED, UNCOVERED]], dtype=np.int8)  # two covering: unknown
    verdicts, seen = recent_verdicts(rows, PublicationConfig(evidence_trips=3, shift_trips=1))
    assert verdicts == [Recent.OBSERVED_ALL, Recent.MIXED, Recent.UNKNOWN]
    assert seen == [3, 2, 0]


def test_quantise_fused_names_the_first_invalid_element() -> None:
    line = [[0.0, 0.0], [4.0, 0.0]]
    good = MapElement(ElementClass.LANE_DIVIDER, line, 0.25)
    cases = [
        ([good, MapElement(ElementClass.STOP_LINE, line, 1.5)], "elements_m[1].score"),
        ([good, MapElement(ElementClass.STOP_LINE, line, float("nan"))], "elements_m[1].score"),
        ([MapElement(ElementClass.STOP_LINE, [[0.0, 0.0], [np.inf, 1.0]], 2.0), good],
         "elements_m[0].points"),  # points are checked before the score
        ([good, MapElement(ElementClass.STOP_LINE, line, -0.1),
          MapElement(ElementClass.STOP_LINE, line, 7.0)], "elements_m[1].score"),
    ]
    for elements, field_name in cases:
        with pytest.raises(InvalidMessage) as info:
            quantise_fused(elements)
        assert info.value.field == field_name and info.value.reason == "invalid_fusion"


def test_quantise_fused_scores_are_quantise_score_of_each() -> None:
    rng = np.random.default_rng(3)
    raw: list[float | None] = [None, 0.0, 1.0, 0.00005, 0.00015, 0.99995, *rng.uniform(0.0, 1.0, 40).tolist()]
    line = [[0.0, 0.0], [4.0, 0.0]]
    for scores in (raw, [np.float64(s) if s is not None else None for s in raw]):
        got = quantise_fused([MapElement(ElementClass.LANE_DIVIDER, line, s) for s in scores])
        assert [e.score for e in got] == [quantise_score(s) for s in scores]
        assert all(type(e.score) is type(quantise_score(s)) for e, s in zip(got, scores, strict=True))
