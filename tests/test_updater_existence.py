"""The existence test against Wald's SPRT computed by hand, alone and inside the tile updater."""

from __future__ import annotations

import math

import numpy as np
import pytest
from updater_scenes import SECOND, tile_at, to_batch

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater import ExistenceConfig, TileUpdater, UpdaterConfig
from egcvmap_stream.updater.existence import (
    ACCEPTED,
    REJECTED,
    UNDECIDED,
    Existence,
    advance,
    detection_rate,
    expected_passes_to_removal,
    thresholds,
)

DIV = ElementClass.LANE_DIVIDER
# p1 pinned at 0.9 (min = max detection rate), p0 = 0.1: every pass moves the ratio by ln 9.
PINNED = ExistenceConfig(min_detection_rate=0.9, max_detection_rate=0.9, removal_rate=0.1)
LN9 = math.log(9.0)
LN49 = math.log(49.0)  # Wald's thresholds at alpha = beta = 0.02: +-ln(0.98 / 0.02)


def test_thresholds_are_walds_at_two_percent() -> None:
    assert thresholds(ExistenceConfig()) == (pytest.approx(-LN49, abs=1e-12), pytest.approx(LN49, abs=1e-12))


def test_a_fixed_sequence_gives_the_hand_computed_ratio_and_decisions() -> None:
    seen, miss = True, False
    one = advance(Existence(), DIV, [seen], [1.0], PINNED)
    assert (one.llr, one.decision) == (pytest.approx(LN9, abs=1e-12), UNDECIDED)  # 2.20 < 3.89
    two = advance(one, DIV, [seen], [1.0], PINNED)
    assert (two.llr, two.decision) == (pytest.approx(LN49, abs=1e-12), ACCEPTED)  # 4.39, kept at 3.89
    # From the upper threshold, k misses reject once ln 49 - k ln 9 <= -ln 49: k >= 3.54, so 4.
    state = two
    for k in range(1, 5):
        state = advance(state, DIV, [miss], [1.0], PINNED)
        expected = max(LN49 - k * LN9, -LN49)
        assert state.llr == pytest.approx(expected, abs=1e-12), k
        assert state.decision == (REJECTED if k == 4 else ACCEPTED), k
        assert state.published == (k < 4)
    assert (state.passes, state.seen) == (6.0, 2.0)
    # Rejected, a remnant seen once is not enough to come back: -ln 49 + ln 9 is undecided.
    back = advance(state, DIV, [seen], [1.0], PINNED)
    assert back.llr == pytest.approx(-LN49 + LN9, abs=1e-12) and not back.published


def test_partial_passes_weigh_their_covered_share_and_uncovered_ones_nothing() -> None:
    state = advance(Existence(), DIV, [False, True, False, True], [0.25, 0.0, 0.5, 1.0], PINNED)
    assert state.llr == pytest.approx(-0.25 * LN9 - 0.5 * LN9 + LN9, abs=1e-12)
    assert (state.passes, state.seen) == (1.75, 1.0)


def test_the_detection_rate_is_the_history_shrunk_to_the_class_prior() -> None:
    config = ExistenceConfig(prior_detection_stop_line=0.8, prior_weight=4.0, removal_rate=0.1)
    assert detection_rate(Existence(passes=4.0, seen=3.0), ElementClass.STOP_LINE, config) == \
        pytest.approx((3.0 + 4 * 0.8) / (4.0 + 4.0), abs=1e-12)
    assert detection_rate(Existence(passes=100.0, seen=0.0), DIV, config) == config.min_detection_rate
    assert detection_rate(Existence(passes=100.0, seen=100.0), DIV, config) == config.max_detection_rate
    # Each pass uses the rate estimated before it: seen (p1 = 0.8), then missed (p1 = 4.2 / 5).
    state = advance(Existence(), ElementClass.STOP_LINE, [True, False], [1.0, 1.0], config)
    p1 = (1.0 + 3.2) / 5.0
    assert state.llr == pytest.approx(math.log(0.8 / 0.1) + math.log((1 - p1) / 0.9), abs=1e-12)


@pytest.mark.parametrize(("cls", "prior", "misses"), [(ElementClass.STOP_LINE, 0.3, 35), (DIV, 0.7, 14)])
def test_an_element_seen_once_then_missed_is_rejected_after_the_hand_computed_misses(
        cls: ElementClass, prior: float, misses: int) -> None:
    # Default config (prior worth 4 passes, p0 0.1, floor 0.2). Seen once at the prior:
    # ln(prior / 0.1). The k-th miss after it is weighed at the rate pooled over the passes
    # before it, (1 + 4 prior) / (1 + (k - 1) + 4), until that sinks to the floor 0.2.
    config = ExistenceConfig()
    by_hand = [math.log(prior / 0.1)]
    for k in range(1, misses + 1):
        p1 = max((1 + 4 * prior) / (4 + k), 0.2)
        by_hand.append(by_hand[-1] + math.log((1 - p1) / 0.9))
    assert by_hand[-2] > -LN49 >= by_hand[-1]  # the last miss is the first to reach -ln 49
    state = advance(Existence(), cls, [True], [1.0], config)
    for k in range(1, misses + 1):
        state = advance(state, cls, [False], [1.0], config)
        assert state.llr == pytest.approx(max(by_hand[k], -LN49), abs=1e-12), k
        assert state.decision == (REJECTED if k == misses else UNDECIDED), k


@pytest.mark.parametrize(("p1", "p0", "expected"), [(0.9, 0.1, 2.1), (0.7, 0.15, 5.7), (0.5, 0.1, 10.2),
                                                    (0.35, 0.1, 22.3)])
def test_walds_expected_sample_size(p1: float, p0: float, expected: float) -> None:
    kl = p0 * math.log(p0 / p1) + (1 - p0) * math.log((1 - p0) / (1 - p1))
    by_hand = (0.98 * LN49 - 0.02 * LN49) / kl  # (1 - b) ln((1 - b) / a) + b ln(b / (1 - a)), a = b
    assert expected_passes_to_removal(p1, p0, 0.02, 0.02) == pytest.approx(by_hand, rel=1e-12)
    assert by_hand == pytest.approx(expected, abs=0.05)


TILE = tile_at(40.4, -3.7)
HALF = TileFrame(TILE).extent(5.0).size_m / 2


def _line(y: float) -> MapElement:
    return MapElement(DIV, [[-HALF, y], [0.0, y], [HALF, y]], 0.9, None, 3)


class Driver:
    """One trip per step (no coverage: estimated from its own pieces), fused as given."""

    def __init__(self, existence: ExistenceConfig) -> None:
        self.updater: TileUpdater = UpdaterConfig(existence=existence).build(TILE)
        self.now = 1_760_000_000 * SECOND
        self.step = 0

    def trip(self, fused: list[MapElement], seen: list[MapElement]) -> set[float]:
        self.step += 1
        self.now += 10 * SECOND
        trip = LocalTrip("veh", f"t{self.step:04d}", self.now, tuple(seen))
        assert self.updater.on_batch(to_batch(TILE, trip), self.now).accepted
        request = self.updater.poll(self.updater.next_deadline_ns() or self.now)
        assert request is not None
        self.updater.on_fused(request, fused, self.now + SECOND, "test", "test-1")
        update = self.updater.latest_update()
        assert update is not None
        frame = TileFrame(TILE)
        return {round(float(np.mean(frame.to_local(e.points)[:, 1])), 1) for e in update.elements}


def test_the_updater_removes_after_the_hand_computed_number_of_covering_misses() -> None:
    d = Driver(PINNED)
    # One sighting: 0 < ln 9 < ln 49, undecided but leaning to exists: published as the
    # fuser proposes it; a second accepts it.
    assert d.trip([_line(0.0), _line(3.0)], [_line(0.0), _line(3.0)]) == {0.0, 3.0}
    assert d.trip([_line(0.0), _line(3.0)], [_line(0.0), _line(3.0)]) == {0.0, 3.0}
    # The fuser still proposes the line at 0; trips see only the one 3 m away, so their
    # estimated coverage (6 m around what they saw) covers it: four misses reject it.
    for k in range(1, 5):
        assert d.trip([_line(0.0), _line(3.0)], [_line(3.0)]) == ({3.0} if k == 4 else {0.0, 3.0}), k
    # A trip that drove elsewhere (all it saw lies 20 m away) is no evidence at all.
    d = Driver(PINNED)
    for _ in range(2):
        d.trip([_line(0.0), _line(20.0)], [_line(0.0), _line(20.0)])
    for _ in range(8):
        assert d.trip([_line(20.0)], [_line(20.0)]) == {0.0, 20.0}


def test_a_candidate_the_window_rejects_is_not_added_and_scores_play_no_part() -> None:
    # Covered and missed once, then seen once: -ln 9 + ln 9 = 0 is no lean to exists.
    d = Driver(PINNED)
    d.trip([_line(3.0)], [_line(3.0)])
    assert d.trip([_line(3.0), _line(0.0)], [_line(3.0), _line(0.0)]) == {3.0}
    assert d.trip([_line(3.0), _line(0.0)], [_line(3.0), _line(0.0)]) == {3.0, 0.0}
    d = Driver(PINNED)
    for _ in range(3):
        d.trip([_line(3.0)], [_line(3.0)])
    # Proposed at score 0.01 and seen by the one trip that looked there: published with
    # that score (a planner filters by score, the worker does not).
    faint = MapElement(DIV, _line(20.0).points, 0.01, None, 1)
    assert d.trip([_line(3.0), faint], [_line(20.0), _line(3.0)]) == {3.0, 20.0}
    update = d.updater.latest_update()
    assert update is not None and 0.01 in {e.score for e in update.elements}
    # A fused line the window's trips covered and missed three times, then saw. Read newest
    # first: ln 9 - 3 ln 9 reaches -ln 49 (rejected, held), so it needs acceptance: the next
    # sightings give -ln 49 + (k - 1) ln 9 >= ln 49 only at k = 5 (k - 1 >= 3.54), although
    # the ratio is positive from k = 3 on.
    d = Driver(PINNED)
    for _ in range(3):
        d.trip([_line(3.0)], [_line(3.0)])
    for k in range(1, 6):
        shown = d.trip([_line(3.0), _line(-1.0)], [_line(3.0), _line(-1.0)])
        assert shown == ({3.0, -1.0} if k == 5 else {3.0}), k



def test_an_accepted_line_the_fuser_drops_stays_until_its_test_rejects_it() -> None:
    # Accepted (2 ln 9 >= ln 49) before the fuser dropped it; trips then cover it (their
    # estimated coverage reaches 6 m around the line they see 3 m away) and miss it: it
    # stays until ln 49 - k ln 9 <= -ln 49, k = 4 covering misses (k >= 2 ln 49 / ln 9 = 3.54).
    d = Driver(PINNED)
    for _ in range(2):
        assert d.trip([_line(0.0), _line(3.0)], [_line(0.0), _line(3.0)]) == {0.0, 3.0}
    for k in range(1, 6):
        assert d.trip([_line(3.0)], [_line(3.0)]) == ({3.0} if k >= 4 else {0.0, 3.0}), k
