"""Where the fused map's geometric error sits, against what averaging the trips can reach.

For ten-trip simulated scenes of the training families (validation seeds 850,000+ by
default; nothing here feeds back into training or thresholds), every truth element inside
the tile is paired with its nearest same-class element (Chamfer distance, points every
0.25 m, pairs under ``PAIR_M``) of each fuser's output and of each single trip. Per class
it prints, for single trips, classical and learned fusion:

* the median Chamfer distance of the pairs, and its median after removing the pair's
  mean offset (what is left is shape: corners, ends, bends);
* the share of pairs under 0.5 m (the strictest AP threshold);
* for single trips, how many trips observe a truth element on average (``n``), and the
  floor ``single / sqrt(n)``: the error of a plain average of independent observations.
  Trip errors are not independent within a trip (one calibration and pose error moves all
  of its elements alike), so no fuser of these trips alone can beat the position of that
  average.

    .venv/bin/python experiments/error_budget.py [--scenes 60] [--seed 850000] [--checkpoint PATH]
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import ELEMENT_CLASSES, ElementClass, MapElement, TileExtent
from egcvmap_stream.fusers import load_learned_fuser
from egcvmap_stream.fusion.base import Fuser
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.sim import SimConfig, simulate_scene

PAIR_M = 1.5  # a prediction farther than this from a truth element is not its estimate
STEP_M = 0.25
MIN_SCORE = 0.3  # the publishing side of the scores


def dense(element: MapElement, box: shapely.Polygon) -> np.ndarray | None:
    """Points every ``STEP_M`` along the part of ``element`` inside ``box``."""
    outline = np.vstack([element.points, element.points[:1]]) if element.cls.is_closed else element.points
    part = shapely.LineString(outline).intersection(box)
    pieces = [g for g in getattr(part, "geoms", [part]) if not g.is_empty and g.length > 0.5]
    if not pieces:
        return None
    return np.concatenate([
        shapely.get_coordinates(shapely.line_interpolate_point(g, np.arange(0.0, g.length + 1e-9, STEP_M)))
        for g in pieces
    ])


def same_class(elements: Sequence[MapElement], cls: ElementClass, box: shapely.Polygon) -> list[np.ndarray]:
    return [p for e in elements if e.cls is cls and (p := dense(e, box)) is not None]


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = np.sqrt(((a[:, None] - b[None]) ** 2).sum(axis=2))
    return float((d.min(axis=0).mean() + d.min(axis=1).mean()) / 2.0)


def pair(truth: np.ndarray, candidates: Sequence[np.ndarray]) -> tuple[float, float] | None:
    """(Chamfer, Chamfer after the mean offset is removed) to the nearest candidate."""
    best: tuple[float, np.ndarray] | None = None
    for c in candidates:
        d = chamfer(c, truth)
        if best is None or d < best[0]:
            best = (d, c)
    if best is None or best[0] > PAIR_M:
        return None
    d, c = best
    nearest = truth[np.sqrt(((c[:, None] - truth[None]) ** 2).sum(axis=2)).argmin(axis=1)]
    shift = (nearest - c).mean(axis=0)  # the offset that best lays c onto the truth
    return d, chamfer(c + shift, truth)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--seed", type=int, default=850_000)
    parser.add_argument("--checkpoint", default=None,
                        help="weights of the learned fuser: a file or package:NAME (default: the default "
                        "shipped ones)")
    add_smoke_flag(parser, scenes=2)
    args = parse_args(parser)
    extent = TileExtent()
    half = extent.size_m / 2.0
    box = shapely.box(-half, -half, half, half)
    fusers: dict[str, Fuser] = {"classical": ClassicalFuser(), "learned": load_learned_fuser(args.checkpoint)}
    rows: dict[tuple[str, ElementClass], list[tuple[float, float]]] = {}
    observing: dict[ElementClass, list[int]] = {c: [] for c in ELEMENT_CLASSES}
    for k in range(args.scenes):
        scene = simulate_scene(args.seed + k, SimConfig(n_trips=10))
        outputs = {name: [e for e in f.fuse(scene.trips, extent) if (e.score or 1.0) >= MIN_SCORE]
                   for name, f in fusers.items()}
        for truth in scene.ground_truth:
            t = dense(truth, box)
            if t is None:
                continue
            for name, elements in outputs.items():
                got = pair(t, same_class(elements, truth.cls, box))
                if got is not None:
                    rows.setdefault((name, truth.cls), []).append(got)
            seen = 0
            for trip in scene.trips:
                got = pair(t, same_class(trip.elements, truth.cls, box))
                if got is not None:
                    rows.setdefault(("single trip", truth.cls), []).append(got)
                    seen += 1
            observing[truth.cls].append(seen)
        print(f"\rscene {k + 1}/{args.scenes}", end="", flush=True)
    print(f"\n{args.scenes} ten-trip scenes, seeds {args.seed}..{args.seed + args.scenes - 1}; "
          f"pairs under {PAIR_M} m; fused elements scored >= {MIN_SCORE}\n")
    print("| class | source | pairs | Chamfer median (m) | after removing the offset (m) | under 0.5 m | "
          "averaging floor (m) |")
    print("|---|---|---|---|---|---|---|")
    for cls in ELEMENT_CLASSES:
        n_seen = float(np.mean([s for s in observing[cls] if s > 0])) if observing[cls] else 0.0
        for name in ("single trip", *fusers):
            r = np.array(rows.get((name, cls), [(math.nan, math.nan)]))
            floor = ""
            if name == "single trip" and n_seen > 0:
                floor = f"{np.median(r[:, 0]) / math.sqrt(n_seen):.3f} (n = {n_seen:.1f})"
            print(f"| {cls.value} | {name} | {len(r)} | {np.median(r[:, 0]):.3f} | "
                  f"{np.median(r[:, 1]):.3f} | {100 * np.mean(r[:, 0] < 0.5):.0f} % | {floor} |")


if __name__ == "__main__":
    main()
