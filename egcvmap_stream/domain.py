"""Domain values: element classes, map elements, trips, trip batches, tile updates and diffs.

Pure data, no I/O. Values are frozen dataclasses; numpy arrays inside them are treated as
immutable by convention (constructors copy and mark them read-only).

Coordinate frames are part of each container's contract:

* ``MapElement.points`` is ``(N, 2)`` float64 in the frame of the container that holds it.
* Wire messages (``TripBatch``, ``TileUpdate``, ``TileDiff``, ``Trip``) hold WGS84
  ``(lon, lat)`` degrees, GeoJSON order, exactly as on the wire.
* The fusion core (``fusion``, ``model``, ``sim``, ``evaluation``, ``updater``) works on
  ``LocalTrip`` and element lists in tile-local east/north metres, origin at the tile
  centre. ``tiles.TileFrame`` converts between the two.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class ElementClass(str, enum.Enum):
    """Map element classes with their wire names."""

    LANE_DIVIDER = "lane_divider"
    STOP_LINE = "stop_line"
    CROSSWALK = "crosswalk"

    @property
    def is_closed(self) -> bool:
        """Closed rings (polygons) rather than open polylines."""
        return self is ElementClass.CROSSWALK

    @property
    def min_points(self) -> int:
        """Fewest distinct points a valid element of this class has."""
        return 3 if self.is_closed else 2


ELEMENT_CLASSES: tuple[ElementClass, ...] = tuple(ElementClass)


class Condition(str, enum.Enum):
    """Perception conditions of a trip."""

    NORMAL = "normal"
    RAIN = "rain"
    NIGHT = "night"
    UNKNOWN = "unknown"


def frozen_points(points: object) -> FloatArray:
    """Copy ``points`` to a read-only ``(N, 2)`` float64 array."""
    array = np.array(points, dtype=np.float64, copy=True)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {array.shape}")
    array.flags.writeable = False
    return array


@dataclass(frozen=True, slots=True, eq=False)
class MapElement:
    """One vectorized map element.

    ``points``: ``(N, 2)`` float64 in the container's frame; crosswalk rings are stored
    without repeating the first point at the end. ``score`` is a confidence in [0, 1]
    where known; ``element_id`` a stable id where known; ``support`` the number of trips
    that observed the element (fused maps only).
    """

    cls: ElementClass
    points: FloatArray
    score: float | None = None
    element_id: str | None = None
    support: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", frozen_points(self.points))

    def with_points(self, points: object) -> MapElement:
        return MapElement(self.cls, frozen_points(points), self.score, self.element_id, self.support)

    def same_as(self, other: MapElement) -> bool:
        """Exact equality, arrays compared element-wise."""
        return (
            self.cls is other.cls
            and self.score == other.score
            and self.element_id == other.element_id
            and self.support == other.support
            and self.points.shape == other.points.shape
            and bool(np.array_equal(self.points, other.points))
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, MapElement) and self.same_as(other)

    def __hash__(self) -> int:
        return hash((self.cls, self.element_id, self.points.shape))


def elements_equal(a: Sequence[MapElement], b: Sequence[MapElement]) -> bool:
    return len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b, strict=True))


@dataclass(frozen=True, slots=True)
class TripKey:
    """Identity of one trip's batch in one tile: what idempotency is keyed on."""

    vehicle_id: str
    trip_id: str
    tile: str


@dataclass(frozen=True, slots=True)
class Trip:
    """A whole trip in WGS84, before it is split into per-tile batches."""

    vehicle_id: str
    trip_id: str
    captured_at_ns: int
    elements: tuple[MapElement, ...]
    condition: Condition = Condition.UNKNOWN
    coverage: FloatArray | None = None  # (M, 2) lon/lat ring of the area observed


@dataclass(frozen=True, slots=True)
class TripBatch:
    """One trip's elements inside one z19 tile (plus its context margin), WGS84."""

    vehicle_id: str
    trip_id: str
    tile: str
    captured_at_ns: int
    elements: tuple[MapElement, ...]
    condition: Condition = Condition.UNKNOWN
    coverage: FloatArray | None = None  # (M, 2) lon/lat ring, without the closing point
    sent_at_ns: int | None = None

    @property
    def key(self) -> TripKey:
        return TripKey(self.vehicle_id, self.trip_id, self.tile)

    def __post_init__(self) -> None:
        if self.coverage is not None:
            object.__setattr__(self, "coverage", frozen_points(self.coverage))


@dataclass(frozen=True, slots=True)
class LocalTrip:
    """One trip's view of a tile in tile-local metres: what fusers consume.

    ``trip_index`` orders trips oldest first inside a window (the model's trip-aware
    encoding); ``coverage_m`` is the observed area as a ring in metres, if known.
    """

    vehicle_id: str
    trip_id: str
    captured_at_ns: int
    elements: tuple[MapElement, ...]
    condition: Condition = Condition.UNKNOWN
    coverage_m: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.coverage_m is not None:
            object.__setattr__(self, "coverage_m", frozen_points(self.coverage_m))


@dataclass(frozen=True, slots=True)
class TileUpdate:
    """A tile's fused map at one version, WGS84 (what planners replicate)."""

    tile: str
    version: int
    parent_version: int | None
    created_at_ns: int
    trip_ids: tuple[str, ...]
    fuser: str
    model_id: str
    content_hash: str
    elements: tuple[MapElement, ...]
    #: The epoch of the shard lease it was published under; None from a worker without a lease.
    lease_epoch: int | None = None

    def element_by_id(self) -> dict[str, MapElement]:
        return {e.element_id: e for e in self.elements if e.element_id is not None}


@dataclass(frozen=True, slots=True)
class TileDiff:
    """Change of a tile's map from ``from_version`` to ``to_version``, WGS84."""

    tile: str
    from_version: int
    to_version: int
    created_at_ns: int
    added: tuple[MapElement, ...]
    removed: tuple[str, ...]
    modified: tuple[MapElement, ...]
    content_hash: str
    trip_ids: tuple[str, ...] = ()
    #: The epoch of the shard lease it was published under; None from a worker without a lease.
    lease_epoch: int | None = None

    @property
    def is_empty(self) -> bool:
        return not (self.added or self.removed or self.modified)


@dataclass(frozen=True, slots=True)
class ErrorReport:
    """Why a payload was rejected; published on the error channel.

    ``count``: how many payloads the report stands for (refusals of one sender on one key
    are reported together); ``received_at_ns`` and ``trip_id`` are then the first one's.
    """

    key: str
    reason: str
    detail: str
    received_at_ns: int
    vehicle_id: str | None = None
    trip_id: str | None = None
    count: int = 1


@dataclass(frozen=True, slots=True)
class Scene:
    """A ground-truth map of one area in local metres, with the trips observing it."""

    name: str
    ground_truth: tuple[MapElement, ...]
    trips: tuple[LocalTrip, ...] = field(default_factory=tuple)


@dataclass(frozen=True, slots=True)
class TileExtent:
    """The square area a fuser works on, in tile-local metres centred on the origin.

    ``size_m`` is the tile's side (the fixed extent coordinates are normalised by);
    ``margin_m`` the context beyond each edge that input batches may contain. Fused
    output is clipped to the tile itself, ``bounds_m``.
    """

    size_m: float = 60.0
    margin_m: float = 5.0

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        h = self.size_m / 2.0
        return (-h, -h, h, h)

    @property
    def context_bounds_m(self) -> tuple[float, float, float, float]:
        h = self.size_m / 2.0 + self.margin_m
        return (-h, -h, h, h)
