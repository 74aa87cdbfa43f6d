"""Trip alignment's one-pass nearest segments: the compiled kernel, its numpy reference and the
per-class segment index agree bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.geometry.alignment_kernels import (
    alignment_round_compiled,
    alignment_round_reference,
    pieces_nearest_compiled,
    pieces_nearest_reference,
    run_sums_compiled,
    run_sums_reference,
    segment_index,
)
from egcvmap_stream.geometry.boxes import radius_gap
from egcvmap_stream.geometry.segments import SegmentIndex


def _lines(rng: np.random.Generator, count: int, q: int, closed: bool) -> np.ndarray:
    centre = rng.uniform(-20.0, 20.0, (count, 1, 2))
    if closed:
        angle = np.linspace(0.0, 2 * np.pi, q, endpoint=False)[None, :, None]
        radius = rng.uniform(0.5, 3.0, (count, 1, 1))
        return centre + radius * np.concatenate([np.cos(angle), np.sin(angle)], axis=2)
    steps = rng.normal(0.0, 1.5, (count, q, 2))
    lines = centre + np.cumsum(steps, axis=1)
    stalled = rng.random(count) < 0.1
    lines[stalled, 1] = lines[stalled, 0]  # a zero-length segment now and then
    return lines


def _case(seed: int) -> tuple[list[SegmentIndex], list[tuple[np.ndarray, int]], float]:
    """Indexes of a few classes (open lines, rings), pieces of points near them, a radius."""
    rng = np.random.default_rng(seed)
    q = int(rng.integers(2, 22))
    indexes = [SegmentIndex.of(_lines(rng, int(rng.integers(1, 12)), q, bool(c == 2)), bool(c == 2))
               for c in range(int(rng.integers(1, 4)))]
    pieces = []
    for _ in range(int(rng.integers(0, 30))):
        c = int(rng.integers(len(indexes)))
        m = int(rng.integers(1, 25))
        start = rng.uniform(-25.0, 25.0, 2)
        pts = start + np.cumsum(rng.normal(0.0, 0.8, (m, 2)), axis=0)
        if rng.random() < 0.2:  # points on a line's vertices: equally near segments
            b = int(rng.integers(len(indexes[c].boxes)))
            pts[: min(m, indexes[c].sx.shape[1])] = np.c_[indexes[c].sx[b * indexes[c].units],
                                                          indexes[c].sy[b * indexes[c].units]][:m]
        pieces.append((pts, c))
    return indexes, pieces, float(rng.choice([0.375, 0.75, 1.5, 6.0]))


def _joined(indexes: list[SegmentIndex]) -> dict[str, np.ndarray]:
    lines = np.array([len(s.boxes) for s in indexes], dtype=np.intp)
    per_line = np.repeat(np.array([s.units for s in indexes], dtype=np.intp), lines)
    return {"first_line": np.concatenate([[0], np.cumsum(lines)]).astype(np.intp),
            "first_unit": (np.cumsum(per_line) - per_line).astype(np.intp), "units": per_line,
            **{k: np.concatenate([getattr(s, k) for s in indexes])
               for k in ("boxes", "unit_boxes", "sx", "sy", "vx", "vy", "den")}}


def _run(kernel, indexes, pieces, radius):  # type: ignore[no-untyped-def]
    j = _joined(indexes)
    pts = np.concatenate([p for p, _ in pieces]) if pieces else np.zeros((0, 2))
    starts = np.concatenate([[0], np.cumsum([len(p) for p, _ in pieces])]).astype(np.intp)
    cls = np.array([c for _, c in pieces], dtype=np.intp)
    return kernel(np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]), starts,
                  j["first_line"][cls], j["first_line"][cls + 1], j["boxes"], j["first_unit"], j["units"],
                  j["unit_boxes"], radius_gap(radius), j["sx"], j["sy"], j["vx"], j["vy"], j["den"])


@pytest.mark.parametrize("seed", range(80))
def test_the_kernel_is_its_reference_and_each_class_s_index_bit_for_bit(seed: int) -> None:
    indexes, pieces, radius = _case(seed)
    got = _run(pieces_nearest_compiled, indexes, pieces, radius)
    want = _run(pieces_nearest_reference, indexes, pieces, radius)
    for a, b in zip(got, want, strict=True):  # (numpy's clip may turn a -0.0 of a point on a vertex to 0.0)
        assert a.dtype == b.dtype and np.array_equal(a, b)
    # what each class's own index gives (in numpy), given every (point, line) pair
    at = 0
    for pts, c in pieces:
        seg = indexes[c]
        point = np.repeat(np.arange(len(pts)), len(seg.boxes))
        line = np.tile(np.arange(len(seg.boxes)), len(pts))
        ox, oy, found = seg.nearest(pts[:, 0].copy(), pts[:, 1].copy(), point, line, radius)
        assert np.array_equal(ox, got[0][at:at + len(pts)])
        assert np.array_equal(oy, got[1][at:at + len(pts)])
        assert np.array_equal(found, got[2][at:at + len(pts)])
        at += len(pts)


def test_the_cases_find_and_miss_and_no_pieces_measure_nothing() -> None:
    found = np.concatenate([_run(pieces_nearest_compiled, *_case(s))[2] for s in range(80)])
    assert found.any() and not found.all()
    indexes, _, radius = _case(0)
    assert all(len(a) == 0 for a in _run(pieces_nearest_compiled, indexes, [], radius))


@pytest.mark.parametrize("seed", range(40))
def test_the_compiled_segment_index_is_segment_index_of_array_for_array(seed: int) -> None:
    rng = np.random.default_rng(2000 + seed)
    closed = bool(seed % 2)
    q = int(rng.integers(1 if closed else 2, 24))
    lines = _lines(rng, int(rng.integers(0, 9)), q, closed) if q >= 2 else rng.normal(0.0, 5.0, (3, q, 2))
    got, want = segment_index(lines, closed), SegmentIndex.of(lines, closed)
    assert got.units == want.units
    for name in ("sx", "sy", "vx", "vy", "den", "unit_boxes", "boxes"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.shape == b.shape and a.dtype == b.dtype and a.flags.c_contiguous
        assert np.array_equal(a, b), name  # equal values (a box may keep a -0.0 for a 0.0)
        if name not in ("unit_boxes", "boxes"):
            assert a.tobytes() == b.tobytes(), name


def _round(kernel, indexes, pieces, radius, seed):  # type: ignore[no-untyped-def]
    """One alignment round of ``kernel`` over the pieces, dealt to a few trips (some inactive)."""
    rng = np.random.default_rng(5000 + seed)
    trips = int(rng.integers(1, 5))
    j = _joined(indexes)
    pts = np.concatenate([p for p, _ in pieces]) if pieces else np.zeros((0, 2))
    piece_trip = np.sort(rng.integers(0, trips, len(pieces))).astype(np.intp)  # gathered trip by trip
    active = rng.random(trips) < 0.8
    offsets = rng.normal(0.0, 0.5, (trips, 2))
    return kernel(np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]),
                  np.array([len(p) for p, _ in pieces], dtype=np.intp), piece_trip,
                  np.array([c for _, c in pieces], dtype=np.intp), active, offsets, j["first_line"],
                  j["boxes"], j["first_unit"], j["units"], j["unit_boxes"], radius_gap(radius), radius,
                  j["sx"], j["sy"], j["vx"], j["vy"], j["den"])


@pytest.mark.parametrize("seed", range(60))
def test_the_round_kernel_is_its_reference_bit_for_bit(seed: int) -> None:
    indexes, pieces, radius = _case(seed)
    (got, got_counts), (want, want_counts) = (_round(k, indexes, pieces, radius, seed)
                                              for k in (alignment_round_compiled, alignment_round_reference))
    assert got.shape == want.shape and got.tobytes() == want.tobytes()
    assert got_counts.tolist() == want_counts.tolist() and got_counts.sum() == len(got)


def test_a_round_keeps_only_pulls_within_the_radius_from_active_trips() -> None:
    """Hand-placed: a line along x = 0; trip 0 (active, moved by +0.5 m) has points at x = 0.6 and
    x = 2.0, trip 1 (inactive) one at x = 0.1: only trip 0's first point pulls, by -1.1 m."""
    seg = SegmentIndex.of(np.array([[[0.0, -10.0], [0.0, 10.0]]]), False)
    j = _joined([seg])
    index = np.intp
    vectors, counts = alignment_round_compiled(
        np.array([0.6, 2.0, 0.1]), np.zeros(3), np.array([2, 1], dtype=index), np.array([0, 1], dtype=index),
        np.zeros(2, dtype=index), np.array([True, False]), np.array([[0.5, 0.0], [0.0, 0.0]]),
        j["first_line"], j["boxes"], j["first_unit"], j["units"], j["unit_boxes"], radius_gap(1.5), 1.5,
        j["sx"], j["sy"], j["vx"], j["vy"], j["den"])
    assert counts.tolist() == [1, 0]
    assert vectors.tolist() == [[-1.1, 0.0]]


@pytest.mark.parametrize("seed", range(30))
def test_run_sums_are_numpys_reductions_bit_for_bit(seed: int) -> None:
    """Runs of every length (empty, one row, hundreds), values of very different magnitudes
    (where the order of the additions shows in the last bits)."""
    rng = np.random.default_rng(7000 + seed)
    k = int(rng.integers(0, 900))
    values = rng.normal(0.0, 1.0, (k, 2)) * 10.0 ** rng.integers(-6, 6, (k, 1))
    cuts = np.sort(rng.integers(0, k + 1, int(rng.integers(0, 12))))
    starts = np.concatenate([[0], cuts]).astype(np.intp)
    stops = np.concatenate([cuts, [k]]).astype(np.intp)
    got, want = run_sums_compiled(values, starts, stops), run_sums_reference(values, starts, stops)
    assert got.shape == want.shape == (len(starts), 2)
    assert got.tobytes() == want.tobytes()


def test_run_sums_by_hand() -> None:
    """1e16 + 1 + 1 row after row is 1e16 (each 1 is lost); an empty run sums to 0."""
    values = np.array([[1e16, 1.0], [1.0, 2.0], [1.0, 3.0], [5.0, 5.0]])
    sums = run_sums_compiled(values, np.array([0, 3, 4], dtype=np.intp), np.array([3, 4, 4], dtype=np.intp))
    assert sums.tolist() == [[1e16, 6.0], [5.0, 5.0], [0.0, 0.0]]
