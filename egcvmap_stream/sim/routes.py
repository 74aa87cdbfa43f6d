"""Routes through a road network: lane following, lane changes, turns and roundabout passes.

A route enters the network at an ``end`` node, follows a lane of each road (changing lane
smoothly before a turn when the next manoeuvre needs another lane: left turns from the
innermost lane, right turns from the outermost), crosses junctions on smooth turning
curves from the stop line to the exit lane, circulates roundabouts counter-clockwise,
and leaves at another ``end`` node. U-turns are not made.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from egcvmap_stream.domain import FloatArray
from egcvmap_stream.geometry import path_length, resample
from egcvmap_stream.sim.markings import bezier_curve, ccw_arc
from egcvmap_stream.sim.network import ArmPlan, Network, arm_geometry

#: Most roads a route traverses (districts), a guard against cycling in a grid.
MAX_LEGS = 8


@dataclass(frozen=True, slots=True, eq=False)
class Route:
    """Vehicle poses along a route: ``poses_m`` ``(T, 2)``, ``headings`` ``(T,)`` rad."""

    poses_m: FloatArray
    headings: FloatArray
    roads: tuple[int, ...]

    def trimmed(self, keep: np.ndarray) -> Route:
        return Route(self.poses_m[keep], self.headings[keep], self.roads)


@dataclass(frozen=True, slots=True)
class _Leg:
    road: int
    forward: bool  # driving start -> end


def _leaving_lanes(net: Network, road: int, at_start: bool) -> int:
    """Lanes that drive away from the node at this road end."""
    return net.roads[road].drivable_lanes(at_start)


def _legs(net: Network, rng: np.random.Generator) -> list[_Leg]:
    entries = [
        (r, at_start)
        for n_idx, node in enumerate(net.nodes)
        if node.kind == "end"
        for r, at_start in net.arms(n_idx)
        if _leaving_lanes(net, r, at_start) > 0
    ]
    r, at_start = entries[int(rng.integers(len(entries)))]
    legs = [_Leg(r, at_start)]
    while len(legs) < MAX_LEGS:
        leg = legs[-1]
        road = net.roads[leg.road]
        node = road.end if leg.forward else road.start
        if net.nodes[node].kind == "end":
            break
        options = [
            (nr, ns)
            for nr, ns in net.arms(node)
            if (nr, ns) != (leg.road, not leg.forward) and _leaving_lanes(net, nr, ns) > 0
        ]
        if not options:
            break
        nr, ns = options[int(rng.integers(len(options)))]
        legs.append(_Leg(nr, ns))
    return legs


def _turn(net: Network, a: _Leg, b: _Leg) -> int:
    """-1 right, 0 straight, +1 left, for the manoeuvre from leg ``a`` into leg ``b``."""
    h_in = arm_geometry(net.roads[a.road], not a.forward)[0] + math.pi  # heading arriving at the node
    h_out = arm_geometry(net.roads[b.road], b.forward)[0]
    cross = math.sin(h_out - h_in)
    return 1 if cross > 0.35 else (-1 if cross < -0.35 else 0)


def _approach_lane(lanes: int, turn: int, rng: np.random.Generator) -> int:
    if turn > 0:
        return 0
    if turn < 0:
        return lanes - 1
    return int(rng.integers(lanes))


def _smoothstep(u: FloatArray) -> FloatArray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _leg_points(
    net: Network,
    plans: dict[tuple[int, bool], ArmPlan],
    leg: _Leg,
    lane_in: int,
    lane_out: int,
    first: bool,
    last: bool,
    rng: np.random.Generator,
) -> FloatArray:
    road = net.roads[leg.road]
    sec = road.section
    entry = plans[(leg.road, leg.forward)]
    exit_ = plans[(leg.road, not leg.forward)]
    d_entry = 0.0 if first else entry.outbound_start_m
    d_exit = 0.0 if last else (exit_.stop_m if exit_.stop_m is not None else exit_.inbound_end_m)
    s_a, s_b = entry.s_of(road, d_entry), exit_.s_of(road, d_exit)
    n = max(2, int(abs(s_b - s_a)) + 1)
    s = np.linspace(s_a, s_b, n)
    d0, d1 = sec.lane_offset(leg.forward, lane_in), sec.lane_offset(leg.forward, lane_out)
    u = np.linspace(0.0, 1.0, n)
    if lane_in != lane_out:
        mid = float(rng.uniform(0.3, 0.7))
        width = min(0.4, 25.0 / max(abs(s_b - s_a), 1.0))
        u = _smoothstep((u - mid + width / 2) / width)
    else:
        u = np.zeros(n)
    return road.path.at(s, d0 + (d1 - d0) * u)


def _heading_at_end(points: FloatArray, start: bool) -> FloatArray:
    v = points[1] - points[0] if start else points[-1] - points[-2]
    return v / max(float(np.linalg.norm(v)), 1e-9)


def _connector(net: Network, node: int, p_in: FloatArray, p_out: FloatArray, turn: int) -> FloatArray:
    t_in, t_out = _heading_at_end(p_in, False), _heading_at_end(p_out, True)
    a, b = p_in[-1], p_out[0]
    n = net.nodes[node]
    if n.kind != "roundabout":
        return bezier_curve(a, t_in, b, t_out)
    centre = np.asarray(n.xy)
    lane_r = n.ring_radius_m
    if n.ring_lanes > 1:
        lane_r += (1 if turn < 0 else -1) * n.ring_lane_width_m / 2.0
    ang_in = math.atan2(*(a - centre)[::-1]) + 0.45
    ang_out = math.atan2(*(b - centre)[::-1]) - 0.45
    arc = ccw_arc(centre, lane_r, ang_in, ang_out)
    tan_a = _heading_at_end(arc, True)
    tan_b = _heading_at_end(arc, False)
    return np.vstack(
        [bezier_curve(a, t_in, arc[0], tan_a), arc[1:-1], bezier_curve(arc[-1], tan_b, b, t_out)]
    )


def plan_route(
    net: Network, plans: dict[tuple[int, bool], ArmPlan], rng: np.random.Generator, step_m: float
) -> Route:
    """Draw one route and sample its poses every ``step_m``."""
    legs = _legs(net, rng)
    turns = [_turn(net, a, b) for a, b in itertools.pairwise(legs)]
    pieces: list[FloatArray] = []
    prev_points: FloatArray | None = None
    lane = int(rng.integers(_leaving_lanes(net, legs[0].road, legs[0].forward)))
    for i, leg in enumerate(legs):
        last = i == len(legs) - 1
        road = net.roads[leg.road]
        lanes = road.drivable_lanes(leg.forward)
        lane_in = min(lane, lanes - 1)
        if last:
            lane_out = lane_in if rng.random() < 0.7 else int(rng.integers(lanes))
        else:
            lane_out = _approach_lane(lanes, turns[i], rng)
        points = _leg_points(net, plans, leg, lane_in, lane_out, i == 0, last, rng)
        if prev_points is not None:
            node = road.start if leg.forward else road.end
            pieces.append(_connector(net, node, prev_points, points, turns[i - 1])[1:-1])
        pieces.append(points)
        prev_points = points
        if not last:
            nxt = legs[i + 1]
            out_lanes = _leaving_lanes(net, nxt.road, nxt.forward)
            turn = turns[i]
            lane = 0 if turn > 0 else (out_lanes - 1 if turn < 0 else min(lane_out, out_lanes - 1))
    dense = np.vstack(pieces)
    n = max(2, int(path_length(dense) / step_m) + 1)
    poses = resample(dense, n)
    d = np.diff(poses, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    headings = np.concatenate([heading, heading[-1:]])
    return Route(poses, headings, tuple(leg.road for leg in legs))


def partial(route: Route, rng: np.random.Generator, inside: np.ndarray) -> Route:
    """Cut a route so it starts or ends inside the area (``inside``: poses within it)."""
    idx = np.flatnonzero(inside)
    if len(idx) < 6:
        return route
    lo, hi = int(idx[0]), int(idx[-1])
    cut = lo + int((hi - lo) * float(rng.uniform(0.3, 0.7)))
    keep = np.zeros(len(route.poses_m), dtype=bool)
    if rng.random() < 0.5:
        keep[cut:] = True
    else:
        keep[: cut + 1] = True
    return route.trimmed(keep)
