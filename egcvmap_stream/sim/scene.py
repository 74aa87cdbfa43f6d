"""Single-tile scenes: a layout, its ground truth, and a fleet's trips over it.

Every random draw comes from generators seeded by the scene's ``seed`` and a fixed
stream number (``np.random.default_rng([seed, stream, ...])``): the family, the layout,
the change, the vehicles and each trip ``k`` have their own streams, so a scene does not
depend on the scenes simulated before it, and trip ``k`` does not depend on how many
trips follow it.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from egcvmap_stream.domain import Condition, FloatArray, LocalTrip, MapElement
from egcvmap_stream.geometry import Box
from egcvmap_stream.sim.changes import MapChange, apply_change
from egcvmap_stream.sim.config import ALL_FAMILIES, Fleet, FovConfig, SimConfig
from egcvmap_stream.sim.layouts import generate_layout
from egcvmap_stream.sim.localisation import Calibration, draw_calibration, draw_pose_error
from egcvmap_stream.sim.markings import ground_truth
from egcvmap_stream.sim.noise import resolve_mixture
from egcvmap_stream.sim.perception import MarkingSamples, perceive, sample_markings
from egcvmap_stream.sim.routes import Route, partial, plan_route
from egcvmap_stream.sim.surface import weather_surface

_HOUR_NS = 3_600_000_000_000

# Random stream numbers (the second seed word); never renumber, or every scene changes.
_FAMILY, _LAYOUT, _CHANGE, _VEHICLE, _TRIP, _TIME, _SURFACE, _CONDITION, _NOISE, _FLEET = range(10)
_CONDITIONS = (Condition.NORMAL, Condition.RAIN, Condition.NIGHT)


def scene_name(seed: int) -> str:
    """The dataset name of the scene simulated from ``seed``."""
    return f"sim{seed:07d}"


@dataclass(frozen=True, slots=True, eq=False)
class SimScene:
    """A simulated tile in tile-local metres (origin at the tile centre).

    ``ground_truth`` is the final map (after the change, if any), clipped to the tile;
    ``ground_truth_before`` the map before a change (``None`` when nothing changed).
    ``trips`` are oldest first; trips from ``change.at_trip`` on saw the changed map.
    ``params`` records the family, layout parameters, condition and fleet (JSON-ready).
    """

    name: str
    seed: int
    family: str
    ground_truth: tuple[MapElement, ...]
    ground_truth_before: tuple[MapElement, ...] | None
    trips: tuple[LocalTrip, ...]
    change: MapChange | None
    params: dict[str, Any] = field(default_factory=dict)

    def ground_truth_at(self, trip_index: int) -> tuple[MapElement, ...]:
        """The map as it was when trip ``trip_index`` was captured."""
        if self.change is not None and self.ground_truth_before is not None:
            assert self.change.at_trip is not None
            if trip_index < self.change.at_trip:
                return self.ground_truth_before
        return self.ground_truth


def _expand(bounds: Box, by: float) -> Box:
    return (bounds[0] - by, bounds[1] - by, bounds[2] + by, bounds[3] + by)


def within(points: FloatArray, bounds: Box) -> np.ndarray:
    return (
        (points[:, 0] >= bounds[0])
        & (points[:, 0] <= bounds[2])
        & (points[:, 1] >= bounds[1])
        & (points[:, 1] <= bounds[3])
    )


def route_near(route: Route, area: Box, fov: FovConfig, rng: np.random.Generator) -> Route:
    """Keep the poses whose field of view can reach ``area``; maybe cut the route short inside it."""
    if rng.random() < fov.partial_route_prob:
        route = partial(route, rng, within(route.poses_m, area))
    reach = max(fov.ahead_m, fov.behind_m, fov.side_m)
    return route.trimmed(within(route.poses_m, _expand(area, reach)))


def simulate_scene(seed: int, config: SimConfig | None = None) -> SimScene:
    """Simulate one scene; the same ``seed`` and ``config`` always give the same scene."""
    if seed < 0:
        raise ValueError("seed must be >= 0")
    config = resolve_mixture(config or SimConfig(), np.random.default_rng([seed, _NOISE]))
    fam_rng = np.random.default_rng([seed, _FAMILY])
    family = config.families[int(fam_rng.integers(len(config.families)))]
    layout_rng = np.random.default_rng([seed, _LAYOUT, ALL_FAMILIES.index(family)])
    layout = generate_layout(family, layout_rng, config.layout)
    tile, area = config.extent.bounds_m, config.extent.context_bounds_m
    name = scene_name(seed)

    surface_rng = np.random.default_rng([seed, _SURFACE])
    world = weather_surface(layout.markings, surface_rng, config.errors, area)
    site_bias = (
        float(surface_rng.normal(0.0, config.errors.site_gnss_sigma_m)),
        float(surface_rng.normal(0.0, config.errors.site_gnss_sigma_m)),
    )
    samples_before = sample_markings(world)
    samples_after: MarkingSamples | None = None
    change: MapChange | None = None
    gt_before = ground_truth(world, tile)
    gt_after = gt_before
    at = config.change.at_trip
    if at is not None:
        applied = apply_change(
            world, layout.candidates, np.random.default_rng([seed, _CHANGE]), config.change, tile
        )
        if applied is not None:
            ch = applied.change
            change = MapChange(ch.kind, ch.description, ch.removed, ch.added, at_trip=at)
            samples_after = sample_markings(applied.markings)
            gt_after = ground_truth(applied.markings, tile)

    ego_cal = draw_calibration(np.random.default_rng([seed, _VEHICLE]), config.errors)
    time_rng = np.random.default_rng([seed, _TIME])
    t_ns = config.start_ns + int(time_rng.integers(0, 60 * 24)) * _HOUR_NS // 24
    routes: list[Route] = []
    trips: list[LocalTrip] = []
    calibrations: list[dict[str, float]] = []
    for k in range(config.n_trips):
        rng = np.random.default_rng([seed, _TRIP, k])
        condition = config.condition
        if config.condition_weights is not None:
            weights = np.asarray(config.condition_weights, dtype=np.float64)
            pick = np.random.default_rng([seed, _CONDITION, k]).choice(3, p=weights / weights.sum())
            condition = _CONDITIONS[int(pick)]
        if config.fleet is Fleet.EGO:
            vehicle, cal = f"{name}-ego", ego_cal
        elif config.n_vehicles is not None:  # a small fleet: trips share vehicles
            v = int(np.random.default_rng([seed, _FLEET, k]).integers(config.n_vehicles))
            vehicle = f"{name}-v{v:02d}"
            cal = draw_calibration(np.random.default_rng([seed, _VEHICLE, v]), config.errors)
        else:
            vehicle = f"{name}-v{k:02d}"
            cal = draw_calibration(np.random.default_rng([seed, _VEHICLE, k]), config.errors)
        if config.fleet is Fleet.EGO and routes and rng.random() < config.ego_route_repeat_prob:
            route = routes[int(rng.integers(len(routes)))]
        else:
            route = plan_route(layout.network, layout.plans, rng, config.fov.pose_step_m)
        routes.append(route)
        calibrations.append(_calibration_params(cal))
        seen = route_near(route, area, config.fov, rng)
        samples = (
            samples_after if samples_after is not None and at is not None and k >= at else samples_before
        )
        perception = perceive(
            samples,
            seen,
            cal,
            draw_pose_error(rng, config.errors, site_bias),
            rng,
            config.fov,
            config.errors,
            config.conditions.of(condition),
            area,
        )
        trips.append(
            LocalTrip(
                vehicle,
                f"{name}-t{k:02d}",
                t_ns,
                perception.elements,
                condition,
                perception.coverage_m,
            )
        )
        t_ns += int(float(time_rng.uniform(*config.trip_interval_h)) * _HOUR_NS)

    params = dict(layout.params)
    mixed = config.condition_weights is not None
    params.update(
        condition="mixed" if mixed else config.condition.value,
        fleet=config.fleet.value,
        n_trips=config.n_trips,
        noise=config.noise,
    )
    params["trip_calibrations"] = calibrations
    return SimScene(
        name=name,
        seed=seed,
        family=family,
        ground_truth=gt_after,
        ground_truth_before=gt_before if change is not None else None,
        trips=tuple(trips),
        change=change,
        params=params,
    )


def _calibration_params(cal: Calibration) -> dict[str, float]:
    return {
        "lateral_m": round(cal.lateral_m, 4),
        "longitudinal_m": round(cal.longitudinal_m, 4),
        "yaw_deg": round(float(np.degrees(cal.yaw_rad)), 4),
        "noise_scale": round(cal.noise_scale, 4),
    }


def simulate_scenes(seeds: Iterable[int], config: SimConfig | None = None) -> Iterator[SimScene]:
    """Simulate one scene per seed, lazily."""
    for seed in seeds:
        yield simulate_scene(seed, config)
