"""PNG pictures of a tile: ground truth, trips and predictions in the paper's colours.

Lane dividers are blue, stop lines green, crosswalks red. Ground truth is drawn thick,
trips thin and translucent (one shade per trip, with their coverage outlines), and
predictions dashed; with predictions, :func:`save_scene_png` draws them in a second
panel over a faint copy of the ground truth so the two can be compared side by side.
Uses matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Polygon as PolygonPatch

from egcvmap_stream.domain import ElementClass, LocalTrip, MapElement, TileExtent

CLASS_COLOURS: dict[ElementClass, str] = {
    ElementClass.LANE_DIVIDER: "#1f4fd1",
    ElementClass.STOP_LINE: "#119a35",
    ElementClass.CROSSWALK: "#d62020",
}


def _draw(ax: Axes, el: MapElement, **style: Any) -> None:
    pts = np.asarray(el.points)
    colour = style.pop("color", CLASS_COLOURS[el.cls])
    if el.cls.is_closed:
        ring = np.vstack([pts, pts[:1]])
        fill = style.pop("fill_alpha", 0.0)
        if fill:
            ax.add_patch(PolygonPatch(pts, closed=True, facecolor=colour, alpha=fill, edgecolor="none"))
        ax.plot(ring[:, 0], ring[:, 1], color=colour, **style)
    else:
        style.pop("fill_alpha", None)
        ax.plot(pts[:, 0], pts[:, 1], color=colour, **style)


def plot_tile(
    ax: Axes,
    ground_truth: Sequence[MapElement] | None,
    trips: Sequence[LocalTrip] | Sequence[Sequence[MapElement]] = (),
    predictions: Sequence[MapElement] | None = None,
    extent: TileExtent | None = None,
    title: str | None = None,
    show_coverage: bool = True,
) -> None:
    """Draw one tile on ``ax``: trips under ground truth under predictions.

    ``trips`` are ``LocalTrip`` values (their coverage outlines drawn faintly) or plain
    element lists, as read from a data directory.
    """
    extent = extent or TileExtent()
    xmin, ymin, xmax, ymax = extent.bounds_m
    cxmin, cymin, cxmax, cymax = extent.context_bounds_m
    ax.add_patch(
        PolygonPatch(
            np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]]),
            closed=True,
            facecolor="none",
            edgecolor="#777777",
            linewidth=0.8,
            linestyle=":",
        )
    )
    for trip in trips:
        if isinstance(trip, LocalTrip):
            elements: Sequence[MapElement] = trip.elements
            if show_coverage and trip.coverage_m is not None and len(trip.coverage_m) >= 3:
                cov = np.vstack([trip.coverage_m, trip.coverage_m[:1]])
                ax.plot(cov[:, 0], cov[:, 1], color="#888888", linewidth=0.4, alpha=0.35)
        else:
            elements = trip
        for el in elements:
            _draw(ax, el, linewidth=0.7, alpha=0.45)
    for el in ground_truth or ():
        if predictions is not None:
            _draw(ax, el, linewidth=3.0, alpha=0.25)
        else:
            _draw(ax, el, linewidth=2.2, alpha=0.95, fill_alpha=0.12)
    for el in predictions or ():
        _draw(ax, el, linewidth=1.6, linestyle="--", alpha=0.95)
    ax.set_xlim(cxmin, cxmax)
    ax.set_ylim(cymin, cymax)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("east (m)", fontsize=8)
    ax.set_ylabel("north (m)", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)


def save_scene_png(
    path: Path,
    ground_truth: Sequence[MapElement] | None,
    trips: Sequence[LocalTrip] | Sequence[Sequence[MapElement]] = (),
    predictions: Sequence[MapElement] | None = None,
    extent: TileExtent | None = None,
    title: str | None = None,
    dpi: int = 90,
) -> None:
    """Write a PNG of a tile; with ``predictions``, a second panel shows them over the ground truth."""
    panels = 1 if predictions is None else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.6 * panels, 5.8), squeeze=False)
    try:
        plot_tile(
            axes[0, 0], ground_truth, trips, None, extent, f"{title or ''} ground truth + {len(trips)} trips"
        )
        if predictions is not None:
            plot_tile(
                axes[0, 1], ground_truth, (), predictions, extent, "predictions (dashed) over ground truth"
            )
        fig.tight_layout()
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)
