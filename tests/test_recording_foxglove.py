"""The Foxglove visualization channel: GeoJSON of each tile update, in WGS84."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement, TileUpdate
from egcvmap_stream.keyexpr import update_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.recording import RecordingWriter, read_messages
from egcvmap_stream.recording.foxglove import GEOJSON_SCHEMA_NAME, foxglove_message_for_update
from egcvmap_stream.tiles import TileFrame

TILE = "1202102332221212210"


def _update() -> TileUpdate:
    frame = TileFrame(TILE)
    divider = frame.to_lonlat(np.array([[-20.0, 0.0], [0.0, 1.0], [20.0, 0.0]]))
    crosswalk = frame.to_lonlat(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 8.0], [0.0, 8.0]]))
    return TileUpdate(
        tile=TILE,
        version=3,
        parent_version=2,
        created_at_ns=1_700_000_000_000_000_000,
        trip_ids=("t1", "t2"),
        fuser="classical",
        model_id="classical-v1",
        content_hash="0" * 64,
        elements=(
            MapElement(ElementClass.LANE_DIVIDER, divider, 0.9, "e1", 2),
            MapElement(ElementClass.CROSSWALK, crosswalk, 0.8, "e2", 2),
        ),
    )


def test_geojson_message_draws_outline_and_elements_in_wgs84() -> None:
    update = _update()
    message = foxglove_message_for_update(update)
    assert message.topic == f"foxglove/tiles/{TILE}"
    assert message.schema_name == "foxglove.GeoJSON"
    schema = json.loads(message.schema_json)
    assert schema["title"] == "foxglove.GeoJSON" and schema["properties"]["geojson"]["type"] == "string"
    document = json.loads(json.loads(message.data)["geojson"])
    assert document["type"] == "FeatureCollection"
    outline, divider, crosswalk = document["features"]
    west, south, east, north = TileFrame(TILE).bounds_lonlat
    assert outline["geometry"]["coordinates"][0][0] == [west, south]
    assert outline["geometry"]["coordinates"][0][2] == [east, north]
    assert divider["geometry"]["type"] == "LineString"
    np.testing.assert_array_equal(divider["geometry"]["coordinates"], update.elements[0].points)
    ring = crosswalk["geometry"]["coordinates"][0]
    assert crosswalk["geometry"]["type"] == "Polygon" and ring[0] == ring[-1] and len(ring) == 5
    assert crosswalk["properties"] | {"style": None} == {
        "id": "e2", "cls": "crosswalk", "score": 0.8, "support": 2, "tile": TILE, "version": 3, "style": None
    }


def test_writer_mirrors_tile_updates_on_a_json_channel(tmp_path: Path) -> None:
    path = tmp_path / "viz.mcap"
    update = _update()
    encoded = codec.encode_tile_update(update)
    with RecordingWriter(path, foxglove=True) as writer:
        writer.write(update_key(TILE), encoded, 10, 9)
        writer.write(update_key(TILE), b"\xc1 malformed", 11, 11)  # recorded, not drawn
    got = list(read_messages([path]))
    assert [(m.kind, m.log_time_ns) for m in got] == [(MessageKind.TILE_UPDATE, 10), ("foxglove_geojson", 10),
                                                      (MessageKind.TILE_UPDATE, 11)]
    assert got[1].payload == foxglove_message_for_update(codec.decode_tile_update(encoded)).data
    assert got[1].schema_name == GEOJSON_SCHEMA_NAME
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    channel = next(c for c in summary.channels.values() if c.topic.startswith("foxglove/"))
    assert channel.message_encoding == "json"
    assert summary.schemas[channel.schema_id].encoding == "jsonschema"
