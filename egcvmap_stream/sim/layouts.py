"""Procedural road layouts of one tile, one generator per family in ``ALL_FAMILIES``.

Each generator draws a :class:`Network` around a centre offset from the tile's centre by
up to ``LayoutConfig.max_centre_offset_m`` and rotated arbitrarily; roads run about 80 m
out from the centre so they leave the tile and its context margin on every side.
:func:`generate_layout` then plans the junctions and renders the markings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from egcvmap_stream.domain import FloatArray
from egcvmap_stream.sim.config import ALL_FAMILIES, LayoutConfig
from egcvmap_stream.sim.markings import Marking, render
from egcvmap_stream.sim.network import (
    ArmPlan,
    CrossSection,
    LaneTaper,
    Network,
    Node,
    Path,
    Road,
    bent_path,
    plan_arms,
)

#: How far roads reach out from a layout's centre, metres.
ARM_LENGTH_M = 80.0


@dataclass(frozen=True, slots=True)
class Layout:
    """A tile's road network with its planned junctions and painted markings (world frame)."""

    family: str
    network: Network
    plans: dict[tuple[int, bool], ArmPlan]
    markings: tuple[Marking, ...]
    candidates: tuple[Marking, ...]  # crosswalks a map change may add
    params: dict[str, Any]


def draw_section(
    rng: np.random.Generator, cfg: LayoutConfig, max_lanes: int | None = None, one_way: bool = False
) -> CrossSection:
    lo, hi = cfg.lanes_per_direction
    hi = min(hi, max_lanes) if max_lanes else hi
    n = int(rng.integers(lo, max(lo, hi) + 1))
    width = float(rng.uniform(*cfg.lane_width_m))
    if one_way:
        return CrossSection(n, 0, width, 0.0)
    n_bwd = n
    if n >= 2 and rng.random() < 0.2:
        n_bwd = n - 1
    median = 0.0
    if min(n, n_bwd) >= 2 and rng.random() < cfg.median_prob:
        median = float(rng.uniform(*cfg.median_width_m))
    return CrossSection(n, n_bwd, width, median)


def _flipped(sec: CrossSection) -> CrossSection:
    """The same carriageway seen from the other direction."""
    return CrossSection(sec.lanes_bwd, sec.lanes_fwd, sec.lane_width_m, sec.median_m)


def _arm_path(
    rng: np.random.Generator, centre: tuple[float, float], heading: float, curve_prob: float
) -> Path:
    straight = float(rng.uniform(15.0, 30.0))
    if rng.random() < curve_prob:
        k = float(rng.choice([-1.0, 1.0])) / float(rng.uniform(60.0, 200.0))
        return bent_path(centre, heading, [(straight, 0.0), (ARM_LENGTH_M - straight, k)])
    return bent_path(centre, heading, [(ARM_LENGTH_M, 0.0)])


def _junction(
    rng: np.random.Generator,
    cfg: LayoutConfig,
    centre: tuple[float, float],
    headings: list[float],
    sections: list[CrossSection],
    curve_prob: float = 0.0,
) -> Network:
    """Arms from one junction; an approach with >= 2 lanes may open a turn bay near the junction."""
    nodes = [Node(centre, "junction")]
    roads = []
    for h, sec in zip(headings, sections, strict=True):
        nodes.append(Node((0.0, 0.0), "end"))
        taper = None
        if sec.lanes_bwd >= 2 and rng.random() < cfg.turn_bay_prob:  # inbound lanes are the backward ones
            s0 = float(rng.uniform(38.0, 50.0))
            taper = LaneTaper(False, s0, s0 + float(rng.uniform(12.0, 25.0)), True)
        roads.append(Road(_arm_path(rng, centre, h, curve_prob), sec, 0, len(nodes) - 1, taper))
    return _with_end_positions(Network(tuple(nodes), tuple(roads)))


def _with_end_positions(net: Network) -> Network:
    """Place every ``end`` node at its road's far end."""
    nodes = list(net.nodes)
    for road in net.roads:
        for idx, pt in ((road.start, road.path.points[0]), (road.end, road.path.points[-1])):
            if nodes[idx].kind == "end":
                nodes[idx] = Node((float(pt[0]), float(pt[1])), "end")
    return Network(tuple(nodes), net.roads)


def _through_road(rng: np.random.Generator, cfg: LayoutConfig, path: Path, sec: CrossSection) -> Network:
    """One road end to end, split by a mid-block crossing with ``midblock_crosswalk_prob``,
    or else with a lane drop near the area's centre with ``lane_drop_prob``."""
    if rng.random() >= cfg.midblock_crosswalk_prob:
        taper = None
        forward = bool(rng.random() < 0.5)
        lanes = sec.lanes_fwd if forward else sec.lanes_bwd
        if lanes >= 2 and rng.random() < cfg.lane_drop_prob:
            near = float(path.s[int(np.argmin(np.linalg.norm(path.points, axis=1)))])
            s0 = near + float(rng.uniform(-15.0, 5.0))
            taper = LaneTaper(
                forward, s0, s0 + float(rng.uniform(*cfg.taper_length_m)), bool(rng.random() < 0.5)
            )
        return _with_end_positions(
            Network((Node((0, 0), "end"), Node((0, 0), "end")), (Road(path, sec, 0, 1, taper),))
        )
    s_cross = path.length / 2.0 + float(rng.uniform(-12.0, 12.0))
    first = Path(path.points[path.s <= s_cross])
    second = Path(path.points[path.s >= s_cross])
    xy = first.points[-1]
    nodes = (Node((0, 0), "end"), Node((float(xy[0]), float(xy[1])), "crossing"), Node((0, 0), "end"))
    second = Path(np.vstack([first.points[-1:], second.points]))
    return _with_end_positions(Network(nodes, (Road(first, sec, 0, 1), Road(second, sec, 1, 2))))


def _centred(path_of: Any, centre: tuple[float, float], heading: float) -> Path:
    """A path built from the origin, moved so its midpoint lies on ``centre``."""
    path: Path = path_of(heading)
    pos, _, _ = path.frame_at(np.array(path.length / 2.0))
    return Path(path.points - pos + np.asarray(centre))


def _straight(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    path = _centred(lambda hd: bent_path((0, 0), hd, [(2 * ARM_LENGTH_M, 0.0)]), c, h)
    return _through_road(rng, cfg, path, draw_section(rng, cfg))


def _curve(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    radius = float(rng.uniform(*cfg.curve_radius_m))
    arc = min(radius * math.radians(float(rng.uniform(30.0, 120.0))), 110.0)
    side = float(rng.choice([-1.0, 1.0]))
    rest = (2 * ARM_LENGTH_M - arc) / 2.0
    pieces = [(rest, 0.0), (arc, side / radius), (rest, 0.0)]
    path = _centred(lambda hd: bent_path((0, 0), hd, pieces), c, h)
    return _through_road(rng, cfg, path, draw_section(rng, cfg))


def _jitter(rng: np.random.Generator, deg: float) -> float:
    return math.radians(float(rng.uniform(-deg, deg)))


def _t_junction(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    main = draw_section(rng, cfg)
    stem = draw_section(
        rng, cfg, max_lanes=max(main.lanes_fwd, main.lanes_bwd), one_way=rng.random() < cfg.one_way_prob
    )
    side = float(rng.choice([-1.0, 1.0]))
    heads = [h + _jitter(rng, 3), h + math.pi + _jitter(rng, 3), h + side * math.pi / 2 + _jitter(rng, 6)]
    return _junction(rng, cfg, c, heads, [main, _flipped(main), stem], curve_prob=0.2)


def _crossroads(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    main = draw_section(rng, cfg)
    minor = draw_section(rng, cfg, max_lanes=max(main.lanes_fwd, main.lanes_bwd))
    heads = [h + k * math.pi / 2 + _jitter(rng, 6) for k in range(4)]
    return _junction(rng, cfg, c, heads, [main, minor, _flipped(main), _flipped(minor)], curve_prob=0.15)


def _spread_headings(rng: np.random.Generator, n: int, min_gap_deg: float) -> list[float]:
    for _ in range(200):
        heads = sorted(float(a) for a in rng.uniform(0.0, 2 * math.pi, n))
        gaps = np.diff([*heads, heads[0] + 2 * math.pi])
        if gaps.min() >= math.radians(min_gap_deg):
            return heads
    return [2 * math.pi * k / n for k in range(n)]


def _skewed(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    n = int(rng.choice([3, 4]))
    heads = [a + h for a in _spread_headings(rng, n, 50.0 if n == 3 else 45.0)]
    secs = [draw_section(rng, cfg, max_lanes=3) for _ in range(n)]
    return _junction(rng, cfg, c, heads, secs, curve_prob=0.6)


def _roundabout(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    radius = float(rng.uniform(*cfg.roundabout_radius_m))
    lanes = 2 if radius > 12.0 and rng.random() < 0.6 else 1
    ring_w = float(rng.uniform(4.0, 5.0))
    n = int(rng.choice([3, 4], p=[0.35, 0.65]))
    heads = [h + 2 * math.pi * k / n + _jitter(rng, 15) for k in range(n)]
    nodes = [Node(c, "roundabout", radius, lanes, ring_w)]
    roads = []
    for hd in heads:
        lo, hi = cfg.lanes_per_direction
        n_l = int(rng.integers(lo, max(lo, min(hi, 2 if radius >= 13.0 else 1)) + 1))
        median = float(rng.uniform(1.0, 3.0)) if radius >= 12.0 and rng.random() < 0.5 else 0.0
        sec = CrossSection(n_l, n_l, float(rng.uniform(*cfg.lane_width_m)), median)
        nodes.append(Node((0, 0), "end"))
        roads.append(Road(bent_path(c, hd, [(ARM_LENGTH_M, 0.0)]), sec, 0, len(nodes) - 1))
    return _with_end_positions(Network(tuple(nodes), tuple(roads)))


def _multi_road(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    lanes = int(rng.integers(max(2, cfg.lanes_per_direction[0]), max(2, cfg.lanes_per_direction[1]) + 1))
    width = float(rng.uniform(*cfg.lane_width_m))
    median = float(rng.uniform(*cfg.median_width_m)) if rng.random() < 0.8 else 0.0
    main = CrossSection(lanes, lanes, width, median)
    if rng.random() < 0.5:
        radius = float(rng.uniform(150.0, 400.0)) * float(rng.choice([-1.0, 1.0]))
        pieces = [(2 * ARM_LENGTH_M, 1.0 / radius)]
    else:
        pieces = [(2 * ARM_LENGTH_M, 0.0)]
    main_path = _centred(lambda hd: bent_path((0, 0), hd, pieces), c, h)
    sides = [1.0, -1.0] if rng.random() < 0.5 else [float(rng.choice([-1.0, 1.0]))]
    carriageways: list[tuple[FloatArray, CrossSection, bool]] = [(main_path.points, main, False)]
    for side in sides:
        two_way = rng.random() < 0.3
        svc_lanes = int(rng.integers(1, 3))
        svc = (
            CrossSection(1, 1, float(rng.uniform(*cfg.lane_width_m)), 0.0)
            if two_way
            else CrossSection(svc_lanes, 0, float(rng.uniform(*cfg.lane_width_m)), 0.0)
        )
        belt = float(rng.uniform(2.0, 8.0))
        if side > 0:  # left of the main road: its traffic runs the backward way
            off = main.left_m + belt + svc.right_m
            carriageways.append(((main_path.points + main_path.normals * off)[::-1], svc, True))
        else:
            off = main.right_m + belt + svc.left_m
            carriageways.append((main_path.points - main_path.normals * off, svc, False))
    # A pedestrian crossing over every carriageway at one station, or none.
    cut = None
    if rng.random() < cfg.midblock_crosswalk_prob:
        cut = int(np.argmin(np.linalg.norm(main_path.points, axis=1))) + int(rng.integers(-10, 11))
        cut = min(max(cut, 20), len(main_path.points) - 21)
    nodes: list[Node] = []
    roads: list[Road] = []
    for pts, sec, reverse in carriageways:
        nodes.append(Node((0, 0), "end"))
        if cut is not None:
            i = len(pts) - 1 - cut if reverse else cut
            nodes.append(Node((float(pts[i, 0]), float(pts[i, 1])), "crossing"))
            roads.append(Road(Path(pts[: i + 1]), sec, len(nodes) - 2, len(nodes) - 1))
            pts = pts[i:]
        nodes.append(Node((0, 0), "end"))
        roads.append(Road(Path(pts), sec, len(nodes) - 2, len(nodes) - 1))
    return _with_end_positions(Network(tuple(nodes), tuple(roads)))


def _staggered(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    """Two T-junctions on one through road, their stems on opposite sides, 32-45 m apart."""
    main = draw_section(rng, cfg, max_lanes=3)
    gap = float(rng.uniform(32.0, 45.0))
    u = np.array([math.cos(h), math.sin(h)])
    j1, j2 = np.asarray(c) - u * gap / 2, np.asarray(c) + u * gap / 2
    nodes = [Node((float(j1[0]), float(j1[1])), "junction"), Node((float(j2[0]), float(j2[1])), "junction")]
    nodes += [Node((0.0, 0.0), "end") for _ in range(4)]

    def straight(a: FloatArray, b: FloatArray) -> Path:
        return Path(a + (b - a) * np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(b - a)) + 1))[:, None])

    roads = [
        Road(straight(j1 - u * ARM_LENGTH_M, j1), main, 2, 0),
        Road(straight(j1, j2), main, 0, 1),
        Road(straight(j2, j2 + u * ARM_LENGTH_M), main, 1, 3),
    ]
    side = float(rng.choice([-1.0, 1.0]))
    for node, end, sgn in ((0, 4, side), (1, 5, -side)):
        stem = draw_section(rng, cfg, max_lanes=2, one_way=bool(rng.random() < cfg.one_way_prob))
        heading = h + sgn * math.pi / 2 + _jitter(rng, 8)
        roads.append(Road(_arm_path(rng, nodes[node].xy, heading, 0.3), stem, node, end))
    return _with_end_positions(Network(tuple(nodes), tuple(roads)))


def _arterial_section(rng: np.random.Generator) -> CrossSection:
    """Two or three lanes each way (one fewer one way at times), often a raised median."""
    n = int(rng.integers(2, 4))
    n_bwd = n - 1 if rng.random() < 0.25 else n
    median = float(rng.uniform(1.0, 6.0)) if rng.random() < 0.6 else 0.0
    return CrossSection(n, n_bwd, float(rng.uniform(3.0, 3.6)), median)


def _arterial(rng: np.random.Generator, cfg: LayoutConfig, c: tuple[float, float], h: float) -> Network:
    """A city arterial: half the time a long gentle S- or C-curve through the tile, with a
    lane drop or a mid-block crossing more often than on minor roads; else the arterial
    crossing a side road at a junction, its dividers ending at the junction and resuming
    beyond it, its arms curving away."""
    main = _arterial_section(rng)
    if rng.random() < 0.5:
        r1, r2 = (float(rng.uniform(80.0, 300.0)) for _ in range(2))
        a1, a2 = float(rng.uniform(30.0, 60.0)), float(rng.uniform(0.0, 50.0))
        k1 = float(rng.choice([-1.0, 1.0])) / r1
        k2 = -k1 * r1 / r2 if rng.random() < 0.5 else 0.0  # S-curve or single curve
        rest = (2 * ARM_LENGTH_M - a1 - a2) / 2.0
        pieces = [(rest, 0.0), (a1, k1), (a2, k2), (rest, 0.0)]
        path = _centred(lambda hd: bent_path((0, 0), hd, pieces), c, h)
        busy = replace(cfg, lane_drop_prob=0.6, midblock_crosswalk_prob=0.3)
        return _through_road(rng, busy, path, main)
    minor = draw_section(rng, cfg, max_lanes=2)
    heads = [h + k * math.pi / 2 + _jitter(rng, 10) for k in range(4)]
    secs = [main, minor, _flipped(main), _flipped(minor)]
    if rng.random() < 0.4:  # a T: the side road on one side only
        heads, secs = heads[:3], secs[:3]
    return _junction(rng, cfg, c, heads, secs, curve_prob=0.7)


_GENERATORS = {
    "straight": _straight,
    "curve": _curve,
    "t_junction": _t_junction,
    "crossroads": _crossroads,
    "skewed_junction": _skewed,
    "roundabout": _roundabout,
    "multi_road": _multi_road,
    "staggered_junction": _staggered,
    "arterial": _arterial,
}
assert tuple(_GENERATORS) == ALL_FAMILIES


def _params(family: str, net: Network, centre: tuple[float, float], heading: float) -> dict[str, Any]:
    roads = [
        {
            "lanes_fwd": r.section.lanes_fwd,
            "lanes_bwd": r.section.lanes_bwd,
            "lane_width_m": round(r.section.lane_width_m, 3),
            "median_m": round(r.section.median_m, 3),
        }
        for r in net.roads
    ]
    out: dict[str, Any] = {
        "family": family,
        "centre_m": [round(centre[0], 3), round(centre[1], 3)],
        "rotation_deg": round(math.degrees(heading) % 360.0, 2),
        "roads": roads,
    }
    rings = [n for n in net.nodes if n.kind == "roundabout"]
    if rings:
        out["ring_radius_m"] = round(rings[0].ring_radius_m, 3)
        out["ring_lanes"] = rings[0].ring_lanes
    out["crossing"] = any(n.kind == "crossing" for n in net.nodes)
    return out


def layout_from_network(
    family: str, net: Network, rng: np.random.Generator, cfg: LayoutConfig, params: dict[str, Any]
) -> Layout:
    plans = plan_arms(net, rng, cfg)
    markings, candidates = render(net, plans, rng, cfg)
    return Layout(family, net, plans, tuple(markings), tuple(candidates), params)


def generate_layout(family: str, rng: np.random.Generator, cfg: LayoutConfig) -> Layout:
    """Draw one layout of ``family``."""
    if family not in _GENERATORS:
        raise ValueError(f"unknown layout family {family!r}; known: {', '.join(ALL_FAMILIES)}")
    off = cfg.max_centre_offset_m
    centre = (float(rng.uniform(-off, off)), float(rng.uniform(-off, off)))
    heading = float(rng.uniform(0.0, 2 * math.pi))
    net = _GENERATORS[family](rng, cfg, centre, heading)
    return layout_from_network(family, net, rng, cfg, _params(family, net, centre, heading))
