"""The vectorised evidence rule (and id matching) gives exactly what the plain loops give."""

from __future__ import annotations

import numpy as np
import pytest
from evidence_reference import evidence_matrix as reference_matrix
from evidence_reference import match_one_to_one as reference_match
from evidence_reference import recent_shift as reference_shift
from evidence_reference import trip_offset as reference_offset

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.geometry import resample
from egcvmap_stream.updater import EvidenceConfig, IdentityConfig, PublicationConfig, evidence
from egcvmap_stream.updater.evidence import (
    MISSED,
    OBSERVED,
    UNCOVERED,
    Observations,
    TripEvidence,
    evidence_matrices,
    evidence_matrix,
    trip_offset,
    trip_offsets,
)
from egcvmap_stream.updater.identity import ResampleCache, match_one_to_one, resampled_stack
from egcvmap_stream.updater.publication import recent_shift

CONFIG = EvidenceConfig()
PUBLICATION = PublicationConfig()
N = IdentityConfig().resample_points
MATCH_M = IdentityConfig().match_distance_m
CLASSES = tuple(ElementClass)


def _element(rng: np.random.Generator, cls: ElementClass) -> MapElement:
    centre = rng.uniform(-25.0, 25.0, 2)
    if cls.is_closed:
        w, h = rng.uniform(0.5, 4.0, 2)
        ring = centre + np.array([[-w, -h], [w, -h], [w, h], [-w, h]])
        return MapElement(cls, ring, float(rng.uniform(0.2, 1.0)))
    length = rng.uniform(1.0, 60.0)
    angle = rng.uniform(0.0, np.pi)
    along = np.linspace(-0.5, 0.5, int(rng.integers(2, 6)))[:, None] * length
    pts = centre + along * [np.cos(angle), np.sin(angle)] + rng.normal(0.0, 0.1, (len(along), 2))
    return MapElement(cls, pts, float(rng.uniform(0.2, 1.0)))


def _observations(rng: np.random.Generator, truth: list[MapElement]) -> Observations:
    """Noisy, partial, shifted copies of some of ``truth``, some strays, sometimes a class absent."""
    shift = rng.normal(0.0, 0.7, 2)
    pieces: dict[ElementClass, list[np.ndarray]] = {}
    for e in truth:
        if rng.random() < 0.3:
            continue
        pts = resample(e.points, N, e.cls.is_closed)
        if not e.cls.is_closed and rng.random() < 0.3:
            pts = resample(pts[: int(rng.integers(2, N))], N)  # seen in part
        piece = pts + shift + rng.normal(0.0, rng.choice([0.05, 0.5]), (N, 2))
        pieces.setdefault(e.cls, []).append(piece)
        if rng.random() < 0.1:
            pieces[e.cls].append(piece.copy())  # the same piece twice: equally near segments
    for _ in range(int(rng.integers(0, 3))):
        stray = _element(rng, CLASSES[int(rng.integers(len(CLASSES)))])
        pieces.setdefault(stray.cls, []).append(resample(stray.points, N, stray.cls.is_closed))
    if rng.random() < 0.1:
        pieces.setdefault(ElementClass.STOP_LINE, []).append(np.repeat(rng.uniform(-20, 20, (1, 2)), N, 0))
    drop = [c for c in pieces if rng.random() < 0.15]  # a class the trip did not report
    return {c: np.stack(p) for c, p in pieces.items() if c not in drop}


def _coverage(rng: np.random.Generator) -> np.ndarray | None:
    kind = rng.random()
    if kind < 0.25:
        return None  # no coverage ring: the trip looked everywhere
    if kind < 0.3:
        return rng.uniform(-30, 30, (2, 2))  # too few points to be a ring: none
    centre = rng.uniform(-15.0, 15.0, 2)
    angles = np.sort(rng.uniform(0.0, 2 * np.pi, int(rng.integers(3, 9))))
    radii = rng.uniform(5.0, 35.0, len(angles))
    return centre + np.c_[np.cos(angles), np.sin(angles)] * radii[:, None]


def _case(seed: int) -> tuple[list[MapElement], list[TripEvidence], list[MapElement]]:
    rng = np.random.default_rng(seed)
    n_classes = int(rng.integers(0, 4))
    present = [CLASSES[i] for i in rng.choice(len(CLASSES), n_classes, replace=False)]
    truth = [_element(rng, present[int(rng.integers(n_classes))]) for _ in range(int(rng.integers(0, 25)))] \
        if present else []
    n_trips = int(rng.integers(0, 8))
    trips = [TripEvidence.of(_observations(rng, truth), _coverage(rng)) for _ in range(n_trips)]
    published = [e for e in truth if rng.random() < 0.8]
    return truth, trips, published


@pytest.mark.parametrize("seed", range(60))
def test_offsets_and_matrices_match_the_plain_loop(seed: int) -> None:
    elements, trips, published = _case(seed)
    offsets = trip_offsets([t.observations for t in trips], published, CONFIG, N)
    for trip, offset in zip(trips, offsets, strict=True):
        expected = reference_offset(trip.observations, published, CONFIG, N)
        assert offset.tobytes() == expected.tobytes()
        assert trip_offset(trip.observations, published, CONFIG, N).tobytes() == expected.tobytes()
    radii = (CONFIG.observe_distance_m, PUBLICATION.move_distance_m, 0.05, 3.0)
    for radius, got in zip(radii, evidence_matrices(elements, trips, offsets, CONFIG, N, radii), strict=True):
        want = reference_matrix(elements, trips, offsets, CONFIG, N, radius)
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(evidence_matrix(elements, trips, offsets, CONFIG, N),
                                  reference_matrix(elements, trips, offsets, CONFIG, N))


def test_the_random_cases_reach_every_outcome() -> None:
    seen: set[int] = set()
    for seed in range(60):
        elements, trips, published = _case(seed)
        offsets = trip_offsets([t.observations for t in trips], published, CONFIG, N)
        seen |= set(evidence_matrix(elements, trips, offsets, CONFIG, N).ravel().tolist())
    assert seen == {OBSERVED, MISSED, UNCOVERED}


def test_no_elements_or_no_trips() -> None:
    elements, trips, published = _case(3)
    assert evidence_matrix([], trips, [np.zeros(2)] * len(trips), CONFIG, N).shape == (0, len(trips))
    assert evidence_matrix(elements, [], [], CONFIG, N).shape == (len(elements), 0)
    empty = TripEvidence.of({}, None)
    assert (evidence_matrix(elements, [empty], [np.zeros(2)], CONFIG, N) == MISSED).all()
    assert trip_offsets([{}], published, CONFIG, N)[0].tolist() == [0.0, 0.0]
    assert all(o.tolist() == [0.0, 0.0] for o in trip_offsets([t.observations for t in trips], [], CONFIG, N))


@pytest.mark.parametrize("seed", range(30))
def test_matching_measures_only_nearby_pairs_and_matches_the_same(seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    truth, _, published = _case(seed)
    moved = [MapElement(e.cls, e.points + rng.normal(0.0, rng.choice([0.1, 1.0, 3.0]), 2), e.score)
             for e in truth if rng.random() < 0.9]
    got = match_one_to_one(published, moved, MATCH_M, N, ResampleCache())
    assert got == reference_match(published, moved, MATCH_M, N)
    assert got == match_one_to_one(published, moved, MATCH_M, N)


def test_resampling_in_bulk_is_resampling_one_by_one() -> None:
    elements, _, _ = _case(7)
    cache = ResampleCache()
    stack = resampled_stack(elements, N, cache)
    for e, row in zip(elements, stack, strict=True):
        assert row.tobytes() == resample(e.points, N, e.cls.is_closed).tobytes()
    assert resampled_stack(elements[::-1], N, cache).tobytes() == stack[::-1].tobytes()


def _shift_case(seed: int) -> tuple[list[TripEvidence], list[MapElement], list[np.ndarray]]:
    """Trips that see most published lines moved alike by about 1.2 m, some still in place."""
    rng = np.random.default_rng(seed)
    published = [_element(rng, ElementClass.LANE_DIVIDER) for _ in range(int(rng.integers(1, 12)))]
    move = rng.normal(0.0, 1.0, 2)
    move *= rng.uniform(0.9, 1.6) / np.hypot(*move)
    trips = []
    for _ in range(int(rng.integers(3, 7))):
        pieces = []
        for e in published:
            pts = resample(e.points, N)
            if rng.random() < 0.8:
                pieces.append(pts + move + rng.normal(0.0, 0.1, (N, 2)))
            if rng.random() < 0.25:
                pieces.append(pts + rng.normal(0.0, 0.1, (N, 2)))  # the old paint, faintly
        pieces += [resample(_element(rng, ElementClass.LANE_DIVIDER).points, N) for _ in range(3)]
        trips.append(TripEvidence.of({ElementClass.LANE_DIVIDER: np.stack(pieces)}, None))
    return trips, published, [np.zeros(2)] * len(trips)


def test_recent_shift_measures_only_pieces_within_reach_and_matches_measuring_all() -> None:
    """Pieces beyond ``shift_reach_m`` are skipped; the shift is the same, bit for bit."""
    found = 0
    cases = [(*_case(seed)[1:], None) for seed in range(60)] + [_shift_case(seed) for seed in range(60)]
    for config in (PUBLICATION, PublicationConfig(evidence_trips=2, shift_trips=1)):
        for trips, published, given in cases:
            offsets = given or trip_offsets([t.observations for t in trips], published, CONFIG, N)
            rows = evidence_matrix(published, trips, offsets, CONFIG, N)
            for element, row in zip(published, rows, strict=True):
                got = recent_shift(element, row, trips, offsets, config, N)
                expected = reference_shift(element, row, trips, offsets, config, N)
                assert (got is None) == (expected is None)
                if got is not None and expected is not None:
                    assert got.tobytes() == expected.tobytes()
                    found += 1
    assert found >= 300, found  # the cases do reach a shift, not only None


def test_the_offset_solver_is_numpys_solve_bit_for_bit_with_or_without_its_private_gufunc(
        monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    u = rng.normal(size=(40, 6, 2))
    normals = np.einsum("kni,knj->kij", u, u) + 1e-9 * np.eye(2)
    sums = rng.normal(size=(40, 2, 1))
    expected = np.linalg.solve(normals, sums)
    assert np.array_equal(evidence._solve(normals, sums), expected)
    monkeypatch.setattr(evidence, "_gesv", None)  # a numpy without the private name
    assert np.array_equal(evidence._solve(normals, sums), expected)
