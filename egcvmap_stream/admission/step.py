"""The admission of one trip payload, decided the same way by the live worker and by replay.

``admit(key, payload, now_ns, rules, limiter)`` is a function of its arguments alone (no
I/O, no clock of its own): the key must be a trips key of a tile the worker serves, the
payload a trip batch naming that tile; the batch is cut to the tile and its margin
(``cut_to_tile``), may be bounded by what the worker can still hold (``hold``), and its
vehicle must be within the rate limit at ``now_ns``. The outcome is ``Admitted`` (the
tile, the batch as its updater takes it, the bytes to store) or ``Refused`` (reason code
and message, as the error report and the ingest reply carry them).

``into_window`` then offers an admitted batch to its tile's updater and charges the
vehicle's rate limit only when the updater accepts it. Checks run in this order, so a
payload that fails several is refused for the first.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from egcvmap_stream import codec
from egcvmap_stream.admission.cut import cut_to_tile
from egcvmap_stream.domain import TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.keyexpr import KeyKind, parse_tile_from_key
from egcvmap_stream.protocol import Reason
from egcvmap_stream.ratelimit import RateLimiter
from egcvmap_stream.tiles import in_shard, validate_shard
from egcvmap_stream.updater.tile_updater import BatchOutcome, TileUpdater

#: ``hold(tile, stored_bytes)`` raises ``InvalidMessage`` when the worker cannot hold a batch
#: of ``stored_bytes`` more for ``tile`` (it reads the worker's counts, changes nothing).
HoldCheck = Callable[[str, int], None]


def served_regions(regions: tuple[str, ...], field: str = "regions[]") -> tuple[str, ...]:
    """``regions`` if each is a shard and none lies inside another, else raise ``InvalidMessage``."""
    for region in regions:
        validate_shard(region, field)
    for k, region in enumerate(regions):
        # nested or repeated shards would subscribe twice: every batch would arrive twice
        inner = [other for j, other in enumerate(regions) if j != k and in_shard(other, region)]
        if inner:
            raise InvalidMessage(field, f"{inner[0]} lies inside {region}: give disjoint shards",
                                 reason="invalid_config")
    return regions


def in_regions(tile: str, regions: tuple[str, ...]) -> bool:
    """Whether a worker serving ``regions`` (empty: every region) serves ``tile``."""
    return not regions or any(in_shard(tile, shard) for shard in regions)


@dataclass(frozen=True, slots=True)
class AdmissionRules:
    """What a worker admits: tiles in ``regions`` (disjoint shards; empty: all), each batch cut
    to its tile grown by ``margin_m`` (the window's context margin, ``WindowConfig.margin_m``)."""

    regions: tuple[str, ...]
    margin_m: float

    def __post_init__(self) -> None:
        served_regions(self.regions)

    def serves(self, tile: str) -> bool:
        return in_regions(tile, self.regions)


@dataclass(frozen=True, slots=True)
class Admitted:
    """A payload fit for ``tile``'s updater: ``batch`` cut to the tile; ``stored`` its canonical
    bytes (the payload itself when it was plain and nothing was cut)."""

    tile: str
    batch: TripBatch
    stored: bytes


@dataclass(frozen=True, slots=True)
class Refused:
    """A refused payload: ``reason`` the error report's code, ``message`` its ``field: detail``."""

    reason: str
    message: str


def admit(key: str, payload: bytes, now_ns: int, rules: AdmissionRules, limiter: RateLimiter | None = None,
          hold: HoldCheck | None = None) -> Admitted | Refused:
    """Decide whether ``payload``, come on ``key``, may go to its tile's updater at ``now_ns``.

    ``limiter`` is only read here (``into_window`` charges it); ``hold``: see ``HoldCheck``.
    """
    try:
        tile = parse_tile_from_key(key, KeyKind.TRIPS)
        if not rules.serves(tile):
            raise InvalidMessage("key", f"tile {tile} is not in this worker's regions",
                                 reason=Reason.NOT_SERVED)
        decoded, plain = codec.decode_trip_batch_plain(payload)
        if decoded.tile != tile:
            raise InvalidMessage("tile", f"payload names tile {decoded.tile} but came on {key}",
                                 reason=Reason.WRONG_TILE)
        batch = cut_to_tile(decoded, rules.margin_m)
        # What is stored is what was admitted: a sender's padding (unknown fields) or cut-off
        # geometry never reaches the disk or a restart (such a batch is stored re-encoded).
        stored = payload if plain and batch is decoded else codec.encode_trip_batch(batch)
        if hold is not None:
            hold(tile, len(stored))
    except InvalidMessage as exc:
        return Refused(exc.reason, str(exc))
    if limiter is not None and limiter.wait_ns(batch.vehicle_id, tile, now_ns) > 0:
        per_hour = limiter.config.max_trips_per_tile_per_hour_per_vehicle
        return Refused(Reason.RATE_LIMITED, f"trip: vehicle {batch.vehicle_id} exceeds {per_hour} trips "
                       f"per hour on tile {tile}")
    return Admitted(tile, batch, stored)


def into_window(updater: TileUpdater, admitted: Admitted, now_ns: int,
                limiter: RateLimiter | None = None) -> BatchOutcome | Refused:
    """Offer ``admitted`` to its tile's ``updater``; only an accepted batch uses up its vehicle's
    rate-limit budget."""
    outcome = updater.on_batch(admitted.batch, now_ns)
    if outcome.reason is not None:  # refused (None only when accepted)
        return Refused(outcome.reason, f"trip: {outcome.detail}")
    if limiter is not None:
        limiter.allow(admitted.batch.vehicle_id, admitted.tile, now_ns)
    return outcome
