"""Synthetic tile states for the view's tests and benchmarks: a grid of road-like tiles. Pure.

Each tile gets east-west lane dividers, a stop line and a crosswalk per few dividers, in
WGS84 with stable ids and seeded scores, so states can be injected into a ``ViewModel``
without a worker.
"""

from __future__ import annotations

import numpy as np

from egcvmap_stream.domain import ElementClass, MapElement, TileUpdate
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_xy_to_quadkey
from egcvmap_stream.updater.hashing import content_hash_of_update

#: A z19 tile in Shanghai (near the demo's centre).
ORIGIN_TILE = "1321211021122020131"


def tile_grid(n: int, start: str = ORIGIN_TILE) -> list[str]:
    """``n`` tiles filling a square-ish grid east and south of ``start``."""
    side = max(1, int(np.ceil(np.sqrt(n))))
    x, y, _ = quadkey_to_tile_xy(start)
    return [tile_xy_to_quadkey(x + k % side, y + k // side) for k in range(n)]


def synthetic_update(tile: str, elements: int, version: int = 1, seed: int = 0,
                     created_at_ns: int = 0, trips: int = 10) -> TileUpdate:
    """A tile state with about ``elements`` elements (dividers, stop lines, crosswalks)."""
    rng = np.random.default_rng([seed, version, int(tile, 4) % (2**32)])
    frame = TileFrame(tile)
    out: list[MapElement] = []
    x = np.linspace(-29.0, 29.0, 12)
    for k in range(elements):
        kind = k % 5
        offset = -27.0 + 54.0 * ((k * 0.618) % 1.0)
        score = float(rng.uniform(0.3, 1.0))
        if kind == 3:
            cx = float(rng.uniform(-20, 20))
            lo, hi = offset - 3, offset + 3
            cls = ElementClass.CROSSWALK
            pts = np.array([[cx - 2, lo], [cx + 2, lo], [cx + 2, hi], [cx - 2, hi]])
        elif kind == 4:
            cx = float(rng.uniform(-25, 25))
            cls, pts = ElementClass.STOP_LINE, np.array([[cx, offset - 3.0], [cx, offset + 3.0]])
        else:
            cls = ElementClass.LANE_DIVIDER
            pts = np.column_stack([x, offset + 0.3 * np.sin(x / 9.0 + k)])
        out.append(MapElement(cls, frame.to_lonlat(pts), score=round(score, 3),
                              element_id=f"{tile[-6:]}-{k:04d}", support=int(rng.integers(1, trips + 1))))
    out.sort(key=lambda e: str(e.element_id))
    draft = TileUpdate(tile, version, version - 1 or None, created_at_ns,
                       tuple(f"trip-{version}-{i}" for i in range(trips)), "synthetic", "", "", tuple(out))
    return TileUpdate(draft.tile, draft.version, draft.parent_version, draft.created_at_ns, draft.trip_ids,
                      draft.fuser, draft.model_id, content_hash_of_update(draft), draft.elements)
