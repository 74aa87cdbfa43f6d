"""``egcvmap eval``: Chamfer AP of a prediction directory against a data directory's labels.

Scenes are those of ``DATA_DIR/vec``; a scene without ``PRED_DIR/<scene>.txt`` counts as
predicting nothing. Prints a table, or with ``--json`` the
``{"AP": .., "mAP": .., "AP_at": ..}`` object.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from egcvmap_stream.evaluation import EvalResult


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="Chamfer AP of predictions against ground truth (StreamMapNet protocol)",
        description="Evaluate PRED_DIR/<scene>.txt against DATA_DIR/label/<scene>.txt per class at "
        "Chamfer thresholds 0.5, 1.0, 1.5 m within x, y in [-30, 30] m.",
    )
    parser.add_argument("data_dir", metavar="DATA_DIR", help="directory holding vec/ and label/")
    parser.add_argument("pred_dir", metavar="PRED_DIR", help="directory of <scene>.txt predictions")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(func=run)


def format_table(result: EvalResult) -> str:
    thresholds = sorted({t for by_t in result.ap_at.values() for t in by_t})
    head = ["class", "gt", "pred", *[f"AP@{t}" for t in thresholds], "AP"]
    rows = [
        [cls, str(result.num_gt.get(cls, 0)), str(result.num_pred.get(cls, 0))]
        + [f"{result.ap_at[cls][t]:.2f}" for t in thresholds]
        + [f"{ap:.2f}"]
        for cls, ap in result.ap.items()
    ]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    lines = [
        "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in [head, *rows]
    ]
    lines.append(f"mAP {result.mean_ap:.2f}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from egcvmap_stream.datasets import list_scenes, read_element_file
    from egcvmap_stream.errors import DatasetError
    from egcvmap_stream.evaluation import evaluate

    data_dir, pred_dir = Path(args.data_dir), Path(args.pred_dir)
    if not pred_dir.is_dir():
        print(f"egcvmap eval: {pred_dir}: no such directory", file=sys.stderr)
        return 2
    ground_truths = []
    predictions = []
    found = 0
    try:
        scenes = list_scenes(data_dir)
        for name in scenes:
            label = data_dir / "label" / f"{name}.txt"
            if not label.is_file():
                raise DatasetError(str(label), 0, f"scene {name} has no ground truth")
            ground_truths.append(read_element_file(label))
            pred = pred_dir / f"{name}.txt"
            found += pred.is_file()
            predictions.append(read_element_file(pred) if pred.is_file() else [])
    except DatasetError as exc:
        print(f"egcvmap eval: {exc}", file=sys.stderr)
        return 1
    if scenes and not found:
        print(f"egcvmap eval: {pred_dir}: no prediction file for any of the {len(scenes)} scenes of "
              f"{data_dir / 'vec'} (expected PRED_DIR/<scene>.txt, e.g. {scenes[0]}.txt)", file=sys.stderr)
        return 1
    if found < len(scenes):
        print(f"egcvmap eval: {len(scenes) - found} of {len(scenes)} scenes have no prediction file in "
              f"{pred_dir}: they count as predicting nothing", file=sys.stderr)
    result = evaluate(ground_truths, predictions)
    print(json.dumps(result.to_json(), indent=2) if args.json else format_table(result))
    return 0
