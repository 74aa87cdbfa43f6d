"""Noisy trips over one tile of a straight road whose ground truth can change (tile-local metres)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from egcvmap_stream.domain import Condition, ElementClass, MapElement, TripBatch
from egcvmap_stream.tiles import TileFrame, tile_of

SECOND_NS = 1_000_000_000
EPOCH_NS = 1_767_225_600 * SECOND_NS


@dataclass(frozen=True, slots=True)
class RoadTruth:
    """Dividers (y of each line, metres) and crosswalks (x of each centre) of a straight road."""

    dividers_y_m: tuple[float, ...] = (-3.5, 0.0, 3.5)
    crosswalks_x_m: tuple[float, ...] = (10.0,)

    def elements(self) -> list[MapElement]:
        xs = np.linspace(-34.0, 34.0, 35)
        out = [MapElement(ElementClass.LANE_DIVIDER, np.c_[xs, np.full_like(xs, y)])
               for y in self.dividers_y_m]
        for cx in self.crosswalks_x_m:
            out.append(MapElement(ElementClass.CROSSWALK, [[cx - 2, -6.0], [cx + 2, -6.0], [cx + 2, 6.0],
                                                           [cx - 2, 6.0]]))
        return out


def road_batch(tile: str, truth: RoadTruth, index: int, seed: int = 0,
               shift_sd_m: float = 0.2, jitter_sd_m: float = 0.05, epoch_ns: int = EPOCH_NS) -> TripBatch:
    """Trip ``index`` (captured ``index`` seconds after ``epoch_ns``): every element shifted by
    about ``shift_sd_m``, points jittered by ``jitter_sd_m``."""
    rng = np.random.default_rng([seed, index])
    frame = TileFrame(tile)
    elements = []
    for e in truth.elements():
        pts = e.points + rng.normal(0, shift_sd_m, 2) + rng.normal(0, jitter_sd_m, e.points.shape)
        elements.append(MapElement(e.cls, frame.to_lonlat(pts)))
    coverage = frame.to_lonlat(np.array([[-35.0, -12.0], [35.0, -12.0], [35.0, 12.0], [-35.0, 12.0]]))
    return TripBatch(
        vehicle_id=f"veh{index % 5}", trip_id=f"t{seed}-{index}", tile=tile,
        captured_at_ns=epoch_ns + index * SECOND_NS, elements=tuple(elements),
        condition=Condition.NORMAL, coverage=coverage,
    )


def nearest_offset_m(elements: Sequence[MapElement], target: MapElement) -> float:
    """Mean distance from ``target``'s points (inside the tile) to the closest element of its
    class (its outline for crosswalks); inf when there is none."""
    pts = target.points[np.abs(target.points).max(axis=1) < 28.0]
    probes = shapely.points(pts)
    best = float("inf")
    for e in elements:
        if e.cls is not target.cls:
            continue
        ring = np.vstack([e.points, e.points[:1]]) if e.cls.is_closed else e.points
        best = min(best, float(shapely.distance(probes, shapely.linestrings(ring)).mean()))
    return best


#: A z19 tile in Munich.
TILE = tile_of(11.575, 48.137)
DIVIDERS = (-9.0, -5.5, -2.0, 1.5, 5.0, 8.5)
BEFORE = RoadTruth(dividers_y_m=DIVIDERS, crosswalks_x_m=(-20.0, 10.0))
#: Divider 3 repainted 1.2 m north, the crosswalk at x=10 removed, one at x=-5 added.
AFTER = RoadTruth(dividers_y_m=(*DIVIDERS[:3], DIVIDERS[3] + 1.2, *DIVIDERS[4:]),
                  crosswalks_x_m=(-20.0, -5.0))


def reflects(elements: list[MapElement], truth: RoadTruth, other: RoadTruth) -> dict[str, bool]:
    """Whether the map shows ``truth``'s version of the three changed elements."""
    n = len(DIVIDERS)
    shifted_new, shifted_old = truth.elements()[3], other.elements()[3]
    cw_new, cw_old = truth.elements()[n + 1], other.elements()[n + 1]
    return {
        "divider_shifted": nearest_offset_m(elements, shifted_new) < 0.4
        and nearest_offset_m(elements, shifted_old) > 0.8,
        "crosswalk_added": nearest_offset_m(elements, cw_new) < 0.5,
        "crosswalk_removed": nearest_offset_m(elements, cw_old) > 1.5,
    }
