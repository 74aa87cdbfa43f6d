"""Ground truth for the view's overlay, read from disk, returned in WGS84.

``--truth PATH`` accepts:

* an EGC-VMAP / ``egcvmap simulate`` data directory: ``label/<scene>.txt`` in tile-local
  metres. A scene named by a z19 quadkey lies in that tile; other scenes (simulated scenes
  are named ``sim<seed>``) are laid, in sorted order, on the tiles given as ``tiles``
  (the viewer's ``--tile`` list), one scene per tile;
* a GeoJSON file (or a directory of ``*.geojson`` files) of WGS84 LineStrings and
  Polygons whose ``class`` (or ``cls``) property names an element class, as
  ``datasets.elements_geojson`` writes them.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from egcvmap_stream.datasets import read_element_file
from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.errors import DatasetError
from egcvmap_stream.tiles import TileFrame, is_tile_key

log = logging.getLogger(__name__)

_CLASSES = {c.value: c for c in ElementClass} | {"lane_marking": ElementClass.LANE_DIVIDER,
                                                  "stop_location": ElementClass.STOP_LINE,
                                                  "cross_walk": ElementClass.CROSSWALK}


def load_truth(path: Path, tiles: Sequence[str] = ()) -> list[MapElement]:
    """Every ground-truth element under ``path``, WGS84; raises ``DatasetError`` on bad input."""
    path = Path(path)
    if path.is_file():
        return _geojson_file(path)
    if not path.is_dir():
        raise DatasetError(str(path), 0, "no such file or directory")
    label = path / "label"
    if label.is_dir():
        return _label_dir(label, tiles)
    files = sorted(path.glob("*.geojson"))
    if not files:
        raise DatasetError(str(path), 0, "neither a label/ directory nor *.geojson files")
    return [e for f in files for e in _geojson_file(f)]


def _label_dir(label: Path, tiles: Sequence[str]) -> list[MapElement]:
    scenes = sorted(p for p in label.glob("*.txt") if p.is_file())
    spare = [t for t in tiles if t not in {p.stem for p in scenes}]
    out: list[MapElement] = []
    for scene in scenes:
        if is_tile_key(scene.stem):
            tile = scene.stem
        elif spare:
            tile = spare.pop(0)
        else:
            log.warning("truth scene %s names no tile and no --tile is left for it; not shown", scene.stem)
            continue
        frame = TileFrame(tile)
        out.extend(e.with_points(frame.to_lonlat(e.points)) for e in read_element_file(scene))
    return out


def _geojson_file(path: Path) -> list[MapElement]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DatasetError(str(path), 0, f"not a GeoJSON file: {exc}") from exc
    features: list[Any] = data.get("features", []) if isinstance(data, dict) else []
    out: list[MapElement] = []
    for k, feature in enumerate(features):
        try:
            props = feature.get("properties") or {}
            cls = _CLASSES[str(props.get("class", props.get("cls")))]
            geometry = feature["geometry"]
            coords = geometry["coordinates"]
            if geometry["type"] == "Polygon":
                coords = coords[0][:-1] if coords[0][0] == coords[0][-1] else coords[0]
            elif geometry["type"] != "LineString":
                continue
            out.append(MapElement(cls, np.asarray(coords, dtype=np.float64)[:, :2]))
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            raise DatasetError(str(path), 0, f"feature {k}: {exc!r}") from exc
    return out
