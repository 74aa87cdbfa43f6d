"""The offline fusion of each tile's final window beside its published map: no I/O, no clocks.

A tile's last published version names the trips it was fused from (``TileUpdate.trip_ids``:
the window of the fusion behind it, in the window's order, oldest first). The demo logged
every batch it sent, so each final window is rebuilt from those batches as the worker took
them in: decoded from their wire bytes and cut to the tile and its margin by the worker's
own admission (``admission.admit``), then converted to the tile's metres as its window
converts them (``updater.window.local_trips``), over the extent the tile's updater asks
its fuser to fill. Fused once more by the fuser the workers ran, these windows give the map
the fuser alone makes of exactly the trips behind the published one; the difference
between the two is what publication (identity, hysteresis, the existence test) did.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from egcvmap_stream import codec
from egcvmap_stream.admission.step import AdmissionRules, Refused, admit
from egcvmap_stream.demo.analysis import SentBatch, present_classes_map, tiles_eval_config
from egcvmap_stream.domain import LocalTrip, MapElement, TileExtent, TileUpdate, TripBatch
from egcvmap_stream.evaluation import evaluate
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.sim.district import District
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.updater.window import local_trips


@dataclass(frozen=True, slots=True)
class FinalWindow:
    """The fuser's input behind a tile's last published version."""

    tile: str
    version: int
    trip_ids: tuple[str, ...]
    trips: tuple[LocalTrip, ...]  # tile-local metres, in the version's trip order
    extent: TileExtent


def final_windows(sent: Sequence[SentBatch], replicas: Mapping[str, TileUpdate],
                  margin_m: float) -> dict[str, FinalWindow]:
    """Per replicated tile, the window its last version was fused from, rebuilt from ``sent``.

    ``margin_m``: the workers' window margin (``WindowConfig.margin_m``), which both the
    admission cut and the fusion extent use. Raises ``ValueError`` when a version names a
    trip the demo did not send to that tile (or sent twice under one id): the window would
    be a guess.
    """
    by_key: dict[tuple[str, str], TripBatch] = {}
    twice: set[tuple[str, str]] = set()
    for entry in sent:
        key = (entry.batch.tile, entry.batch.trip_id)
        if key in by_key:
            twice.add(key)
        by_key[key] = entry.batch
    rules = AdmissionRules((), margin_m)
    out: dict[str, FinalWindow] = {}
    for tile in sorted(replicas):
        update = replicas[tile]
        batches = []
        for trip_id in update.trip_ids:
            key = (tile, trip_id)
            if key not in by_key or key in twice:
                how = "was sent more than once" if key in twice else "was never sent"
                raise ValueError(f"tile {tile} version {update.version}: trip {trip_id} {how} to this tile")
            admitted = admit(trips_key(tile), codec.encode_trip_batch(by_key[key]), 0, rules)
            if isinstance(admitted, Refused):
                raise ValueError(f"tile {tile}: trip {trip_id} is not admissible: {admitted.message}")
            batches.append(admitted.batch)
        frame = TileFrame(tile)
        out[tile] = FinalWindow(tile, update.version, update.trip_ids, local_trips(batches, frame.frame),
                                frame.extent(margin_m))
    return out


def fuse_windows(windows: Mapping[str, FinalWindow], fuser: Fuser) -> dict[str, list[MapElement]]:
    """Each window fused as the worker fuses a request (``fuser.fuse(trips, extent)``), in tile metres."""
    return {tile: list(fuser.fuse(w.trips, w.extent)) for tile, w in windows.items()}


def _figure(value: float) -> float | None:
    return round(value, 2) if value == value else None  # NaN (no truth in the tile) stays unscored


def _difference(published: float, offline: float) -> float | None:
    return _figure(published - offline)


def _class_aps(result_ap: Mapping[str, float], num_gt: Mapping[str, int]) -> dict[str, float | None]:
    """AP per class the ground truth holds (a class it lacks scores nothing either way)."""
    return {cls: _figure(ap) for cls, ap in sorted(result_ap.items()) if num_gt.get(cls, 0) > 0}


def compare_with_offline(district: District, at_ns: int | None, published: Mapping[str, list[MapElement]],
                         offline: Mapping[str, list[MapElement]],
                         windows: Mapping[str, FinalWindow]) -> dict[str, object]:
    """The published maps against the offline fusion of their windows (both in tile metres).

    Overall: the area mAP over every tile of the district (``analysis.area_map``, the final
    published figure's scoring) and AP per class over the area; per tile: its mAP over the classes its
    truth has (as the per-version timelines score it), AP per class, element counts. Every
    difference is published minus offline.
    """
    gts = {t: list(district.ground_truth_tile(t, at_ns)) for t in district.tiles}
    area_gts = [gts[t] for t in district.tiles]
    # area_map's scoring, kept whole for the AP per class
    area = tiles_eval_config(district.tiles)
    area_published = evaluate(area_gts, [published.get(t, []) for t in district.tiles], area)
    area_offline = evaluate(area_gts, [offline.get(t, []) for t in district.tiles], area)
    pub_map, off_map = area_published.mean_ap, area_offline.mean_ap
    pub_ap = _class_aps(area_published.ap, area_published.num_gt)
    off_ap = _class_aps(area_offline.ap, area_offline.num_gt)
    tiles: dict[str, dict[str, object]] = {}
    for tile in district.tiles:
        own = tiles_eval_config([tile])
        pub = evaluate([gts[tile]], [published.get(tile, [])], own)
        off = evaluate([gts[tile]], [offline.get(tile, [])], own)
        tile_pub, tile_off = present_classes_map(pub), present_classes_map(off)
        window = windows.get(tile)
        tile_pub_ap, tile_off_ap = _class_aps(pub.ap, pub.num_gt), _class_aps(off.ap, off.num_gt)
        tiles[tile] = {
            "version": None if window is None else window.version,
            "window_trips": 0 if window is None else len(window.trip_ids),
            "published_mAP": _figure(tile_pub),
            "offline_mAP": _figure(tile_off),
            "published_minus_offline_mAP": _difference(tile_pub, tile_off),
            "published_elements": len(published.get(tile, [])),
            "offline_elements": len(offline.get(tile, [])),
            "truth_elements": len(gts[tile]),
            "published_AP": tile_pub_ap,
            "offline_AP": tile_off_ap,
        }
    return {
        "published_mAP": _figure(pub_map),
        "offline_mAP": _figure(off_map),
        "published_minus_offline_mAP": _difference(pub_map, off_map),
        "published_AP": pub_ap,
        "offline_AP": off_ap,
        "published_minus_offline_AP": {cls: _difference(area_published.ap[cls], area_offline.ap[cls])
                                       for cls in pub_ap},
        "tiles": tiles,
    }
