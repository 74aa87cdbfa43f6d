"""Fields of the updater's rules that no other test moves: each changes its rule as documented.

Hand-computed cases on parallel straight lines, where every distance is exact.
"""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.updater import EvidenceConfig, IdentityConfig, PublicationConfig, ToleranceConfig
from egcvmap_stream.updater.evidence import trip_offset
from egcvmap_stream.updater.identity import resampled_stack
from egcvmap_stream.updater.publication import explained, explained_share
from egcvmap_stream.updater.tolerance import displacement, moved

DIV = ElementClass.LANE_DIVIDER
N = IdentityConfig().resample_points  # 20


def _line(y: float, x0: float = -10.0, x1: float = 10.0) -> MapElement:
    return MapElement(DIV, [[x0, y], [x1, y]], 0.9, "e", 3)


def test_refine_ratio_replaces_a_geometry_whose_standard_error_fell_that_far() -> None:
    prev, cand = _line(0.0), _line(0.2)  # 0.2 m apart, same extent
    # tolerance: clip(3 * hypot(0.2, 0.09), 0.15, 0.7) = 0.658 > 0.2: not moved by it; but
    # se 0.09 <= 0.5 * 0.2 and the move 0.2 >= the floor 0.15: a refinement.
    assert moved(prev, cand, 0.2, 0.09, False, ToleranceConfig(), N)
    assert not moved(prev, cand, 0.2, 0.09, False, ToleranceConfig(refine_ratio=0.4), N)  # 0.09 > 0.08
    assert not moved(prev, cand, 0.2, 0.09, True, ToleranceConfig(), N)  # the recent trips confirm it
    # a refinement still needs the floor: 0.25 > 0.2
    assert not moved(prev, cand, 0.2, 0.09, False, ToleranceConfig(tolerance_floor_m=0.25), N)


def test_a_geometry_one_trip_set_is_refined_even_when_the_recent_trips_confirm_it() -> None:
    prev, cand = _line(0.0), _line(0.2)  # 0.2 m apart, same extent; the candidate built from 3 trips
    tol = ToleranceConfig()
    # se_prev at the cap (0.7: one trip set it): se 0.3 <= 0.5 * 0.7 and 0.2 >= the floor, so it
    # is refined although confirmed, by a candidate of 3 trips when 3 are asked, not when 4 are
    assert moved(prev, cand, 0.7, 0.3, True, tol, N, confirmed_refine_support=3)
    assert not moved(prev, cand, 0.7, 0.3, True, tol, N, confirmed_refine_support=4)
    assert not moved(prev, cand, 0.7, 0.3, True, tol, N)  # no support asked: never under confirmation
    unknown = MapElement(DIV, [[-10.0, 0.2], [10.0, 0.2]], 0.9, "e", None)
    assert not moved(prev, unknown, 0.7, 0.3, True, tol, N, confirmed_refine_support=1)
    # at se_prev 0.69 (several trips) confirmation holds it; unconfirmed, 0.3 <= 0.345 refines it
    assert not moved(prev, cand, 0.69, 0.3, True, tol, N, confirmed_refine_support=3)
    assert moved(prev, cand, 0.69, 0.3, False, tol, N)
    assert not moved(prev, cand, 0.7, 0.36, True, tol, N, confirmed_refine_support=3)  # 0.36 > 0.35
    # ...and never by a fragment: x -10..-1 shrank by 11 m >= extent_tolerance_m (10 m)
    short = _line(0.2, -10.0, -1.0)
    assert not moved(prev, short, 0.7, 0.3, True, tol, N, confirmed_refine_support=3)
    assert moved(prev, short, 0.7, 0.3, True, ToleranceConfig(extent_tolerance_m=12.0), N,
                 confirmed_refine_support=3)


def test_explain_distance_m_and_explain_share_decide_what_lies_along_another_element() -> None:
    published = [_line(0.0)]
    assert explained_share(_line(0.8), published, PublicationConfig(), N) == 1.0  # 0.8 < 1.0
    assert explained_share(_line(0.8), published, PublicationConfig(explain_distance_m=0.5), N) == 0.0
    # Half along: resampled at x = -10 + 20 k / 19; k >= 10 lie on the other line, k = 9
    # (x = -0.53) is 0.53 m from its end, k = 8 (x = -1.58) too far: 11 of 20 points.
    half = [_line(0.0, 0.0, 20.0)]
    x = resampled_stack([_line(0.0)], N)[0][:, 0]
    assert int((x >= -1.0).sum()) == 11
    assert explained_share(_line(0.0), half, PublicationConfig(), N) == pytest.approx(0.55)
    assert explained(_line(0.0), half, PublicationConfig(explain_share=0.55), N)
    assert not explained(_line(0.0), half, PublicationConfig(explain_share=0.56), N)


def test_align_radius_m_and_align_min_points_bound_how_a_trip_is_laid_onto_the_map() -> None:
    published = [_line(0.0)]
    pieces = {DIV: resampled_stack([_line(0.3)], N)}  # one piece of 20 points, 0.3 m off
    # Each round solves (20 u u^T + 0.02 I) t = sum v with u = (0, -1), v = (0, -0.3 + offset):
    # the offset converges to (0, -0.3) (each round leaves 1/1001 of the rest).
    offset = trip_offset(pieces, published, EvidenceConfig(), N)
    assert offset[0] == 0.0 and offset[1] == pytest.approx(-0.3, abs=1e-6)
    assert trip_offset(pieces, published, EvidenceConfig(align_min_points=21), N).tolist() == [0.0, 0.0]
    assert trip_offset(pieces, published, EvidenceConfig(align_radius_m=0.3), N).tolist() == [0.0, 0.0]
    near = trip_offset(pieces, published, EvidenceConfig(align_radius_m=0.31), N)
    np.testing.assert_allclose(near, offset, atol=1e-6)


def _crosswalk(x0: float, x1: float, y0: float = 0.0, y1: float = 3.0) -> MapElement:
    return MapElement(ElementClass.CROSSWALK, [[x0, y0], [x1, y0], [x1, y1], [x0, y1]], 0.9, "c", 3)


def test_a_ring_grows_to_the_whole_crosswalk_by_ring_extent_tolerance_m() -> None:
    # A crosswalk first seen in part (x 0..2 of 0..7, 3 m deep), then fused whole. Both rings
    # are resampled to 20 points through their corners (perimeters 10 and 20 m, every 0.5 and
    # 1 m from (0, 0)). The whole ring's far edge (x = 7) lies 5 m beyond the partial ring;
    # the partial ring lies within the whole one (its cut edge inside, the rest on its outline).
    partial, whole = _crosswalk(0.0, 2.0), _crosswalk(0.0, 7.0)
    _, grown, shrunk = displacement(partial, whole, N)
    assert grown == pytest.approx(5.0) and shrunk == pytest.approx(0.0, abs=1e-9)
    assert displacement(whole, partial, N)[1:] == pytest.approx((0.0, 5.0), abs=1e-9)  # the other way
    tol = ToleranceConfig()  # ring_extent_tolerance_m 2.0
    # however many recent trips confirm the partial geometry, the whole one replaces it...
    assert moved(partial, whole, 0.3, 0.3, True, tol, N)
    assert not moved(partial, whole, 0.3, 0.3, True, ToleranceConfig(ring_extent_tolerance_m=5.5), N)
    # ...while an outline 0.3 m wider is no growth, and a line keeps its 10 m extent tolerance
    wider = _crosswalk(0.0, 7.3, 0.0, 3.3)
    assert 0.2 < displacement(whole, wider, N)[1] < 0.5
    assert not moved(whole, wider, 0.3, 0.3, True, tol, N)
    assert not moved(_line(0.0, -10.0, 0.0), _line(0.0, -10.0, 7.0), 0.3, 0.3, True, tol, N)
