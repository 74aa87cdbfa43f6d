"""EGC-VMAP dataset files (tab-separated WKT) and GeoJSON export.

Layout of a data directory::

    DATA/vec/<scene>/<k>.txt     one file per trip k (0.txt, 1.txt, ... in numeric order)
    DATA/label/<scene>.txt       the scene's ground truth
    PRED/<scene>.txt             predictions, with a third column ``score``

Each file has a header row ``geom<TAB>type`` (``geom<TAB>type<TAB>score`` for
predictions); ``geom`` is WKT (``LINESTRING``, ``MULTILINESTRING``, each part one
element, or ``POLYGON``, its exterior ring), ``type`` one of ``lane_marking``,
``stop_location``, ``cross_walk``. Fields may be double-quoted; CRLF line ends and blank
lines are accepted. A malformed row raises :class:`DatasetError` naming the file and its
1-based line.

Coordinates are metres in the scene's local frame. Every reader and writer takes an
optional :class:`LocalFrame`: when given, the file holds WGS84 ``lon lat`` degrees and the
frame converts them to and from local metres.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, MultiPolygon, Polygon

from egcvmap_stream.domain import ElementClass, FloatArray, MapElement, TileUpdate
from egcvmap_stream.errors import DatasetError
from egcvmap_stream.geometry import dedupe_consecutive
from egcvmap_stream.tiles import LocalFrame

logger = logging.getLogger(__name__)

#: ``type`` column values of the EGC-VMAP files, per element class.
FILE_TYPE_OF: dict[ElementClass, str] = {
    ElementClass.LANE_DIVIDER: "lane_marking",
    ElementClass.STOP_LINE: "stop_location",
    ElementClass.CROSSWALK: "cross_walk",
}
# Readers also accept the product's own class names.
_CLASS_OF_TYPE: dict[str, ElementClass] = {
    **{name: cls for cls, name in FILE_TYPE_OF.items()},
    **{cls.value: cls for cls in ElementClass},
}

_SCENE_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")
_TRIP_FILE_RE = re.compile(r"(0|[1-9][0-9]*)\.txt")


@dataclass(frozen=True, slots=True)
class DatasetScene:
    """One scene as stored on disk: its trips (in file order) and ground truth, if any."""

    name: str
    trips: tuple[tuple[MapElement, ...], ...]
    ground_truth: tuple[MapElement, ...] | None


# ---------------------------------------------------------------------------- reading


def _points_of(geom: shapely.Geometry, closed: bool) -> list[FloatArray]:
    """The point arrays of one WKT geometry (rings without their closing point)."""
    if isinstance(geom, Polygon):
        ring = np.asarray(geom.exterior.coords, dtype=np.float64)[:, :2]
        return [ring[:-1] if len(ring) > 1 and np.array_equal(ring[0], ring[-1]) else ring]
    if isinstance(geom, LineString):
        pts = np.asarray(geom.coords, dtype=np.float64)[:, :2]
        if closed and len(pts) > 1 and np.array_equal(pts[0], pts[-1]):
            pts = pts[:-1]
        return [pts]
    if isinstance(geom, MultiLineString | MultiPolygon):
        out: list[FloatArray] = []
        for part in geom.geoms:
            out.extend(_points_of(part, closed))
        return out
    raise ValueError(f"unsupported geometry {geom.geom_type}")


def _parse_row(row: list[str], columns: dict[str, int], frame: LocalFrame | None) -> list[MapElement]:
    """One data row -> its elements; raises ``ValueError`` with the reason."""
    if len(row) != len(columns):
        raise ValueError(f"expected {len(columns)} tab-separated fields, got {len(row)}")
    type_name = row[columns["type"]].strip()
    cls = _CLASS_OF_TYPE.get(type_name)
    if cls is None:
        known = ", ".join(sorted(FILE_TYPE_OF.values()))
        raise ValueError(f"unknown type {type_name!r:.40} (expected one of {known})")
    score: float | None = None
    if "score" in columns:
        text = row[columns["score"]].strip()
        if text:
            try:
                score = float(text)
            except ValueError:
                raise ValueError(f"score is not a number: {text!r:.40}") from None
            if not 0.0 <= score <= 1.0:  # also rejects nan
                raise ValueError(f"score {text} outside [0, 1]")
    wkt = row[columns["geom"]].strip()
    try:
        with np.errstate(invalid="ignore"):  # nan coordinates are rejected below
            geom = shapely.from_wkt(wkt)
    except shapely.errors.ShapelyError as exc:
        raise ValueError(f"bad WKT geometry ({exc}): {wkt!r:.60}") from None
    if geom is None or geom.is_empty:
        raise ValueError(f"empty geometry: {wkt!r:.60}")
    if cls.is_closed and not isinstance(geom, Polygon | MultiPolygon | LineString | MultiLineString):
        raise ValueError(f"{type_name} needs a POLYGON, got {geom.geom_type}")
    if not cls.is_closed and not isinstance(geom, LineString | MultiLineString):
        raise ValueError(f"{type_name} needs a LINESTRING or MULTILINESTRING, got {geom.geom_type}")
    elements = []
    for part, pts in enumerate(_points_of(geom, cls.is_closed)):
        if not np.isfinite(pts).all():
            raise ValueError(f"part {part}: non-finite coordinate")
        if len(dedupe_consecutive(pts, cls.is_closed)) < cls.min_points:
            raise ValueError(f"part {part}: a {type_name} needs at least {cls.min_points} distinct points")
        if frame is not None:
            _check_lonlat(pts, part)
            pts = frame.to_local(pts)
        elements.append(MapElement(cls, pts, score=score))
    return elements


def _check_lonlat(pts: FloatArray, part: int) -> None:
    if (np.abs(pts[:, 0]) > 180.0).any() or (np.abs(pts[:, 1]) > 90.0).any():
        raise ValueError(f"part {part}: coordinates out of WGS84 lon/lat range")


def read_element_file(path: Path, frame: LocalFrame | None = None) -> list[MapElement]:
    """Read one trip, ground-truth or prediction file; ``score`` is read when its column exists.

    With ``frame``, the file's coordinates are WGS84 lon/lat and are returned in the
    frame's local metres.
    """
    path = Path(path)
    try:
        handle = path.open("r", encoding="utf-8-sig", newline="")
    except OSError as exc:
        raise DatasetError(str(path), 0, f"cannot open: {exc.strerror or exc}") from exc
    elements: list[MapElement] = []
    with handle:
        reader = csv.reader(handle, delimiter="\t", quotechar='"')
        columns: dict[str, int] | None = None
        try:
            for row in reader:
                if not any(field.strip() for field in row):
                    continue
                if columns is None:
                    columns = _header_columns(row, path, reader.line_num)
                    continue
                try:
                    elements.extend(_parse_row(row, columns, frame))
                except ValueError as exc:
                    raise DatasetError(str(path), reader.line_num, str(exc)) from None
        except csv.Error as exc:
            raise DatasetError(str(path), reader.line_num, f"malformed row: {exc}") from None
        except UnicodeDecodeError as exc:
            raise DatasetError(str(path), reader.line_num + 1, f"not UTF-8 text: {exc.reason}") from None
    if columns is None:
        raise DatasetError(str(path), 1, "missing header row 'geom<TAB>type'")
    return elements


def _header_columns(row: list[str], path: Path, line: int) -> dict[str, int]:
    names = [field.strip().lower() for field in row]
    for required in ("geom", "type"):
        if required not in names:
            raise DatasetError(str(path), line, f"header lacks the {required!r} column: {row!r:.80}")
    if len(set(names)) != len(names):
        raise DatasetError(str(path), line, f"duplicate header column: {row!r:.80}")
    return {name: i for i, name in enumerate(names)}


# ---------------------------------------------------------------------------- writing


def _num(value: float) -> str:
    return repr(float(value))


def element_wkt(element: MapElement, frame: LocalFrame | None = None) -> str:
    """WKT of one element: ``POLYGON`` (closed) for crosswalks, ``LINESTRING`` otherwise.

    Coordinates are written with full float precision (``repr``); with ``frame`` the
    element's local metres are written as WGS84 lon/lat.
    """
    pts = np.asarray(element.points, dtype=np.float64)
    if frame is not None:
        pts = frame.to_lonlat(pts)
    if not np.isfinite(pts).all():
        raise ValueError("cannot write a non-finite coordinate")
    if element.cls.is_closed:
        pts = np.vstack([pts, pts[:1]])
    body = ", ".join(f"{_num(x)} {_num(y)}" for x, y in pts)
    return f"POLYGON (({body}))" if element.cls.is_closed else f"LINESTRING ({body})"


def write_element_file(
    path: Path,
    elements: Sequence[MapElement],
    with_score: bool = False,
    frame: LocalFrame | None = None,
) -> None:
    """Write elements as one tab-separated file (creating parent directories).

    ``with_score`` adds the ``score`` column (empty where an element has none); with
    ``frame`` coordinates are written as WGS84 lon/lat.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8", newline="") as handle:
        writer = csv.writer(handle, delimiter="\t", quotechar='"', lineterminator="\n")
        writer.writerow(["geom", "type", "score"] if with_score else ["geom", "type"])
        for element in elements:
            row = [element_wkt(element, frame), FILE_TYPE_OF[element.cls]]
            if with_score:
                row.append("" if element.score is None else _num(element.score))
            writer.writerow(row)


# ---------------------------------------------------------------------------- scenes


def _check_scene_name(name: str, where: Path) -> str:
    if not isinstance(name, str) or _SCENE_NAME_RE.fullmatch(name) is None:
        raise DatasetError(str(where), 0, f"invalid scene name {name!r:.60}")
    return name


def list_scenes(data_dir: Path) -> list[str]:
    """Scene names (the subdirectories of ``vec/``), sorted."""
    vec = Path(data_dir) / "vec"
    if not vec.is_dir():
        raise DatasetError(str(vec), 0, "no vec/ directory: not an EGC-VMAP data directory")
    return sorted(p.name for p in vec.iterdir() if p.is_dir() and _SCENE_NAME_RE.fullmatch(p.name))


def _trip_files(scene_dir: Path) -> list[Path]:
    files = [p for p in scene_dir.iterdir() if p.is_file() and _TRIP_FILE_RE.fullmatch(p.name)]
    return sorted(files, key=lambda p: int(p.stem))


def read_scene(data_dir: Path, scene: str, frame: LocalFrame | None = None) -> DatasetScene:
    """Read a scene's trips (numeric order of ``k``) and its ground truth (``None`` if absent)."""
    data_dir = Path(data_dir)
    scene_dir = data_dir / "vec" / _check_scene_name(scene, data_dir)
    if not scene_dir.is_dir():
        raise DatasetError(str(scene_dir), 0, f"no such scene {scene!r}")
    trips = tuple(tuple(read_element_file(p, frame)) for p in _trip_files(scene_dir))
    label = data_dir / "label" / f"{scene}.txt"
    ground_truth = tuple(read_element_file(label, frame)) if label.is_file() else None
    logger.debug("read scene %s: %d trips, ground truth %s", scene, len(trips), ground_truth is not None)
    return DatasetScene(scene, trips, ground_truth)


def write_scene(
    data_dir: Path,
    name: str,
    trips: Sequence[Sequence[MapElement]],
    ground_truth: Sequence[MapElement] | None,
    frame: LocalFrame | None = None,
) -> None:
    """Write a scene: ``vec/<name>/<k>.txt`` per trip, ``label/<name>.txt`` if ``ground_truth``.

    Trip files of an earlier write beyond ``len(trips)`` are removed, so reading back gives
    exactly these trips.
    """
    data_dir = Path(data_dir)
    scene_dir = data_dir / "vec" / _check_scene_name(name, data_dir)
    scene_dir.mkdir(parents=True, exist_ok=True)
    for stale in _trip_files(scene_dir):
        if int(stale.stem) >= len(trips):
            stale.unlink()
    for k, trip in enumerate(trips):
        write_element_file(scene_dir / f"{k}.txt", trip, frame=frame)
    if ground_truth is not None:
        write_element_file(data_dir / "label" / f"{name}.txt", ground_truth, frame=frame)


def read_predictions(pred_dir: Path, scene: str, frame: LocalFrame | None = None) -> list[MapElement]:
    """Read ``PRED_DIR/<scene>.txt`` (with its ``score`` column)."""
    pred_dir = Path(pred_dir)
    return read_element_file(pred_dir / f"{_check_scene_name(scene, pred_dir)}.txt", frame)


def write_predictions(
    pred_dir: Path, scene: str, elements: Sequence[MapElement], frame: LocalFrame | None = None
) -> None:
    """Write ``PRED_DIR/<scene>.txt`` with a ``score`` column."""
    pred_dir = Path(pred_dir)
    path = pred_dir / f"{_check_scene_name(scene, pred_dir)}.txt"
    write_element_file(path, elements, with_score=True, frame=frame)


# ---------------------------------------------------------------------------- GeoJSON


def _coords(points: FloatArray) -> list[list[float]]:
    return [[float(x), float(y)] for x, y in np.asarray(points, dtype=np.float64)]


def element_feature(element: MapElement) -> dict[str, Any]:
    """A GeoJSON Feature: ``LineString`` for polylines, closed ``Polygon`` for crosswalks."""
    pts = np.asarray(element.points, dtype=np.float64)
    if element.cls.is_closed:
        geometry: dict[str, Any] = {"type": "Polygon", "coordinates": [_coords(np.vstack([pts, pts[:1]]))]}
    else:
        geometry = {"type": "LineString", "coordinates": _coords(pts)}
    return {
        "type": "Feature",
        "id": element.element_id,
        "geometry": geometry,
        "properties": {
            "cls": element.cls.value,
            "id": element.element_id,
            "score": element.score,
            "support": element.support,
        },
    }


def _collection(elements: Sequence[MapElement], properties: dict[str, Any]) -> dict[str, Any]:
    features = [element_feature(e) for e in elements]
    for feature in features:
        if feature["id"] is None:
            del feature["id"]
    return {"type": "FeatureCollection", "properties": properties, "features": features}


def tile_update_geojson(update: TileUpdate) -> dict[str, Any]:
    """A tile update (WGS84) as a GeoJSON FeatureCollection; tile and version in its properties."""
    return _collection(
        update.elements,
        {
            "tile": update.tile,
            "version": update.version,
            "parent_version": update.parent_version,
            "created_at_ns": update.created_at_ns,
            "fuser": update.fuser,
            "model_id": update.model_id,
            "content_hash": update.content_hash,
            "trip_ids": list(update.trip_ids),
        },
    )


def elements_geojson(
    elements: Sequence[MapElement], frame: LocalFrame | None = None, **properties: Any
) -> dict[str, Any]:
    """Local-metre elements as a FeatureCollection; converted to lon/lat when ``frame`` is given.

    Without a frame the coordinates stay in local metres (not a geographic CRS). Extra
    keyword arguments become the collection's properties.
    """
    if frame is not None:
        elements = [e.with_points(frame.to_lonlat(e.points)) for e in elements]
        properties = {**properties, "crs": "wgs84"}
    else:
        properties = {**properties, "crs": "local_m"}
    return _collection(elements, properties)


def write_geojson(path: Path, collection: dict[str, Any]) -> None:
    """Write a GeoJSON object (creating parent directories); non-finite numbers are refused."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8") as handle:
        json.dump(collection, handle, allow_nan=False, separators=(",", ":"))
        handle.write("\n")


def centre_frame(elements: Sequence[MapElement]) -> LocalFrame:
    """A local frame at the centre of the bounding box of lon/lat ``elements``.

    For reading WGS84 files whose origin is not given: read them once without a frame
    (raw lon/lat), build the frame from them, then read with it.
    """
    if not elements:
        raise ValueError("no elements to centre a frame on")
    pts = np.concatenate([np.asarray(e.points, dtype=np.float64) for e in elements])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2.0
    if not (math.isfinite(centre[0]) and math.isfinite(centre[1])):
        raise ValueError("non-finite coordinates")
    return LocalFrame(float(centre[0]), float(centre[1]))
