"""``egcvmap plot-scene``: a PNG of one scene of a data directory.

Draws the ground truth (thick), every trip (thin, translucent; with their coverage
outlines when the directory's ``scenes.json`` manifest records them) and, with
``--pred``, the scene's predictions in a second panel (dashed over a faint ground truth).
Lane dividers are blue, stop lines green, crosswalks red.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from egcvmap_stream.domain import LocalTrip, MapElement

logger = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "plot-scene",
        help="draw a scene's ground truth, trips and predictions as a PNG",
        description="Draw DATA_DIR's SCENE: ground truth, trips and, with --pred, predictions.",
    )
    parser.add_argument("data_dir", metavar="DATA_DIR", help="directory holding vec/ (and label/)")
    parser.add_argument("scene", metavar="SCENE", help="scene name (a directory of vec/)")
    parser.add_argument("--out", required=True, metavar="FILE.png", help="PNG to write")
    parser.add_argument(
        "--pred", default=None, metavar="PRED_DIR", help="directory of <scene>.txt predictions"
    )
    parser.add_argument("--extent", type=float, default=60.0, metavar="M", help="tile side in metres")
    parser.add_argument("--dpi", type=int, default=90, help="resolution of the PNG (dots per inch)")
    parser.set_defaults(func=run)


def _manifest_entry(data_dir: Path, scene: str) -> dict[str, Any] | None:
    import json

    path = data_dir / "scenes.json"
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
        return next((s for s in manifest.get("scenes", []) if s.get("name") == scene), None)
    except (ValueError, AttributeError, TypeError) as exc:
        logger.warning("ignoring unreadable manifest %s: %s", path, exc)
        return None


def _trips(elements: tuple[tuple[MapElement, ...], ...], entry: dict[str, Any] | None) -> list[LocalTrip]:
    import numpy as np

    from egcvmap_stream.domain import LocalTrip

    meta = {t.get("k"): t for t in (entry or {}).get("trips", []) if isinstance(t, dict)}
    out = []
    for k, els in enumerate(elements):
        cov = meta.get(k, {}).get("coverage_m")
        ring = np.asarray(cov, dtype=np.float64) if cov and len(cov) >= 3 else None
        out.append(LocalTrip(f"trip-{k}", f"trip-{k}", k, els, coverage_m=ring))
    return out


def run(args: argparse.Namespace) -> int:
    from egcvmap_stream.datasets import read_predictions, read_scene
    from egcvmap_stream.domain import TileExtent
    from egcvmap_stream.errors import DatasetError
    from egcvmap_stream.plotting import save_scene_png

    data_dir = Path(args.data_dir)
    try:
        scene = read_scene(data_dir, args.scene)
        predictions = read_predictions(Path(args.pred), args.scene) if args.pred else None
    except DatasetError as exc:
        print(f"egcvmap plot-scene: {exc}", file=sys.stderr)
        return 1
    entry = _manifest_entry(data_dir, args.scene)
    title = args.scene if entry is None else f"{args.scene} ({entry.get('family', '?')})"
    extent = TileExtent(size_m=args.extent)
    trips = _trips(scene.trips, entry)
    save_scene_png(Path(args.out), scene.ground_truth, trips, predictions, extent, title, dpi=args.dpi)
    logger.info("wrote %s", args.out)
    return 0
