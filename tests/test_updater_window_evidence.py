"""The window's evidence made per fusion from what each trip keeps: the same coverage as
``TripEvidence.of_trip`` makes of each trip alone (a ring, a self-crossing ring that needs
repair, a ring of too few points, no ring), point by point over and around the tile, and
the same as a prepared GEOS polygon of each ring says (the points on its edges included)."""

from __future__ import annotations

import numpy as np
import shapely

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent
from egcvmap_stream.updater.evidence import EvidenceConfig, TripEvidence, remembered_trip_offsets
from egcvmap_stream.updater.window_evidence import (
    evidence_of,
    keep_alignments,
    kept_evidence,
)

EXTENT = TileExtent(60.0, 5.0)
CONFIG = EvidenceConfig()


def _trip(trip_id: str, coverage_m: np.ndarray | None, rng: np.random.Generator) -> LocalTrip:
    line = MapElement(ElementClass.LANE_DIVIDER, rng.uniform(-30.0, 30.0, (4, 2)))
    return LocalTrip("v", trip_id, 0, (line,), coverage_m=coverage_m)


def _observations(trip: LocalTrip) -> dict[ElementClass, np.ndarray]:
    return {e.cls: e.points[None].copy() for e in trip.elements}


def test_evidence_made_per_fusion_covers_what_each_trip_alone_covers() -> None:
    rng = np.random.default_rng(5)
    square = np.array([[-20.0, -20.0], [20.0, -20.0], [20.0, 20.0], [-20.0, 20.0]])
    bowtie = np.array([[-25.0, -25.0], [25.0, 25.0], [25.0, -25.0], [-25.0, 25.0]])  # crosses itself
    star = np.array([[r * np.cos(a), r * np.sin(a)] for a, r in zip(
        np.linspace(0, 2 * np.pi, 11)[:-1], [35.0, 12.0] * 5, strict=True)])
    closed_bowtie = np.vstack([bowtie, bowtie[:1]])
    rings = [square, None, bowtie, square[:2], star, rng.uniform(-40.0, 40.0, (7, 2)), closed_bowtie,
             np.round(star)]
    trips = [_trip(f"t{i}", ring, rng) for i, ring in enumerate(rings)]
    kept = [kept_evidence(_observations(t), t, EXTENT, CONFIG) for t in trips]
    # a ring is not kept as a polygon; a trip without one keeps its estimated raster
    assert [isinstance(k, TripEvidence) for k in kept] == [False, True, False, True] + [False] * 4
    made = evidence_of(kept, trips)
    alone = [TripEvidence.of_trip(_observations(t), t.coverage_m, EXTENT, CONFIG) for t in trips]
    grid = np.stack(np.meshgrid(np.linspace(-41, 41, 83), np.linspace(-41, 41, 83)), axis=-1)
    points = np.concatenate([grid.reshape(-1, 2), rng.uniform(-45.0, 45.0, (2000, 2))])
    for m, a, trip in zip(made, alone, trips, strict=True):
        assert m.observations.keys() == a.observations.keys()
        assert all(np.array_equal(m.observations[c], a.observations[c]) for c in a.observations)
        assert type(m.coverage) is type(a.coverage)
        covered = m.covers(points)
        assert np.array_equal(covered, a.covers(points))
        if trip.coverage_m is not None and len(trip.coverage_m) >= 3:
            assert m.coverage is trip.coverage_m  # the ring is the coverage: no polygon kept or made
            ring = trip.coverage_m
            polygon = shapely.make_valid(shapely.polygons(np.vstack([ring, ring[:1]])))
            shapely.prepare(polygon)
            assert np.array_equal(covered, shapely.contains_xy(polygon, points[:, 0], points[:, 1]))
            assert 0 < covered.sum() < len(points)  # the check reads inside and outside each ring


def test_no_trips_no_evidence() -> None:
    assert evidence_of([], []) == []


def test_alignment_memo_outlives_the_fusion_that_made_it() -> None:
    """A ringed trip's evidence is made again per fusion; its alignment memo is not lost with it."""
    rng = np.random.default_rng(9)
    square = np.array([[-20.0, -20.0], [20.0, -20.0], [20.0, 20.0], [-20.0, 20.0]])
    trips = [_trip(f"t{i}", square if i % 2 else None, rng) for i in range(4)]
    published = [MapElement(ElementClass.LANE_DIVIDER, e.points + 0.3) for t in trips for e in t.elements]
    kept = [kept_evidence(_observations(t), t, EXTENT, CONFIG) for t in trips]
    first = evidence_of(kept, trips)
    offsets = remembered_trip_offsets(first, published, CONFIG, 20)
    keep_alignments(kept, first)
    again = evidence_of(kept, trips)
    assert all(len(e.aligned) == 32 for e in again)  # every trip, ringed or not, remembers
    # a planted memo is what the next fusion reads: it is not measured again
    planted = again[1].aligned[:16] + np.array([7.0, -2.0]).tobytes()
    object.__setattr__(again[1], "aligned", planted)
    keep_alignments(kept, again)
    read = remembered_trip_offsets(evidence_of(kept, trips), published, CONFIG, 20)
    assert read[1].tolist() == [7.0, -2.0]
    others = [k for k in range(len(trips)) if k != 1]
    assert [read[k].tobytes() for k in others] == [offsets[k].tobytes() for k in others]
