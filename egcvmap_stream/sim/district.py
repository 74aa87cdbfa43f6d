"""Districts: a geo-referenced block of z19 tiles with a street grid and a timeline of fleet trips.

The district's frame is the local metric frame of its centre tile (``tiles.TileFrame``);
its area is the union of its tiles (axis-aligned in that frame, since the frame is linear
in lon/lat). Streets cross the whole area (two or three each way, rotated arbitrarily,
crossing at oblique angles, some ending at a T-junction) and run on beyond it, so
routes enter at one side, turn at junctions and leave at another, crossing tile edges.

Trips are drawn at random times over ``duration_h`` from a fleet of ``n_vehicles``
(each with its own calibration error), with conditions drawn by ``condition_weights``;
they carry WGS84 elements and coverage. With ``change_at_fraction`` the map changes at
that point of the timeline, inside one tile.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from egcvmap_stream.domain import Condition, FloatArray, MapElement, Trip
from egcvmap_stream.geometry import Box
from egcvmap_stream.sim.changes import MapChange, apply_change
from egcvmap_stream.sim.config import ChangeConfig, DistrictConfig
from egcvmap_stream.sim.layouts import draw_section, layout_from_network
from egcvmap_stream.sim.localisation import draw_calibration, draw_pose_error
from egcvmap_stream.sim.markings import Marking, ground_truth
from egcvmap_stream.sim.network import CrossSection, Network, Node, Path, Road
from egcvmap_stream.sim.perception import perceive, sample_markings
from egcvmap_stream.sim.routes import plan_route
from egcvmap_stream.sim.scene import route_near
from egcvmap_stream.sim.surface import weather_surface
from egcvmap_stream.tiles import LocalFrame, TileFrame, lonlat_to_tile_xy, tile_xy_to_quadkey

_HOUR_NS = 3_600_000_000_000
#: Streets run on this far beyond the district's edges, metres.
OVERHANG_M = 70.0
#: Context beyond the district's edge that trips report, metres (as tile batches do).
MARGIN_M = 5.0

_LAYOUT, _CHANGE, _VEHICLE, _TRIP, _TIME, _SURFACE = range(6)


@dataclass(frozen=True, slots=True, eq=False)
class District:
    """A simulated district. ``tiles`` are row-major, north to south, west to east.

    Ground truth is kept in the district frame (``frame``, metres); the accessors give it
    in WGS84 or in one tile's own frame, as it was at a given time.
    """

    seed: int
    tiles: tuple[str, ...]
    frame: LocalFrame
    bounds_m: Box
    trips: tuple[Trip, ...]  # oldest first
    change: MapChange | None
    ground_truth_before_m: tuple[MapElement, ...]
    ground_truth_after_m: tuple[MapElement, ...]

    def ground_truth_m(self, at_ns: int | None = None) -> tuple[MapElement, ...]:
        """District-frame ground truth at ``at_ns`` (``None``: the final map)."""
        changed_at = None if self.change is None else self.change.at_ns
        if changed_at is not None and at_ns is not None and at_ns < changed_at:
            return self.ground_truth_before_m
        return self.ground_truth_after_m

    def ground_truth_lonlat(self, at_ns: int | None = None) -> tuple[MapElement, ...]:
        """WGS84 ``(lon, lat)`` ground truth of the whole district at ``at_ns``."""
        return tuple(e.with_points(self.frame.to_lonlat(e.points)) for e in self.ground_truth_m(at_ns))

    def ground_truth_tile(self, tile: str, at_ns: int | None = None) -> tuple[MapElement, ...]:
        """One tile's ground truth in that tile's local metres, clipped to the tile."""
        tf = TileFrame(tile)
        local = [
            e.with_points(tf.to_local(self.frame.to_lonlat(e.points))) for e in self.ground_truth_m(at_ns)
        ]
        return ground_truth([Marking(e.cls, "", e.points) for e in local], tf.bounds_m)


def _district_tiles(cfg: DistrictConfig) -> tuple[list[str], TileFrame]:
    x0, y0 = lonlat_to_tile_xy(cfg.centre_lon, cfg.centre_lat)
    xs = range(x0 - (cfg.tiles_x - 1) // 2, x0 - (cfg.tiles_x - 1) // 2 + cfg.tiles_x)
    ys = range(y0 - (cfg.tiles_y - 1) // 2, y0 - (cfg.tiles_y - 1) // 2 + cfg.tiles_y)
    return [tile_xy_to_quadkey(x, y) for y in ys for x in xs], TileFrame(tile_xy_to_quadkey(x0, y0))


def _tile_box(frame: LocalFrame, tile: str) -> Box:
    west, south, east, north = TileFrame(tile).bounds_lonlat
    c = frame.to_local(np.array([[west, south], [east, north]]))
    return (float(c[0, 0]), float(c[0, 1]), float(c[1, 0]), float(c[1, 1]))


def _line_hits(p: FloatArray, u: FloatArray, q: FloatArray, v: FloatArray) -> tuple[float, float] | None:
    """Parameters ``(t, s)`` where ``p + t u`` meets ``q + s v``, or ``None`` if parallel."""
    den = u[0] * v[1] - u[1] * v[0]
    if abs(den) < 1e-6:
        return None
    w = q - p
    return (w[0] * v[1] - w[1] * v[0]) / den, (w[0] * u[1] - w[1] * u[0]) / den


def _segment(a: FloatArray, b: FloatArray) -> Path:
    count = max(2, int(np.linalg.norm(b - a)) + 1)
    return Path(a + (b - a) * np.linspace(0.0, 1.0, count)[:, None])


def _street_grid(rng: np.random.Generator, cfg: DistrictConfig, area: Box) -> Network:
    w, h = area[2] - area[0], area[3] - area[1]
    centre = np.array([(area[0] + area[2]) / 2, (area[1] + area[3]) / 2])
    theta = float(rng.uniform(-0.35, 0.35))
    half = math.hypot(w, h) / 2 + OVERHANG_M
    lines: list[tuple[FloatArray, FloatArray, CrossSection]] = []
    for family, count, extent in ((0, max(2, round(h / 90)), h), (1, max(2, round(w / 90)), w)):
        offsets = np.linspace(-extent / 2, extent / 2, count + 2)[1:-1]
        base = theta + family * (math.pi / 2 + float(rng.uniform(-0.3, 0.3)))
        normal = np.array([-math.sin(base), math.cos(base)])
        for off in offsets:
            ang = base + float(rng.uniform(-0.06, 0.06))
            u = np.array([math.cos(ang), math.sin(ang)])
            p = centre + normal * (off + float(rng.uniform(-10.0, 10.0))) - u * half
            lines.append((p, u, draw_section(rng, cfg.layout, max_lanes=3)))
    nodes: list[Node] = []
    junction_at: dict[tuple[int, int], int] = {}
    for i, (p, u, _) in enumerate(lines):
        for j in range(i + 1, len(lines)):
            q, v, _ = lines[j]
            hit = _line_hits(p, u, q, v)
            if hit is None or not (0 < hit[0] < 2 * half and 0 < hit[1] < 2 * half):
                continue
            xy = p + u * hit[0]
            junction_at[(i, j)] = junction_at[(j, i)] = len(nodes)
            nodes.append(Node((float(xy[0]), float(xy[1])), "junction"))
    roads: list[Road] = []
    n_junctions = len(nodes)  # nodes so far are all junctions
    for i, (p, u, sec) in enumerate(lines):
        stops = sorted(
            (float(np.dot(np.asarray(nodes[n].xy) - p, u)), n) for (a, _), n in junction_at.items() if a == i
        )
        ends = [(0.0, -1), *stops, (2 * half, -2)]
        if len(stops) >= 2 and rng.random() < 0.3:  # a street that ends at its first or last crossing
            ends = ends[1:] if rng.random() < 0.5 else ends[:-1]
        prev_t, prev_node = ends[0]
        if prev_node < 0:
            nodes.append(Node((float(p[0]), float(p[1])), "end"))
            prev_node = len(nodes) - 1
        for t, n in ends[1:]:
            if n < 0:
                xy = p + u * t
                nodes.append(Node((float(xy[0]), float(xy[1])), "end"))
                n = len(nodes) - 1
            between = prev_node < n_junctions and n < n_junctions and t - prev_t > 75.0
            if between and rng.random() < cfg.layout.midblock_crosswalk_prob:  # a crossing mid-block
                mid = prev_t + (t - prev_t) * float(rng.uniform(0.4, 0.6))
                xy = p + u * mid
                nodes.append(Node((float(xy[0]), float(xy[1])), "crossing"))
                roads.append(Road(_segment(p + u * prev_t, xy), sec, prev_node, len(nodes) - 1))
                prev_t, prev_node = mid, len(nodes) - 1
            roads.append(Road(_segment(p + u * prev_t, p + u * t), sec, prev_node, n))
            prev_t, prev_node = t, n
    return Network(tuple(nodes), tuple(roads))


def _to_lonlat(frame: LocalFrame, elements: Sequence[MapElement]) -> tuple[MapElement, ...]:
    return tuple(e.with_points(frame.to_lonlat(e.points)) for e in elements)


def _change(
    seed: int,
    cfg: DistrictConfig,
    world: Sequence[Marking],
    candidates: Sequence[Marking],
    tiles: list[str],
    frame: LocalFrame,
    at_ns: int,
) -> tuple[tuple[Marking, ...], MapChange] | None:
    rng = np.random.default_rng([seed, _CHANGE])
    for t_idx in rng.permutation(len(tiles)):
        focus = _tile_box(frame, tiles[t_idx])
        applied = apply_change(world, candidates, rng, ChangeConfig(kinds=cfg.change_kinds), focus)
        if applied is None:
            continue
        ch = applied.change
        touched = [e for e in (*ch.removed, *ch.added)]
        hit = tuple(
            q
            for q in tiles
            if any(
                (e.points[:, 0].max() >= b[0])
                and (e.points[:, 0].min() <= b[2])
                and (e.points[:, 1].max() >= b[1])
                and (e.points[:, 1].min() <= b[3])
                for e in touched
                for b in [_tile_box(frame, q)]
            )
        )
        return applied.markings, MapChange(
            ch.kind, ch.description, ch.removed, ch.added, at_ns=at_ns, tiles=hit
        )
    return None


#: Local solar hours counted as night: [19, 24) and [0, 6).
_NIGHT_START_H, _NIGHT_END_H = 19.0, 6.0
#: Mean length of a rain episode, hours.
_RAIN_EPISODE_H = 3.0


def _is_night(t_ns: int, lon: float) -> bool:
    hour = (t_ns / _HOUR_NS + lon / 15.0) % 24.0
    return hour >= _NIGHT_START_H or hour < _NIGHT_END_H


def _timeline(rng: np.random.Generator, cfg: DistrictConfig) -> list[tuple[int, Condition]]:
    """Capture times and conditions: night trips fall in local night hours, rain comes in episodes.

    Times are drawn so that about ``condition_weights[2]`` of the trips are at night; rain
    episodes (about 3 h each) cover about the share ``condition_weights[1]`` of the
    remaining trips' daytime.
    """
    w_normal, w_rain, w_night = (float(w) for w in cfg.condition_weights)
    total = w_normal + w_rain + w_night
    duration_ns = max(1, int(cfg.duration_h * _HOUR_NS))
    night_time = (24.0 - _NIGHT_START_H + _NIGHT_END_H) / 24.0
    accept_night, accept_day = w_night / total / night_time, (1.0 - w_night / total) / (1.0 - night_time)
    top = max(accept_night, accept_day)
    times: list[int] = []
    while len(times) < cfg.n_trips:
        t = cfg.start_ns + int(rng.integers(0, duration_ns))
        if rng.random() < (accept_night if _is_night(t, cfg.centre_lon) else accept_day) / top:
            times.append(t)
    times.sort()
    wet_share = w_rain / max(w_normal + w_rain, 1e-9)
    episodes: list[tuple[int, int]] = []
    t = cfg.start_ns
    while t < cfg.start_ns + duration_ns and 0.0 < wet_share < 1.0:
        dry = rng.exponential(_RAIN_EPISODE_H * (1.0 - wet_share) / wet_share)
        wet = rng.exponential(_RAIN_EPISODE_H)
        start = t + int(dry * _HOUR_NS)
        episodes.append((start, start + int(wet * _HOUR_NS)))
        t = episodes[-1][1]
    out = []
    for t in times:
        if _is_night(t, cfg.centre_lon):
            out.append((t, Condition.NIGHT))
        elif wet_share >= 1.0 or any(a <= t < b for a, b in episodes):
            out.append((t, Condition.RAIN))
        else:
            out.append((t, Condition.NORMAL))
    return out


def simulate_district(seed: int, config: DistrictConfig | None = None) -> District:
    """Simulate a district: its street grid, ground truth over time, and the fleet's trips."""
    if seed < 0:
        raise ValueError("seed must be >= 0")
    cfg = config or DistrictConfig()
    tiles, centre_tile = _district_tiles(cfg)
    frame = centre_tile.frame
    boxes = [_tile_box(frame, q) for q in tiles]
    area: Box = (
        min(b[0] for b in boxes),
        min(b[1] for b in boxes),
        max(b[2] for b in boxes),
        max(b[3] for b in boxes),
    )
    context: Box = (area[0] - MARGIN_M, area[1] - MARGIN_M, area[2] + MARGIN_M, area[3] + MARGIN_M)
    layout_rng = np.random.default_rng([seed, _LAYOUT])
    net = _street_grid(layout_rng, cfg, area)
    layout = layout_from_network("district", net, layout_rng, cfg.layout, {"family": "district"})
    surface_rng = np.random.default_rng([seed, _SURFACE])
    world = weather_surface(layout.markings, surface_rng, cfg.errors, context)
    site_bias = (
        float(surface_rng.normal(0.0, cfg.errors.site_gnss_sigma_m)),
        float(surface_rng.normal(0.0, cfg.errors.site_gnss_sigma_m)),
    )

    duration_ns = int(cfg.duration_h * _HOUR_NS)
    change: MapChange | None = None
    after = world
    if cfg.change_at_fraction is not None:
        at_ns = cfg.start_ns + int(duration_ns * cfg.change_at_fraction)
        found = _change(seed, cfg, world, layout.candidates, tiles, frame, at_ns)
        if found is not None:
            after, change = found
    samples_before, samples_after = sample_markings(world), sample_markings(after)

    timeline = _timeline(np.random.default_rng([seed, _TIME]), cfg)
    vehicles = [
        draw_calibration(np.random.default_rng([seed, _VEHICLE, v]), cfg.errors)
        for v in range(cfg.n_vehicles)
    ]
    trips = []
    for k, (t_ns, condition) in enumerate(timeline):
        rng = np.random.default_rng([seed, _TRIP, k])
        v = int(rng.integers(cfg.n_vehicles))
        route = route_near(plan_route(net, layout.plans, rng, cfg.fov.pose_step_m), context, cfg.fov, rng)
        changed = change is not None and change.at_ns is not None and t_ns >= change.at_ns
        perception = perceive(
            samples_after if changed else samples_before,
            route,
            vehicles[v],
            draw_pose_error(rng, cfg.errors, site_bias),
            rng,
            cfg.fov,
            cfg.errors,
            cfg.conditions.of(condition),
            context,
        )
        coverage = frame.to_lonlat(perception.coverage_m) if len(perception.coverage_m) >= 3 else None
        trips.append(
            Trip(
                f"d{seed}-v{v:03d}",
                f"d{seed}-t{k:04d}",
                int(t_ns),
                _to_lonlat(frame, perception.elements),
                condition,
                coverage,
            )
        )
    return District(
        seed=seed,
        tiles=tuple(tiles),
        frame=frame,
        bounds_m=area,
        trips=tuple(trips),
        change=change,
        ground_truth_before_m=ground_truth(world, area),
        ground_truth_after_m=ground_truth(after, area),
    )
