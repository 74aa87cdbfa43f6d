"""What one trip perceives of the painted world: field of view, occlusion and every error source.

For each pose of the route the vehicle sees an oriented box (``FovConfig``: ahead, behind,
to either side), minus what occluders hide for part of the route (a parked truck hides
one side beyond ``occlusion_side_near_m``; a lead vehicle hides a cone ahead). A
marking point counts as observed if some pose saw it, and is placed as seen from the
nearest such pose, through that vehicle's calibration error (lateral/longitudinal offset
and yaw, in the vehicle frame) and the trip's pose error (GNSS bias with slow drift, and
a heading error). Observed pieces of lines are then fragmented and truncated, get smooth
and white noise growing with range, and are re-vertexed at the trip's spacing.
Crosswalks are perceived from the visible part of their span (partial crosswalks), with
corner jitter and depth error. Detection recall, false positives (ghost copies of real
lines, tar seams, phantom stop lines and crosswalks) and class confusion complete it.

A trip's coverage is the union of its field-of-view boxes (occluders are not subtracted),
clipped to the area bounds and simplified.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely

from egcvmap_stream.domain import ElementClass, FloatArray, MapElement
from egcvmap_stream.geometry import Box, clip_element
from egcvmap_stream.sim.config import ConditionEffect, ErrorConfig, FovConfig
from egcvmap_stream.sim.localisation import Calibration, PoseError
from egcvmap_stream.sim.markings import Marking
from egcvmap_stream.sim.network import DENSE_STEP_M
from egcvmap_stream.sim.routes import Route

#: Coverage rings are simplified to this tolerance, metres.
COVERAGE_SIMPLIFY_M = 0.5


@dataclass(frozen=True, slots=True, eq=False)
class MarkingSamples:
    """Markings as one array of dense sample points (crosswalks: along their span across the road)."""

    markings: tuple[Marking, ...]
    points: FloatArray  # (M, 2)
    starts: np.ndarray  # (E + 1,) sample index range of each marking


def sample_markings(markings: Sequence[Marking]) -> MarkingSamples:
    chunks = []
    for m in markings:
        if m.cls.is_closed:
            c = m.points
            right, left = (c[0] + c[3]) / 2.0, (c[1] + c[2]) / 2.0
            n = max(2, int(np.linalg.norm(left - right) / DENSE_STEP_M) + 1)
            chunks.append(right + (left - right) * np.linspace(0.0, 1.0, n)[:, None])
        else:
            chunks.append(m.points)
    starts = np.concatenate([[0], np.cumsum([len(c) for c in chunks])]).astype(np.int64)
    points = np.vstack(chunks) if chunks else np.zeros((0, 2))
    return MarkingSamples(tuple(markings), points, starts)


@dataclass(frozen=True, slots=True, eq=False)
class Perception:
    """One trip's perceived elements and coverage ring, in the world frame."""

    elements: tuple[MapElement, ...]
    coverage_m: FloatArray


@dataclass(frozen=True, slots=True)
class _View:
    """The trip's geometry: who saw each sample point, from where, and where it appears."""

    poses: FloatArray
    headings: FloatArray
    seen: np.ndarray  # (M,) bool
    best: np.ndarray  # (M,) pose index each point is seen from
    range_m: FloatArray  # (M,) distance to that pose
    perceived: FloatArray  # (M, 2) where the trip places each point
    calibration: Calibration
    pose_error: PoseError
    route_s: FloatArray  # (T,) arc length of each pose


def _to_perceived(view: _View, points: FloatArray, t_idx: np.ndarray) -> FloatArray:
    """True world points seen from poses ``t_idx`` -> where this trip places them."""
    p, h = view.poses[t_idx], view.headings[t_idx]
    c, s = np.cos(h), np.sin(h)
    dx, dy = points[:, 0] - p[:, 0], points[:, 1] - p[:, 1]
    scale = view.pose_error.range_scale
    xv, yv = (dx * c + dy * s) * scale, (-dx * s + dy * c) * scale
    cal = view.calibration
    yaw = cal.yaw_rad + view.pose_error.heading_rad
    cy, sy = math.cos(yaw), math.sin(yaw)
    xv2 = xv * cy - yv * sy + cal.longitudinal_m
    yv2 = xv * sy + yv * cy + cal.lateral_m
    out = np.stack([p[:, 0] + xv2 * c - yv2 * s, p[:, 1] + xv2 * s + yv2 * c], axis=1)
    return out + view.pose_error.offset_at(view.route_s[t_idx])


def _view(
    samples: MarkingSamples,
    route: Route,
    calibration: Calibration,
    pose_error: PoseError,
    rng: np.random.Generator,
    fov: FovConfig,
    effect: ConditionEffect,
    bounds: Box,
) -> tuple[_View, tuple[float, float, float]]:
    ahead, behind, side = (r * effect.range_scale for r in (fov.ahead_m, fov.behind_m, fov.side_m))
    q = samples.points
    p, h = route.poses_m, route.headings
    reach = max(ahead, behind, side)
    lo = np.maximum(p.min(axis=0) - reach, bounds[:2]) if len(p) else np.asarray(bounds[:2])
    hi = np.minimum(p.max(axis=0) + reach, bounds[2:]) if len(p) else np.asarray(bounds[:2])
    inside = (q[:, 0] >= lo[0]) & (q[:, 0] <= hi[0]) & (q[:, 1] >= lo[1]) & (q[:, 1] <= hi[1])
    idx = np.flatnonzero(inside)
    # Relative coordinates in float32: a few tens of metres, so micrometre precision suffices.
    q32, p32 = q[idx].astype(np.float32), p.astype(np.float32)
    dx = q32[:, None, 0] - p32[None, :, 0]
    dy = q32[:, None, 1] - p32[None, :, 1]
    c, s = np.cos(h).astype(np.float32)[None, :], np.sin(h).astype(np.float32)[None, :]
    xv, yv = dx * c + dy * s, dy * c - dx * s
    vis = (xv <= ahead) & (xv >= -behind) & (np.abs(yv) <= side)
    n_poses = len(p)
    for _ in range(int(rng.poisson(fov.occlusions_per_trip))):
        span = max(1, int(float(rng.uniform(*fov.occlusion_length_m)) / fov.pose_step_m))
        t0 = int(rng.integers(max(1, n_poses - span + 1)))
        sl = slice(t0, t0 + span)
        if rng.random() < 0.6:
            sign = float(rng.choice([-1.0, 1.0]))
            hide = yv[:, sl] * sign > fov.occlusion_side_near_m
        else:
            tan_half = math.tan(math.radians(fov.occlusion_ahead_half_angle_deg))
            hide = (xv[:, sl] > 4.0) & (np.abs(yv[:, sl]) < xv[:, sl] * tan_half)
        vis[:, sl] &= ~hide
    dist2 = np.where(vis, xv * xv + yv * yv, np.float32(np.inf))
    best_local = dist2.argmin(axis=1) if n_poses else np.zeros(len(idx), dtype=np.int64)
    seen = np.zeros(len(q), dtype=bool)
    seen[idx] = vis.any(axis=1)
    best = np.zeros(len(q), dtype=np.int64)
    best[idx] = best_local
    range_m = np.zeros(len(q))
    range_m[idx] = np.sqrt(
        np.where(vis.any(axis=1), dist2[np.arange(len(idx)), best_local], 0.0).astype(np.float64)
    )
    route_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    view = _View(p, h, seen, best, range_m, np.zeros_like(q), calibration, pose_error, route_s)
    perceived = np.zeros_like(q)
    perceived[seen] = _to_perceived(view, q[seen], best[seen])
    return _View(p, h, seen, best, range_m, perceived, calibration, pose_error, route_s), (
        ahead,
        behind,
        side,
    )


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` index ranges of consecutive ``True`` values."""
    if not mask.any():
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _noisy_line(
    pts: FloatArray,
    range_m: FloatArray,
    rng: np.random.Generator,
    errors: ErrorConfig,
    ns: float,
    spacing: float,
) -> FloatArray:
    d = np.diff(pts, axis=0)
    seg = np.hypot(d[:, 0], d[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg)])
    tan = np.vstack([d[:1], d[:-1] + d[1:], d[-1:]])
    tan /= np.maximum(np.hypot(tan[:, 0], tan[:, 1]), 1e-9)[:, None]
    gain = 1.0 + errors.noise_range_gain * range_m
    lam = rng.uniform(*errors.noise_smooth_wavelength_m, size=3)
    phase = rng.uniform(0.0, 2 * math.pi, size=3)
    amp = errors.noise_smooth_sigma_m * ns * math.sqrt(2.0 / 3.0)
    wobble = amp * np.sin(2 * math.pi * s[:, None] / lam[None, :] + phase[None, :]).sum(axis=1) * gain
    white = rng.normal(0.0, errors.noise_white_sigma_m * ns, size=pts.shape) * gain[:, None]
    out = pts + np.stack([-tan[:, 1] * wobble, tan[:, 0] * wobble], axis=1) + white
    n_out = max(2, math.ceil(s[-1] / spacing) + 1)
    targets = np.linspace(0.0, s[-1], n_out)  # true arc length: vertices at the trip's spacing
    if errors.vertex_spacing_jitter > 0.0:  # irregular steps around the trip's spacing
        j = errors.vertex_spacing_jitter
        steps = spacing * (1.0 + j * rng.uniform(-1.0, 1.0, size=n_out))
        inner = np.cumsum(steps)
        targets = np.concatenate([[0.0], inner[inner < s[-1] - 0.2 * spacing], [s[-1]]])
    return np.stack([np.interp(targets, s, out[:, 0]), np.interp(targets, s, out[:, 1])], axis=1)


def _cut(
    length: int, rng: np.random.Generator, errors: ErrorConfig, rate_scale: float
) -> list[tuple[int, int]]:
    """Truncate both ends and cut gaps into a run of ``length`` samples (1 m apart)."""
    keep = np.ones(length, dtype=bool)
    trunc = errors.truncation_max_m / DENSE_STEP_M
    fade = errors.truncation_min_m / DENSE_STEP_M
    keep[: int(rng.uniform(fade, trunc))] = False
    keep[length - int(rng.uniform(fade, trunc)) :] = False
    for _ in range(int(rng.poisson(errors.fragments_per_100m * rate_scale * length * DENSE_STEP_M / 100.0))):
        centre = float(rng.uniform(0, length))
        half = float(rng.uniform(*errors.fragment_gap_m)) / 2.0 / DENSE_STEP_M
        keep[max(0, int(centre - half)) : int(centre + half) + 1] = False
    min_len = max(2, int(errors.min_piece_m / DENSE_STEP_M) + 1)
    return [(a, b) for a, b in _runs(keep) if b - a >= min_len]


def _crosswalk(
    view: _View,
    m: Marking,
    lo: int,
    hi: int,
    n: int,
    idx0: int,
    rng: np.random.Generator,
    errors: ErrorConfig,
    ns: float,
    fov_area: shapely.Geometry,
) -> FloatArray | None:
    """The perceived (partial) crosswalk over samples ``[lo, hi)`` of its span, or ``None``.

    The visible part of the span, cut to the field of view, then displaced as seen from
    the pose nearest its middle, with depth error and corner jitter.
    """
    c = m.points
    u0, u1 = lo / max(n - 1, 1), (hi - 1) / max(n - 1, 1)
    near = np.array([c[0] + (c[1] - c[0]) * u0, c[0] + (c[1] - c[0]) * u1])
    far = np.array([c[3] + (c[2] - c[3]) * u1, c[3] + (c[2] - c[3]) * u0])
    far = near[::-1] + (far - near[::-1]) * (1.0 + float(rng.normal(0.0, errors.crosswalk_depth_sigma * ns)))
    poly = _largest_ring(shapely.intersection(shapely.polygons(np.vstack([near, far])), fov_area))
    if poly is None or shapely.area(shapely.polygons(poly)) < 1.0:
        return None
    poly = _to_perceived(view, poly, np.full(len(poly), view.best[idx0 + (lo + hi) // 2]))
    poly = poly + rng.normal(0.0, errors.crosswalk_corner_sigma_m * ns, size=poly.shape)
    shape = shapely.polygons(poly)
    if not shapely.is_valid(shape):  # jitter folded a sliver: keep its convex outline
        return _largest_ring(shapely.convex_hull(shape))
    return poly


def _false_positives(
    view: _View,
    lines: list[FloatArray],
    rng: np.random.Generator,
    errors: ErrorConfig,
    effect: ConditionEffect,
    reach: tuple[float, float, float],
) -> list[MapElement]:
    ahead, _, side = reach
    out: list[MapElement] = []
    n_poses = len(view.poses)

    def at_pose(x: FloatArray, y: FloatArray) -> FloatArray:
        t = int(rng.integers(n_poses))
        h = view.headings[t]
        c, s = math.cos(h), math.sin(h)
        return view.poses[t] + np.stack([x * c - y * s, x * s + y * c], axis=1)

    for _ in range(int(rng.poisson(errors.fp_dividers_per_trip * effect.fp_scale))):
        long_lines = [ln for ln in lines if len(ln) >= 3]
        if long_lines and rng.random() < 0.5:  # a ghost copy of part of a real line
            src = long_lines[int(rng.integers(len(long_lines)))]
            a = int(rng.integers(len(src) - 1))
            part = src[a : a + int(rng.integers(2, 6))]
            d = np.diff(part, axis=0).sum(axis=0)
            nrm = np.array([-d[1], d[0]]) / max(float(np.linalg.norm(d)), 1e-9)
            out.append(
                MapElement(
                    ElementClass.LANE_DIVIDER, part + nrm * float(rng.choice([-1, 1]) * rng.uniform(0.3, 0.9))
                )
            )
            continue
        length = float(rng.uniform(2.0, 10.0))
        x0, y0 = float(rng.uniform(-5.0, ahead * 0.7)), float(rng.uniform(-side * 0.7, side * 0.7))
        ang = math.radians(float(rng.normal(0.0, 8.0)))
        u = np.linspace(0.0, length, 3)
        bend = np.array([0.0, float(rng.normal(0.0, 0.15)), 0.0])
        out.append(
            MapElement(
                ElementClass.LANE_DIVIDER, at_pose(x0 + u * math.cos(ang), y0 + u * math.sin(ang) + bend)
            )
        )
    for _ in range(int(rng.poisson(errors.fp_stop_lines_per_trip * effect.fp_scale))):
        x0, y0 = float(rng.uniform(5.0, ahead * 0.8)), float(rng.uniform(-6.0, 6.0))
        half = float(rng.uniform(1.5, 4.0))
        out.append(
            MapElement(ElementClass.STOP_LINE, at_pose(np.array([x0, x0]), np.array([y0 - half, y0 + half])))
        )
    for _ in range(int(rng.poisson(errors.fp_crosswalks_per_trip * effect.fp_scale))):
        x0, y0 = float(rng.uniform(5.0, ahead * 0.8)), float(rng.uniform(-4.0, 4.0))
        dep, half = float(rng.uniform(3.0, 5.0)), float(rng.uniform(3.0, 7.0))
        xs = np.array([x0, x0, x0 + dep, x0 + dep])
        ys = np.array([y0 - half, y0 + half, y0 + half, y0 - half])
        out.append(MapElement(ElementClass.CROSSWALK, at_pose(xs, ys)))
    if errors.fp_parallel_per_trip > 0.0:
        out.extend(_parallel_lines(lines, rng, errors, effect))
    return out


def _parallel_lines(
    lines: list[FloatArray], rng: np.random.Generator, errors: ErrorConfig, effect: ConditionEffect
) -> list[MapElement]:
    """False lines running along a stretch of a perceived divider, a few metres to one side
    (kerbs, surface seams, tyre marks)."""
    out: list[MapElement] = []
    long_lines = [ln for ln in lines if len(ln) >= 3]
    if not long_lines:
        return out
    for _ in range(int(rng.poisson(errors.fp_parallel_per_trip * effect.fp_scale))):
        src = long_lines[int(rng.integers(len(long_lines)))]
        a = int(rng.integers(len(src) - 2))
        part = src[a : a + int(rng.integers(3, 12))]
        d = np.diff(part, axis=0)
        tan = np.vstack([d[:1], d[:-1] + d[1:], d[-1:]])
        tan /= np.maximum(np.hypot(tan[:, 0], tan[:, 1]), 1e-9)[:, None]
        offset = float(rng.choice([-1.0, 1.0])) * float(rng.uniform(*errors.fp_parallel_offset_m))
        out.append(
            MapElement(ElementClass.LANE_DIVIDER, part + np.stack([-tan[:, 1], tan[:, 0]], axis=1) * offset)
        )
    return out


def _exit_point(q: FloatArray, r: FloatArray, bounds: Box) -> FloatArray:
    """Where the segment from ``q`` (inside ``bounds``) to ``r`` (outside) leaves the box."""
    t = 1.0
    for k, (lo, hi) in enumerate(((bounds[0], bounds[2]), (bounds[1], bounds[3]))):
        d = r[k] - q[k]
        if r[k] > hi:
            t = min(t, (hi - q[k]) / d)
        elif r[k] < lo:
            t = min(t, (lo - q[k]) / d)
    return q + (r - q) * t


def _clip(points: FloatArray, closed: bool, bounds: Box) -> list[FloatArray]:
    """Clip to ``bounds``; lines that leave the box only at their ends are cut without shapely."""
    inside = (
        (points[:, 0] >= bounds[0])
        & (points[:, 0] <= bounds[2])
        & (points[:, 1] >= bounds[1])
        & (points[:, 1] <= bounds[3])
    )
    if inside.all():
        return [points]
    runs = _runs(inside)
    if closed or len(runs) != 1:
        return clip_element(points, closed, bounds)
    a, b = runs[0]
    parts = [points[a:b]]
    if a > 0:
        parts.insert(0, _exit_point(points[a], points[a - 1], bounds)[None, :])
    if b < len(points):
        parts.append(_exit_point(points[b - 1], points[b], bounds)[None, :])
    line = np.vstack(parts)
    return [line] if np.hypot(*(line[-1] - line[0])) > 1e-6 or len(line) > 2 else []


def _straight_runs(poses: FloatArray, headings: FloatArray) -> list[tuple[int, int, float]]:
    """Split poses into runs along one heading: ``(first, last, heading)``.

    The union of the field-of-view boxes of a straight run is one long box, so coverage
    needs one polygon per run instead of one per pose.
    """
    runs = []
    t0 = 0
    for t in range(1, len(poses) + 1):
        if t < len(poses):
            dh = (headings[t] - headings[t0] + math.pi) % (2 * math.pi) - math.pi
            d = poses[t] - poses[t0]
            lateral = abs(-d[0] * math.sin(headings[t0]) + d[1] * math.cos(headings[t0]))
            if abs(dh) < math.radians(1.5) and lateral < 0.2:
                continue
        runs.append((t0, t - 1, float(headings[t0])))
        t0 = t
    return runs


def _fov_area(view: _View, reach: tuple[float, float, float]) -> shapely.Geometry:
    """Union of the field-of-view boxes of every pose (true world frame)."""
    ahead, behind, side = reach
    boxes = []
    for t0, t1, h in _straight_runs(view.poses, view.headings):
        c, s = math.cos(h), math.sin(h)
        along = (view.poses[t1] - view.poses[t0]) @ np.array([c, s])
        local = np.array([[-behind, -side], [ahead + along, -side], [ahead + along, side], [-behind, side]])
        boxes.append(view.poses[t0] + local @ np.array([[c, s], [-s, c]]))
    return shapely.union_all(shapely.polygons(np.array(boxes)))


def _largest_ring(geom: shapely.Geometry) -> FloatArray | None:
    parts = [g for g in getattr(geom, "geoms", [geom]) if g.geom_type == "Polygon" and not g.is_empty]
    if not parts:
        return None
    best = max(parts, key=lambda g: g.area)
    return np.asarray(best.exterior.coords, dtype=np.float64)[:-1]


def _coverage(fov_area: shapely.Geometry, bounds: Box) -> FloatArray:
    area = shapely.simplify(shapely.intersection(fov_area, shapely.box(*bounds)), COVERAGE_SIMPLIFY_M)
    ring = _largest_ring(area)
    return np.zeros((0, 2)) if ring is None else ring


def perceive(
    samples: MarkingSamples,
    route: Route,
    calibration: Calibration,
    pose_error: PoseError,
    rng: np.random.Generator,
    fov: FovConfig,
    errors: ErrorConfig,
    effect: ConditionEffect,
    bounds: Box,
) -> Perception:
    """One trip's perception of ``samples`` along ``route``; output clipped to ``bounds``."""
    view, reach = _view(samples, route, calibration, pose_error, rng, fov, effect, bounds)
    fov_area = _fov_area(view, reach) if len(view.poses) else shapely.Polygon()
    ns = effect.noise_scale * calibration.noise_scale
    effect = replace(effect, fp_scale=effect.fp_scale * calibration.noise_scale)
    spacing = float(rng.uniform(*errors.vertex_spacing_m))
    recall = {
        ElementClass.LANE_DIVIDER: errors.recall_lane_divider,
        ElementClass.STOP_LINE: errors.recall_stop_line,
        ElementClass.CROSSWALK: errors.recall_crosswalk,
    }
    out: list[MapElement] = []
    lines: list[FloatArray] = []
    for e, m in enumerate(samples.markings):
        lo, hi = int(samples.starts[e]), int(samples.starts[e + 1])
        seen = view.seen[lo:hi]
        base = 1.0 if m.role == "clutter" else 1.0 - (1.0 - recall[m.cls]) * calibration.noise_scale
        detect = max(base, 0.0) * effect.recall_scale * (1.0 - m.wear)
        if not seen.any() or rng.random() >= detect:
            continue
        confused = rng.random() < errors.confusion_prob
        for a, b in _runs(seen):
            if m.cls.is_closed:
                if (b - a) * DENSE_STEP_M < errors.min_piece_m * 1.5:
                    continue
                poly = _crosswalk(view, m, a, b, hi - lo, lo, rng, errors, ns, fov_area)
                if poly is None:
                    continue
                if confused:
                    out.append(MapElement(ElementClass.STOP_LINE, poly[:2]))
                else:
                    out.append(MapElement(ElementClass.CROSSWALK, poly))
                continue
            rate = effect.fragment_scale * (1.5 if m.role == "lane" else 1.0) * (1.0 + 2.0 * m.wear)
            for c0, c1 in _cut(b - a, rng, errors, rate):
                sl = slice(lo + a + c0, lo + a + c1)
                pts = _noisy_line(view.perceived[sl], view.range_m[sl], rng, errors, ns, spacing)
                cls = ElementClass.LANE_DIVIDER if confused and m.cls is ElementClass.STOP_LINE else m.cls
                out.append(MapElement(cls, pts))
                if cls is ElementClass.LANE_DIVIDER:
                    lines.append(pts)
    if len(view.poses):
        out.extend(_false_positives(view, lines, rng, errors, effect, reach))
    clipped: list[MapElement] = []
    for el in out:
        for piece in _clip(el.points, el.cls.is_closed, bounds):
            # Onboard maps report lines in no particular direction and rings from any corner.
            if el.cls.is_closed:
                piece = np.roll(piece, -int(rng.integers(len(piece))), axis=0)
            if rng.random() < 0.5:
                piece = piece[::-1]
            clipped.append(MapElement(el.cls, piece))
    order = rng.permutation(len(clipped))
    coverage = _coverage(fov_area, bounds) if len(view.poses) else np.zeros((0, 2))
    return Perception(tuple(clipped[i] for i in order), coverage)
