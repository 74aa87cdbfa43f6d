"""``egcvmap fuse-dataset`` and ``egcvmap eval`` end to end on a small written dataset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from baseline_scenes import road_scene

from egcvmap_stream.cli import main
from egcvmap_stream.datasets import read_predictions, write_scene
from egcvmap_stream.tiles import LocalFrame


def write_dataset(root: Path, n: int = 3, with_labels: bool = True, frame: LocalFrame | None = None) -> None:
    for seed in range(n):
        gt, trips = road_scene(seed, n_trips=5)
        write_scene(root, f"scene-{seed}", [t.elements for t in trips], gt if with_labels else None, frame)


def test_classical_predictions_evaluate_better_than_single_trip(tmp_path: Path, capsys) -> None:
    data = tmp_path / "data"
    write_dataset(data)
    scores = {}
    for fuser in ("single-trip", "classical"):
        pred = tmp_path / fuser
        assert main(["fuse-dataset", str(data), "--out", str(pred), "--fuser", fuser]) == 0
        assert sorted(p.name for p in pred.iterdir()) == ["scene-0.txt", "scene-1.txt", "scene-2.txt"]
        capsys.readouterr()
        assert main(["eval", str(data), str(pred), "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert set(out["AP"]) == {"lane_divider", "stop_line", "crosswalk"}
        assert set(out["AP_at"]["crosswalk"]) == {"0.5", "1.0", "1.5"}
        scores[fuser] = out["mAP"]
    assert scores["classical"] > scores["single-trip"]
    assert main(["eval", str(data), str(tmp_path / "classical")]) == 0
    table = capsys.readouterr().out
    assert "lane_divider" in table and "mAP" in table


def test_labels_may_be_absent_and_predictions_carry_scores(tmp_path: Path) -> None:
    data = tmp_path / "data"
    write_dataset(data, n=1, with_labels=False)
    pred = tmp_path / "pred"
    assert main(["fuse-dataset", str(data), "--out", str(pred), "--max-trips", "3"]) == 0
    elements = read_predictions(pred, "scene-0")
    assert elements and all(e.score is not None and 0 < e.score <= 1 for e in elements)


def test_a_malformed_scene_is_reported_and_the_others_fused(tmp_path: Path, capsys) -> None:
    data = tmp_path / "data"
    write_dataset(data, n=2)
    (data / "vec" / "scene-1" / "2.txt").write_text("geom\ttype\nLINESTRING (0 0, 1\tlane_marking\n")
    pred = tmp_path / "pred"
    assert main(["fuse-dataset", str(data), "--out", str(pred), "--fuser", "single-trip"]) == 0
    err = capsys.readouterr().err
    assert "2.txt:2" in err
    assert (pred / "scene-0.txt").is_file() and not (pred / "scene-1.txt").exists()


def test_all_scenes_failing_is_an_error(tmp_path: Path) -> None:
    data = tmp_path / "data"
    write_dataset(data, n=1)
    (data / "vec" / "scene-0" / "0.txt").write_text("nonsense\n")
    assert main(["fuse-dataset", str(data), "--out", str(tmp_path / "pred")]) == 1


def test_wgs84_files_round_trip_through_the_origin(tmp_path: Path, capsys) -> None:
    frame = LocalFrame(11.58, 48.14)
    data = tmp_path / "data"
    write_dataset(data, n=1, frame=frame)
    pred = tmp_path / "pred"
    args = ["fuse-dataset", str(data), "--out", str(pred), "--crs", "wgs84", "--origin", "11.58,48.14"]
    assert main(args) == 0
    local = read_predictions(pred, "scene-0", frame)
    assert local and max(abs(float(e.points.max())) for e in local) <= 30.0 + 1e-6
    with pytest.raises(SystemExit):
        main(["fuse-dataset", str(data), "--out", str(pred), "--fuser", "bogus"])
    assert main(["fuse-dataset", str(data), "--out", str(pred), "--crs", "wgs84"]) == 2
    assert "--origin" in capsys.readouterr().err


def test_checkpoint_is_for_the_learned_fuser_only(tmp_path: Path, capsys) -> None:
    data = tmp_path / "data"
    write_dataset(data, n=1)
    args = [
        "fuse-dataset",
        str(data),
        "--out",
        str(tmp_path / "p"),
        "--fuser",
        "classical",
        "--checkpoint",
        "x.pt",
    ]
    assert main(args) == 2
    assert "--checkpoint" in capsys.readouterr().err
