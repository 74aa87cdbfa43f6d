"""Trip offsets remembered with each trip give exactly what measuring every trip again gives."""

from __future__ import annotations

import numpy as np
import pytest
from evidence_reference import trip_offset as reference_offset
from test_evidence_vectorised import CONFIG, N, _case

from egcvmap_stream.domain import MapElement
from egcvmap_stream.updater import EvidenceConfig
from egcvmap_stream.updater.evidence import TripEvidence, remembered_trip_offsets
from egcvmap_stream.updater.identity import ResampleCache


def _expected(trips: list[TripEvidence], reference: list[MapElement], config: EvidenceConfig) -> list[bytes]:
    return [reference_offset(t.observations, reference, config, N).tobytes() for t in trips]


@pytest.mark.parametrize("seed", range(40))
def test_remembered_offsets_are_the_plain_loop_s_through_a_sliding_window(seed: int) -> None:
    rng = np.random.default_rng(500 + seed)
    _, trips, published = _case(seed)
    moved = [MapElement(e.cls, e.points + rng.normal(0.0, 0.3, 2), e.score) for e in published]
    # the window slides a trip at a time, the reference changing now and then (and changing back)
    for step in range(len(trips) + 3):
        reference = moved if step % 3 == 2 else published
        window = trips[max(0, step - 4):step + 1]
        got = remembered_trip_offsets(window, reference, CONFIG, N, ResampleCache() if step % 2 else None)
        assert [o.tobytes() for o in got] == _expected(window, reference, CONFIG)


def test_a_trip_keeps_32_bytes_and_its_offset_is_read_back_not_measured_again() -> None:
    _, trips, published = _case(7)
    assert trips and published
    first = remembered_trip_offsets(trips, published, CONFIG, N)
    assert all(len(t.aligned) == 32 for t in trips)
    # the memo is what is read while the reference is the same: a planted offset comes back
    planted = trips[0].aligned[:16] + np.array([123.0, -4.5]).tobytes()
    object.__setattr__(trips[0], "aligned", planted)
    again = remembered_trip_offsets(trips, published, CONFIG, N)
    assert again[0].tolist() == [123.0, -4.5]
    assert [o.tobytes() for o in again[1:]] == [o.tobytes() for o in first[1:]]


def test_another_reference_or_configuration_is_measured_afresh() -> None:
    _, trips, published = _case(7)
    remembered_trip_offsets(trips, published, CONFIG, N)
    fewer = published[:-1]
    assert [o.tobytes() for o in remembered_trip_offsets(trips, fewer, CONFIG, N)] == \
        _expected(trips, fewer, CONFIG)
    tighter = EvidenceConfig(align_radius_m=0.7, align_min_points=5)
    assert [o.tobytes() for o in remembered_trip_offsets(trips, fewer, tighter, N)] == \
        _expected(trips, fewer, tighter)


def test_without_a_reference_every_offset_is_zero_and_nothing_is_kept() -> None:
    _, trips, _ = _case(7)
    assert all(o.tolist() == [0.0, 0.0] for o in remembered_trip_offsets(trips, [], CONFIG, N))
    assert all(t.aligned == b"" for t in trips)
    assert remembered_trip_offsets([], [], CONFIG, N) == []


def test_the_memo_plays_no_part_in_equality() -> None:
    _, trips, published = _case(7)
    twin = TripEvidence(trips[0].observations, trips[0].coverage)
    remembered_trip_offsets(trips[:1], published, CONFIG, N)
    assert trips[0] == twin
