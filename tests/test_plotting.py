"""Tile pictures: the plotting functions and the plot-scene command write real PNGs."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from egcvmap_stream import cli
from egcvmap_stream.datasets import write_predictions
from egcvmap_stream.domain import ElementClass, MapElement, TileExtent
from egcvmap_stream.plotting import CLASS_COLOURS, plot_tile, save_scene_png
from egcvmap_stream.sim import SimConfig, simulate_scene

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_plot_tile_draws_every_layer_in_class_colours() -> None:
    scene = simulate_scene(2, SimConfig(n_trips=3, families=("crossroads",)))
    predictions = [MapElement(e.cls, e.points + 0.3, score=0.9) for e in scene.ground_truth]
    fig, ax = plt.subplots()
    try:
        plot_tile(ax, scene.ground_truth, scene.trips, predictions, TileExtent(), title="t")
        colours = {line.get_color() for line in ax.get_lines()}
        assert {CLASS_COLOURS[c] for c in {e.cls for e in scene.ground_truth}} <= colours
        assert any(line.get_linestyle() == "--" for line in ax.get_lines())
        assert ax.get_xlim() == (-35.0, 35.0)
    finally:
        plt.close(fig)


def test_save_scene_png_with_and_without_predictions(tmp_path: Path) -> None:
    gt = [MapElement(ElementClass.LANE_DIVIDER, np.array([[-20.0, 0.0], [20.0, 0.0]]))]
    for preds, name in ((None, "one.png"), (gt, "two.png")):
        path = tmp_path / name
        save_scene_png(path, gt, [gt], preds, title="x")
        assert path.read_bytes()[:8] == PNG_MAGIC
    assert (tmp_path / "two.png").stat().st_size > (tmp_path / "one.png").stat().st_size


def test_plot_scene_command(tmp_path: Path) -> None:
    data, pred = tmp_path / "data", tmp_path / "pred"
    assert cli.main(["simulate", "--out", str(data), "--scenes", "1", "--trips", "3", "--seed", "5"]) == 0
    scene = simulate_scene(5, SimConfig(n_trips=3))
    write_predictions(pred, scene.name, [MapElement(e.cls, e.points, score=0.5) for e in scene.ground_truth])
    out = tmp_path / "scene.png"
    assert cli.main(["plot-scene", str(data), scene.name, "--out", str(out), "--pred", str(pred)]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert cli.main(["plot-scene", str(data), "no-such-scene", "--out", str(out)]) == 1
