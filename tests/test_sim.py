"""Simulator: determinism, layout validity, field of view, errors, conditions, changes, districts, CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon

from egcvmap_stream import cli
from egcvmap_stream.datasets import read_scene
from egcvmap_stream.domain import Condition, ElementClass, MapElement, TileExtent
from egcvmap_stream.geometry import path_length, resample
from egcvmap_stream.sim import (
    LAYOUT_FAMILIES,
    ChangeConfig,
    DistrictConfig,
    ErrorConfig,
    Fleet,
    SimConfig,
    simulate_district,
    simulate_scene,
    simulate_scenes,
)
from egcvmap_stream.sim.config import ConditionEffect, FovConfig, LayoutConfig
from egcvmap_stream.sim.layouts import generate_layout
from egcvmap_stream.sim.localisation import Calibration, PoseError
from egcvmap_stream.sim.markings import ground_truth
from egcvmap_stream.sim.perception import perceive, sample_markings
from egcvmap_stream.sim.routes import plan_route
from egcvmap_stream.tiles import tile_of

#: Perception without any error: points land exactly on the painted world.
EXACT = ErrorConfig(
    calib_lateral_sigma_m=0.0,
    calib_longitudinal_sigma_m=0.0,
    calib_yaw_sigma_deg=0.0,
    calib_outlier_prob=0.0,
    vehicle_quality_sigma=0.0,
    gross_pose_error_prob=0.0,
    gnss_sigma_m=0.0,
    gnss_drift_m=0.0,
    heading_sigma_deg=0.0,
    noise_smooth_sigma_m=0.0,
    noise_white_sigma_m=0.0,
    recall_lane_divider=1.0,
    recall_stop_line=1.0,
    recall_crosswalk=1.0,
    fp_dividers_per_trip=0.0,
    fp_stop_lines_per_trip=0.0,
    fp_crosswalks_per_trip=0.0,
    fragments_per_100m=0.0,
    truncation_max_m=0.0,
    confusion_prob=0.0,
    crosswalk_corner_sigma_m=0.0,
    crosswalk_depth_sigma=0.0,
    site_gnss_sigma_m=0.0,
    wear_beta=(0.0, 1.0),
    clutter_per_scene=0.0,
)


def _geoms(elements: tuple[MapElement, ...]) -> dict[ElementClass, shapely.Geometry]:
    """Per class, the union of the elements (crosswalks as areas)."""
    out = {}
    for cls in ElementClass:
        parts = [
            Polygon(e.points) if cls.is_closed else LineString(e.points) for e in elements if e.cls is cls
        ]
        out[cls] = shapely.union_all(parts) if parts else shapely.GeometryCollection()
    return out


def _same_scene(a, b) -> bool:
    if a.name != b.name or a.family != b.family or len(a.trips) != len(b.trips):
        return False
    if not all(x.same_as(y) for x, y in zip(a.ground_truth, b.ground_truth, strict=False)):
        return False
    for ta, tb in zip(a.trips, b.trips, strict=True):
        if (ta.vehicle_id, ta.trip_id, ta.captured_at_ns) != (tb.vehicle_id, tb.trip_id, tb.captured_at_ns):
            return False
        if len(ta.elements) != len(tb.elements) or not all(
            x.same_as(y) for x, y in zip(ta.elements, tb.elements, strict=True)
        ):
            return False
        if not np.array_equal(ta.coverage_m, tb.coverage_m):
            return False
    return True


def test_same_seed_same_scene_different_seed_different_scene() -> None:
    cfg = SimConfig(n_trips=4, change=ChangeConfig(at_trip=2))
    assert _same_scene(simulate_scene(11, cfg), simulate_scene(11, cfg))
    assert not _same_scene(simulate_scene(11, cfg), simulate_scene(12, cfg))


def test_scene_does_not_depend_on_earlier_scenes_or_later_trips() -> None:
    cfg = SimConfig(n_trips=3)
    batch = list(simulate_scenes([5, 6, 7], cfg))
    assert _same_scene(batch[2], simulate_scene(7, cfg))
    longer = simulate_scene(7, replace(cfg, n_trips=5))
    assert all(
        all(x.same_as(y) for x, y in zip(a.elements, b.elements, strict=True))
        for a, b in zip(batch[2].trips, longer.trips[:3], strict=True)
    )


@pytest.mark.parametrize("family", LAYOUT_FAMILIES)
def test_every_family_gives_valid_ground_truth_inside_the_tile(family: str) -> None:
    cfg = SimConfig(n_trips=2, families=(family,))
    xmin, ymin, xmax, ymax = TileExtent().bounds_m
    for seed in range(4):
        scene = simulate_scene(seed, cfg)
        assert scene.family == family and scene.params["family"] == family
        assert scene.ground_truth, "a scene without any marking"
        classes = {e.cls for e in scene.ground_truth}
        assert ElementClass.LANE_DIVIDER in classes
        for e in scene.ground_truth:
            p = e.points
            assert np.isfinite(p).all()
            assert (p[:, 0] >= xmin - 1e-9).all() and (p[:, 0] <= xmax + 1e-9).all()
            assert (p[:, 1] >= ymin - 1e-9).all() and (p[:, 1] <= ymax + 1e-9).all()
            assert len(np.unique(p, axis=0)) >= e.cls.min_points
            if e.cls.is_closed:
                poly = Polygon(p)
                assert poly.is_valid and poly.area > 0.5
                inside = (np.abs(p) < xmax - 1e-6).all()
                assert len(p) >= 4 or not inside
            else:
                assert LineString(p).length > 0.5
        for road in scene.params["roads"]:
            assert 2.8 <= road["lane_width_m"] <= 3.8
            assert 1 <= max(road["lanes_fwd"], road["lanes_bwd"]) <= 4


def test_junction_families_have_stop_lines_and_crosswalks() -> None:
    for family in ("t_junction", "crossroads", "skewed_junction", "roundabout"):
        classes = set()
        for seed in range(6):
            classes |= {
                e.cls for e in simulate_scene(seed, SimConfig(n_trips=1, families=(family,))).ground_truth
            }
        assert {ElementClass.STOP_LINE, ElementClass.CROSSWALK} <= classes, family


def test_straight_road_dividers_are_a_lane_width_apart() -> None:
    for seed in range(6):
        scene = simulate_scene(seed, SimConfig(n_trips=1, families=("straight",)))
        road = scene.params["roads"][0]
        dividers = [LineString(e.points) for e in scene.ground_truth if e.cls is ElementClass.LANE_DIVIDER]
        probe = max(dividers, key=lambda g: g.length)
        mid = probe.interpolate(0.5, normalized=True)
        gaps = sorted(mid.distance(g) for g in dividers if g.length > 20 and g is not probe)
        allowed = {round(road["lane_width_m"], 1), round(road["median_m"], 1)}
        nearest = gaps[0]
        assert any(abs(nearest - a) < 0.15 for a in allowed) or nearest > 2.7, (seed, gaps, road)


def test_trip_elements_lie_within_coverage() -> None:
    for errors, tol in ((EXACT, 0.05), (ErrorConfig(), 4.0)):
        cfg = SimConfig(n_trips=5, errors=errors, condition=Condition.NIGHT)
        inside = total = 0
        for seed in range(3):
            for trip in simulate_scene(seed, cfg).trips:
                assert trip.coverage_m is not None and len(trip.coverage_m) >= 3
                cov = Polygon(trip.coverage_m).buffer(tol + 0.5)  # + coverage simplification
                for e in trip.elements:
                    if e.cls.is_closed:
                        assert len(e.points) >= 3 and Polygon(e.points).is_valid
                    else:
                        assert len(e.points) >= 2 and LineString(e.points).length > 0
                pts = np.vstack([e.points for e in trip.elements]) if trip.elements else np.zeros((0, 2))
                inside += int(shapely.contains_xy(cov, pts[:, 0], pts[:, 1]).sum())
                total += len(pts)
        assert total > 0
        assert inside / total >= (1.0 if errors is EXACT else 0.995)


def test_exact_perception_reproduces_the_painted_world() -> None:
    scene = simulate_scene(3, SimConfig(n_trips=4, errors=EXACT, families=("crossroads",)))
    gt = _geoms(scene.ground_truth)
    for trip in scene.trips:
        for e in trip.elements:
            in_tile = e.points[(np.abs(e.points) < 29.0).all(axis=1)]
            for x, y in in_tile:
                assert gt[e.cls].distance(Point(x, y)) < 0.3


def test_ego_trips_share_one_calibration_crowdsourced_trips_do_not() -> None:
    ego = simulate_scene(4, SimConfig(n_trips=6, fleet=Fleet.EGO))
    crowd = simulate_scene(4, SimConfig(n_trips=6, fleet=Fleet.CROWDSOURCED))
    assert len({t.vehicle_id for t in ego.trips}) == 1
    assert len({t.vehicle_id for t in crowd.trips}) == 6
    assert len({json.dumps(c) for c in ego.params["trip_calibrations"]}) == 1
    assert len({json.dumps(c) for c in crowd.params["trip_calibrations"]}) == 6


def test_calibration_offsets_everything_the_vehicle_sees() -> None:
    layout = generate_layout("straight", np.random.default_rng(5), LayoutConfig())
    samples = sample_markings(layout.markings)
    route = plan_route(layout.network, layout.plans, np.random.default_rng(6), 2.0)
    no_pose_error = PoseError((0.0, 0.0), 0.0, (0.0, 0.0), (100.0, 100.0), (0.0, 0.0))
    fov = FovConfig(occlusions_per_trip=0.0)
    bounds = TileExtent().context_bounds_m
    gt = _geoms(ground_truth(layout.markings, bounds))[ElementClass.LANE_DIVIDER]
    effect = ConditionEffect()
    for lateral in (0.0, 0.4, -0.7):
        seen = perceive(
            samples,
            route,
            Calibration(lateral, 0.0, 0.0),
            no_pose_error,
            np.random.default_rng(7),
            fov,
            EXACT,
            effect,
            bounds,
        )
        pts = np.vstack([e.points for e in seen.elements if e.cls is ElementClass.LANE_DIVIDER])
        pts = pts[(np.abs(pts) < 30).all(axis=1)]
        d = np.array([gt.distance(Point(x, y)) for x, y in pts])
        assert np.median(d) == pytest.approx(abs(lateral), abs=0.02)


def _recall_and_noise(condition: Condition, seeds: range) -> tuple[float, float]:
    recalls, errors = [], []
    for seed in seeds:
        scene = simulate_scene(seed, SimConfig(n_trips=4, condition=condition))
        gt = _geoms(scene.ground_truth)
        samples = {
            cls: np.vstack(
                [
                    resample(e.points, max(2, int(path_length(e.points, cls.is_closed))), cls.is_closed)
                    for e in scene.ground_truth
                    if e.cls is cls
                ]
            )
            for cls in ElementClass
            if any(e.cls is cls for e in scene.ground_truth)
        }
        for trip in scene.trips:
            seen = _geoms(trip.elements)
            for cls, pts in samples.items():
                if len(pts):
                    recalls.append(np.mean([seen[cls].distance(Point(p)) < 1.0 for p in pts]))
            for e in trip.elements:
                if e.cls is ElementClass.LANE_DIVIDER and len(e.points) >= 6:
                    d = np.array([gt[e.cls].distance(Point(p)) for p in e.points])
                    if d.max() < 1.5:  # a real line, not a false positive: its wobble about the truth
                        errors.append(float(d.std()))
    return float(np.mean(recalls)), float(np.mean(errors))


def test_rain_and_night_lower_recall_and_raise_noise() -> None:
    seeds = range(40, 50)
    normal, rain, night = (
        _recall_and_noise(c, seeds) for c in (Condition.NORMAL, Condition.RAIN, Condition.NIGHT)
    )
    assert night[0] < rain[0] < normal[0]
    assert normal[1] < rain[1] < night[1]


def test_map_change_is_seen_from_its_trip_on() -> None:
    at = 3
    for kind in (
        "divider_shifted",
        "crosswalk_removed",
        "crosswalk_added",
        "stop_line_moved",
        "divider_removed",
    ):
        cfg = SimConfig(
            n_trips=6,
            errors=EXACT,
            change=ChangeConfig(at_trip=at, kinds=(kind,), remnant_visibility=0.0),
            families=("crossroads",),
        )
        scene = next(s for s in simulate_scenes(range(30), cfg) if s.change is not None)
        assert scene.change is not None and scene.change.kind == kind and scene.change.at_trip == at
        assert scene.ground_truth_before is not None
        assert scene.ground_truth_at(at - 1) is scene.ground_truth_before
        assert scene.ground_truth_at(at) is scene.ground_truth
        changed = scene.change.removed or scene.change.added
        assert changed
        for k, trip in enumerate(scene.trips):
            gt = _geoms(scene.ground_truth_at(k))
            for e in trip.elements:
                for x, y in e.points[(np.abs(e.points) < 29.0).all(axis=1)]:
                    assert gt[e.cls].distance(Point(x, y)) < 0.3, (kind, k)


def test_conditions_and_families_are_validated() -> None:
    with pytest.raises(ValueError):
        SimConfig(families=("motorway",))
    with pytest.raises(ValueError):
        SimConfig(n_trips=4, change=ChangeConfig(at_trip=4))
    scenes = list(simulate_scenes(range(5), SimConfig(n_trips=1, families=("roundabout", "curve"))))
    assert {s.family for s in scenes} <= {"roundabout", "curve"}


def test_district_trips_cross_tiles_in_time_order() -> None:
    district = simulate_district(1, DistrictConfig(n_trips=24, n_vehicles=8))
    assert len(district.tiles) == 9 and len(set(district.tiles)) == 9
    times = [t.captured_at_ns for t in district.trips]
    assert times == sorted(times)
    for trip in district.trips:  # night is by local solar time
        hour = (trip.captured_at_ns / 3.6e12 + 121.47 / 15.0) % 24
        assert (trip.condition is Condition.NIGHT) == (hour >= 19 or hour < 6)
    multi = 0
    for trip in district.trips:
        tiles = {tile_of(float(x), float(y)) for e in trip.elements for x, y in e.points}
        multi += len(tiles) >= 2
        if trip.coverage is not None:
            assert np.all(np.abs(trip.coverage[:, 1] - 31.23) < 0.01)
    assert multi >= 0.8 * len(district.trips)
    assert district.change is not None and district.change.tiles
    assert set(district.change.tiles) <= set(district.tiles)
    tile = district.change.tiles[0]
    before = district.ground_truth_tile(tile, district.change.at_ns - 1)
    after = district.ground_truth_tile(tile, district.change.at_ns)
    assert len(before) != len(after) or not all(a.same_as(b) for a, b in zip(before, after, strict=True))
    lonlat = np.vstack([e.points for e in district.ground_truth_lonlat()])
    assert {tile_of(float(x), float(y)) for x, y in lonlat[::25]} <= set(district.tiles)


def test_simulate_command_writes_a_readable_dataset(tmp_path: Path) -> None:
    out = tmp_path / "data"
    argv = [
        "simulate",
        "--out",
        str(out),
        "--scenes",
        "3",
        "--trips",
        "4",
        "--seed",
        "7",
        "--families",
        "crossroads,roundabout",
        "--change-at",
        "2",
        "--condition",
        "rain",
    ]
    assert cli.main(argv) == 0
    manifest = json.loads((out / "scenes.json").read_text())
    assert [s["seed"] for s in manifest["scenes"]] == [7, 8, 9]
    assert manifest["options"]["families"] == ["crossroads", "roundabout"]
    cfg = SimConfig(
        n_trips=4,
        condition=Condition.RAIN,
        families=("crossroads", "roundabout"),
        change=ChangeConfig(at_trip=2),
    )
    for record in manifest["scenes"]:
        expected = simulate_scene(record["seed"], cfg)
        assert record["family"] == expected.family and record["name"] == expected.name
        stored = read_scene(out, record["name"])
        assert len(stored.trips) == 4
        assert stored.ground_truth is not None
        assert all(a.same_as(b) for a, b in zip(stored.ground_truth, expected.ground_truth, strict=True))
        for got, want in zip(stored.trips, expected.trips, strict=True):
            assert [e.cls for e in got] == [e.cls for e in want.elements]
        assert len(record["trips"]) == 4 and record["trips"][0]["coverage_m"]
    assert cli.main(["simulate", "--out", str(out), "--families", "motorway"]) == 2


def test_mixed_conditions_are_drawn_per_trip() -> None:
    cfg = SimConfig(n_trips=10, condition_weights=(0.4, 0.3, 0.3))
    conditions = [t.condition for s in simulate_scenes(range(3), cfg) for t in s.trips]
    assert set(conditions) == {Condition.NORMAL, Condition.RAIN, Condition.NIGHT}
    plain = simulate_scene(0, SimConfig(n_trips=10, condition=Condition.RAIN))
    assert {t.condition for t in plain.trips} == {Condition.RAIN}
    with pytest.raises(ValueError):
        SimConfig(condition_weights=(0.0, 0.0, 0.0))


def test_road_edges_count_as_dividers_only_when_configured() -> None:
    for family in ("crossroads", "roundabout", "straight"):
        with_edges = simulate_scene(2, SimConfig(n_trips=1, families=(family,)))
        without = simulate_scene(
            2, SimConfig(n_trips=1, families=(family,), layout=LayoutConfig(road_edges_as_dividers=False))
        )
        count = [
            sum(e.cls is ElementClass.LANE_DIVIDER for e in s.ground_truth) for s in (with_edges, without)
        ]
        assert count[1] < count[0], family
