"""Which perception effect hurts which fuser: validation scenes, one effect at a time.

    .venv/bin/python experiments/noise_effects.py [--scenes 30] [--seed 900000] [--model whole-line]
        [--effects all] [--fusers baseline,classical] [--condition normal] [--families arterial]
        [--only alone|without|both|none]

Each effect is a group of the noise model's overrides (``EFFECTS``). For every effect it
simulates the validation scenes with the standard model plus that effect alone, and with
the whole model minus it, and prints per fuser the AP per class, mAP, and two divider
diagnostics: fused divider length over true divider length inside the tile, and the share
of fused divider length farther than 1 m from every true divider. Validation seeds only
(900,000 to 999,999); never run on test seeds.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import shapely
from shapely.geometry import LineString

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import Condition, ElementClass, MapElement, TileExtent
from egcvmap_stream.evaluation import evaluate
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.sim import SimConfig, simulate_scene
from egcvmap_stream.sim.noise import NOISE_MODELS

LANE = ElementClass.LANE_DIVIDER
CLASSES = ("lane_divider", "stop_line", "crosswalk")
#: Groups of a model's overrides that make one physical effect (field-name prefixes).
EFFECTS: dict[str, tuple[str, ...]] = {
    "whole-lines": ("fragments_per_100m", "vertex_spacing", "min_piece_m", "fragment_gap_m"),
    "pose": ("gnss_", "gross_pose"),
    "calibration": ("calib_", "vehicle_quality"),
    "range-scale": ("range_scale",),
    "parallel-lines": ("fp_parallel",),
    "fading-ends": ("truncation_",),
    "range": ("fov:",),
    "noise": ("noise_", "fp_dividers"),
}


def overrides_of(model: str, effect: str) -> tuple[dict[str, object], dict[str, object]]:
    """The model's error and field-of-view overrides that belong to ``effect``."""
    prefixes = EFFECTS[effect]
    m = NOISE_MODELS[model]
    errors = {k: v for k, v in m.errors if k.startswith(prefixes)}
    fov = dict(m.fov) if "fov:" in prefixes else {}
    return errors, fov


FAMILIES: tuple[str, ...] = SimConfig().families


def config(condition: str, errors: dict[str, object], fov: dict[str, object]) -> SimConfig:
    base = SimConfig(condition=Condition(condition), families=FAMILIES)
    return replace(base, errors=replace(base.errors, **errors), fov=replace(base.fov, **fov))  # type: ignore[arg-type]


def divider_diagnostics(
    truths: list[tuple[MapElement, ...]], preds: list[list[MapElement]]
) -> tuple[float, float]:
    fused_len = true_len = off_len = 0.0
    for truth, pred in zip(truths, preds, strict=True):
        gt = [LineString(e.points) for e in truth if e.cls is LANE]
        true_len += sum(g.length for g in gt)
        near = shapely.buffer(shapely.union_all(gt), 1.0) if gt else shapely.Polygon()
        for e in pred:
            if e.cls is LANE and len(e.points) >= 2:
                line = LineString(e.points)
                fused_len += line.length
                off_len += shapely.difference(line, near).length
    return fused_len / max(true_len, 1e-9), off_len / max(fused_len, 1e-9)


def run(name: str, cfg: SimConfig, seeds: range, fusers: list[str]) -> None:
    scenes = [simulate_scene(s, cfg) for s in seeds]
    truths = [s.ground_truth for s in scenes]
    extent = TileExtent()
    for fuser_name in fusers:
        fuser = make_fuser(fuser_name)
        start = time.perf_counter()
        preds = [fuser.fuse(s.trips, extent) for s in scenes]
        seconds = time.perf_counter() - start
        r = evaluate(truths, preds)
        length, off = divider_diagnostics(truths, preds)
        aps = " | ".join(f"{r.ap[c]:.2f}" for c in CLASSES)
        row = f"| {name} | {fuser_name} | {aps} | {r.mean_ap:.2f} | {length:.2f} | {off:.2f} | {seconds:.0f}"
        print(row, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=900_000)
    parser.add_argument("--model", default="whole-line")
    parser.add_argument("--effects", default="all")
    parser.add_argument("--fusers", default="baseline,classical")
    parser.add_argument("--condition", default="normal")
    parser.add_argument("--only", choices=("alone", "without", "both", "none"), default="both")
    parser.add_argument("--families", default=None, help="comma-separated layout families (default: all)")
    add_smoke_flag(parser, scenes=1, effects="pose", only="alone")
    args = parse_args(parser)
    global FAMILIES
    if args.families:
        FAMILIES = tuple(args.families.split(","))
    if not (args.seed >= 900_000 and args.seed + args.scenes <= 1_000_000):
        parser.error("--seed: validation seeds only (900000 to 999999)")
    seeds = range(args.seed, args.seed + args.scenes)
    fusers = args.fusers.split(",")
    model = NOISE_MODELS[args.model]
    effects = list(EFFECTS) if args.effects == "all" else args.effects.split(",")
    print(
        "| setting | fuser | AP_lane | AP_stop | AP_cross | mAP | divider length / true | off > 1 m | s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    run("standard", config(args.condition, {}, {}), seeds, fusers)
    run(args.model, config(args.condition, dict(model.errors), dict(model.fov)), seeds, fusers)
    for effect in effects:
        errors, fov = overrides_of(args.model, effect)
        if not errors and not fov:
            continue
        if args.only in ("alone", "both"):
            run(f"standard + {effect}", config(args.condition, errors, fov), seeds, fusers)
        if args.only in ("without", "both"):
            rest_e = {k: v for k, v in model.errors if k not in errors}
            rest_f = {k: v for k, v in model.fov if k not in fov}
            run(f"{args.model} - {effect}", config(args.condition, rest_e, rest_f), seeds, fusers)


if __name__ == "__main__":
    main()
