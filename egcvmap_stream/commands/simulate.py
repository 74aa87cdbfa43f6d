"""``egcvmap simulate``: write simulated scenes as an EGC-VMAP data directory.

Scene ``i`` (0-based) is simulated from seed ``S + i`` and named ``sim<seed>`` (seven
digits), so a scene set is fully described by its first seed, its size and its options,
and disjoint seed ranges give disjoint scene sets. Writes:

* ``DIR/vec/<scene>/<k>.txt``: trip ``k``'s elements (oldest trip first),
* ``DIR/label/<scene>.txt``: the scene's ground truth (after its change, if any),
* ``DIR/label_before/<scene>.txt``: the ground truth before the change (changed scenes only),
* ``DIR/scenes.json``: the manifest (options, the full simulator configuration, and per
  scene its seed, family, layout parameters, change, and each trip's vehicle, capture
  time, condition and coverage ring in tile metres).
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from egcvmap_stream.sim import SimConfig, SimScene

logger = logging.getLogger(__name__)

MANIFEST_NAME = "scenes.json"
MANIFEST_FORMAT = "egcvmap-sim/1"
#: Condition weights (normal, rain, night) of ``--condition mixed``.
MIXED_CONDITIONS = (0.7, 0.15, 0.15)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="simulate crowdsourced trips over generated road scenes (EGC-VMAP data layout)",
        description="Simulate N single-tile scenes (60 m, tile-local metres) with their ground truth "
        "and trips; scene i uses seed S + i.",
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="data directory to write")
    parser.add_argument("--scenes", type=int, default=10, metavar="N", help="number of scenes")
    parser.add_argument("--trips", type=int, default=10, metavar="K", help="trips per scene")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the first scene")
    parser.add_argument(
        "--condition",
        choices=("normal", "rain", "night", "mixed"),
        default="normal",
        help="each trip's perception condition; mixed draws it per trip (70%% normal, 15%% rain, 15%% night)",
    )
    parser.add_argument("--fleet", choices=("crowdsourced", "ego"), default="crowdsourced",
                        help="each trip a different vehicle (its own calibration error), or one vehicle "
                        "driving every trip")
    parser.add_argument(
        "--noise",
        choices=("standard", "whole-line", "fragmented", "few-vehicles", "mixture"),
        default="standard",
        help="perception-noise model (docs/SIMULATOR.md); mixture draws a training model per scene",
    )
    parser.add_argument(
        "--families", default=None, metavar="A,B", help="comma-separated layout families (default: all)"
    )
    parser.add_argument(
        "--change-at", type=int, default=None, metavar="K",
        help="the map changes from trip K on (0-based; 1 <= K < --trips; default: no change)"
    )
    parser.set_defaults(func=run)


def _jsonable(value: Any) -> Any:
    import dataclasses
    import enum

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    return value


def scene_record(scene: SimScene) -> dict[str, Any]:
    """The manifest entry of one scene."""
    change = None
    if scene.change is not None:
        change = {
            "kind": scene.change.kind,
            "at_trip": scene.change.at_trip,
            "description": scene.change.description,
        }
    return {
        "name": scene.name,
        "seed": scene.seed,
        "family": scene.family,
        "change": change,
        "params": scene.params,
        "trips": [
            {
                "k": k,
                "trip_id": t.trip_id,
                "vehicle_id": t.vehicle_id,
                "captured_at_ns": t.captured_at_ns,
                "condition": t.condition.value,
                "coverage_m": None
                if t.coverage_m is None
                else [[round(x, 3), round(y, 3)] for x, y in t.coverage_m],
            }
            for k, t in enumerate(scene.trips)
        ],
    }


def _config(args: argparse.Namespace) -> SimConfig:
    from egcvmap_stream.domain import Condition
    from egcvmap_stream.sim import ALL_FAMILIES, LAYOUT_FAMILIES, ChangeConfig, Fleet, SimConfig
    from egcvmap_stream.sim.noise import with_noise

    families = LAYOUT_FAMILIES
    if args.families:
        families = tuple(f.strip() for f in args.families.split(",") if f.strip())
        unknown = [f for f in families if f not in ALL_FAMILIES]
        if unknown or not families:
            raise ValueError(f"--families: unknown {', '.join(unknown)}; known: {', '.join(ALL_FAMILIES)}")
    if args.scenes < 0:
        raise ValueError("--scenes: must be >= 0")
    if args.trips < 1:
        raise ValueError("--trips: must be >= 1")
    if args.seed < 0:
        raise ValueError("--seed: must be >= 0")
    if args.change_at is not None and not 0 < args.change_at < args.trips:
        raise ValueError(f"--change-at: must lie in 1..{args.trips - 1}")
    mixed = args.condition == "mixed"
    config = SimConfig(
        n_trips=args.trips,
        condition=Condition.NORMAL if mixed else Condition(args.condition),
        condition_weights=MIXED_CONDITIONS if mixed else None,
        fleet=Fleet(args.fleet),
        families=families,
        change=ChangeConfig(at_trip=args.change_at),
    )
    return with_noise(config, args.noise)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from egcvmap_stream.datasets import write_element_file, write_scene
    from egcvmap_stream.sim import simulate_scenes

    try:
        config = _config(args)
    except ValueError as exc:
        print(f"egcvmap simulate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    seeds = range(args.seed, args.seed + args.scenes)
    tty = sys.stderr.isatty()
    step = max(1, args.scenes // 10)
    for i, scene in enumerate(simulate_scenes(seeds, config), start=1):
        write_scene(out, scene.name, [t.elements for t in scene.trips], scene.ground_truth)
        if scene.ground_truth_before is not None:
            write_element_file(out / "label_before" / f"{scene.name}.txt", scene.ground_truth_before)
        records.append(scene_record(scene))
        if tty or i % step == 0 or i == args.scenes:
            sys.stderr.write(
                f"\rsimulated {i}/{args.scenes} scenes" if tty else f"simulated {i}/{args.scenes} scenes\n"
            )
            sys.stderr.flush()
    if tty and args.scenes:
        sys.stderr.write("\n")
    manifest = {
        "format": MANIFEST_FORMAT,
        "seed_rule": "scene i (0-based) is simulated from seed + i and named sim<seed:07d>",
        "options": {
            "scenes": args.scenes,
            "trips": args.trips,
            "seed": args.seed,
            "condition": args.condition,
            "fleet": args.fleet,
            "families": list(config.families),
            "change_at": args.change_at,
            "noise": args.noise,
        },
        "config": _jsonable(config),
        "scenes": records,
    }
    (out / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    logger.info("wrote %d scenes to %s", len(records), out)
    return 0
