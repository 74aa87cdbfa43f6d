"""Log tile updates, diffs and trip batches to a Rerun recording (an ``.rrd`` file).

Needs the optional ``rerun`` extra (``pip install 'egcvmap-stream[rerun]'``, which brings
``rerun-sdk``); open the file with ``rerun FILE.rrd``. Each :class:`RerunMapLogger` owns
its own ``RecordingStream`` saved to one file, so several loggers can write at once and
nothing touches Rerun's global recording or starts a viewer.

Timelines
    ``log_time``: a timestamp timeline, the log time (ns) each message is logged at (the
    MCAP log time in ``egcvmap replay --rerun``; Rerun's own wall-clock ``log_time`` and
    ``log_tick`` are turned off). ``version``: a sequence timeline set on
    the map and diff entities only, the tile version an update has or a diff leads to.

Frames (``frame=``)
    ``"region"`` (default): metres east/north of the south-west corner of the tile's z12
    region, one linear map per region (scale at the region's centre), so neighbouring
    tiles line up; each region has its own origin, so view one region at a time
    (``map/<region>``). ``"tile"``: each tile in its own tile-local metres (origin at the tile
    centre, ``tiles.TileFrame``); tiles then overlap, view one at a time.

Entity paths (``<region>``: z12 quadkey; ``<tile>``: z19 quadkey; ``<class>``: one of
``lane_divider``, ``stop_line``, ``crosswalk``; ids escaped as entity path parts)

``map/<region>/<tile>/<class>``
    ``LineStrips2D``, one strip per element of the tile's latest update (crosswalk rings
    closed), coloured lane divider blue, stop line green, crosswalk red, labelled with the
    element id. Every update logs all three classes, an empty batch where a class has no
    element, so the latest row is always the tile's current map. Alongside, a
    ``MapElement`` archetype per strip: ``element_id``, ``score`` (NaN: unknown) and
    ``support`` (-1: unknown).
``map/<region>/<tile>/outline``
    ``Boxes2D``: the tile's square, labelled ``<tile> v<version>``, with a ``TileUpdate``
    archetype: ``version``, ``trips``, ``fuser``, ``model_id``, ``content_hash``.
``diffs/<region>/<tile>/{added,modified,removed}``
    ``LineStrips2D`` of one diff's elements (with ``MapElement`` as above), all three
    logged on every diff, empty where none; cyan, orange and magenta. ``removed`` draws
    the removed elements as they were in the diff's ``from_version`` where this logger
    saw that version (else nothing; the summary still lists their ids).
``diffs/<region>/<tile>/summary``
    ``TextLog``: ``<tile> v<from> -> v<to>: +<added> ~<modified> -<removed>``, with a
    ``TileDiff`` archetype: ``from_version``, ``to_version``, ``added``, ``modified``,
    ``removed_ids``.
``trips/<region>/<tile>/<vehicle>/<trip>``
    ``LineStrips2D``, thin grey: one trip batch's elements in that tile (with its context
    margin), labelled with their class.
"""

from __future__ import annotations

import uuid
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Final, Literal

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from egcvmap_stream.domain import (
    ELEMENT_CLASSES,
    ElementClass,
    FloatArray,
    MapElement,
    TileDiff,
    TileUpdate,
    TripBatch,
)
from egcvmap_stream.tiles import REGION_ZOOM, LocalFrame, TileFrame, tile_bounds_lonlat

Frame = Literal["tile", "region"]
FRAMES: Final[tuple[Frame, ...]] = ("tile", "region")

LOG_TIME: Final = "log_time"
VERSION: Final = "version"

#: Paper colours of the element classes (RGB).
CLASS_COLOURS: Final[dict[ElementClass, tuple[int, int, int]]] = {
    ElementClass.LANE_DIVIDER: (31, 119, 230),
    ElementClass.STOP_LINE: (30, 160, 60),
    ElementClass.CROSSWALK: (220, 40, 40),
}
DIFF_COLOURS: Final = {"added": (0, 200, 200), "modified": (250, 160, 20), "removed": (200, 0, 200)}
OUTLINE_COLOUR: Final = (128, 128, 128)
TRIP_COLOUR: Final = (150, 150, 150)

# Stroke radii in metres: map lines read at a whole-region zoom, trips stay in the background,
# diffs are wider so they halo the map line they change.
_MAP_RADIUS_M: Final = 0.15
_DIFF_RADIUS_M: Final = 0.35
_TRIP_RADIUS_M: Final = 0.05
_OUTLINE_RADIUS_M: Final = 0.1
# Versions of each tile kept to draw a diff's removed elements (diffs follow their update).
_VERSIONS_KEPT: Final = 4


@dataclass(slots=True)
class LoggerStats:
    """What a logger has logged so far."""

    updates: int = 0
    diffs: int = 0
    trip_batches: int = 0


def map_entity(tile: str, cls: ElementClass | str) -> str:
    return f"map/{tile[:REGION_ZOOM]}/{tile}/{ElementClass(cls).value}"


def outline_entity(tile: str) -> str:
    return f"map/{tile[:REGION_ZOOM]}/{tile}/outline"


def diff_entity(tile: str, part: str) -> str:
    """``part``: ``added``, ``modified``, ``removed`` or ``summary``."""
    return f"diffs/{tile[:REGION_ZOOM]}/{tile}/{part}"


def trip_entity(tile: str, vehicle_id: str, trip_id: str) -> str:
    vehicle = rr.escape_entity_path_part(vehicle_id)
    trip = rr.escape_entity_path_part(trip_id)
    return f"trips/{tile[:REGION_ZOOM]}/{tile}/{vehicle}/{trip}"


class _Projection:
    """WGS84 lon/lat -> the logger's metric frame, one cached linear map per tile or region."""

    def __init__(self, frame: Frame) -> None:
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        self.frame = frame
        self._maps: dict[str, tuple[LocalFrame, FloatArray]] = {}

    def _map(self, tile: str) -> tuple[LocalFrame, FloatArray]:
        key = tile if self.frame == "tile" else tile[:REGION_ZOOM]
        found = self._maps.get(key)
        if found is None:
            if self.frame == "tile":
                found = (TileFrame(tile).frame, np.zeros(2))
            else:
                west, south, east, north = tile_bounds_lonlat(key)
                centre = LocalFrame((west + east) / 2.0, (south + north) / 2.0)
                found = (centre, centre.to_local(np.array([west, south])))
            self._maps[key] = found
        return found

    def __call__(self, tile: str, lonlat: FloatArray) -> FloatArray:
        frame, origin = self._map(tile)
        return frame.to_local(lonlat) - origin

    def tile_box(self, tile: str) -> tuple[FloatArray, FloatArray]:
        """The tile's ``(min corner, size)`` in this frame."""
        west, south, east, north = tile_bounds_lonlat(tile)
        corners = self(tile, np.array([[west, south], [east, north]]))
        return corners[0], corners[1] - corners[0]


def _strip(points: FloatArray, closed: bool) -> FloatArray:
    return np.vstack([points, points[:1]]) if closed and len(points) >= 3 else points


def _default_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="Map and trips", origin="/", contents=["/map/**", "/trips/**"]),
            rrb.Vertical(
                rrb.Spatial2DView(name="Diffs", origin="/", contents=["/map/**", "/diffs/**"]),
                rrb.TextLogView(name="Diff log", origin="/diffs"),
            ),
            column_shares=[2, 1],
        ),
        collapse_panels=False,
    )


class RerunMapLogger:
    """Writes tile updates, diffs and trip batches into one ``.rrd`` file (see module docs).

    ``frame``: ``"region"`` (metres from the region's south-west corner) or ``"tile"``
    (tile-local metres). ``recording_name``: shown by the viewer (e.g. the source file's
    name). ``recording_id``: fixed where the same id should be used again (a UUID otherwise).
    Log calls take the log time in ns; ``close()`` (or leaving the ``with`` block) finishes
    the file.
    """

    def __init__(
        self,
        path: str | Path,
        frame: Frame = "region",
        application_id: str = "egcvmap",
        *,
        recording_name: str | None = None,
        recording_id: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.stats = LoggerStats()
        self._project = _Projection(frame)
        self._versions: dict[str, OrderedDict[int, dict[str, MapElement]]] = {}
        self._closed = False
        self._rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()))
        # Rerun's own wall-clock "log_time" would overwrite ours (same name); its tick is noise.
        self._rec.set_log_time_enabled(False)
        self._rec.set_log_tick_enabled(False)
        if recording_name is not None:
            self._rec.send_recording_name(recording_name)
        self._rec.save(self.path, default_blueprint=_default_blueprint())

    @property
    def frame(self) -> Frame:
        return self._project.frame

    # --- time -----------------------------------------------------------------------------

    def _at(self, log_time_ns: int, version: int | None = None) -> None:
        # Time is sticky on a stream: reset so a trip batch does not inherit the last version.
        self._rec.reset_time()
        self._rec.set_time(LOG_TIME, timestamp=np.datetime64(int(log_time_ns), "ns"))
        if version is not None:
            self._rec.set_time(VERSION, sequence=version)

    # --- drawing --------------------------------------------------------------------------

    def _strips(
        self,
        entity: str,
        tile: str,
        elements: Sequence[MapElement],
        colours: Sequence[tuple[int, int, int]] | tuple[int, int, int],
        radius_m: float,
        labels: Sequence[str],
        draw_order: float,
    ) -> None:
        strips = [_strip(self._project(tile, e.points), e.cls.is_closed) for e in elements]
        ids = [e.element_id or "" for e in elements]
        scores = [float("nan") if e.score is None else float(e.score) for e in elements]
        supports = [-1 if e.support is None else int(e.support) for e in elements]
        self._rec.log(
            entity,
            rr.LineStrips2D(strips, radii=radius_m, colors=colours, labels=list(labels),
                            draw_order=draw_order),
            rr.DynamicArchetype(
                "MapElement",
                components={
                    "element_id": pa.array(ids, pa.string()),
                    "score": pa.array(scores, pa.float64()),
                    "support": pa.array(supports, pa.int64()),
                },
            ),
        )

    def _by_class(self, elements: Sequence[MapElement]) -> dict[ElementClass, list[MapElement]]:
        grouped: dict[ElementClass, list[MapElement]] = {cls: [] for cls in ELEMENT_CLASSES}
        for element in elements:
            grouped[element.cls].append(element)
        return grouped

    def _remember(self, tile: str, version: int, elements: dict[str, MapElement]) -> None:
        versions = self._versions.setdefault(tile, OrderedDict())
        versions[version] = elements
        versions.move_to_end(version)
        while len(versions) > _VERSIONS_KEPT:
            versions.popitem(last=False)

    # --- public API -----------------------------------------------------------------------

    def log_update(self, update: TileUpdate, log_time_ns: int) -> None:
        """Draw ``update`` as the tile's current map: one entity per class, and the outline."""
        self._check_open()
        tile = update.tile
        self._at(log_time_ns, update.version)
        for cls, elements in self._by_class(update.elements).items():
            self._strips(map_entity(tile, cls), tile, elements, CLASS_COLOURS[cls], _MAP_RADIUS_M,
                         [e.element_id or "" for e in elements], draw_order=20.0)
        corner, size = self._project.tile_box(tile)
        self._rec.log(
            outline_entity(tile),
            rr.Boxes2D(mins=[corner], sizes=[size], colors=OUTLINE_COLOUR, radii=_OUTLINE_RADIUS_M,
                       labels=[f"{tile} v{update.version}"], draw_order=0.0),
            rr.DynamicArchetype(
                "TileUpdate",
                components={
                    "version": pa.array([update.version], pa.int64()),
                    "trips": pa.array([len(update.trip_ids)], pa.int64()),
                    "fuser": pa.array([update.fuser], pa.string()),
                    "model_id": pa.array([update.model_id], pa.string()),
                    "content_hash": pa.array([update.content_hash], pa.string()),
                },
            ),
        )
        self._remember(tile, update.version, update.element_by_id())
        self.stats.updates += 1

    def log_diff(self, diff: TileDiff, log_time_ns: int) -> None:
        """Draw what ``diff`` added, modified and removed, and a one-line summary."""
        self._check_open()
        tile = diff.tile
        self._at(log_time_ns, diff.to_version)
        known = self._versions.get(tile)
        before = None if known is None else known.get(diff.from_version)
        removed = [before[i] for i in diff.removed if before is not None and i in before]
        for part, elements in (("added", diff.added), ("modified", diff.modified), ("removed", removed)):
            self._strips(diff_entity(tile, part), tile, elements, DIFF_COLOURS[part], _DIFF_RADIUS_M,
                         [e.element_id or "" for e in elements], draw_order=10.0)
        self._rec.log(
            diff_entity(tile, "summary"),
            rr.TextLog(f"{tile} v{diff.from_version} -> v{diff.to_version}: +{len(diff.added)} "
                       f"~{len(diff.modified)} -{len(diff.removed)}", level="INFO"),
            rr.DynamicArchetype(
                "TileDiff",
                components={
                    "from_version": pa.array([diff.from_version], pa.int64()),
                    "to_version": pa.array([diff.to_version], pa.int64()),
                    "added": pa.array([len(diff.added)], pa.int64()),
                    "modified": pa.array([len(diff.modified)], pa.int64()),
                    "removed_ids": pa.array(list(diff.removed), pa.string()),
                },
            ),
        )
        if before is not None and known is not None and diff.to_version not in known:
            gone = set(diff.removed)
            after = {k: v for k, v in before.items() if k not in gone}
            after.update({e.element_id: e for e in (*diff.added, *diff.modified) if e.element_id is not None})
            self._remember(tile, diff.to_version, after)
        self.stats.diffs += 1

    def log_trip_batch(self, batch: TripBatch, log_time_ns: int) -> None:
        """Draw one trip batch's elements, thin and grey, under its vehicle and trip."""
        self._check_open()
        self._at(log_time_ns)
        self._strips(trip_entity(batch.tile, batch.vehicle_id, batch.trip_id), batch.tile, batch.elements,
                     TRIP_COLOUR, _TRIP_RADIUS_M, [e.cls.value for e in batch.elements], draw_order=5.0)
        self.stats.trip_batches += 1

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: logger is closed")

    def close(self) -> None:
        """Flush and finish the file (idempotent)."""
        if not self._closed:
            self._closed = True
            self._rec.flush()
            # Dropping the file sink writes the footer and closes the file.
            self._rec.disconnect()

    def __enter__(self) -> RerunMapLogger:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
