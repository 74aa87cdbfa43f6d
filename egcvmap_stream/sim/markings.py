"""Painted markings of a road network, and the ground truth of a tile.

What counts as a ``lane_divider``: every painted longitudinal line, i.e. lines between
lanes of one direction, the centre line between directions (or both edges of a raised
median), and, when ``LayoutConfig.road_edges_as_dividers`` is set (the default, as in the
reference dataset where kerb-side edge lines are lane markings), the road edge lines,
including the far kerb running through a T-junction and the edges of roundabout rings
and islands; and left-turn guide lines across large junctions. Lines stop at junction
mouths: inbound lines at the stop line, outbound lines behind the crosswalk.
``stop_line``: one line across all inbound lanes of an approach (a yield line at
roundabouts). ``crosswalk``: a four-corner polygon spanning the road kerb to kerb (two
polygons over a wide median when split).

Markings are rendered in the world frame, unclipped (perception sees the real world);
:func:`ground_truth` clips them to a tile.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from egcvmap_stream.domain import ElementClass, FloatArray, MapElement
from egcvmap_stream.geometry import Box, clip_element
from egcvmap_stream.sim.config import LayoutConfig
from egcvmap_stream.sim.network import DENSE_STEP_M, ArmPlan, Network, Road, arm_geometry, open_gaps

#: Vertices of ground-truth lines deviate at most this much from the true curve, metres.
GT_SIMPLIFY_M = 0.02
#: Clipping slivers below these sizes are dropped from ground truth (no one could perceive them).
GT_MIN_LENGTH_M = 1.0
GT_MIN_AREA_M2 = 1.0


@dataclass(frozen=True, slots=True, eq=False)
class Marking:
    """One painted marking in the world frame.

    ``points`` are dense (about 1 m spacing) for lines and the corners for crosswalks
    (near-right, near-left, far-left, far-right: the long sides are edges 0-1 and 2-3).
    ``role`` is ``lane``, ``centre``, ``median``, ``edge``, ``kerb``, ``ring``, ``guide``,
    ``stop`` or ``crosswalk``, or ``clutter`` for paint that is not part of the map (old lines,
    tar seams; never ground truth); ``away`` is, for stop lines, the unit vector pointing
    away from their junction along the road. ``wear`` in [0, 1) lowers the chance that a
    trip detects the marking (faded paint; for clutter, 1 - its visibility).
    """

    cls: ElementClass
    role: str
    points: FloatArray
    away: tuple[float, float] | None = None
    wear: float = 0.0

    def worn(self, wear: float) -> Marking:
        return Marking(self.cls, self.role, self.points, self.away, wear)


def _line_spans(road: Road, d: float, role: str, a: ArmPlan, b: ArmPlan) -> list[tuple[float, float]]:
    """Arc-length spans of a longitudinal line between the plans of the road's two ends.

    A line is interrupted where it would cross a crosswalk set back from its junction
    (roundabout arms: yield line at the ring, crosswalk a car length back).
    """
    fwd_side = d < 0 or (d == 0 and road.section.lanes_bwd == 0)
    if role == "centre":
        start, end = a.inbound_end_m, b.inbound_end_m
    elif fwd_side:  # forward lanes leave the start node and approach the end node
        start, end = a.outbound_start_m, b.inbound_end_m
    else:
        start, end = a.inbound_end_m, b.outbound_start_m
    length = road.path.length
    spans = [(start, length - end)]
    cuts = []
    if a.crosswalk is not None and a.crosswalk[0] > start:
        cuts.append((a.crosswalk[0], a.crosswalk[1]))
    if b.crosswalk is not None and b.crosswalk[0] > end:
        cuts.append((length - b.crosswalk[1], length - b.crosswalk[0]))
    for c0, c1 in cuts:
        spans = [piece for s0, s1 in spans for piece in ((s0, min(s1, c0)), (max(s0, c1), s1))]
    return [(s0, s1) for s0, s1 in spans if s1 - s0 >= 1.0]


def _tapered_line(road: Road, d: float, role: str, s0: float, s1: float) -> list[FloatArray]:
    """A longitudinal line, following the road's lane taper if it borders the tapered lane."""
    t = road.taper
    if t is None:
        return [road.path.line(s0, s1, d)]
    sec = road.section
    sign = -1.0 if t.forward else 1.0
    n = sec.lanes_fwd if t.forward else sec.lanes_bwd
    inner = sign * (sec.median_m / 2.0 + (n - 1) * sec.lane_width_m)
    outer = sign * (sec.median_m / 2.0 + n * sec.lane_width_m)
    if role == "lane" and abs(d - inner) < 1e-9:  # the line between the tapered lane and the next
        lo, hi = (s0, min(s1, t.s0)) if t.extra_before else (max(s0, t.s1), s1)
        return [road.path.line(lo, hi, d)] if hi - lo >= 1.0 else []
    if role == "edge" and abs(d - outer) < 1e-9:
        s = np.linspace(s0, s1, max(2, math.ceil((s1 - s0) / DENSE_STEP_M) + 1))
        u = np.clip((s - t.s0) / (t.s1 - t.s0), 0.0, 1.0)
        u = u * u * (3.0 - 2.0 * u)
        offset = outer + (inner - outer) * u if t.extra_before else inner + (outer - inner) * u
        return [road.path.at(s, offset)]
    return [road.path.line(s0, s1, d)]


def _crosswalk_polys(road: Road, s0: float, s1: float, split: bool) -> list[FloatArray]:
    sec = road.section
    spans = [(-sec.right_m, sec.left_m)]
    if split:
        spans = [(-sec.right_m, -sec.median_m / 2.0), (sec.median_m / 2.0, sec.left_m)]
    out = []
    for lo, hi in spans:
        s = np.array([s0, s0, s1, s1])
        d = np.array([lo, hi, hi, lo])
        out.append(road.path.at(s, d))
    return out


def _crossing_poly(road: Road, depth: float) -> FloatArray:
    """A mid-block crosswalk centred on the start of ``road`` (the crossing node)."""
    pos, tan, nor = road.path.frame_at(np.array(0.0))
    sec = road.section
    corners = [
        (-depth / 2, -sec.right_m),
        (-depth / 2, sec.left_m),
        (depth / 2, sec.left_m),
        (depth / 2, -sec.right_m),
    ]
    return np.array([pos + tan * u + nor * d for u, d in corners])


def offset_polyline(points: FloatArray, d: FloatArray | float) -> FloatArray:
    """A dense polyline moved ``d`` metres to its left (``d`` scalar or one per point)."""
    tan = np.gradient(points, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    return points + normal * np.asarray(d, dtype=np.float64).reshape(-1, 1)


def bezier_curve(p0: FloatArray, t0: FloatArray, p3: FloatArray, t3: FloatArray) -> FloatArray:
    """Cubic Bezier from ``p0`` leaving along ``t0`` to ``p3`` arriving along ``t3``."""
    dist = float(np.linalg.norm(p3 - p0))
    k = dist / 3.0
    c1, c2 = p0 + t0 * k, p3 - t3 * k
    n = max(3, math.ceil(dist * 1.3 / DENSE_STEP_M) + 1)
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c1 + 3 * (1 - u) * u**2 * c2 + u**3 * p3


def ccw_arc(centre: FloatArray, radius: float, a0: float, a1: float) -> FloatArray:
    """Counter-clockwise arc from angle ``a0`` to ``a1`` (rad)."""
    span = (a1 - a0) % (2 * math.pi) or 2 * math.pi
    n = max(3, math.ceil(radius * span / DENSE_STEP_M) + 1)
    ang = a0 + np.linspace(0.0, span, n)
    return centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def _side_offset(road: Road, at_start: bool, left: bool) -> float:
    """Road offset of an arm's left or right edge, sides seen looking outward from the node."""
    sec = road.section
    if at_start:
        return sec.left_m if left else -sec.right_m
    return -sec.right_m if left else sec.left_m


def render(
    net: Network, plans: dict[tuple[int, bool], ArmPlan], rng: np.random.Generator, cfg: LayoutConfig
) -> tuple[list[Marking], list[Marking]]:
    """All markings of the network, and candidate crosswalks that a map change may add."""
    out: list[Marking] = []
    for i, road in enumerate(net.roads):
        a, b = plans[(i, True)], plans[(i, False)]
        for d, role in road.section.lines():
            if role == "edge" and not cfg.road_edges_as_dividers:
                continue
            for s0, s1 in _line_spans(road, d, role, a, b):
                for pts in _tapered_line(road, d, role, s0, s1):
                    out.append(Marking(ElementClass.LANE_DIVIDER, role, pts))
        for plan in (a, b):
            out.extend(_approach_markings(net, road, plan, rng, cfg))
    for n_idx, node in enumerate(net.nodes):
        if node.kind == "junction" and cfg.road_edges_as_dividers:
            out.extend(_through_kerbs(net, plans, n_idx))
        if node.kind == "junction":
            out.extend(_guide_lines(net, plans, n_idx, rng, cfg))
        if node.kind == "roundabout":
            out.extend(_ring_markings(net, n_idx, cfg))
    return out, _candidate_crosswalks(net, plans, rng, cfg)


def _approach_markings(
    net: Network, road: Road, plan: ArmPlan, rng: np.random.Generator, cfg: LayoutConfig
) -> list[Marking]:
    out: list[Marking] = []
    node = net.nodes[plan.node]
    sec = road.section
    if plan.crosswalk is not None:
        if node.kind == "crossing":
            if plan.at_start:
                depth = 2.0 * plan.crosswalk[1]
                out.append(Marking(ElementClass.CROSSWALK, "crosswalk", _crossing_poly(road, depth)))
        else:
            split = sec.median_m >= 2.0 and bool(rng.random() < cfg.split_crosswalk_prob)
            s0, s1 = plan.s_of(road, plan.crosswalk[0]), plan.s_of(road, plan.crosswalk[1])
            for poly in _crosswalk_polys(road, s0, s1, split):
                out.append(Marking(ElementClass.CROSSWALK, "crosswalk", poly))
    if plan.stop_m is not None and plan.inbound_lanes(road) > 0:
        s = plan.s_of(road, plan.stop_m)
        inner = sec.median_m / 2.0
        d0, d1 = (inner, sec.left_m) if plan.at_start else (-inner, -sec.right_m)
        n = max(2, int(abs(d1 - d0) / DENSE_STEP_M) + 1)
        pts = road.path.at(np.full(n, s), np.linspace(d0, d1, n))
        _, tan, _ = road.path.frame_at(np.array(s))
        away = tan if plan.at_start else -tan
        out.append(Marking(ElementClass.STOP_LINE, "stop", pts, (float(away[0]), float(away[1]))))
    return out


def _through_kerbs(net: Network, plans: dict[tuple[int, bool], ArmPlan], node: int) -> list[Marking]:
    out = []
    for (ra, sa), (rb, sb) in open_gaps(net, node):
        road_a, road_b = net.roads[ra], net.roads[rb]
        pa_plan, pb_plan = plans[(ra, sa)], plans[(rb, sb)]
        pa = road_a.path.at(np.array(pa_plan.s_of(road_a, pa_plan.mouth_m)), _side_offset(road_a, sa, True))
        pb = road_b.path.at(np.array(pb_plan.s_of(road_b, pb_plan.mouth_m)), _side_offset(road_b, sb, False))
        ha, hb = arm_geometry(road_a, sa)[0], arm_geometry(road_b, sb)[0]
        ta = -np.array([math.cos(ha), math.sin(ha)])
        tb = np.array([math.cos(hb), math.sin(hb)])
        out.append(Marking(ElementClass.LANE_DIVIDER, "kerb", bezier_curve(pa, ta, pb, tb)))
    return out


def _guide_lines(
    net: Network,
    plans: dict[tuple[int, bool], ArmPlan],
    node: int,
    rng: np.random.Generator,
    cfg: LayoutConfig,
) -> list[Marking]:
    """Left-turn guide lines across a large junction: both sides of the innermost turning lane,
    from the approach's mouth to the mouth of the arm it turns into."""
    out = []
    arms = net.arms(node)
    for ra, sa in arms:
        road_a = net.roads[ra]
        inbound = road_a.section.lanes_bwd if sa else road_a.section.lanes_fwd
        if inbound < 2 or rng.random() >= cfg.guide_line_prob:
            continue
        h_in = arm_geometry(road_a, sa)[0] + math.pi  # heading of traffic arriving from this arm
        lefts = [
            (rb, sb)
            for rb, sb in arms
            if (rb, sb) != (ra, sa) and math.sin(arm_geometry(net.roads[rb], sb)[0] - h_in) > 0.5
        ]
        if not lefts:
            continue
        rb, sb = lefts[0]
        road_b = net.roads[rb]
        if (road_b.section.lanes_fwd if sb else road_b.section.lanes_bwd) < 1:
            continue
        pa_plan, pb_plan = plans[(ra, sa)], plans[(rb, sb)]
        ha, hb = arm_geometry(road_a, sa)[0], arm_geometry(road_b, sb)[0]
        t_in = -np.array([math.cos(ha), math.sin(ha)])
        t_out = np.array([math.cos(hb), math.sin(hb)])
        side_a = 1.0 if sa else -1.0  # inbound lanes lie left of the centreline when the road starts here
        side_b = -1.0 if sb else 1.0  # outbound lanes lie right of it
        for k in (0, 1):  # the inner and outer boundary of the turning lane
            da = side_a * (road_a.section.median_m / 2.0 + k * road_a.section.lane_width_m)
            db = side_b * (road_b.section.median_m / 2.0 + k * road_b.section.lane_width_m)
            pa = road_a.path.at(np.array(pa_plan.s_of(road_a, pa_plan.mouth_m)), da)
            pb = road_b.path.at(np.array(pb_plan.s_of(road_b, pb_plan.mouth_m)), db)
            out.append(Marking(ElementClass.LANE_DIVIDER, "guide", bezier_curve(pa, t_in, pb, t_out)))
    return out


def _ring_markings(net: Network, node_idx: int, cfg: LayoutConfig) -> list[Marking]:
    node = net.nodes[node_idx]
    centre = np.asarray(node.xy, dtype=np.float64)
    out = []
    if node.ring_lanes > 1:  # the line between the ring's two lanes
        out.append(Marking(ElementClass.LANE_DIVIDER, "ring", ccw_arc(centre, node.ring_radius_m, 0.0, 0.0)))
    if not cfg.road_edges_as_dividers:
        return out
    out.append(Marking(ElementClass.LANE_DIVIDER, "ring", ccw_arc(centre, node.ring_inner_m, 0.0, 0.0)))
    r_out = node.ring_outer_m
    spans = []
    for road, at_start in net.arms(node_idx):
        h, left, right = arm_geometry(net.roads[road], at_start)
        spans.append(
            (h, math.asin(min(0.95, (left + 1.0) / r_out)), math.asin(min(0.95, (right + 1.0) / r_out)))
        )
    spans.sort(key=lambda t: t[0] % (2 * math.pi))
    for (h0, left0, _), (h1, _, right1) in zip(spans, spans[1:] + spans[:1], strict=True):
        a0, a1 = h0 + left0, h1 - right1
        if (a1 - a0) % (2 * math.pi) > 0.15:
            out.append(Marking(ElementClass.LANE_DIVIDER, "ring", ccw_arc(centre, r_out, a0, a1)))
    return out


def _candidate_crosswalks(
    net: Network, plans: dict[tuple[int, bool], ArmPlan], rng: np.random.Generator, cfg: LayoutConfig
) -> list[Marking]:
    """One possible new crosswalk per road, in its free stretch nearest the area's centre."""
    out = []
    for i, road in enumerate(net.roads):
        a, b = plans[(i, True)], plans[(i, False)]
        depth = float(rng.uniform(*cfg.crosswalk_depth_m))
        if road.taper is not None:  # its width changes along the road
            continue
        lo = a.inbound_end_m + 8.0 if net.nodes[road.start].kind != "end" else 0.0
        hi = road.path.length - (b.inbound_end_m + 8.0 if net.nodes[road.end].kind != "end" else 0.0) - depth
        if hi <= lo:
            continue
        s = np.arange(lo, hi, 2.0)
        if len(s) == 0:
            continue
        pos, _, _ = road.path.frame_at(s)
        s0 = float(s[int(np.argmin(np.linalg.norm(pos, axis=1)))])
        for poly in _crosswalk_polys(road, s0, s0 + depth, False):
            out.append(Marking(ElementClass.CROSSWALK, "crosswalk", poly))
    return out


def ground_truth(markings: Sequence[Marking], bounds: Box) -> tuple[MapElement, ...]:
    """Markings clipped to ``bounds``, lines simplified to ``GT_SIMPLIFY_M``, slivers dropped."""
    out = []
    for m in markings:
        if m.role == "clutter":
            continue
        for piece in clip_element(m.points, m.cls.is_closed, bounds):
            if m.cls.is_closed:
                if shapely.area(shapely.polygons(piece)) < GT_MIN_AREA_M2:
                    continue
                out.append(MapElement(m.cls, piece))
                continue
            line = shapely.linestrings(piece)
            if shapely.length(line) < GT_MIN_LENGTH_M:
                continue
            pts = np.asarray(shapely.simplify(line, GT_SIMPLIFY_M).coords) if len(piece) > 2 else piece
            out.append(MapElement(m.cls, pts))
    return tuple(out)
