"""Road networks: centreline paths, lane cross-sections, nodes, and how roads meet at nodes.

A :class:`Road` runs along a dense centreline from its start node to its end node. Its
*forward* lanes drive start -> end on the right of the centreline (right-hand traffic),
its *backward* lanes end -> start on the left. Lateral offsets are signed, positive to
the left of the direction of travel start -> end.

Nodes are ``end`` (the road leaves the simulated area), ``junction`` (T, X, Y, skewed),
``roundabout`` (a ring road around an island) or ``crossing`` (a mid-block pedestrian
crossing splitting one road in two). :func:`plan_arms` decides, for every road end at a
node, where the painted road begins (the junction mouth, computed from the neighbouring
arms' widths and angles), where its crosswalk and stop line lie and where lines stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from egcvmap_stream.domain import FloatArray
from egcvmap_stream.sim.config import LayoutConfig

#: Spacing of dense centreline and marking points, metres.
DENSE_STEP_M = 1.0


class Path:
    """A dense polyline with arc length, unit tangents and left normals."""

    __slots__ = ("length", "normals", "points", "s", "tangents")

    def __init__(self, points: FloatArray) -> None:
        pts = np.asarray(points, dtype=np.float64)
        seg = np.diff(pts, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        keep = np.concatenate([[True], seg_len > 1e-9])
        pts = pts[keep]
        seg = np.diff(pts, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        self.points = pts
        self.s = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.length = float(self.s[-1])
        unit = seg / seg_len[:, None]
        tangents = np.vstack([unit[:1], (unit[:-1] + unit[1:]) / 2.0, unit[-1:]])
        self.tangents = tangents / np.linalg.norm(tangents, axis=1, keepdims=True)
        self.normals = np.stack([-self.tangents[:, 1], self.tangents[:, 0]], axis=1)

    def frame_at(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Positions, tangents and normals at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        pos = np.stack([np.interp(s, self.s, self.points[:, k]) for k in (0, 1)], axis=-1)
        tan = np.stack([np.interp(s, self.s, self.tangents[:, k]) for k in (0, 1)], axis=-1)
        tan /= np.linalg.norm(tan, axis=-1, keepdims=True)
        nor = np.stack([-tan[..., 1], tan[..., 0]], axis=-1)
        return pos, tan, nor

    def at(self, s: FloatArray, d: FloatArray | float) -> FloatArray:
        """Points at arc lengths ``s`` and lateral offsets ``d`` (positive left)."""
        pos, _, nor = self.frame_at(s)
        return pos + nor * np.asarray(d, dtype=np.float64)[..., None]

    def line(self, s0: float, s1: float, d: float) -> FloatArray:
        """Dense polyline at offset ``d`` from arc length ``s0`` to ``s1``."""
        n = max(2, math.ceil(abs(s1 - s0) / DENSE_STEP_M) + 1)
        return self.at(np.linspace(s0, s1, n), d)


def bent_path(start: tuple[float, float], heading: float, pieces: list[tuple[float, float]]) -> Path:
    """Integrate ``pieces`` of ``(length_m, curvature_per_m)`` from ``start`` with ``heading`` (rad)."""
    lengths = [p[0] for p in pieces]
    total = sum(lengths)
    n = max(2, math.ceil(total / DENSE_STEP_M) + 1)
    s = np.linspace(0.0, total, n)
    ds = s[1] - s[0]
    bounds = np.cumsum([0.0, *lengths])
    curv = np.zeros(n)
    for (_, k), a, b in zip(pieces, bounds[:-1], bounds[1:], strict=True):
        curv[(s >= a) & (s <= b)] = k
    theta = heading + np.concatenate([[0.0], np.cumsum((curv[1:] + curv[:-1]) / 2.0 * ds)])
    step = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    mid = (step[1:] + step[:-1]) / 2.0 * ds
    pts = np.vstack([[0.0, 0.0], np.cumsum(mid, axis=0)]) + np.asarray(start)
    return Path(pts)


@dataclass(frozen=True, slots=True)
class CrossSection:
    """Lanes of a road. A one-way road has ``lanes_bwd == 0`` and its left edge on the centreline."""

    lanes_fwd: int
    lanes_bwd: int
    lane_width_m: float
    median_m: float = 0.0  # raised median width; 0 is a painted centre line

    @property
    def left_m(self) -> float:
        """Distance from the centreline to the left edge."""
        return self.median_m / 2.0 + self.lanes_bwd * self.lane_width_m

    @property
    def right_m(self) -> float:
        """Distance from the centreline to the right edge."""
        return self.median_m / 2.0 + self.lanes_fwd * self.lane_width_m

    def lane_offset(self, forward: bool, index: int) -> float:
        """Offset of lane ``index`` (0 innermost, next to the centre) of one direction."""
        d = self.median_m / 2.0 + (index + 0.5) * self.lane_width_m
        return -d if forward else d

    def lines(self) -> list[tuple[float, str]]:
        """``(offset, role)`` of every longitudinal line: ``lane``, ``centre``, ``median``, ``edge``."""
        m, w = self.median_m / 2.0, self.lane_width_m
        out: list[tuple[float, str]] = []
        out += [(-(m + k * w), "lane") for k in range(1, self.lanes_fwd)]
        out.append((-(m + self.lanes_fwd * w), "edge"))
        if self.lanes_bwd == 0:
            out.append((0.0, "edge"))
            return out
        if m > 0:
            out += [(-m, "median"), (m, "median")]
        else:
            out.append((0.0, "centre"))
        out += [(m + k * w, "lane") for k in range(1, self.lanes_bwd)]
        out.append((m + self.lanes_bwd * w, "edge"))
        return out


@dataclass(frozen=True, slots=True)
class LaneTaper:
    """The outermost lane of one direction exists only on part of the road (a lane drop or add).

    The lane exists for arc lengths below ``s0`` (``extra_before``) or above ``s1``; the edge
    line tapers between ``s0`` and ``s1``.
    """

    forward: bool
    s0: float
    s1: float
    extra_before: bool


@dataclass(frozen=True, slots=True)
class Road:
    path: Path
    section: CrossSection
    start: int  # node index
    end: int
    taper: LaneTaper | None = None

    def drivable_lanes(self, forward: bool) -> int:
        """Lanes of a direction that run the whole road (a tapered lane is not driven)."""
        n = self.section.lanes_fwd if forward else self.section.lanes_bwd
        return n - 1 if self.taper is not None and self.taper.forward == forward else n


@dataclass(frozen=True, slots=True)
class Node:
    xy: tuple[float, float]
    kind: str  # "end", "junction", "roundabout" or "crossing"
    ring_radius_m: float = 0.0  # roundabout: radius of the ring road's centreline
    ring_lanes: int = 0
    ring_lane_width_m: float = 0.0

    @property
    def ring_outer_m(self) -> float:
        return self.ring_radius_m + self.ring_lanes * self.ring_lane_width_m / 2.0

    @property
    def ring_inner_m(self) -> float:
        return self.ring_radius_m - self.ring_lanes * self.ring_lane_width_m / 2.0


@dataclass(frozen=True, slots=True)
class Network:
    nodes: tuple[Node, ...]
    roads: tuple[Road, ...]

    def arms(self, node: int) -> list[tuple[int, bool]]:
        """``(road, at_start)`` for every road end at ``node``."""
        out = []
        for i, r in enumerate(self.roads):
            if r.start == node:
                out.append((i, True))
            if r.end == node:
                out.append((i, False))
        return out


@dataclass(frozen=True, slots=True)
class ArmPlan:
    """Where things lie on one road end at a node; distances measured from the node along the road."""

    road: int
    at_start: bool
    node: int
    heading: float  # outward direction of the arm (rad)
    mouth_m: float  # where the painted road begins
    crosswalk: tuple[float, float] | None  # (near, far) distances of the crosswalk, if painted
    stop_m: float | None  # stop / yield line of the inbound lanes, if any
    inbound_end_m: float  # inbound-side lines end here
    outbound_start_m: float  # outbound-side lines start here

    def s_of(self, road: Road, dist_m: float) -> float:
        """Arc length along the road of a distance from this arm's node."""
        return dist_m if self.at_start else road.path.length - dist_m

    def inbound_lanes(self, road: Road) -> int:
        return road.section.lanes_bwd if self.at_start else road.section.lanes_fwd


def arm_geometry(road: Road, at_start: bool) -> tuple[float, float, float]:
    """``(outward heading, left half-width, right half-width)`` of an arm, sides seen outward."""
    _, tan, _ = road.path.frame_at(np.array(0.0 if at_start else road.path.length))
    t = tan if at_start else -tan
    sec = road.section
    left, right = (sec.left_m, sec.right_m) if at_start else (sec.right_m, sec.left_m)
    return math.atan2(float(t[1]), float(t[0])), left, right


#: Arms further apart than this (rad) do not constrain each other's mouths; their facing
#: edge lines run through the junction (the far kerb of a T-junction).
OPEN_GAP_RAD = math.radians(150.0)


def _mouths(headings: list[float], lefts: list[float], rights: list[float]) -> list[float]:
    order = sorted(range(len(headings)), key=lambda i: headings[i] % (2 * math.pi))
    need = [0.0] * len(headings)
    for a, b in zip(order, order[1:] + order[:1], strict=True):
        gap = (headings[b] - headings[a]) % (2 * math.pi)
        if len(order) == 1 or gap >= OPEN_GAP_RAD or gap < 1e-6:
            continue
        sin_g, cos_g = math.sin(gap), math.cos(gap)
        need[a] = max(need[a], (rights[b] + lefts[a] * cos_g) / sin_g)
        need[b] = max(need[b], (lefts[a] + rights[b] * cos_g) / sin_g)
    return need


def open_gaps(net: Network, node: int) -> list[tuple[tuple[int, bool], tuple[int, bool]]]:
    """Consecutive arm pairs (counter-clockwise) at ``node`` whose facing kerbs run through."""
    arms = net.arms(node)
    if len(arms) < 2:
        return []
    heads = [arm_geometry(net.roads[r], s)[0] for r, s in arms]
    order = sorted(range(len(arms)), key=lambda i: heads[i] % (2 * math.pi))
    out = []
    for a, b in zip(order, order[1:] + order[:1], strict=True):
        if (heads[b] - heads[a]) % (2 * math.pi) >= OPEN_GAP_RAD:
            out.append((arms[a], arms[b]))
    return out


def plan_arms(net: Network, rng: np.random.Generator, cfg: LayoutConfig) -> dict[tuple[int, bool], ArmPlan]:
    """Decide mouths, crosswalks and stop lines of every road end."""
    plans: dict[tuple[int, bool], ArmPlan] = {}
    for n_idx, node in enumerate(net.nodes):
        arms = net.arms(n_idx)
        geo = [arm_geometry(net.roads[r], s) for r, s in arms]
        if node.kind == "end":
            for (r, s), (h, _, _) in zip(arms, geo, strict=True):
                plans[(r, s)] = ArmPlan(r, s, n_idx, h, 0.0, None, None, 0.0, 0.0)
            continue
        depth = float(rng.uniform(*cfg.crosswalk_depth_m))
        if node.kind == "crossing":
            half = depth / 2.0
            gap = float(rng.uniform(*cfg.stop_line_gap_m))
            for (r, s), (h, _, _) in zip(arms, geo, strict=True):
                plans[(r, s)] = ArmPlan(r, s, n_idx, h, 0.0, (0.0, half), half + gap, half + gap, half + 0.3)
            continue
        ring = node.kind == "roundabout"
        need = (
            [0.0] * len(arms)
            if ring
            else _mouths([g[0] for g in geo], [g[1] for g in geo], [g[2] for g in geo])
        )
        clearance = float(rng.uniform(*cfg.corner_clearance_m))
        for (r, s), (h, _, _), base in zip(arms, geo, need, strict=True):
            has_cw = bool(rng.random() < cfg.crosswalk_prob)
            gap = float(rng.uniform(*cfg.stop_line_gap_m))
            road = net.roads[r]
            inbound = road.section.lanes_bwd if s else road.section.lanes_fwd
            if ring:  # yield line at the ring; the crosswalk sits one car length back
                mouth = node.ring_outer_m + float(rng.uniform(0.5, 2.0))
                cw = (mouth + 5.0, mouth + 5.0 + depth) if has_cw else None
                plans[(r, s)] = ArmPlan(
                    r, s, n_idx, h, mouth, cw, mouth if inbound else None, mouth, mouth + 0.3
                )
                continue
            mouth = max(base, 3.0) + clearance * float(rng.uniform(0.8, 1.2))
            cw = (mouth, mouth + depth) if has_cw else None
            far = cw[1] if cw else mouth
            stop = far + gap if inbound else None
            plans[(r, s)] = ArmPlan(r, s, n_idx, h, mouth, cw, stop, stop or far + 0.3, far + 0.3)
    return plans
