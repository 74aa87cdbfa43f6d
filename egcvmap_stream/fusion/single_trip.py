"""The single-vehicle baseline: the most recent trip's elements, as that vehicle saw them."""

from __future__ import annotations

from collections.abc import Sequence

from egcvmap_stream.domain import LocalTrip, MapElement, TileExtent
from egcvmap_stream.geometry import clip_element


class SingleTripFuser:
    """Outputs the newest trip's elements clipped to the tile.

    Each element keeps its own score when the trip carries one, else scores 1.0; support
    is 1. No fusion at all: its AP is what one vehicle perceives, the figure every fuser
    must beat.
    """

    @property
    def name(self) -> str:
        return "single-trip"

    @property
    def model_id(self) -> str:
        return "single-trip/1"

    def fuse(self, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement]:
        if not trips:
            return []
        out: list[MapElement] = []
        for element in trips[-1].elements:
            score = 1.0 if element.score is None else float(element.score)
            for piece in clip_element(element.points, element.cls.is_closed, extent.bounds_m):
                out.append(MapElement(element.cls, piece, score=score, support=1))
        return out
