"""Zenoh key expressions of the product, built and parsed from validated parts only.

Pure string logic. ``<region>`` is the 12-digit z12 prefix of the 19-digit z19 ``<tile>``::

    egcvmap/v1/trips/<region>/<tile>            trip batches from vehicles
    egcvmap/v1/tiles/<region>/<tile>/update     versioned tile maps
    egcvmap/v1/tiles/<region>/<tile>/diff       diffs between versions
    egcvmap/v1/tiles/<region>/<tile>/state      queryable: the latest update
    egcvmap/v1/ingest/<region>/<tile>           queryable: acknowledged ingest of a batch
    egcvmap/v1/errors/<region>/<tile>           error reports about rejected payloads
    egcvmap/v1/workers/<worker_id>              liveliness token of a tile worker
    egcvmap/v1/workers/<worker_id>/metrics      a worker's metrics

Region-wide subscriptions put ``*`` in the tile chunk; :data:`REGION_ALL` as the region
puts ``*`` in the region chunk too (every region). A *shard* finer than a region (a
13-18 digit quadkey prefix, ``tiles``) puts the prefix and ``$*`` in the tile chunk
(``egcvmap/v1/trips/<region>/<shard>$*``: every tile whose quadkey starts with it); a
19-digit shard is one tile's key.
"""

from __future__ import annotations

import enum
import re

from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.protocol import Reason
from egcvmap_stream.tiles import (
    REGION_ZOOM,
    TILE_ZOOM,
    is_region_key,
    is_tile_key,
    region_of,
    validate_shard,
)

PREFIX = "egcvmap/v1"
#: Pass as ``region`` to a region-wide builder to subscribe to every region.
REGION_ALL = "*"

_WORKER_ID_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class KeyKind(enum.StrEnum):
    """The per-tile channels."""

    TRIPS = "trips"
    UPDATE = "update"
    DIFF = "diff"
    STATE = "state"
    INGEST = "ingest"
    ERRORS = "errors"


def _layout(kind: KeyKind, region: str, tile: str) -> str:
    if kind is KeyKind.TRIPS:
        return f"{PREFIX}/trips/{region}/{tile}"
    if kind is KeyKind.INGEST:
        return f"{PREFIX}/ingest/{region}/{tile}"
    if kind is KeyKind.ERRORS:
        return f"{PREFIX}/errors/{region}/{tile}"
    return f"{PREFIX}/tiles/{region}/{tile}/{kind.value}"


def tile_key(tile: str, kind: KeyKind) -> str:
    """The key of ``kind`` for one z19 ``tile`` (validated)."""
    return _layout(KeyKind(kind), region_of(tile), tile)


def trips_key(tile: str) -> str:
    return tile_key(tile, KeyKind.TRIPS)


def update_key(tile: str) -> str:
    return tile_key(tile, KeyKind.UPDATE)


def diff_key(tile: str) -> str:
    return tile_key(tile, KeyKind.DIFF)


def state_key(tile: str) -> str:
    return tile_key(tile, KeyKind.STATE)


def ingest_key(tile: str) -> str:
    return tile_key(tile, KeyKind.INGEST)


def errors_key(tile: str) -> str:
    return tile_key(tile, KeyKind.ERRORS)


def region_key(region: str, kind: KeyKind) -> str:
    """Every tile of ``region`` on the ``kind`` channel.

    ``region``: a z12 quadkey, :data:`REGION_ALL`, or a finer shard (a 13-19 digit quadkey
    prefix: the tiles inside it).
    """
    if region == REGION_ALL:
        return _layout(KeyKind(kind), region, "*")
    shard = validate_shard(region, "region")
    if len(shard) == REGION_ZOOM:
        return _layout(KeyKind(kind), shard, "*")
    if len(shard) == TILE_ZOOM:
        return _layout(KeyKind(kind), shard[:REGION_ZOOM], shard)
    return _layout(KeyKind(kind), shard[:REGION_ZOOM], f"{shard}$*")


def trips_region_key(region: str) -> str:
    return region_key(region, KeyKind.TRIPS)


def updates_region_key(region: str) -> str:
    return region_key(region, KeyKind.UPDATE)


def diffs_region_key(region: str) -> str:
    return region_key(region, KeyKind.DIFF)


def state_region_key(region: str) -> str:
    return region_key(region, KeyKind.STATE)


def ingest_region_key(region: str) -> str:
    return region_key(region, KeyKind.INGEST)


def errors_region_key(region: str) -> str:
    return region_key(region, KeyKind.ERRORS)


def validate_worker_id(worker_id: object, field: str = "worker_id") -> str:
    """Return ``worker_id`` if it is 1-64 characters of ``[A-Za-z0-9_.-]``, else raise."""
    if not isinstance(worker_id, str) or _WORKER_ID_RE.fullmatch(worker_id) is None:
        raise InvalidMessage(field, f"not a worker id (1-64 of [A-Za-z0-9_.-]): {worker_id!r:.80}")
    return worker_id


def worker_key(worker_id: str) -> str:
    """The liveliness token key of a worker."""
    return f"{PREFIX}/workers/{validate_worker_id(worker_id)}"


def metrics_key(worker_id: str) -> str:
    return f"{PREFIX}/workers/{validate_worker_id(worker_id)}/metrics"


#: Liveliness subscription to every worker (one chunk, so metrics keys do not match).
WORKERS_ALL_KEY = f"{PREFIX}/workers/*"
#: Subscription to every worker's metrics.
METRICS_ALL_KEY = f"{PREFIX}/workers/*/metrics"


def _bad_key(key: object, detail: str) -> InvalidMessage:
    return InvalidMessage("key", f"{detail}: {key!r:.120}", reason=Reason.INVALID_KEY)


def parse_tile_from_key(key: str, kind: KeyKind) -> str:
    """The z19 tile of a concrete ``kind`` key; raises ``InvalidMessage`` (field ``key``) otherwise.

    Rejects keys of another layout, wildcards, region or tile chunks that are not valid
    quadkeys, and a region that is not the tile's z12 prefix.
    """
    kind = KeyKind(kind)
    if not isinstance(key, str):
        raise _bad_key(key, "not a string")
    chunks = key.split("/")
    expected = _layout(kind, "<region>", "<tile>").split("/")
    if len(chunks) != len(expected):
        raise _bad_key(key, f"not a {kind.value} key ({'/'.join(expected)})")
    region = tile = ""
    for got, want in zip(chunks, expected, strict=True):
        if want == "<region>":
            region = got
        elif want == "<tile>":
            tile = got
        elif got != want:
            raise _bad_key(key, f"not a {kind.value} key ({'/'.join(expected)})")
    if not is_region_key(region):
        raise _bad_key(key, f"region chunk is not a z{REGION_ZOOM} quadkey")
    if not is_tile_key(tile):
        raise _bad_key(key, "tile chunk is not a z19 quadkey")
    if tile[:REGION_ZOOM] != region:
        raise _bad_key(key, f"region {region} is not the prefix of tile {tile}")
    return tile


def parse_worker_from_key(key: str, metrics: bool = False) -> str:
    """The worker id of a liveliness (or, with ``metrics``, a metrics) key."""
    if not isinstance(key, str):
        raise _bad_key(key, "not a string")
    head = f"{PREFIX}/workers/"
    tail = "/metrics" if metrics else ""
    if not key.startswith(head) or not key.endswith(tail):
        raise _bad_key(key, "not a worker key")
    worker_id = key[len(head) : len(key) - len(tail)]
    if _WORKER_ID_RE.fullmatch(worker_id) is None:
        raise _bad_key(key, "invalid worker id")
    return worker_id
