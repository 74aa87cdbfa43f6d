"""Pictures of the demo: the whole area and each tile (edge: matplotlib, PNG files)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.lines import Line2D

from egcvmap_stream.demo.analysis import DemoLog, to_local
from egcvmap_stream.domain import ElementClass, MapElement, TileUpdate
from egcvmap_stream.plotting import CLASS_COLOURS, save_scene_png
from egcvmap_stream.sim.district import District
from egcvmap_stream.tiles import TileFrame

_CHANGE_REMOVED = "#d000d0"
_CHANGE_ADDED = "#ff8c00"


def _line(ax: Axes, element: MapElement, colour: str | None = None, **style: object) -> None:
    pts = element.points
    if element.cls.is_closed:
        pts = np.vstack([pts, pts[:1]])
    ax.plot(pts[:, 0], pts[:, 1], color=colour or CLASS_COLOURS[element.cls], **style)  # type: ignore[arg-type]


def _tile_outlines(ax: Axes, district: District) -> None:
    for tile in district.tiles:
        west, south, east, north = TileFrame(tile).bounds_lonlat
        corners = district.frame.to_local(np.array([[west, south], [east, south], [east, north],
                                                    [west, north], [west, south]]))
        ax.plot(corners[:, 0], corners[:, 1], color="#999999", linewidth=0.6, linestyle=":")


def _district_elements(district: District, update: TileUpdate) -> list[MapElement]:
    return [e.with_points(district.frame.to_local(e.points)) for e in update.elements]


def save_area_png(path: Path, district: District, replicas: dict[str, TileUpdate], dpi: int = 110) -> None:
    """Two panels over the whole district: ground truth with trips, and the fused map.

    The map change is highlighted in both: removed ground truth in magenta, added in orange.
    """
    fig, axes = plt.subplots(1, 2, figsize=(15, 7.6))
    try:
        gt_final = district.ground_truth_m()
        left, right = axes
        for trip in district.trips[-40:]:
            for e in trip.elements:
                _line(left, e.with_points(district.frame.to_local(e.points)), linewidth=0.5, alpha=0.3)
        for e in gt_final:
            _line(left, e, linewidth=1.8)
            _line(right, e, colour="#bbbbbb", linewidth=3.0, alpha=0.6)
        for update in replicas.values():
            for e in _district_elements(district, update):
                _line(right, e, linewidth=1.3)
        if district.change is not None:
            for ax in axes:
                for e in district.change.removed:
                    _line(ax, e, colour=_CHANGE_REMOVED, linewidth=2.6, linestyle="--")
                for e in district.change.added:
                    _line(ax, e, colour=_CHANGE_ADDED, linewidth=2.6)
        for ax, title in ((left, "ground truth (final) and the last 40 trips"),
                          (right, "fused map from the planner's replicas (grey: ground truth)")):
            _tile_outlines(ax, district)
            ax.set_aspect("equal")
            ax.set_title(title, fontsize=10)
            ax.tick_params(labelsize=7)
            ax.set_xlabel("east (m)", fontsize=8)
            ax.set_ylabel("north (m)", fontsize=8)
        handles = [Line2D([], [], color=CLASS_COLOURS[c], label=c.value) for c in ElementClass]
        handles += [Line2D([], [], color=_CHANGE_REMOVED, linestyle="--", label="map change: removed"),
                    Line2D([], [], color=_CHANGE_ADDED, label="map change: added")]
        fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8, frameon=False)
        fig.tight_layout(rect=(0, 0.05, 1, 1))
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)


def save_tile_pngs(directory: Path, district: District, demo_log: DemoLog,
                   replicas: dict[str, TileUpdate], window: int = 10) -> list[Path]:
    """One PNG per tile: ground truth with the window's trips, and the fused replica over it."""
    written: list[Path] = []
    for tile in district.tiles:
        frame = TileFrame(tile)
        recent: Sequence[Sequence[MapElement]] = [
            to_local(tile, s.batch.elements) for s in demo_log.sent if s.batch.tile == tile][-window:]
        update = replicas.get(tile)
        fused = to_local(tile, update.elements) if update is not None else []
        path = directory / f"{tile}.png"
        title = f"{tile} v{update.version}" if update is not None else f"{tile} (no map)"
        save_scene_png(path, district.ground_truth_tile(tile), recent, fused, frame.extent(5.0), title)
        written.append(path)
    return written
