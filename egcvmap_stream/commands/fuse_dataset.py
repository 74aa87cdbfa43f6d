"""``egcvmap fuse-dataset``: fuse every scene of an EGC-VMAP data directory into predictions.

Reads only ``vec/`` (``label/`` may be absent, as for real fleet data). Each scene is one
tile centred on (0, 0) in metres (``--extent`` wide), or on ``--origin`` with ``--crs
wgs84``. Writes ``PRED_DIR/<scene>.txt`` with a ``score`` column, empty when nothing was
found. A malformed scene is reported with its file and line and skipped; the exit code is
non-zero only if no scene could be fused.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from egcvmap_stream.weights import (
    DEFAULT_CHECKPOINT,
    PACKAGE_PREFIX,
    SIMULATOR_NOISE_CHECKPOINT,
    SMALL_CHECKPOINT,
)

if TYPE_CHECKING:
    from egcvmap_stream.domain import LocalTrip, MapElement
    from egcvmap_stream.tiles import LocalFrame

logger = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "fuse-dataset",
        help="fuse the trips of every scene of a data directory into prediction files",
        description="Fuse vec/<scene>/<k>.txt trips per scene with the chosen fuser and write "
        "one prediction file per scene (geom, type, score).",
    )
    parser.add_argument("data_dir", metavar="DATA_DIR", help="directory holding vec/")
    parser.add_argument("--out", required=True, metavar="PRED_DIR", help="where <scene>.txt predictions go")
    parser.add_argument(
        "--fuser",
        choices=("single-trip", "baseline", "classical", "learned"),
        default="classical",
        help="which fuser",
    )
    parser.add_argument(
        "--max-trips",
        type=int,
        default=None,
        metavar="N",
        help="fuse only the N most recent trips (last files)",
    )
    parser.add_argument("--extent", type=float, default=60.0, metavar="M", help="tile side in metres")
    parser.add_argument(
        "--crs", choices=("local", "wgs84"), default="local", help="coordinates of the files (local metres)"
    )
    parser.add_argument("--origin", default=None, metavar="LON,LAT", help="tile centre for --crs wgs84")
    parser.add_argument(
        "--checkpoint",
        default=None,
        metavar="FILE.pt",
        help="weights for --fuser learned: a file, or package:NAME for a shipped one "
        f"(default: {PACKAGE_PREFIX}{DEFAULT_CHECKPOINT}, trained on the mixture of noise models; "
        f"{PACKAGE_PREFIX}{SIMULATOR_NOISE_CHECKPOINT}: the standard model only; "
        f"{PACKAGE_PREFIX}{SMALL_CHECKPOINT}: a smaller, faster network trained on the mixture)",
    )
    parser.set_defaults(func=run)


def local_trips(trips: Sequence[Sequence[MapElement]], max_trips: int | None = None) -> list[LocalTrip]:
    """Dataset trips (file order = oldest first) as fuser input; vehicles are unknown, so
    trip ``k`` is vehicle and trip ``trip-k`` captured at ``k`` ns."""
    from egcvmap_stream.domain import LocalTrip

    indexed = list(enumerate(trips))
    if max_trips is not None:
        indexed = indexed[-max_trips:] if max_trips > 0 else []
    return [LocalTrip(f"trip-{k}", f"trip-{k}", k, tuple(elements)) for k, elements in indexed]


def parse_origin(text: str | None) -> LocalFrame:
    from egcvmap_stream.tiles import LocalFrame

    if text is None:
        raise ValueError("--crs wgs84 needs --origin LON,LAT")
    try:
        lon_text, lat_text = text.split(",")
        lon, lat = float(lon_text), float(lat_text)
    except ValueError:
        raise ValueError(f"--origin: expected LON,LAT, got {text!r}") from None
    if not (-180.0 <= lon <= 180.0 and -85.0 <= lat <= 85.0):
        raise ValueError(f"--origin: {text!r} is not a WGS84 lon,lat")
    return LocalFrame(lon, lat)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from egcvmap_stream.datasets import list_scenes, read_scene, write_predictions
    from egcvmap_stream.domain import TileExtent
    from egcvmap_stream.errors import DatasetError, EgcvmapError
    from egcvmap_stream.fusers import make_fuser

    try:
        frame = parse_origin(args.origin) if args.crs == "wgs84" else None
        if args.extent <= 0:
            raise ValueError("--extent must be positive")
        if args.max_trips is not None and args.max_trips < 1:
            raise ValueError("--max-trips must be at least 1")
        if args.checkpoint is not None and args.fuser != "learned":
            raise ValueError("--checkpoint applies to --fuser learned only")
        scenes = list_scenes(Path(args.data_dir))
    except (ValueError, DatasetError) as exc:
        print(f"egcvmap fuse-dataset: {exc}", file=sys.stderr)
        return 2
    options = {"checkpoint_path": args.checkpoint} if args.checkpoint is not None else {}
    try:
        fuser = make_fuser(args.fuser, **options)
    except EgcvmapError as exc:
        where = f"--checkpoint {args.checkpoint}: " if args.checkpoint is not None else ""
        print(f"egcvmap fuse-dataset: {where}{exc}", file=sys.stderr)
        return 2
    extent = TileExtent(size_m=float(args.extent))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    fused = failed = 0
    for name in scenes:
        try:
            scene = read_scene(Path(args.data_dir), name, frame)
        except DatasetError as exc:
            print(f"egcvmap fuse-dataset: scene {name}: {exc}", file=sys.stderr)
            failed += 1
            continue
        elements = fuser.fuse(local_trips(scene.trips, args.max_trips), extent)
        write_predictions(out_dir, name, elements, frame)
        logger.info("scene %s: %d trips -> %d elements", name, len(scene.trips), len(elements))
        fused += 1
    print(f"fused {fused} scenes with {fuser.name} into {out_dir}" + (f"; {failed} failed" if failed else ""))
    return 1 if scenes and fused == 0 else 0
