"""The lease epoch on the wire: a planner drops what a worker that lost its shard sends late.

A publisher on the router puts diffs on a tile's diff key as a worker would; the diffs
are built from hand-made updates (so whether one applies is known), and one of them is
forged with an older ``lease_epoch`` than the planner has seen: the late message of a
fenced former holder.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement, TileDiff, TileUpdate
from egcvmap_stream.keyexpr import diff_key
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater.diff import diff_updates, empty_update
from egcvmap_stream.updater.hashing import content_hash_of_update

from .conftest import row_of_tiles, wait_for

pytestmark = pytest.mark.integration


def _version(tile: str, version: int, divider_ys_m: list[float]) -> TileUpdate:
    """Version ``version`` of ``tile``: one lane divider across the tile per ``y`` (metres)."""
    frame = TileFrame(tile)
    elements = tuple(
        MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(np.array([[-20.0, y], [20.0, y]])), 0.9,
                   f"divider-{i}", 3)
        for i, y in enumerate(divider_ys_m))
    update = TileUpdate(tile, version, version - 1 or None, version, ("t1",), "classical", "", "", elements)
    return replace(update, content_hash=content_hash_of_update(update))


def test_a_diff_of_an_older_lease_epoch_is_not_applied(client_session) -> None:
    tile = row_of_tiles(1)[0]
    v1, v2, v3 = (_version(tile, 1, [0.0]), _version(tile, 2, [0.0, 3.5]), _version(tile, 3, [3.5]))
    first = replace(diff_updates(empty_update(tile), v1), lease_epoch=2)
    publisher = client_session()

    def put(diff: TileDiff) -> None:
        publisher.put(diff_key(tile), codec.encode_tile_diff(diff), attachment=MessageKind.TILE_DIFF.encode())

    with TileSubscriber(client_session(), tiles=[tile], query_timeout_s=0.2) as planner:
        # Put until it arrives (the subscription reaches the router asynchronously); repeats are old news.
        assert wait_for(lambda: put(first) or planner.versions().get(tile) == 1, 30.0, interval_s=0.1)
        late = replace(diff_updates(v1, v2), lease_epoch=1)  # continues the replica, from a fenced holder
        put(late)
        assert wait_for(lambda: planner.stale_epoch_diffs == 1, 30.0)
        assert planner.versions()[tile] == 1
        put(replace(late, lease_epoch=2))  # the very same change at the current epoch applies
        assert planner.wait_version(tile, 2, 30.0)
        assert [e.element_id for e in planner.elements(tile)] == ["divider-0", "divider-1"]
        put(diff_updates(v2, v3))  # no epoch (a worker without a lease): applied as ever
        assert planner.wait_version(tile, 3, 30.0)
        replica = planner.replica(tile)
        assert replica is not None and replica.content_hash == v3.content_hash
    assert planner.stale_epoch_diffs == 1 and planner.hash_mismatches == 0

