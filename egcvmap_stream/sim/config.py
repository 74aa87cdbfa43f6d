"""Configuration of the simulator: frozen dataclasses, every parameter with its unit and typical value.

Defaults describe a mid-range crowdsourced fleet with camera-based perception and
consumer GNSS in a dense city: single trips are individually usable but miss, cut and
shift elements by decimetres to a metre, as real onboard map outputs do.

Road layouts follow right-hand traffic (vehicles keep right, roundabouts run
counter-clockwise), as in the cities of the reference dataset.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from egcvmap_stream.domain import Condition, TileExtent

#: Procedural layout families; each scene records the one it was drawn from.
LAYOUT_FAMILIES: tuple[str, ...] = (
    "straight",  # one straight road across the tile, optionally a mid-block crossing
    "curve",  # one road bending with a 35-150 m radius, optionally a mid-block crossing
    "t_junction",  # three arms, a through road and a perpendicular stem
    "crossroads",  # four arms at right angles (+-6 deg), main road and side road
    "skewed_junction",  # three or four arms at oblique angles (Y and X shapes), curved arms
    "roundabout",  # ring road around a central island with three or four arms
    "multi_road",  # a divided arterial with parallel service roads behind green belts
    "staggered_junction",  # two T-junctions 32-45 m apart, stems on opposite sides
)
#: Families drawn only when named (``--families``): adding one to the default set would
#: change the family of every existing scene.
OPT_IN_FAMILIES: tuple[str, ...] = (
    "arterial",  # a long curved multi-lane road (4-7 dividers), medians, lane drops, a junction it crosses
)
#: Every family a scene may be drawn from.
ALL_FAMILIES: tuple[str, ...] = LAYOUT_FAMILIES + OPT_IN_FAMILIES

#: Kinds of map change a scene may undergo.
CHANGE_KINDS: tuple[str, ...] = (
    "divider_shifted",  # one lane divider repainted about 1.2 m sideways
    "divider_removed",  # one lane divider removed (lanes merged)
    "crosswalk_added",  # a new crosswalk painted across a road
    "crosswalk_removed",  # a crosswalk removed
    "stop_line_moved",  # a stop line moved 2-5 m back from the junction
)


class Fleet(enum.StrEnum):
    """Who drives a scene's trips."""

    CROWDSOURCED = "crowdsourced"  # each trip a different vehicle, own calibration error
    EGO = "ego"  # every trip the same vehicle: its calibration error never averages out


@dataclass(frozen=True, slots=True)
class LayoutConfig:
    """Road geometry drawn for each scene (uniform ranges ``(low, high)``)."""

    lanes_per_direction: tuple[int, int] = (1, 4)  # lanes each way, inclusive
    lane_width_m: tuple[float, float] = (2.8, 3.8)  # per road; urban lanes 3.0-3.5 m
    median_prob: float = 0.35  # chance a two-way road with >= 2 lanes each way has a raised median
    median_width_m: tuple[float, float] = (0.8, 6.0)  # kerb-to-kerb width of a raised median
    one_way_prob: float = 0.1  # chance a minor road is one-way
    crosswalk_prob: float = 0.85  # chance each junction approach has a crosswalk
    midblock_crosswalk_prob: float = 0.35  # chance a road without junctions has a crossing
    lane_drop_prob: float = 0.3  # chance a road without junctions drops (or adds) an outer lane
    taper_length_m: tuple[float, float] = (20.0, 40.0)  # length of the edge-line taper
    turn_bay_prob: float = 0.3  # chance a junction approach widens by one (turn) lane before the stop line
    guide_line_prob: float = 0.2  # chance an approach with >= 2 lanes has left-turn guide lines
    crosswalk_depth_m: tuple[float, float] = (3.0, 6.0)  # along the road
    split_crosswalk_prob: float = 0.5  # a crosswalk over a >= 2 m median is two polygons
    stop_line_gap_m: tuple[float, float] = (1.0, 3.0)  # stop line behind the crosswalk's edge
    corner_clearance_m: tuple[float, float] = (2.0, 8.0)  # kerb radius room before a junction mouth
    max_centre_offset_m: float = 14.0  # junction / road offset from the tile centre, each axis
    curve_radius_m: tuple[float, float] = (35.0, 150.0)  # centreline radius of curved roads
    roundabout_radius_m: tuple[float, float] = (9.0, 16.0)  # radius of the ring's centreline
    road_edges_as_dividers: bool = True  # painted edge lines count as lane dividers (see markings)


@dataclass(frozen=True, slots=True)
class FovConfig:
    """What a vehicle sees from each pose of its route (vehicle frame: x ahead, y left)."""

    ahead_m: float = 25.0  # detection range ahead of the vehicle
    behind_m: float = 25.0  # range behind (rear and side cameras, temporal accumulation)
    side_m: float = 15.0  # lateral range to either side
    pose_step_m: float = 2.0  # spacing of the poses the route is observed from
    occlusions_per_trip: float = 0.8  # Poisson mean of occluders (parked truck, bus ahead)
    occlusion_length_m: tuple[float, float] = (10.0, 40.0)  # stretch of route an occluder lasts
    occlusion_side_near_m: float = 3.0  # a side occluder hides everything beyond this lateral distance
    occlusion_ahead_half_angle_deg: float = 20.0  # a lead vehicle hides this cone ahead
    partial_route_prob: float = 0.15  # chance a trip starts or ends inside the area (parking, upload cut)


@dataclass(frozen=True, slots=True)
class ErrorConfig:
    """Perception and localisation errors of a trip (normal conditions).

    Systematic (calibration) errors belong to a *vehicle* and are shared by all its trips;
    pose errors belong to a *trip*; noise to each observed point.
    """

    calib_lateral_sigma_m: float = 0.15  # camera-to-vehicle lateral offset, typical 0.05-0.3
    calib_longitudinal_sigma_m: float = 0.3  # longitudinal offset (time sync, pitch), 0.1-0.5
    calib_yaw_sigma_deg: float = 0.3  # camera yaw misalignment, 0.1-0.5 deg
    calib_outlier_prob: float = 0.08  # share of badly calibrated vehicles
    calib_outlier_scale: float = 3.0  # their error multiplier
    vehicle_quality_sigma: float = 0.3  # lognormal spread of a vehicle's sensor quality (noise, FP, misses)
    gnss_sigma_m: float = 0.45  # constant GNSS bias per axis for one trip, 0.3-1 m
    gross_pose_error_prob: float = 0.03  # share of trips with a wrong fix (multipath, wrong lane)
    gross_pose_error_m: tuple[float, float] = (2.0, 5.0)  # its size
    gnss_drift_m: float = 0.2  # amplitude of slow bias drift along the route
    gnss_drift_wavelength_m: tuple[float, float] = (60.0, 200.0)  # drift wavelength range
    heading_sigma_deg: float = 0.35  # trip heading error, 0.2-0.5 deg
    noise_smooth_sigma_m: float = 0.08  # low-frequency wobble along an element, 0.05-0.15
    noise_smooth_wavelength_m: tuple[float, float] = (6.0, 25.0)  # its wavelengths
    noise_white_sigma_m: float = 0.03  # per-vertex jitter, 0.02-0.05
    noise_range_gain: float = 0.04  # noise grows by this fraction per metre of range
    recall_lane_divider: float = 0.9  # chance a visible lane divider is detected
    recall_stop_line: float = 0.8  # stop lines are short and worn
    recall_crosswalk: float = 0.85
    fp_dividers_per_trip: float = 0.5  # Poisson mean: tar seams, shadows, old paint (2-10 m)
    fp_stop_lines_per_trip: float = 0.15  # phantom stop lines (shadows of poles, speed bumps)
    fp_crosswalks_per_trip: float = 0.03  # phantom crosswalks (road-surface patterns)
    fragments_per_100m: float = 1.2  # Poisson rate of gaps cut into long lines
    fragment_gap_m: tuple[float, float] = (1.0, 6.0)  # length of each gap
    truncation_max_m: float = 3.0  # each observed end trimmed by up to this much
    truncation_min_m: float = 0.0  # ... and by at least this much (paint fading towards its ends)
    min_piece_m: float = 2.0  # shorter observed pieces are discarded
    confusion_prob: float = 0.02  # class confusion (crosswalk edge as stop line, stop line as divider)
    crosswalk_corner_sigma_m: float = 0.2  # corner jitter of perceived crosswalk polygons
    crosswalk_depth_sigma: float = 0.1  # relative error of a crosswalk's depth
    vertex_spacing_m: tuple[float, float] = (1.0, 3.0)  # per-trip spacing of output vertices
    vertex_spacing_jitter: float = 0.0  # each vertex step varies by up to this share of the spacing
    range_scale_sigma: float = 0.0  # per-trip scale error of perceived distances (lane spacing), 0.01-0.02
    fp_parallel_per_trip: float = 0.0  # Poisson mean: false lines along a divider (kerbs, seams)
    fp_parallel_offset_m: tuple[float, float] = (3.0, 4.0)  # their lateral distance from that divider
    site_gnss_sigma_m: float = 0.15  # location-bound GNSS bias (urban canyon) shared by every trip
    wear_beta: tuple[float, float] = (1.2, 8.0)  # Beta(a, b) paint wear per marking, mean ~0.13; a=0: none
    clutter_per_scene: float = 1.5  # Poisson mean of persistent non-map paint (old lines, tar seams)
    clutter_visibility: tuple[float, float] = (0.15, 0.5)  # chance a trip detects one such item


@dataclass(frozen=True, slots=True)
class ConditionEffect:
    """How a condition scales the normal-condition errors."""

    noise_scale: float = 1.0  # multiplies every noise sigma
    recall_scale: float = 1.0  # multiplies every recall
    fp_scale: float = 1.0  # multiplies every false-positive rate
    range_scale: float = 1.0  # multiplies the detection ranges ahead/behind/side
    fragment_scale: float = 1.0  # multiplies the fragmentation rate


@dataclass(frozen=True, slots=True)
class ConditionEffects:
    """Per-condition effects; night is worst (short headlight range, glare, low contrast)."""

    normal: ConditionEffect = ConditionEffect()
    rain: ConditionEffect = ConditionEffect(1.4, 0.88, 1.8, 0.9, 1.5)
    night: ConditionEffect = ConditionEffect(1.7, 0.8, 2.2, 0.8, 1.8)

    def of(self, condition: Condition) -> ConditionEffect:
        if condition is Condition.RAIN:
            return self.rain
        if condition is Condition.NIGHT:
            return self.night
        return self.normal


@dataclass(frozen=True, slots=True)
class ChangeConfig:
    """A map change during a scene: trips from ``at_trip`` on see the changed map."""

    at_trip: int | None = None  # trip index of the change; None: the map never changes
    kinds: tuple[str, ...] = CHANGE_KINDS  # kinds drawn from (uniformly, among those possible)
    shift_m: float = 1.2  # lateral shift of a shifted divider
    stop_line_move_m: tuple[float, float] = (2.0, 5.0)  # how far a stop line moves back
    remnant_visibility: float = 0.25  # removed or moved paint stays faintly visible; 0: erased cleanly


@dataclass(frozen=True, slots=True)
class SimConfig:
    """One single-tile scene: layout, trips and errors.

    Scene ``seed`` alone determines its output for a given config (see ``simulate_scene``).
    """

    n_trips: int = 10
    condition: Condition = Condition.NORMAL  # every trip's condition, unless condition_weights is set
    condition_weights: tuple[float, float, float] | None = None  # (normal, rain, night): draw per trip
    fleet: Fleet = Fleet.CROWDSOURCED
    families: tuple[str, ...] = LAYOUT_FAMILIES
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    fov: FovConfig = field(default_factory=FovConfig)
    errors: ErrorConfig = field(default_factory=ErrorConfig)
    conditions: ConditionEffects = field(default_factory=ConditionEffects)
    change: ChangeConfig = field(default_factory=ChangeConfig)
    extent: TileExtent = field(default_factory=TileExtent)
    ego_route_repeat_prob: float = 0.6  # an ego vehicle re-drives one of its earlier routes
    start_ns: int = 1_735_689_600_000_000_000  # 2025-01-01T00:00Z, first possible capture time
    trip_interval_h: tuple[float, float] = (2.0, 30.0)  # time between consecutive trips
    noise: str = "standard"  # the perception-noise model these errors came from (sim.noise)
    n_vehicles: int | None = None  # crowdsourced trips drawn from this many vehicles; None: one each

    def __post_init__(self) -> None:
        unknown = [f for f in self.families if f not in ALL_FAMILIES]
        if unknown or not self.families:
            raise ValueError(f"families must be a non-empty subset of {ALL_FAMILIES}, got {unknown}")
        bad = [k for k in self.change.kinds if k not in CHANGE_KINDS]
        if bad or not self.change.kinds:
            raise ValueError(f"change kinds must be a non-empty subset of {CHANGE_KINDS}, got {bad}")
        if self.n_trips < 1:
            raise ValueError("n_trips must be >= 1")
        if self.condition_weights is not None and (
            len(self.condition_weights) != 3
            or min(self.condition_weights) < 0
            or sum(self.condition_weights) <= 0
        ):
            raise ValueError("condition_weights must be three non-negative weights, not all zero")
        if self.change.at_trip is not None and not 0 < self.change.at_trip < self.n_trips:
            raise ValueError("change.at_trip must lie in 1..n_trips-1")
        if self.n_vehicles is not None and self.n_vehicles < 1:
            raise ValueError("n_vehicles must be >= 1")


@dataclass(frozen=True, slots=True)
class DistrictConfig:
    """A geo-referenced multi-tile area with a timeline of trips from a fleet."""

    centre_lon: float = 121.47  # the district's centre tile contains this point (Shanghai)
    centre_lat: float = 31.23
    tiles_x: int = 3  # z19 tiles east-west (odd: the centre tile in the middle)
    tiles_y: int = 3  # z19 tiles north-south
    n_trips: int = 150
    n_vehicles: int = 40  # fleet size; each trip draws a vehicle
    duration_h: float = 72.0  # the timeline's span
    condition_weights: tuple[float, float, float] = (0.7, 0.15, 0.15)  # trip shares: normal, rain, night
    change_at_fraction: float | None = 0.5  # map change after this share of the timeline; None: none
    change_kinds: tuple[str, ...] = CHANGE_KINDS
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    fov: FovConfig = field(default_factory=FovConfig)
    errors: ErrorConfig = field(default_factory=ErrorConfig)
    conditions: ConditionEffects = field(default_factory=ConditionEffects)
    start_ns: int = 1_735_689_600_000_000_000  # 2025-01-01T00:00Z

    def __post_init__(self) -> None:
        if self.tiles_x < 1 or self.tiles_y < 1 or self.n_trips < 1 or self.n_vehicles < 1:
            raise ValueError("tiles_x, tiles_y, n_trips and n_vehicles must be >= 1")
        if (
            len(self.condition_weights) != 3
            or min(self.condition_weights) < 0
            or sum(self.condition_weights) <= 0
        ):
            raise ValueError("condition_weights must be three non-negative weights, not all zero")
        if self.duration_h <= 0:
            raise ValueError("duration_h must be > 0")
        bad = [k for k in self.change_kinds if k not in CHANGE_KINDS]
        if bad or not self.change_kinds:
            raise ValueError(f"change kinds must be a non-empty subset of {CHANGE_KINDS}, got {bad}")
