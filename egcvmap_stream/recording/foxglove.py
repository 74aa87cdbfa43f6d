"""A visualization channel for Foxglove: each tile's fused map as GeoJSON in WGS84.

Foxglove's Map panel draws messages of its well-known schema ``foxglove.GeoJSON`` (one
field, ``geojson``: a GeoJSON document as a string) when the channel's message encoding is
``json``. Every recorded ``tile_update`` gets one such message on ``foxglove/tiles/<tile>``:
a FeatureCollection with the tile's outline and one feature per element (dividers and stop
lines as LineStrings, crosswalks as closed Polygons), its properties naming the element id,
class, score, support and the tile version. One topic per tile keeps every tile on the map
at once; each new version replaces that tile's previous drawing.
"""

from __future__ import annotations

import json
from typing import Any, Final, NamedTuple

from egcvmap_stream.domain import MapElement, TileUpdate
from egcvmap_stream.recording.channels import JSONSCHEMA, SchemaRecord
from egcvmap_stream.tiles import tile_bounds_lonlat

GEOJSON_SCHEMA_NAME: Final = "foxglove.GeoJSON"
GEOJSON_KIND: Final = "foxglove_geojson"
TOPIC_PREFIX: Final = "foxglove/tiles"

_SCHEMA_DOCUMENT: Final = {
    "title": GEOJSON_SCHEMA_NAME,
    "description": "A GeoJSON document, as a UTF-8 string, for Foxglove's Map panel",
    "type": "object",
    "properties": {"geojson": {"type": "string", "description": "GeoJSON document (RFC 7946) as text"}},
}
GEOJSON_SCHEMA: Final = SchemaRecord(
    name=GEOJSON_SCHEMA_NAME,
    encoding=JSONSCHEMA,
    data=json.dumps(_SCHEMA_DOCUMENT, indent=2).encode(),
)

#: Stroke colours per element class (a hint for viewers that honour ``style``).
_COLOURS: Final = {"lane_divider": "#f5f5f5", "stop_line": "#e53935", "crosswalk": "#fdd835"}


class FoxgloveMessage(NamedTuple):
    """One visualization message: where it goes, its schema, and its JSON bytes."""

    topic: str
    schema_name: str
    schema_json: bytes
    data: bytes


def _coordinates(points: Any) -> list[list[float]]:
    return [[float(lon), float(lat)] for lon, lat in points]


def _element_feature(element: MapElement, update: TileUpdate) -> dict[str, Any]:
    coordinates = _coordinates(element.points)
    if element.cls.is_closed:
        geometry: dict[str, Any] = {"type": "Polygon", "coordinates": [[*coordinates, coordinates[0]]]}
    else:
        geometry = {"type": "LineString", "coordinates": coordinates}
    properties = {
        "id": element.element_id,
        "cls": element.cls.value,
        "score": element.score,
        "support": element.support,
        "tile": update.tile,
        "version": update.version,
        "style": {"color": _COLOURS.get(element.cls.value, "#90caf9"), "weight": 2},
    }
    return {"type": "Feature", "geometry": geometry, "properties": properties}


def _outline_feature(update: TileUpdate) -> dict[str, Any]:
    west, south, east, north = tile_bounds_lonlat(update.tile)
    ring = [[west, south], [east, south], [east, north], [west, north], [west, south]]
    properties = {
        "tile": update.tile,
        "version": update.version,
        "fuser": update.fuser,
        "model_id": update.model_id,
        "trips": len(update.trip_ids),
        "style": {"color": "#42a5f5", "weight": 1, "fillOpacity": 0.0},
    }
    geometry = {"type": "Polygon", "coordinates": [ring]}
    return {"type": "Feature", "geometry": geometry, "properties": properties}


def geojson_for_update(update: TileUpdate) -> dict[str, Any]:
    """The tile's outline and elements as a GeoJSON FeatureCollection (WGS84 lon/lat)."""
    features = [_outline_feature(update)]
    features.extend(_element_feature(element, update) for element in update.elements)
    return {"type": "FeatureCollection", "features": features}


def foxglove_message_for_update(update: TileUpdate) -> FoxgloveMessage:
    """The ``foxglove.GeoJSON`` message drawing ``update`` on ``foxglove/tiles/<tile>``."""
    document = json.dumps(geojson_for_update(update), separators=(",", ":"))
    data = json.dumps({"geojson": document}, separators=(",", ":")).encode()
    return FoxgloveMessage(f"{TOPIC_PREFIX}/{update.tile}", GEOJSON_SCHEMA_NAME, GEOJSON_SCHEMA.data, data)
