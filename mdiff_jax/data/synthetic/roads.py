"""Road networks for synthetic scenes: straight roads, curves, four-way signalised intersections and on-ramp merges.

A network is a set of *sections*. A section is a reference line sampled every ~0.5 m with parallel lane *slots* at
fixed lateral offsets that share its station (arc length along the reference), so vehicles on parallel lanes
compare positions by station alone and a lane change is a change of lateral offset at constant station. Slot 0 is the
leftmost lane; offsets are positive to the left of the direction of travel (right-hand traffic: a carriageway's lanes
lie right of its reference line). Intersections add single-slot *connector* sections (the turning paths, with a
traffic light per approach); pedestrians walk along single-slot *walkway* sections of their own. *Links* join the end
of a slot to a slot of another section (at a station, so an on-ramp can join the side of a main road).

Every road and connector slot is cut into lane *segments* of 25-45 m at stations shared by the parallel slots (one
roadblock per station range), the unit that the scene's ``lanes`` and ``sim_lane_*`` arrays describe.

Builders take a numpy Generator and return a :class:`RoadNetwork` with the ego's planned route; all world geometry is
in one arbitrary planar frame (metres), which the scene assembly later re-expresses in the ego frame.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from mdiff_jax.data.synthetic import clock, geometry

SECTION_SPACING = 0.5  # m between reference-line samples
KMH = 1.0 / 3.6
# Posted limits the builders draw from, by road class (m/s).
URBAN_LIMITS = np.array([30, 40, 50, 60]) * KMH
ARTERIAL_LIMITS = np.array([50, 60, 70, 80]) * KMH
HIGHWAY_LIMITS = np.array([70, 80, 90]) * KMH
UNKNOWN_LIMIT_PROBABILITY = 0.15
# World extent a route must cover ahead of the ego's first position: the ego can drive at up to ~1.3x the limit for
# the warm-up, the 2 s past and the 15 s future.
ROUTE_SPEED_MARGIN = 1.35


class RoadType(enum.IntEnum):
    """``meta_road_type`` values."""

    STRAIGHT = 0
    CURVE = 1
    INTERSECTION = 2
    MERGE = 3


class SectionKind(enum.IntEnum):
    ROAD = 0
    CONNECTOR = 1  # a turning path inside an intersection
    WALKWAY = 2  # a pedestrian's path (sidewalk and crosswalk), not a lane


class Light(enum.IntEnum):
    """Traffic-light states (the ``sim_traffic_light`` codes and the lane one-hot channel order)."""

    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3


class Maneuver(enum.IntEnum):
    """``meta_ego_maneuver``: what the ego's route asks of it (the driver may add lane changes of its own)."""

    KEEP_LANE = 0
    LANE_CHANGE_LEFT = 1
    LANE_CHANGE_RIGHT = 2
    TURN_LEFT = 3
    GO_STRAIGHT = 4  # through an intersection
    TURN_RIGHT = 5
    MERGE_IN = 6  # from an on-ramp into the main road
    LANE_END = 7  # the ego's lane ends (lane drop or work zone): a forced lane change


@dataclasses.dataclass
class Section:
    """A reference line with parallel lane slots (see the module docstring).

    Attributes:
      points: [Q, 2] reference points, equally spaced by arc length (``spacing`` <= 0.5 m).
      heading: [Q] unwrapped tangent heading.
      curvature: [Q] signed curvature of the reference line.
      slot_offset: [S] lateral offset of each slot's centre line (positive left).
      slot_width: [S] lane widths.
      slot_start, slot_end: [S] station range over which each slot exists (a lane may start or end inside).
      speed_limit: [2] limits before / after ``limit_change`` (m/s; the value drivers obey).
      limit_known: [2] whether the map publishes each limit (False -> ``lanes_has_speed_limit`` False).
      limit_change: station where the second limit starts (inf: never).
      kind: a :class:`SectionKind`.
      light: traffic-light controller id (connectors of a signalised approach), -1 for none.
      arm: for intersection sections, the arm the section lies on; for connectors, their approach arm (-1 otherwise).
      breaks: sorted stations cutting the slots into lane segments, including 0 and the length.
    """

    points: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    slot_offset: np.ndarray
    slot_width: np.ndarray
    slot_start: np.ndarray
    slot_end: np.ndarray
    speed_limit: np.ndarray
    limit_known: np.ndarray
    limit_change: float = np.inf
    kind: int = SectionKind.ROAD
    light: int = -1
    arm: int = -1
    breaks: np.ndarray | None = None

    def __post_init__(self):
        # Points are equally spaced, so one step gives the spacing and the length.
        self.spacing = float(np.linalg.norm(self.points[1] - self.points[0]))
        self.length = float((len(self.points) - 1) * self.spacing)

    @property
    def num_slots(self) -> int:
        return len(self.slot_offset)

    def pose(self, station, offset=0.0):
        """World position [..., 2] and heading [...] at stations along the reference, shifted laterally by offset."""
        station = np.asarray(station, np.float64)
        position = station / self.spacing
        i0 = np.minimum(np.maximum(np.floor(position).astype(np.int64), 0), len(self.points) - 2)
        frac = position - i0
        xy = self.points.take(i0, axis=0) * (1 - frac[..., None]) + self.points.take(i0 + 1, axis=0) * frac[..., None]
        heading = self.heading.take(i0) * (1 - frac) + self.heading.take(i0 + 1) * frac
        offset = np.asarray(offset)
        out = np.empty(np.broadcast_shapes(xy.shape, offset.shape + (2,)))
        out[..., 0], out[..., 1] = xy[..., 0] + offset * -np.sin(heading), xy[..., 1] + offset * np.cos(heading)
        return out, heading

    def limit_at(self, station):
        """Speed limit (m/s) and whether the map publishes it, at stations."""
        after = np.asarray(station) >= self.limit_change
        return self.speed_limit[after.astype(int)], self.limit_known[after.astype(int)]


@dataclasses.dataclass(frozen=True)
class Link:
    """The end of ``from_slot`` of ``from_section`` continues in ``to_slot`` of ``to_section`` at ``to_station``."""

    from_section: int
    from_slot: int
    to_section: int
    to_slot: int
    to_station: float = 0.0


@dataclasses.dataclass(frozen=True)
class RouteStep:
    """One section of a route: enter at ``entry_station`` in ``entry_slot``, leave at ``exit_station``.

    ``exit_slot`` is the slot the route must be in when it leaves (the slot its next link starts from), -1 if any.
    """

    section: int
    entry_slot: int
    entry_station: float
    exit_slot: int
    exit_station: float


@dataclasses.dataclass
class PedestrianRoute:
    """A walkway section and, if the route crosses the road, its crosswalk and the stations where it is on it."""

    section: int
    crosswalk: int = -1
    crosswalk_entry: float = np.nan
    crosswalk_exit: float = np.nan


@dataclasses.dataclass
class LightSchedule:
    """Fixed-time split phasing: each approach in turn gets green, then yellow, then an all-red clearance.

    Split phasing means no two approaches ever have green together, so turning and through movements never cross
    within a phase; the all-red interval lets vehicles that entered on yellow clear the box.
    """

    order: np.ndarray  # approach arm ids in phase order
    green: np.ndarray  # seconds of green per phase
    yellow: float
    all_red: float
    offset: float  # seconds into the cycle at simulation time 0

    def states(self, num_steps: int, dt: float) -> np.ndarray:
        """Light state per approach arm [num_arms, num_steps] int8 (:class:`Light` codes)."""
        phase_length = self.green + self.yellow + self.all_red
        phase_start = np.concatenate([[0.0], np.cumsum(phase_length)[:-1]])
        t = (np.arange(num_steps) * dt + self.offset) % phase_length.sum()
        into = t[None, :] - phase_start[:, None]
        states = np.full((len(self.order), num_steps), Light.RED, np.int8)
        states[(into >= 0) & (into < self.green[:, None] + self.yellow)] = Light.YELLOW
        states[(into >= 0) & (into < self.green[:, None])] = Light.GREEN
        by_arm = np.empty_like(states)
        by_arm[self.order] = states
        return by_arm


@dataclasses.dataclass
class EgoPlan:
    """The ego's route and start, fixed by the builder so every road type produces its characteristic manoeuvre."""

    route: list[RouteStep]
    maneuver: int
    desire_slot: int = -1  # a lane the driver wants to reach on its first section (-1: none) ...
    desire_time: float = np.inf  # ... from this simulation time (s) on


@dataclasses.dataclass
class RoadNetwork:
    """A scene's map, signals and the spots where parked vehicles and static objects stand."""

    road_type: int
    sections: list[Section]
    links: list[Link]
    ego: EgoPlan
    urban: bool
    crosswalks: list[np.ndarray] = dataclasses.field(default_factory=list)  # [4, 2] road-part polygons
    intersection: np.ndarray | None = None  # [V, 2] junction polygon
    lights: LightSchedule | None = None
    pedestrian_routes: list[PedestrianRoute] = dataclasses.field(default_factory=list)
    parking_spots: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))  # x, y, heading
    shoulder_spots: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    cone_spots: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))  # inside closed lanes

    def links_from(self, section: int) -> list[Link]:
        return [link for link in self.links if link.from_section == section]

    def has_predecessor(self, section: int, slot: int) -> bool:
        return any(link.to_section == section and link.to_slot == slot for link in self.links)


# ----------------------------------------------------------------------------------------------------------------
# Section construction helpers.


def section_from_polyline(points: np.ndarray, **fields) -> Section:
    """A section whose reference line is ``points`` resampled every <= 0.5 m.

    Points are equally spaced, so headings are averages of neighbouring segment directions and curvature is their
    central difference over the spacing.
    """
    points = geometry.resample_polyline_by_spacing(points, SECTION_SPACING)
    step = np.diff(points, axis=0)
    segment = geometry.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    heading = np.concatenate([segment[:1], 0.5 * (segment[:-1] + segment[1:]), segment[-1:]])
    spacing = float(np.hypot(*step[0]))
    curvature = np.zeros_like(heading)
    curvature[1:-1] = (heading[2:] - heading[:-2]) / (2 * spacing)
    curvature[0], curvature[-1] = curvature[1], curvature[-2]
    return Section(points=points, heading=heading, curvature=curvature, **fields)


def polyline_from_curvature(start: np.ndarray, heading: float, curvature: np.ndarray, step: float) -> np.ndarray:
    """Integrates a curvature profile (one value per ``step`` of arc length) into a polyline."""
    headings = heading + np.concatenate([[0.0], np.cumsum(curvature[:-1]) * step])
    steps = np.stack([np.cos(headings), np.sin(headings)], axis=-1) * step
    return start + np.concatenate([np.zeros((1, 2)), np.cumsum(steps[:-1], axis=0)])


def rounded_path(waypoints: np.ndarray, radius: float) -> np.ndarray:
    """A polyline through ``waypoints`` with each interior corner replaced by a smooth curve of about ``radius``."""
    pieces = [waypoints[:1]]
    for i in range(1, len(waypoints) - 1):
        before, corner, after = waypoints[i - 1], waypoints[i], waypoints[i + 1]
        d_in, d_out = corner - before, after - corner
        r = min(radius, 0.45 * np.linalg.norm(d_in), 0.45 * np.linalg.norm(d_out))
        u_in, u_out = d_in / np.linalg.norm(d_in), d_out / np.linalg.norm(d_out)
        curve = geometry.smooth_connector(
            corner - r * u_in, np.arctan2(u_in[1], u_in[0]), corner + r * u_out, np.arctan2(u_out[1], u_out[0]), 30
        )
        pieces.append(curve)
    pieces.append(waypoints[-1:])
    return np.concatenate(pieces)


def draw_limit(rng: np.random.Generator, choices: np.ndarray) -> tuple[float, bool]:
    return float(rng.choice(choices)), bool(rng.random() >= UNKNOWN_LIMIT_PROBABILITY)


def segment_breaks(rng: np.random.Generator, length: float, must_cut=(), mean_length: float = 35.0) -> np.ndarray:
    """Stations cutting a section into lane segments of 25-45 m (scaled by mean_length), always cutting must_cut."""
    cuts = [0.0, length]
    s = 0.0
    while True:
        s += rng.uniform(0.7, 1.3) * mean_length
        if s > length - 0.5 * mean_length:
            break
        cuts.append(s)
    cuts += [c for c in must_cut if 0.0 < c < length]
    cuts = np.sort(np.round(np.asarray(cuts), 3))
    cuts = cuts[np.concatenate([[True], cuts[1:] != cuts[:-1]])]  # np.unique, without its overhead
    # Drop slivers next to forced cuts (a 1 m lane segment carries no information).
    keep = np.concatenate([[True], np.diff(cuts) > 4.0])
    keep[-1] = True
    cuts = cuts[keep]
    if len(cuts) >= 3 and cuts[-1] - cuts[-2] <= 4.0:
        cuts = np.delete(cuts, -2)
    return cuts


@dataclasses.dataclass
class CarriagewaySpec:
    """Lane layout and limits of one direction of a road."""

    num_lanes: int
    lane_width: float
    median: float  # distance from the reference line to the inner lane edge
    limits: tuple[float, float]
    limits_known: tuple[bool, bool]
    limit_change: float = np.inf


def carriageway(rng, reference: np.ndarray, spec: CarriagewaySpec, kind=SectionKind.ROAD, must_cut=(), **fields):
    """One direction of travel along ``reference`` with ``spec.num_lanes`` lanes to its right."""
    j = np.arange(spec.num_lanes)
    section = section_from_polyline(
        reference,
        slot_offset=-(spec.median + (j + 0.5) * spec.lane_width),
        slot_width=np.full(spec.num_lanes, spec.lane_width),
        slot_start=np.zeros(spec.num_lanes),
        slot_end=np.zeros(spec.num_lanes),
        speed_limit=np.asarray(spec.limits, np.float64),
        limit_known=np.asarray(spec.limits_known, bool),
        limit_change=spec.limit_change,
        kind=kind,
        **fields,
    )
    section.slot_end[:] = section.length
    section.breaks = segment_breaks(rng, section.length, tuple(must_cut) + (spec.limit_change,))
    return section


def edge_offset(spec: CarriagewaySpec) -> float:
    """Lateral offset of a carriageway's outer (right) edge from its reference line (negative)."""
    return -(spec.median + spec.num_lanes * spec.lane_width)


def draw_carriageway(rng, num_lanes, lane_width, median, limit_choices, allow_change: bool, length: float):
    limit, known = draw_limit(rng, limit_choices)
    limits, knowns, change = (limit, limit), (known, known), np.inf
    if allow_change and rng.random() < 0.25:
        other, other_known = draw_limit(rng, limit_choices[limit_choices != limit])
        limits, knowns, change = (limit, other), (known, other_known), float(rng.uniform(0.35, 0.7) * length)
    return CarriagewaySpec(num_lanes, lane_width, median, limits, knowns, change)


def route_length_needed(limit: float) -> float:
    """Distance a route must extend past the ego's start to cover the whole simulated log (see ROUTE_SPEED_MARGIN)."""
    return ROUTE_SPEED_MARGIN * max(limit, 8.0) * clock.SIM_DURATION + 60.0


def place_along(rng, section: Section, offset: float, count: int, lo: float, hi: float, min_spacing: float, avoid=()):
    """Up to ``count`` poses [n, 3] beside a section at stations in [lo, hi], spaced and away from ``avoid``."""
    stations = []
    for _ in range(4 * count):
        if len(stations) == count:
            break
        s = rng.uniform(lo, hi)
        if all(abs(s - t) > min_spacing for t in stations) and all(abs(s - a) > 12.0 for a in avoid):
            stations.append(s)
    if not stations:
        return np.zeros((0, 3))
    xy, heading = section.pose(np.sort(stations), offset)
    return np.concatenate([xy, heading[:, None]], axis=-1)


# ----------------------------------------------------------------------------------------------------------------
# Builders.


def _two_way_road(rng, reference, forward: CarriagewaySpec, backward: CarriagewaySpec, must_cut=()):
    fwd = carriageway(rng, reference, forward, must_cut=must_cut)
    bwd = carriageway(rng, reference[::-1], backward, must_cut=tuple(fwd.length - c for c in must_cut))
    return fwd, bwd


def _lane_count(rng, choices, probabilities) -> int:
    return int(rng.choice(choices, p=probabilities))


def _roadside(rng, network: RoadNetwork, sections_specs, lo: float, avoid=()):
    """Parked vehicles (urban) and shoulder objects beside the outer edge of the given carriageways."""
    parking, shoulder = [], []
    for section, spec in sections_specs:
        hi = section.length - 20.0
        if network.urban and rng.random() < 0.5:
            parking.append(
                place_along(rng, section, edge_offset(spec) - 1.25, int(rng.integers(1, 4)), lo, hi, 8.0, avoid)
            )
        if rng.random() < 0.5:
            shoulder.append(place_along(rng, section, edge_offset(spec) - 0.9, int(rng.integers(1, 3)), lo, hi, 10.0))
    if parking:
        network.parking_spots = np.concatenate(parking)
    if shoulder:
        network.shoulder_spots = np.concatenate(shoulder)


def _sidewalk_offset(spec: CarriagewaySpec) -> float:
    return edge_offset(spec) - 4.0  # clear of a 2.5 m parking strip, even for pedestrians keeping right


def _miter_offset(waypoints: np.ndarray, offset: float) -> np.ndarray:
    """Waypoints of the polyline shifted ``offset`` to the left of each leg (miter joins at the corners)."""
    legs = np.diff(waypoints, axis=0)
    legs /= np.linalg.norm(legs, axis=1, keepdims=True)
    normals = np.stack([-legs[:, 1], legs[:, 0]], axis=1)
    corner = (normals[:-1] + normals[1:]) / (1.0 + np.sum(normals[:-1] * normals[1:], axis=1, keepdims=True))
    return waypoints + offset * np.concatenate([normals[:1], corner, normals[-1:]])


def _walkway(rng, network: RoadNetwork, waypoints: np.ndarray, crosswalk: int = -1, corner_radius: float = 0.0) -> None:
    """Adds a pedestrian route along ``waypoints``; finds where it is on the crosswalk polygon, if any.

    Pedestrians keep right by a random 0.3-1.0 m, so people walking towards each other pass instead of overlapping.
    The offset is applied to the legs before corners are rounded (offsetting a rounded corner by more than its
    radius would fold the path over itself).
    """
    shifted = _miter_offset(waypoints, -rng.uniform(0.3, 1.0))
    points = rounded_path(shifted, corner_radius) if corner_radius > 0 else shifted
    section = section_from_polyline(
        points,
        slot_offset=np.zeros(1),
        slot_width=np.full(1, 1.5),
        slot_start=np.zeros(1),
        slot_end=np.zeros(1),
        speed_limit=np.zeros(2),
        limit_known=np.zeros(2, bool),
        kind=SectionKind.WALKWAY,
    )
    section.slot_end[:] = section.length
    section.breaks = np.array([0.0, section.length])
    route = PedestrianRoute(section=len(network.sections))
    if crosswalk >= 0:
        inside = geometry.point_in_polygon(section.points, network.crosswalks[crosswalk])
        if inside.any():
            stations = np.flatnonzero(inside) * section.spacing
            route = PedestrianRoute(route.section, crosswalk, float(stations[0]) - 0.3, float(stations[-1]) + 0.3)
    network.sections.append(section)
    network.pedestrian_routes.append(route)


def _straight_or_curve_pedestrians(rng, network, fwd: Section, spec_f, spec_b, crossing_station, count: int):
    """Walkers on both sidewalks; if there is a mid-block crosswalk, some of them cross it."""
    side_offsets = (_sidewalk_offset(spec_f), -_sidewalk_offset(spec_b))
    for _ in range(count):
        side = int(rng.integers(2))
        y_from = side_offsets[side]
        if crossing_station is not None and rng.random() < 0.6:
            s_c = crossing_station
            start = s_c + rng.choice([-1, 1]) * rng.uniform(5.0, 35.0)
            end = s_c + rng.choice([-1, 1]) * rng.uniform(8.0, 40.0)
            y_to = side_offsets[1 - side]
            stations = np.array([start, s_c, s_c, end])
            offsets = np.array([y_from, y_from, y_to, y_to])
            waypoints = fwd.pose(np.clip(stations, 1.0, fwd.length - 1.0), offsets)[0]
            _walkway(rng, network, waypoints, crosswalk=0, corner_radius=2.0)
        else:
            a, b = np.sort(rng.uniform(5.0, fwd.length - 5.0, size=2))
            if b - a < 20.0:
                continue
            s = np.linspace(a, b, max(3, int((b - a) / 2)))
            if rng.random() < 0.5:
                s = s[::-1]
            _walkway(rng, network, fwd.pose(s, np.full_like(s, y_from))[0])


def build_straight_or_curve(rng: np.random.Generator, curved: bool) -> RoadNetwork:
    """A two-way road, straight or with one or two smooth bends, optional lane drop / work zone and crosswalk.

    The ego starts 150 m from the road's start on the forward carriageway; the road extends far enough ahead for the
    whole log.
    """
    num_lanes = _lane_count(rng, (1, 2, 3), (0.3, 0.45, 0.25) if not curved else (0.45, 0.55, 0.0))
    lane_width = rng.uniform(3.2, 3.8)
    median = 0.0 if rng.random() < 0.6 else rng.uniform(0.3, 1.5)
    limit_class = (URBAN_LIMITS, ARTERIAL_LIMITS, HIGHWAY_LIMITS)[int(rng.choice(3, p=(0.4, 0.4, 0.2)))]
    urban = bool(limit_class.max() <= URBAN_LIMITS.max() and num_lanes <= 2)
    ego_start = 150.0
    length = ego_start + route_length_needed(limit_class.max())
    forward = draw_carriageway(rng, num_lanes, lane_width, median, limit_class, True, length)
    backward = draw_carriageway(rng, num_lanes, lane_width, median, limit_class, True, length)

    step = SECTION_SPACING
    stations = np.arange(0.0, length + step, step)
    curvature = np.zeros_like(stations)
    if curved:
        # Raised-cosine curvature bumps: continuous curvature (bounded lateral jerk), radius 45-250 m.
        centre = ego_start + rng.uniform(40.0, 220.0)
        for _ in range(int(rng.integers(1, 3))):
            half = rng.uniform(30.0, 90.0)
            peak = rng.choice([-1, 1]) * rng.uniform(1 / 250, 1 / 45)
            inside = np.abs(stations - centre) < half
            curvature[inside] += peak * 0.5 * (1 + np.cos(np.pi * (stations[inside] - centre) / half))
            centre += 2 * half + rng.uniform(10.0, 80.0)
    reference = polyline_from_curvature(np.zeros(2), 0.0, curvature, step)

    # Lane drop or work zone: the forward carriageway's outer lane ends ahead of the ego (in a work zone, where the
    # cones start: the closed stretch is not drivable, so it is not mapped as lane either).
    lane_end = None
    if num_lanes >= 2 and rng.random() < 0.3:
        lane_end = ego_start + rng.uniform(60.0, 220.0)
    crossing = None
    if urban and not curved and rng.random() < 0.5:
        crossing = ego_start + rng.uniform(30.0, 160.0)
    fwd, bwd = _two_way_road(rng, reference, forward, backward, must_cut=() if lane_end is None else (lane_end,))

    ego_slot = int(rng.integers(num_lanes))
    maneuver, desire_slot, desire_time = Maneuver.KEEP_LANE, -1, np.inf
    network = RoadNetwork(
        road_type=RoadType.CURVE if curved else RoadType.STRAIGHT,
        sections=[fwd, bwd],
        links=[],
        ego=None,
        urban=urban,
    )
    if lane_end is not None:
        fwd.slot_end[-1] = lane_end
        if rng.random() < 0.5:  # work zone: cones close the rest of the lane for a stretch
            closed = np.arange(lane_end + 3.0, lane_end + 3.0 + 6.0 * int(rng.integers(3, 6)), 6.0)
            xy, heading = fwd.pose(closed, fwd.slot_offset[-1])
            network.cone_spots = np.concatenate([xy, heading[:, None]], axis=-1)
        if rng.random() < 0.5:
            ego_slot = num_lanes - 1
            maneuver = Maneuver.LANE_END
    if maneuver == Maneuver.KEEP_LANE and num_lanes >= 2 and rng.random() < 0.35:
        desire_slot = ego_slot + (-1 if ego_slot > 0 and (ego_slot == num_lanes - 1 or rng.random() < 0.5) else 1)
        desire_time = rng.uniform(3.0, 12.0)
        maneuver = Maneuver.LANE_CHANGE_LEFT if desire_slot < ego_slot else Maneuver.LANE_CHANGE_RIGHT
        if lane_end is not None and desire_slot == num_lanes - 1:
            desire_slot, desire_time, maneuver = -1, np.inf, Maneuver.KEEP_LANE
    network.ego = EgoPlan(
        route=[RouteStep(0, ego_slot, ego_start, -1, fwd.length)],
        maneuver=maneuver,
        desire_slot=desire_slot,
        desire_time=desire_time,
    )

    if crossing is not None:  # a 3 m strip across both carriageways (the backward lanes lie left of fwd's line)
        corners_s = np.array([crossing - 1.5, crossing + 1.5, crossing + 1.5, crossing - 1.5])
        right, left = edge_offset(forward) - 0.3, -edge_offset(backward) + 0.3
        network.crosswalks.append(fwd.pose(corners_s, np.array([right, right, left, left]))[0])
    avoid = () if crossing is None else (crossing, fwd.length - crossing)
    _roadside(rng, network, ((fwd, forward), (bwd, backward)), 20.0, avoid)
    if network.urban:
        _straight_or_curve_pedestrians(rng, network, fwd, forward, backward, crossing, int(rng.integers(0, 7)))
    return network


# From an approach (heading into the centre), each movement's exit arm is this many arms on (arms are
# counter-clockwise, so the arm to the left is one back).
_INTERSECTION_ARM_STEPS = {Maneuver.TURN_LEFT: -1, Maneuver.GO_STRAIGHT: 2, Maneuver.TURN_RIGHT: 1}


@dataclasses.dataclass
class _IntersectionLayout:
    """The random choices that shape a four-way intersection, drawn before any section is built."""

    num_lanes: int  # each way, on every arm
    lane_width: float
    with_crosswalks: bool
    box: float  # stop-line distance from the centre
    arm_limits: list  # (speed limit, known) per arm
    ego_distance: float  # the ego starts this far before its stop line
    maneuver: Maneuver  # the ego's
    rotation: float
    arm_angles: np.ndarray
    arm_lengths: np.ndarray


def _intersection_layout(rng: np.random.Generator) -> _IntersectionLayout:
    """Lanes, crosswalks, limits, the ego's start and manoeuvre, and the arms' directions and lengths."""
    num_lanes = _lane_count(rng, (1, 2), (0.45, 0.55))
    lane_width = rng.uniform(3.2, 3.7)
    with_crosswalks = rng.random() < 0.6
    box = num_lanes * lane_width + 5.0 + (4.0 if with_crosswalks else 0.0)
    limit_choices = URBAN_LIMITS
    arm_limits = [draw_limit(rng, limit_choices) for _ in range(4)]
    ego_distance = rng.uniform(15.0, 140.0)
    maneuver = Maneuver(rng.choice([Maneuver.TURN_LEFT, Maneuver.GO_STRAIGHT, Maneuver.TURN_RIGHT], p=(0.3, 0.4, 0.3)))
    ego_exit = _INTERSECTION_ARM_STEPS[maneuver] % 4
    rotation = rng.uniform(-np.pi, np.pi)
    arm_angles = rotation + np.arange(4) * np.pi / 2 + rng.uniform(-0.08, 0.08, size=4)
    # Arms are as long as the ego needs (its approach and exit) and 170 m otherwise, to keep the map small.
    arm_lengths = np.full(4, 170.0)
    arm_lengths[0] = max(ego_distance + 150.0, 180.0)
    arm_lengths[ego_exit] = max(170.0, box + route_length_needed(max(lim for lim, _ in arm_limits)) - ego_distance)
    return _IntersectionLayout(num_lanes, lane_width, with_crosswalks, box, arm_limits, ego_distance, maneuver,
                               rotation, arm_angles, arm_lengths)


def _intersection_arms(rng, network: RoadNetwork, layout: _IntersectionLayout) -> tuple[list, list, list]:
    """Adds every arm's two carriageways, from its outer end to the stop line and back.

    Returns (inbound section per arm, outbound section per arm, carriageway spec per arm).
    """
    inbound, outbound, specs = [], [], []
    for k in range(4):
        u = np.array([np.cos(layout.arm_angles[k]), np.sin(layout.arm_angles[k])])
        radii = np.array([layout.arm_lengths[k], layout.box])
        axis_line = radii[:, None] * u
        limit, known = layout.arm_limits[k]
        spec = CarriagewaySpec(layout.num_lanes, layout.lane_width, 0.0, (limit, limit), (known, known))
        fwd, bwd = _two_way_road(rng, axis_line, spec, spec)
        fwd.arm = bwd.arm = k
        inbound.append(len(network.sections))
        network.sections.append(fwd)
        outbound.append(len(network.sections))
        network.sections.append(bwd)
        specs.append(spec)
    return inbound, outbound, specs


def _connector(layout: _IntersectionLayout, sec_in: Section, j_in: int, arm_in: int, sec_out: Section, j_out: int,
               arm_out: int) -> Section:
    """The one-lane connector from lane j_in at the stop line of ``sec_in`` to lane j_out at the start of ``sec_out``.

    It is signalised by its approach's light, at the lower of the two arms' limits (known only if both are).
    """
    start, h0 = sec_in.pose(sec_in.length, sec_in.slot_offset[j_in])
    end, h1 = sec_out.pose(0.0, sec_out.slot_offset[j_out])
    curve = geometry.smooth_connector(start, float(h0), end, float(h1))
    limit_in, known_in = layout.arm_limits[arm_in]
    limit_out, known_out = layout.arm_limits[arm_out]
    limit = min(limit_in, limit_out)
    connector = section_from_polyline(
        curve,
        slot_offset=np.zeros(1),
        slot_width=np.full(1, layout.lane_width),
        slot_start=np.zeros(1),
        slot_end=np.zeros(1),
        speed_limit=np.array([limit, limit]),
        limit_known=np.array([known_in and known_out] * 2),
        kind=SectionKind.CONNECTOR,
        light=arm_in,
        arm=arm_in,
    )
    connector.slot_end[:] = connector.length
    connector.breaks = np.array([0.0, connector.length])
    return connector


def _intersection_connectors(network: RoadNetwork, layout: _IntersectionLayout, inbound: list, outbound: list) -> dict:
    """Adds the connectors of every movement from every approach (lanes as :func:`build_intersection` says), linked.

    Returns {(arm, movement, entry slot): (connector, exit arm, exit slot)}.
    """
    num_lanes = layout.num_lanes
    connector_of = {}
    for a in range(4):
        for movement, arm_step in _INTERSECTION_ARM_STEPS.items():
            e = (a + arm_step) % 4
            if movement == Maneuver.TURN_LEFT:
                slot_pairs = [(0, 0)]
            elif movement == Maneuver.TURN_RIGHT:
                slot_pairs = [(num_lanes - 1, num_lanes - 1)]
            else:
                slot_pairs = [(j, j) for j in range(num_lanes)]
            for j_in, j_out in slot_pairs:
                sec_in, sec_out = network.sections[inbound[a]], network.sections[outbound[e]]
                connector = _connector(layout, sec_in, j_in, a, sec_out, j_out, e)
                index = len(network.sections)
                network.sections.append(connector)
                network.links.append(Link(inbound[a], j_in, index, 0))
                network.links.append(Link(index, 0, outbound[e], j_out))
                connector_of[(a, movement, j_in)] = (index, e, j_out)
    return connector_of


def _intersection_lights(rng: np.random.Generator) -> LightSchedule:
    """One phase per approach in a random order, with random greens and cycle offset."""
    green = rng.uniform(7.0, 14.0, size=4)
    return LightSchedule(
        order=np.roll(np.arange(4), -int(rng.integers(4))),
        green=green,
        yellow=3.0,
        all_red=2.5,
        offset=rng.uniform(0.0, green.sum() + 4 * 5.5),
    )


def _intersection_ego(rng, network: RoadNetwork, layout: _IntersectionLayout, inbound: list, outbound: list,
                      connector_of: dict) -> EgoPlan:
    """The ego's plan: arm 0, its movement, one of the lanes that movement leaves from."""
    maneuver, ego_distance = layout.maneuver, layout.ego_distance
    candidates = [key for key in connector_of if key[0] == 0 and key[1] == maneuver]
    _, _, j_in = candidates[int(rng.integers(len(candidates)))]
    connector, e, j_out = connector_of[(0, maneuver, j_in)]
    sec_in = network.sections[inbound[0]]
    return EgoPlan(
        route=[
            RouteStep(inbound[0], j_in, sec_in.length - ego_distance, j_in, sec_in.length),
            RouteStep(connector, 0, 0.0, 0, network.sections[connector].length),
            RouteStep(outbound[e], j_out, 0.0, -1, network.sections[outbound[e]].length),
        ],
        maneuver=maneuver,
    )


def _intersection_crosswalks(network: RoadNetwork, layout: _IntersectionLayout) -> None:
    """A 3 m crosswalk across every arm, just outside the stop lines."""
    for k in range(4):
        u = np.array([np.cos(layout.arm_angles[k]), np.sin(layout.arm_angles[k])])
        n = np.array([-u[1], u[0]])
        half = layout.num_lanes * layout.lane_width + 0.3
        r0, r1 = layout.box - 3.5, layout.box - 0.5
        corners = [r0 * u + half * n, r1 * u + half * n, r1 * u - half * n, r0 * u - half * n]
        network.crosswalks.append(np.array(corners))


def build_intersection(rng: np.random.Generator) -> RoadNetwork:
    """A signalised four-way intersection with left, straight and right connectors from every approach.

    Arms have one or two lanes each way. Left turns leave from the leftmost lane into the leftmost exit lane, right
    turns from the rightmost lane, straight movements from every lane into the same lane. The ego approaches from
    arm 0 and turns left, goes straight or turns right.
    """
    layout = _intersection_layout(rng)
    box = layout.box
    network = RoadNetwork(RoadType.INTERSECTION, [], [], ego=None, urban=True)
    inbound, outbound, specs = _intersection_arms(rng, network, layout)
    connector_of = _intersection_connectors(network, layout, inbound, outbound)
    network.lights = _intersection_lights(rng)
    corners = [box * np.array([np.cos(t), np.sin(t)]) * np.sqrt(2)
               for t in layout.rotation + np.pi / 4 + np.arange(4) * np.pi / 2]
    network.intersection = np.array(corners)
    network.ego = _intersection_ego(rng, network, layout, inbound, outbound, connector_of)
    if layout.with_crosswalks:
        _intersection_crosswalks(network, layout)
    half_road = layout.num_lanes * layout.lane_width
    _intersection_pedestrians(rng, network, layout.arm_angles, box, half_road, layout.with_crosswalks)
    _roadside(
        rng,
        network,
        [(network.sections[i], specs[k]) for k, i in enumerate(outbound)]
        + [(network.sections[i], specs[k]) for k, i in enumerate(inbound)],
        25.0,
    )
    # Keep parked vehicles away from the junction (they would stand in the turning paths).
    for name in ("parking_spots", "shoulder_spots"):
        spots = getattr(network, name)
        setattr(network, name, spots[np.linalg.norm(spots[:, :2], axis=-1) > box + 20.0])
    return network


def _intersection_pedestrians(rng, network, arm_angles, box, half_road, with_crosswalks):
    sidewalk = half_road + 4.0
    for _ in range(int(rng.integers(0, 9))):
        k = int(rng.integers(4))
        u = np.array([np.cos(arm_angles[k]), np.sin(arm_angles[k])])
        n = np.array([-u[1], u[0]])
        side = rng.choice([-1.0, 1.0])
        if with_crosswalks and rng.random() < 0.6:
            r_cross = box - 2.0
            r_from, r_to = r_cross + rng.uniform(4.0, 35.0), r_cross + rng.uniform(8.0, 40.0)
            waypoints = np.array(
                [r_from * u + side * sidewalk * n, r_cross * u + side * sidewalk * n,
                 r_cross * u - side * sidewalk * n, r_to * u - side * sidewalk * n]
            )
            _walkway(rng, network, waypoints, crosswalk=k, corner_radius=2.0)
        else:
            r = np.sort(rng.uniform(box + 2.0, box + 60.0, size=2))
            if r[1] - r[0] < 15.0:
                continue
            if rng.random() < 0.5:
                r = r[::-1]
            radii = np.linspace(r[0], r[1], 10)
            _walkway(rng, network, radii[:, None] * u + side * sidewalk * n)


def build_merge(rng: np.random.Generator) -> RoadNetwork:
    """A two-way main road with an on-ramp joining an acceleration lane on the right of the forward carriageway.

    Ramp vehicles drive into the acceleration lane and must change into the main road's outer lane before it ends.
    The ego starts on the ramp (half the scenes) or on the main road upstream of the merge.
    """
    num_lanes = _lane_count(rng, (2, 3), (0.6, 0.4))
    lane_width = rng.uniform(3.4, 3.8)
    median = rng.uniform(0.5, 2.0)
    limit_choices = (ARTERIAL_LIMITS, HIGHWAY_LIMITS)[int(rng.integers(2))]
    ego_on_ramp = rng.random() < 0.5
    ramp_limit, ramp_known = draw_limit(rng, URBAN_LIMITS[URBAN_LIMITS > 10])
    ramp_length = rng.uniform(110.0, 170.0)  # along the ramp reference, before the join
    merge_start = 150.0 + rng.uniform(50.0, 150.0)
    accel_length = rng.uniform(90.0, 170.0)
    length = merge_start + route_length_needed(limit_choices.max()) + 40.0
    forward = draw_carriageway(rng, num_lanes, lane_width, median, limit_choices, False, length)
    backward = draw_carriageway(rng, num_lanes, lane_width, median, limit_choices, False, length)
    reference = np.array([[0.0, 0.0], [length, 0.0]])
    merge_end = merge_start + accel_length
    fwd, bwd = _two_way_road(rng, reference, forward, backward, must_cut=(merge_start, merge_end))
    # The acceleration lane: one more slot outside the forward carriageway, existing over [merge_start, merge_end].
    accel_offset = fwd.slot_offset[-1] - lane_width
    fwd.slot_offset = np.append(fwd.slot_offset, accel_offset)
    fwd.slot_width = np.append(fwd.slot_width, lane_width)
    fwd.slot_start = np.append(fwd.slot_start, merge_start)
    fwd.slot_end = np.append(fwd.slot_end, merge_end)

    join, join_heading = fwd.pose(merge_start, accel_offset)
    # The ramp approaches from the right at an angle (heading turned left of the main road), then bends parallel.
    ramp_heading = float(join_heading) + rng.uniform(0.12, 0.25)
    direction = np.array([np.cos(ramp_heading), np.sin(ramp_heading)])
    bend_start = join - (ramp_length - 50.0) * direction
    lead_in = bend_start - 50.0 * direction
    curve = geometry.smooth_connector(bend_start, ramp_heading, join, float(join_heading))
    ramp_points = np.concatenate([np.linspace(lead_in, bend_start, 20)[:-1], curve])
    ramp = section_from_polyline(
        ramp_points,
        slot_offset=np.zeros(1),
        slot_width=np.full(1, lane_width),
        slot_start=np.zeros(1),
        slot_end=np.zeros(1),
        speed_limit=np.array([ramp_limit, ramp_limit]),
        limit_known=np.array([ramp_known, ramp_known]),
    )
    ramp.slot_end[:] = ramp.length
    ramp.breaks = segment_breaks(rng, ramp.length)

    network = RoadNetwork(RoadType.MERGE, [fwd, bwd, ramp], [Link(2, 0, 0, num_lanes, merge_start)], None, urban=False)
    if ego_on_ramp:
        route = [
            RouteStep(2, 0, max(5.0, ramp.length - rng.uniform(40.0, 110.0)), 0, ramp.length),
            RouteStep(0, num_lanes, merge_start, -1, fwd.length),
        ]
        maneuver = Maneuver.MERGE_IN
    else:
        slot = num_lanes - 1 if rng.random() < 0.6 else int(rng.integers(num_lanes - 1))
        route = [RouteStep(0, slot, 150.0, -1, fwd.length)]
        maneuver = Maneuver.KEEP_LANE
    network.ego = EgoPlan(route=route, maneuver=maneuver)
    _roadside(rng, network, ((bwd, backward),), 20.0)
    return network


BUILDERS = {
    RoadType.STRAIGHT: lambda rng: build_straight_or_curve(rng, curved=False),
    RoadType.CURVE: lambda rng: build_straight_or_curve(rng, curved=True),
    RoadType.INTERSECTION: build_intersection,
    RoadType.MERGE: build_merge,
}
ROAD_TYPE_PROBABILITIES = np.array([0.3, 0.2, 0.35, 0.15])


def build_network(rng: np.random.Generator, road_type: int | None = None) -> RoadNetwork:
    """Draws a road type (unless given) and builds its network."""
    if road_type is None:
        road_type = int(rng.choice(len(BUILDERS), p=ROAD_TYPE_PROBABILITIES))
    return BUILDERS[RoadType(road_type)](rng)


def _turns(section: Section) -> bool:
    """Whether a connector turns (heading change over 30 degrees) rather than going straight through."""
    return abs(section.heading[-1] - section.heading[0]) > np.pi / 6


def sample_route(rng, network: RoadNetwork, section: int, slot: int, station: float, max_steps: int,
                 straight_only: bool = False) -> list[RouteStep]:
    """A random route from a lane position: follow links (mostly ones leaving the current slot) until a sink.

    ``straight_only`` keeps long vehicles out of turning connectors (their front overhang would sweep the
    neighbouring lanes at these tight urban corners).
    """
    route = []
    while len(route) < max_steps:
        outgoing = [link for link in network.links_from(section) if network.sections[section].slot_end[link.from_slot] > station + 1.0]
        if straight_only:
            outgoing = [link for link in outgoing if not _turns(network.sections[link.to_section])] or outgoing
        if not outgoing or len(route) == max_steps - 1:
            route.append(RouteStep(section, slot, station, -1, network.sections[section].length))
            break
        same = [link for link in outgoing if link.from_slot == slot]
        pool = same if same and rng.random() < 0.85 else outgoing
        link = pool[int(rng.integers(len(pool)))]
        route.append(RouteStep(section, slot, station, link.from_slot, network.sections[section].slot_end[link.from_slot]))
        section, slot, station = link.to_section, link.to_slot, link.to_station
    return route
