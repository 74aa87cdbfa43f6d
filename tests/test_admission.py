"""The admission step: one outcome per reason, written out by hand, and the order of its checks."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from egcvmap_stream import codec
from egcvmap_stream.admission.step import AdmissionRules, Admitted, Refused, admit, in_regions, into_window
from egcvmap_stream.domain import Condition, ElementClass, MapElement, TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.ratelimit import HOUR_NS, RateLimitConfig, RateLimiter
from egcvmap_stream.tiles import TileFrame, tile_of
from egcvmap_stream.updater import UpdaterConfig, WindowConfig

SECOND_NS = 1_000_000_000
T0_NS = 1_767_225_600 * SECOND_NS
TILE = tile_of(11.575, 48.137)  # Munich: its region starts 1202...
NEIGHBOUR = TILE[:-1] + str((int(TILE[-1]) + 1) % 4)
KEY = trips_key(TILE)
RULES = AdmissionRules(regions=(), margin_m=5.0)


def _batch(tile: str = TILE, trip_id: str = "t1") -> TripBatch:
    """One 20 m lane divider through the tile's centre (well inside it: no cut)."""
    frame = TileFrame(tile)
    points_m = np.array([[-10.0, 0.0], [0.0, 0.0], [10.0, 0.0]])
    line = MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(points_m))
    return TripBatch("v1", trip_id, tile, T0_NS, (line,), Condition.NORMAL)


PAYLOAD = codec.encode_trip_batch(_batch())


def _reason(outcome: Admitted | Refused) -> str | None:
    return outcome.reason if isinstance(outcome, Refused) else None


def _one_per_hour(burst: int = 1) -> RateLimiter:
    return RateLimitConfig(max_trips_per_tile_per_hour_per_vehicle=1, burst=burst).build()


def test_a_key_that_is_no_trips_key_is_refused_as_invalid_key() -> None:
    assert admit("egcvmap/v1/oops", PAYLOAD, T0_NS, RULES) == Refused(
        "invalid_key", "key: not a trips key (egcvmap/v1/trips/<region>/<tile>): 'egcvmap/v1/oops'")
    wrong_region = f"egcvmap/v1/trips/{'0' * 12}/{TILE}"
    assert admit(wrong_region, PAYLOAD, T0_NS, RULES) == Refused(
        "invalid_key", f"key: region {'0' * 12} is not the prefix of tile {TILE}: {wrong_region!r}")


def test_a_tile_outside_the_regions_is_not_served() -> None:
    rules = AdmissionRules(regions=("0" * 12,), margin_m=5.0)
    assert admit(KEY, PAYLOAD, T0_NS, rules) == Refused(
        "not_served", f"key: tile {TILE} is not in this worker's regions")
    # the tile's own region, and a shard of it that holds the tile, serve it
    assert isinstance(admit(KEY, PAYLOAD, T0_NS, AdmissionRules((TILE[:12],), 5.0)), Admitted)
    assert isinstance(admit(KEY, PAYLOAD, T0_NS, AdmissionRules((TILE[:15], "0" * 12), 5.0)), Admitted)


@pytest.mark.parametrize(("payload", "message"), [
    (b"\xc1", "payload: not a valid msgpack message (FormatError: )"),
    (msgpack.packb([1, 2]), "payload: expected a map, got array"),
    (msgpack.packb({"schema": "egcvmap.trip_batch/1"}), "vehicle_id: missing"),
])
def test_an_undecodable_payload_is_an_invalid_message(payload: bytes, message: str) -> None:
    assert admit(KEY, payload, T0_NS, RULES) == Refused("invalid_message", message)


def test_a_payload_of_another_tile_is_refused_as_wrong_tile() -> None:
    other = codec.encode_trip_batch(_batch(NEIGHBOUR))
    assert admit(KEY, other, T0_NS, RULES) == Refused(
        "wrong_tile", f"tile: payload names tile {NEIGHBOUR} but came on {KEY}")


def test_a_vehicle_past_its_rate_is_limited_until_its_interval_has_passed() -> None:
    limiter = _one_per_hour()
    assert limiter.allow("v1", TILE, T0_NS)  # the one batch of this hour
    assert admit(KEY, PAYLOAD, T0_NS + SECOND_NS, RULES, limiter) == Refused(
        "rate_limited", f"trip: vehicle v1 exceeds 1 trips per hour on tile {TILE}")
    assert admit(KEY, PAYLOAD, T0_NS + HOUR_NS - 1, RULES, limiter) == Refused(
        "rate_limited", f"trip: vehicle v1 exceeds 1 trips per hour on tile {TILE}")
    assert isinstance(admit(KEY, PAYLOAD, T0_NS + HOUR_NS, RULES, limiter), Admitted)
    # another tile of the same vehicle has its own budget
    neighbour = codec.encode_trip_batch(_batch(NEIGHBOUR))
    assert isinstance(admit(trips_key(NEIGHBOUR), neighbour, T0_NS + SECOND_NS, RULES, limiter), Admitted)


def test_an_admitted_plain_payload_is_stored_as_it_came_and_nothing_is_charged() -> None:
    limiter = _one_per_hour()
    outcome = admit(KEY, PAYLOAD, T0_NS, RULES, limiter)
    assert isinstance(outcome, Admitted)
    assert outcome.tile == TILE and outcome.stored is PAYLOAD
    batch = outcome.batch
    assert (batch.vehicle_id, batch.trip_id, batch.captured_at_ns) == ("v1", "t1", T0_NS)
    assert len(limiter) == 0  # admitting reads the limiter; only ``into_window`` charges it


def test_a_sender_s_padding_is_not_what_is_stored() -> None:
    padded = msgpack.packb({**msgpack.unpackb(PAYLOAD), "padding": "x" * 1000})
    outcome = admit(KEY, padded, T0_NS, RULES)
    assert isinstance(outcome, Admitted)
    assert outcome.stored == PAYLOAD  # the codec's own encoding of the same batch


def test_an_element_beyond_the_tile_and_its_margin_is_cut_and_stored_cut() -> None:
    frame = TileFrame(TILE)
    xmax = frame.context_bounds_m(0.0)[2]  # the tile's east edge, metres from its centre
    points_m = np.array([[0.0, 0.0], [xmax + 100.0, 0.0]])
    long_line = MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(points_m))
    payload = codec.encode_trip_batch(TripBatch("v1", "t1", TILE, T0_NS, (long_line,), Condition.NORMAL))
    outcome = admit(KEY, payload, T0_NS, RULES)
    assert isinstance(outcome, Admitted)
    (cut,) = outcome.batch.elements
    end_x_m = frame.to_local(cut.points)[-1, 0]
    assert end_x_m == pytest.approx(xmax + 5.0 + 0.01, abs=1e-6)  # the margin, and the cut's slack
    stored = codec.decode_trip_batch(outcome.stored)
    assert outcome.stored != payload and len(stored.elements) == 1
    assert stored.elements[0].points.tolist() == cut.points.tolist()  # the cut is what is stored


def test_what_the_worker_cannot_hold_is_refused_before_the_rate_limit() -> None:
    asked: list[tuple[str, int]] = []

    def full(tile: str, stored_bytes: int) -> None:
        asked.append((tile, stored_bytes))
        raise InvalidMessage("trip", "the worker holds its maximum", reason="overloaded")

    limiter = _one_per_hour()
    limiter.allow("v1", TILE, T0_NS)
    assert admit(KEY, PAYLOAD, T0_NS, RULES, limiter, full) == Refused(
        "overloaded", "trip: the worker holds its maximum")
    assert asked == [(TILE, len(PAYLOAD))]


def test_the_first_failing_check_names_the_refusal() -> None:
    # not served and of another tile: the region is checked first
    other = codec.encode_trip_batch(_batch(NEIGHBOUR))
    rules = AdmissionRules(regions=("0" * 12,), margin_m=5.0)
    assert _reason(admit(KEY, other, T0_NS, rules)) == "not_served"
    # undecodable on a bad key: the key first
    assert _reason(admit("egcvmap/v1/oops", b"\xc1", T0_NS, RULES)) == "invalid_key"


def test_into_window_charges_only_what_the_updater_accepts() -> None:
    updater = UpdaterConfig(window=WindowConfig(max_age_ns=10**18, max_future_skew_ns=10**18)).build(TILE)
    limiter = _one_per_hour(burst=2)  # two at once, then one an hour
    admitted = admit(KEY, PAYLOAD, T0_NS, RULES, limiter)
    assert isinstance(admitted, Admitted)
    outcome = into_window(updater, admitted, T0_NS, limiter)
    assert not isinstance(outcome, Refused) and outcome.accepted
    assert limiter.wait_ns("v1", TILE, T0_NS) == 0  # one of the burst of two used
    again = into_window(updater, admitted, T0_NS, limiter)
    assert again == Refused("duplicate_trip", "trip: trip v1/t1 already received")
    assert limiter.wait_ns("v1", TILE, T0_NS) == 0  # the duplicate did not use the second
    second = admit(KEY, codec.encode_trip_batch(_batch(trip_id="t2")), T0_NS, RULES, limiter)
    assert isinstance(second, Admitted)
    assert not isinstance(into_window(updater, second, T0_NS, limiter), Refused)
    assert limiter.wait_ns("v1", TILE, T0_NS) == HOUR_NS  # both used: the next in an hour


def test_regions_must_be_disjoint_shards() -> None:
    with pytest.raises(InvalidMessage, match="lies inside"):
        AdmissionRules(regions=(TILE[:12], TILE[:14]), margin_m=5.0)
    with pytest.raises(InvalidMessage, match="regions"):
        AdmissionRules(regions=("12x",), margin_m=5.0)
    assert in_regions(TILE, ()) and in_regions(TILE, (TILE,)) and not in_regions(TILE, (NEIGHBOUR,))


def test_the_lonlat_pre_check_passes_only_points_inside_the_box_in_metres() -> None:
    from egcvmap_stream.admission.cut import CUT_SLACK_M, _inside, _surely_inside_lonlat

    rng = np.random.default_rng(11)
    for tile in (TILE, tile_of(-122.4194, 37.7749), tile_of(151.2093, -33.8688), tile_of(0.0005, 0.0005)):
        frame = TileFrame(tile)
        bounds = frame.context_bounds_m(5.0 + CUT_SLACK_M)
        # points on and within a micrometre-scale band around every edge, and a few far out
        edges_m = np.array([[bounds[0], 0.0], [bounds[2], 0.0], [0.0, bounds[1]], [0.0, bounds[3]]])
        jitter = rng.uniform(-2e-6, 2e-6, (4000, 2)) * rng.choice([1.0, 1e3, 1e6], (4000, 1))
        points_m = edges_m[rng.integers(0, 4, 4000)] + jitter
        lonlat = frame.to_lonlat(points_m)
        lower, upper = _surely_inside_lonlat(tile, 5.0)
        passed = ((lonlat >= lower) & (lonlat <= upper)).all(axis=1)
        assert passed.any() and not passed.all()
        assert _inside(frame.to_local(lonlat), bounds)[passed].all()  # never a point outside in metres
