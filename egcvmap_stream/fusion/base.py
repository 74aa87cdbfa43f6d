"""The interface every fuser implements, so workers, replay and evaluation can run any of them."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from egcvmap_stream.domain import LocalTrip, MapElement, TileExtent


class Fuser(Protocol):
    """Fuse trips over one tile into one map.

    ``trips`` are in tile-local metres, oldest first; they may contain context up to
    ``extent.margin_m`` beyond the tile. The result holds elements in the same frame,
    clipped to ``extent.bounds_m``, each with ``score`` in [0, 1] and ``support`` (how many
    of the trips observed it); ``element_id`` is left ``None`` (the updater assigns ids).
    Deterministic: the same trips give the same elements, in the same order.
    """

    @property
    def name(self) -> str:
        """Short name on the wire and the CLI (``single-trip``, ``classical``, ``learned``)."""
        ...

    @property
    def model_id(self) -> str:
        """Identifies the exact behaviour: parameters, and weights hash for learned fusers."""
        ...

    def fuse(self, trips: Sequence[LocalTrip], extent: TileExtent) -> list[MapElement]: ...
