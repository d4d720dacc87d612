"""Traffic for synthetic scenes: who is on the road, and a batched microscopic simulation of how they move.

**Road users** (the ego, other vehicles, cyclists) move along routes of sections (``roads.RouteStep``) with their
rear axle (so a long vehicle's tail tracks inside a turn, as it should). Their state is a route coordinate p (metres
of station travelled since the route's start), a speed v = dp/dt, an acceleration and a lane: a slot of the current
section, or a lane change in progress (a quintic blend of the lateral offset over a station interval). Longitudinal
control is the Intelligent Driver Model (IDM) against the nearest of

- the leader: the nearest road user ahead whose section lies on the follower's route and who overlaps its lane
  laterally (with p mapped onto the follower's route through the shared section stations); a lane changer occupies
  both lanes from the start of its change;
- the stop line of a signalised connector while its light is red, yellow (if the driver chose to stop: comfortable
  for its style, or unable to clear before red), or while a vehicle from another approach still occupies a crossing
  connector (vehicles never enter a blocked box);
- an occupied crosswalk (a pedestrian has started crossing);
- the end of a lane that the driver must leave (a lane drop, an acceleration lane, the wrong lane for its turn);
- a driver claiming its lane before a forced lane change, if yielding to it is comfortable (zipper merging);

with the desired speed from the driver's style, the posted limit and a curvature limit, each anticipated with a
comfortable deceleration; fixed obstacles are never braked for harder than the constant deceleration that stops in
time. The IDM command passes through a first-order lag and a jerk limit (both style parameters, relaxed when braking
must be firm). Lane changes are mandatory (lane ends, turn lanes), scripted (an intent drawn with the scene) or for
overtaking a slow leader, and start only when MOBIL's safety criterion holds for the changer and its new follower.
The full pairwise search runs at 5 Hz; in between, drivers re-measure the gap to the leader they have.

**Pedestrians** walk their own walkway sections; one that reaches a crosswalk waits at the kerb until every
approaching vehicle is either past it or can still stop comfortably, then crosses while vehicles wait.

**Parked vehicles and static objects** stand still beside the lanes (or inside a closed lane) and take no part.

Every scene's randomness is drawn up front from its own generator, so the batched simulation (numpy over scenes and
agents, a Python loop over 0.1 s steps) gives each scene the same result whatever batch it runs in.
"""

from __future__ import annotations

import dataclasses
import enum
import typing

import numpy as np

from mdiff_jax.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WHEELBASE, EGO_WIDTH  # noqa: F401

from mdiff_jax.data.synthetic import drivers, geometry, roads
from mdiff_jax.data.synthetic.clock import DT, LOG_FUTURE_STEPS, LOG_PAST_STEPS, SIM_DURATION, WARMUP_STEPS
from mdiff_jax.data.synthetic.roads import Light, SectionKind


ROAD_USER_CAPACITY = 32  # simulated vehicles + cyclists per scene, the ego included (row 0)
INFLOW_RESERVE = 8  # of which kept for vehicles entering at the world's edges during the simulation
PEDESTRIAN_CAPACITY = 10
PARKED_CAPACITY = 6
STATIC_OBJECT_CAPACITY = 8
ROUTE_STEPS = 4  # sections per route at most
STOP_LINES = 2  # signalised stop lines per route at most
CAP_SPACING = 2.0  # m between samples of a road user's desired-speed profile (interpolated linearly)

EMERGENCY_DECEL = 7.0  # m/s^2, the hardest braking any driver applies
FIRM_JERK = 10.0  # m/s^3, how fast braking builds up when the IDM asks for more than comfortable ...
EMERGENCY_JERK = 25.0  # ... and when it asks for 2 m/s^2 more than that
LATERAL_MARGIN = 0.25  # m of extra lateral clearance for counting another road user as being in one's lane
MIN_LANE_CHANGE_LENGTH = 20.0  # m of station: lane changes are never sharper than ~17 degrees ...
MIN_FORCED_LANE_CHANGE_LENGTH = 8.0  # ... except when a lane ends or the route needs another lane (>= 1.5 lengths)
LANE_END_STOP_MARGIN = 4.0  # m short of its lane's end where a driver waits for a gap to merge
MIN_LANE_CHANGE_TIME = 1.5  # s: a change shorter than this at the current speed waits (the driver slows first)
ANNOUNCE_DISTANCE = 30.0  # m before a forced lane change's deadline from which the driver claims the next lane
MIN_OVERTAKE_SPEED = 4.0  # m/s: below this, drivers only change lanes when they must
BOX_LOOKAHEAD = 25.0  # m: vehicles closer than this to their stop line check that the box is clear
DILEMMA_DECEL = 6.0  # m/s^2: a driver who cannot clear a yellow before red stops if this suffices
CROSSWALK_STOP_DECEL = 3.0  # m/s^2 a pedestrian assumes vehicles can brake with

# The ego's bumpers from its reference point, the rear axle (mdiff_jax.constants).
EGO_FRONT = EGO_LENGTH / 2 + EGO_REAR_AXLE_TO_CENTER  # rear axle -> front bumper
EGO_REAR = EGO_LENGTH / 2 - EGO_REAR_AXLE_TO_CENTER  # rear axle -> rear bumper

PEDESTRIAN_ACCEL, PEDESTRIAN_DECEL = 1.0, 1.5


class AgentType(enum.IntEnum):
    """``sim_agent_type`` values; the first three are the neighbour one-hot order."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    STATIC = 3


LONG_VEHICLE = 7.0  # m: trucks and buses longer than this only go straight through intersections
# Rear bumper -> rear axle as a share of the length (road users follow their route with the rear axle).
REAR_OVERHANG = {AgentType.VEHICLE: 0.22, AgentType.BICYCLE: 0.3}


class StaticType(enum.IntEnum):
    """``sim_agent_static_type`` values, the ``static_objects`` one-hot order."""

    CZONE_SIGN = 0
    BARRIER = 1
    TRAFFIC_CONE = 2
    GENERIC = 3


STATIC_SIZES = {  # (width, length) ranges
    StaticType.CZONE_SIGN: ((0.4, 0.6), (0.4, 0.6)),
    StaticType.BARRIER: ((0.4, 0.7), (1.5, 2.5)),
    StaticType.TRAFFIC_CONE: ((0.3, 0.45), (0.3, 0.45)),
    StaticType.GENERIC: ((0.4, 1.2), (0.4, 1.5)),
}


class Density(enum.IntEnum):
    """``meta_traffic_density`` values."""

    LIGHT = 0
    MEDIUM = 1
    HEAVY = 2


DENSITY_PROBABILITIES = np.array([0.3, 0.45, 0.25])
DENSITY_EXTRA_GAP = np.array([70.0, 30.0, 10.0])  # mean extra spacing between vehicles beyond the IDM gap (m)


# ----------------------------------------------------------------------------------------------------------------
# Vectorised lookups over one network's sections.


class SceneGeometry:
    """One network's sections packed into flat arrays for vectorised pose, curvature and limit lookups."""

    def __init__(self, network: roads.RoadNetwork, max_slots: int = 4):
        sections = network.sections
        self.network = network
        counts = np.array([len(s.points) for s in sections])
        self.base = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.count = counts
        self.spacing = np.array([s.spacing for s in sections])
        self.points = np.concatenate([s.points for s in sections])
        self.heading = np.concatenate([s.heading for s in sections])
        self.curvature = np.concatenate([s.curvature for s in sections])
        self.length = np.array([s.length for s in sections])
        self.kind = np.array([s.kind for s in sections])
        self.light = np.array([s.light for s in sections])
        self.arm = np.array([s.arm for s in sections])
        self.limit = np.array([s.speed_limit for s in sections])
        self.limit_known = np.array([s.limit_known for s in sections])
        self.limit_change = np.array([s.limit_change for s in sections])
        shape = (len(sections), max_slots)
        self.num_slots = np.array([s.num_slots for s in sections])
        self.slot_offset, self.slot_width = np.zeros(shape), np.zeros(shape)
        self.slot_start, self.slot_end = np.full(shape, np.inf), np.full(shape, -np.inf)
        for i, s in enumerate(sections):
            n = s.num_slots
            self.slot_offset[i, :n], self.slot_width[i, :n] = s.slot_offset, s.slot_width
            self.slot_start[i, :n], self.slot_end[i, :n] = s.slot_start, s.slot_end

    def _locate(self, section, station):
        """(flat point index of the sample at or before each station, fraction of the way to the next one)."""
        position = station / self.spacing.take(section)
        i0 = np.minimum(np.maximum(np.floor(position).astype(np.int64), 0), self.count.take(section) - 2)
        return self.base.take(section) + i0, position - i0

    @staticmethod
    def _interpolate(values, index, frac):
        if values.ndim == 2:
            frac = frac[..., None]
        return values.take(index, axis=0) * (1 - frac) + values.take(index + 1, axis=0) * frac

    def pose(self, section, station, offset=0.0):
        """(xy [..., 2], unwrapped heading [...], curvature [...]) at stations, shifted laterally by ``offset``."""
        index, frac = self._locate(section, station)
        heading = self._interpolate(self.heading, index, frac)
        xy = self._interpolate(self.points, index, frac)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
        return xy + np.asarray(offset)[..., None] * normal, heading, self._interpolate(self.curvature, index, frac)

    def curvature_at(self, section, station):
        return self._interpolate(self.curvature, *self._locate(section, station))

    def limit_at(self, section, station):
        after = (np.asarray(station) >= self.limit_change.take(section)).astype(np.int64)
        flat = np.asarray(section) * 2 + after
        return self.limit.reshape(-1).take(flat), self.limit_known.reshape(-1).take(flat)


# ----------------------------------------------------------------------------------------------------------------
# Population: who is in the scene and where they start.


@dataclasses.dataclass
class Population:
    """The agents of one scene before simulation. Road-user row 0 is the ego.

    Road users have per-row arrays (``kind`` :class:`AgentType`, sizes, ``front``/``rear`` extents from the reference
    point (the rear axle), lateral ``bias`` within the lane, ``spawn_step`` / ``queue_prev`` for vehicles entering later,
    ``speed0``, driver ``styles`` and ``params``, ``max_speed``, scripted lane-change intent) and a route each.
    """

    kind: np.ndarray
    width: np.ndarray
    length: np.ndarray
    front: np.ndarray
    rear: np.ndarray
    bias: np.ndarray
    spawn_step: np.ndarray
    queue_prev: np.ndarray
    speed0: np.ndarray
    styles: np.ndarray
    params: dict
    max_speed: np.ndarray
    desire_slot: np.ndarray
    desire_step: np.ndarray
    routes: list
    wander: np.ndarray  # [R, steps] desired-speed multipliers
    pedestrian_routes: list
    pedestrian_speed: np.ndarray  # desired walking speed
    pedestrian_size: np.ndarray  # [P, 2] width, length
    static_pose: np.ndarray  # [S, 3] parked vehicles then objects
    static_size: np.ndarray  # [S, 2]
    static_kind: np.ndarray  # AgentType.VEHICLE (parked) or AgentType.STATIC
    static_type: np.ndarray  # StaticType, -1 for parked vehicles
    density: int


def _vehicle_sizes(rng, count):
    """(width, length) of cars, vans and the odd truck or bus."""
    truck = rng.random(count) < 0.08
    length = np.where(truck, rng.uniform(8.0, 12.0, count), np.clip(rng.normal(4.7, 0.35, count), 3.9, 5.6))
    width = np.where(truck, rng.uniform(2.4, 2.6, count), np.clip(rng.normal(1.9, 0.08, count), 1.7, 2.1))
    return width, length


def _ou_wander(rng, count, steps, amplitude):
    """Slow Ornstein-Uhlenbeck multipliers around 1 (time constant 6 s, unit stationary spread) for desired speeds.

    x_t = decay x_{t-1} + noise_t is x_t = decay^t (x_0 + sum_s noise_s / decay^s): a cumulative sum.
    """
    decay = 1.0 - DT / 6.0
    scale = decay ** np.arange(steps)
    noise = rng.standard_normal((count, steps)) * np.sqrt(1.0 - decay**2)
    noise[:, 0] = rng.standard_normal(count)
    return 1.0 + amplitude[:, None] * scale * np.cumsum(noise / scale, axis=1)


def _lane_speed(geom: SceneGeometry, section, station, ratio):
    limit, _ = geom.limit_at(section, station)
    curvature = geom.curvature_at(section, station)
    return np.minimum(ratio * limit, np.sqrt(2.0 / np.maximum(np.abs(curvature), 1e-4)))


def _initial_stop_station(network: roads.RoadNetwork, section: int, slot: int, light_at_start) -> float:
    """Station where a vehicle in this lane must be able to stop at time 0: a red/yellow light or a lane end."""
    sec = network.sections[section]
    links = [link for link in network.links_from(section) if link.from_slot == slot]
    if not links:
        return sec.slot_end[slot] if sec.slot_end[slot] < sec.length - 0.5 else np.inf
    light = network.sections[links[0].to_section].light
    if light >= 0 and light_at_start[light] != Light.GREEN:
        return sec.slot_end[slot]
    return np.inf


_ROAD_USER_FIELDS = ("kind", "width", "length", "front", "rear", "bias", "speed0", "max_speed", "spawn_step", "queue_prev")


def _road_user(kind, width, length, speed, route, *, bias=0.0, rear=None, max_speed=np.inf, spawn_step=0,
               queue_prev=-1) -> dict:
    """One road-user row (see :class:`Population`).

    The reference point that follows the route is the rear axle, ``rear`` metres ahead of the rear bumper
    (default: a typical overhang for the kind). A box centred on the path would swing its tail sideways in a turn.
    """
    rear = REAR_OVERHANG[kind] * length if rear is None else rear
    return dict(kind=kind, width=width, length=length, front=length - rear, rear=rear, bias=bias, speed0=speed,
                max_speed=max_speed, spawn_step=spawn_step, queue_prev=queue_prev, route=route)


def _lane_bias(rng) -> float:
    """A driver's small habitual offset from the lane centre (m)."""
    return float(np.clip(rng.normal(0.0, 0.12), -0.3, 0.3))


def _ego(rng, network, geom, ego_style, lights0):
    """The ego's row (at the builder's start, rear-axle reference) and its driver (style id, parameters)."""
    styles, params = drivers.sample_styles(rng, 1, ego_style)
    first = network.ego.route[0]
    speed = float(_lane_speed(geom, first.section, first.entry_station, params["desired_speed_ratio"])[0])
    speed *= 0.0 if rng.random() < 0.08 else rng.uniform(0.6, 1.0)
    stop_at = _initial_stop_station(network, first.section, first.entry_slot, lights0)
    speed = min(speed, np.sqrt(2 * 1.5 * max(0.0, stop_at - first.entry_station - EGO_FRONT - 3.0)))
    row = _road_user(AgentType.VEHICLE, EGO_WIDTH, EGO_LENGTH, speed, network.ego.route, rear=EGO_REAR)
    return row, styles[0], {name: value[0] for name, value in params.items()}


def _initial_traffic(rng, network, geom, extra_gap, lights0, ego) -> list[dict]:
    """Vehicles (and a few cyclists on urban roads) filling every road lane, nearest to the ego kept first."""
    first = ego["route"][0]
    ego_xy = geom.pose(first.section, first.entry_station)[0]
    placed = []  # (distance to ego, section, slot, station, speed, width, length)
    for section_id, sec in enumerate(network.sections):
        if sec.kind != SectionKind.ROAD:
            continue
        for slot in range(sec.num_slots):
            stop_at = _initial_stop_station(network, section_id, slot, lights0)
            placed += _fill_lane(rng, geom, section_id, slot, extra_gap, stop_at, first, ego["speed0"], ego_xy)
    placed.sort(key=lambda row: row[0])
    cyclists_wanted = int(rng.integers(1, 3)) if network.urban and rng.random() < 0.4 else 0
    users = []
    for _, section_id, slot, station, speed, width, length in placed[: ROAD_USER_CAPACITY - 1 - INFLOW_RESERVE]:
        sec = network.sections[section_id]
        route = roads.sample_route(rng, network, section_id, slot, station, ROUTE_STEPS, length > LONG_VEHICLE)
        if cyclists_wanted > 0 and slot == sec.num_slots - 1 and sec.slot_end[slot] >= sec.length - 0.5:
            cyclists_wanted -= 1  # cyclists ride near the right edge of the outer lane, at their own top speed
            top = rng.uniform(4.0, 6.5)
            users.append(_road_user(AgentType.BICYCLE, rng.uniform(0.6, 0.8), rng.uniform(1.6, 1.9), min(speed, top),
                                    route, bias=-(sec.slot_width[slot] / 2 - 0.75), max_speed=top))
        else:
            users.append(_road_user(AgentType.VEHICLE, width, length, speed, route, bias=_lane_bias(rng)))
    return users


def _inflow(rng, network, geom, extra_gap, capacity: int) -> list[dict]:
    """Vehicles entering at the world's edges: Poisson arrivals per entry lane, earliest first, up to capacity.

    Arrivals on one entry lane queue behind each other (``queue_prev``) and enter when the lane is clear.
    """
    arrivals = []
    for section_id, sec in enumerate(network.sections):
        if sec.kind != SectionKind.ROAD:
            continue
        for slot in range(sec.num_slots):
            if sec.slot_start[slot] > 0 or network.has_predecessor(section_id, slot):
                continue
            lane_speed = float(_lane_speed(geom, section_id, 0.0, 1.0))
            headway = (extra_gap + 8.0 + 1.2 * lane_speed) / max(lane_speed, 3.0)
            t = rng.exponential(headway)
            while t < SIM_DURATION - 3.0:
                arrivals.append((t, section_id, slot, lane_speed * rng.uniform(0.75, 0.95)))
                t += rng.exponential(headway)
    arrivals = sorted(arrivals)[:capacity]
    widths, lengths = _vehicle_sizes(rng, len(arrivals))
    users, last_on_lane = [], {}
    for n, (t, section_id, slot, speed) in enumerate(arrivals):
        route = roads.sample_route(rng, network, section_id, slot, 0.0, ROUTE_STEPS, lengths[n] > LONG_VEHICLE)
        users.append(_road_user(AgentType.VEHICLE, widths[n], lengths[n], speed, route, bias=_lane_bias(rng),
                                spawn_step=int(round(t / DT)), queue_prev=last_on_lane.get((section_id, slot), -1)))
        last_on_lane[(section_id, slot)] = n  # an index among the arrivals; shifted to a row below
    return users


def _lane_change_intents(rng, network, routes, kind):
    """(desire_slot, desire_step) per road user: the ego's scripted change, and ~12 % of other vehicles' own."""
    count = len(routes)
    desire_slot = np.full(count, -1)
    desire_step = np.full(count, np.iinfo(np.int32).max)
    if network.ego.desire_slot >= 0:
        desire_slot[0], desire_step[0] = network.ego.desire_slot, int(network.ego.desire_time / DT)
    wants_change = (kind == AgentType.VEHICLE) & (rng.random(count) < 0.12)
    wants_change[0] = False  # the ego's intent comes from its road builder
    for i in np.flatnonzero(wants_change):
        step = routes[i][0]
        sec = network.sections[step.section]
        if step.exit_slot < 0 and sec.num_slots >= 2 and sec.kind == SectionKind.ROAD:
            target = step.entry_slot + rng.choice([-1, 1])
            if 0 <= target < sec.num_slots:
                desire_slot[i], desire_step[i] = target, int(rng.uniform(0, SIM_DURATION) / DT)
    return desire_slot, desire_step


def _standing_agents(rng, network):
    """Parked vehicles and static objects: (pose [S, 3], size [S, 2], AgentType [S], StaticType or -1 [S])."""
    parked = network.parking_spots[:PARKED_CAPACITY]
    parked_width, parked_length = _vehicle_sizes(rng, len(parked))
    parked_length = np.minimum(parked_length, 5.4)  # no parked trucks: they would overhang the strip
    shoulder = network.shoulder_spots
    if len(shoulder) and len(parked):  # keep shoulder objects off the parked cars
        shoulder = shoulder[np.min(np.linalg.norm(shoulder[:, None, :2] - parked[None, :, :2], axis=-1), axis=1) > 4.0]
    objects = np.concatenate([network.cone_spots, shoulder])[:STATIC_OBJECT_CAPACITY]
    object_types = np.concatenate([
        np.full(len(network.cone_spots), StaticType.TRAFFIC_CONE),
        rng.choice([StaticType.CZONE_SIGN, StaticType.BARRIER, StaticType.GENERIC], len(shoulder)),
    ]).astype(np.int64)[:STATIC_OBJECT_CAPACITY]
    object_size = np.zeros((len(objects), 2))
    for n, t in enumerate(object_types):
        (w_lo, w_hi), (l_lo, l_hi) = STATIC_SIZES[StaticType(t)]
        object_size[n] = rng.uniform(w_lo, w_hi), rng.uniform(l_lo, l_hi)
    return (
        np.concatenate([parked, objects]).reshape(-1, 3),
        np.concatenate([np.stack([parked_width, parked_length], -1), object_size]).reshape(-1, 2),
        np.array([AgentType.VEHICLE] * len(parked) + [AgentType.STATIC] * len(objects), np.int64),
        np.concatenate([np.full(len(parked), -1), object_types]).astype(np.int64),
    )


def populate(rng: np.random.Generator, network: roads.RoadNetwork, geom: SceneGeometry, ego_style: int | None = None):
    """Places the ego, traffic, pedestrians, parked vehicles and static objects for one scene."""
    density = int(rng.choice(len(Density), p=DENSITY_PROBABILITIES))
    extra_gap = DENSITY_EXTRA_GAP[density]
    lights0 = network.lights.states(1, DT)[:, 0] if network.lights is not None else np.zeros(0)

    ego, ego_style_id, ego_params = _ego(rng, network, geom, ego_style, lights0)
    users = [ego] + _initial_traffic(rng, network, geom, extra_gap, lights0, ego)
    num_initial = len(users)
    inflow = _inflow(rng, network, geom, extra_gap, ROAD_USER_CAPACITY - num_initial)
    for user in inflow:
        user["queue_prev"] = user["queue_prev"] + num_initial if user["queue_prev"] >= 0 else -1
    users += inflow
    rows = {name: np.array([user[name] for user in users]) for name in _ROAD_USER_FIELDS}
    routes = [user["route"] for user in users]

    styles, params = drivers.sample_styles(rng, len(users))
    styles[0] = ego_style_id
    for name in drivers.PARAMETER_NAMES:
        params[name][0] = ego_params[name]
    desire_slot, desire_step = _lane_change_intents(rng, network, routes, rows["kind"])
    wander = _ou_wander(rng, len(users), WARMUP_STEPS + LOG_PAST_STEPS + LOG_FUTURE_STEPS, params["speed_wander"])

    ped_routes = network.pedestrian_routes[:PEDESTRIAN_CAPACITY]
    ped_speed = np.clip(rng.normal(1.3, 0.15, len(ped_routes)), 0.9, 1.7)
    ped_size = rng.uniform(0.5, 0.8, (len(ped_routes), 2))
    static_pose, static_size, static_kind, static_type = _standing_agents(rng, network)
    return Population(
        **rows,
        styles=styles,
        params=params,
        desire_slot=desire_slot,
        desire_step=desire_step,
        routes=routes,
        wander=wander,
        pedestrian_routes=ped_routes,
        pedestrian_speed=ped_speed,
        pedestrian_size=ped_size,
        static_pose=static_pose,
        static_size=static_size,
        static_kind=static_kind,
        static_type=static_type,
        density=density,
    )


def _fill_lane(rng, geom, section, slot, extra_gap, stop_at, ego_step, ego_speed, ego_xy):
    """Vehicles along one lane with IDM-like gaps, none crowding the ego.

    Spacing is drawn from the downstream end: each gap is the lane's car-following gap (2 m + 1.2 s at its
    typical speed) plus an exponential extra of mean ``extra_gap``. Speeds follow the lane (limit, curvature) and
    allow a comfortable stop before ``stop_at``.

    Returns rows (distance to the ego, section, slot, rear-axle station, speed, width, length).
    """
    lo, hi = geom.slot_start[section, slot] + 3.0, min(geom.slot_end[section, slot], geom.length[section]) - 3.0
    if hi - lo < 6.0:
        return []
    typical = float(_lane_speed(geom, np.array(section), np.array((lo + hi) / 2), 0.9))
    base_gap = 2.0 + 1.2 * typical
    count = int(min(64, (hi - lo) / (base_gap + 4.0) + 1))
    width, length = _vehicle_sizes(rng, count)
    gaps = rng.exponential(extra_gap, count) + base_gap
    gaps[0] -= base_gap  # the first vehicle's gap is to the lane end, not to a leader
    front = hi - np.cumsum(gaps) - np.concatenate([[0.0], np.cumsum(length[:-1])])  # front bumpers
    rear = front - length
    keep = rear >= lo
    if ego_step.section == section and ego_step.entry_slot == slot:
        clear_ahead = ego_step.entry_station + EGO_FRONT + 2.0 + 1.5 * ego_speed
        clear_behind = ego_step.entry_station - EGO_REAR - 2.0 - 1.2 * typical
        keep &= (rear > clear_ahead) | (front < clear_behind)
    if not keep.any():
        return []
    front, width, length = front[keep], width[keep], length[keep]
    axle = front - length * (1.0 - REAR_OVERHANG[AgentType.VEHICLE])  # the simulated reference point
    speed = _lane_speed(geom, np.full(len(axle), section), axle, rng.uniform(0.8, 1.0, len(axle)))
    speed = np.minimum(speed, np.sqrt(2 * 1.5 * np.maximum(0.0, stop_at - front - 3.0)))
    xy = geom.pose(np.full(len(axle), section), axle)[0]
    distance = np.linalg.norm(xy - ego_xy, axis=-1)
    return [(float(r), section, slot, float(c), float(v), float(w), float(l))
            for r, c, v, w, l in zip(distance, axle, speed, width, length)]


# ----------------------------------------------------------------------------------------------------------------
# Packing a batch of populations into padded arrays.


def _conflicting_connectors(geom: SceneGeometry) -> np.ndarray:
    """[NS, NS] bool: connectors from different approaches whose paths come within a vehicle width."""
    sections = geom.network.sections
    ns = len(sections)
    conflict = np.zeros((ns, ns), bool)
    connectors = [i for i, s in enumerate(sections) if s.kind == SectionKind.CONNECTOR]
    if not connectors:
        return conflict
    samples = [geometry.resample_polyline_by_spacing(sections[i].points, 1.5) for i in connectors]
    for a, ia in enumerate(connectors):
        # Every later connector from another approach at once: closest sample distance per connector.
        others = [b for b in range(a + 1, len(connectors)) if sections[connectors[b]].arm != sections[ia].arm]
        if not others:
            continue
        points = np.concatenate([samples[b] for b in others])
        starts = np.cumsum([0] + [len(samples[b]) for b in others[:-1]])
        d = np.minimum.reduceat(np.linalg.norm(samples[a][:, None] - points[None], axis=-1).min(axis=0), starts)
        ib = np.array([connectors[b] for b in others])
        conflict[ia, ib] = conflict[ib, ia] = d < 3.0
    return conflict


def _sibling_connectors(network: roads.RoadNetwork) -> dict:
    """{connector: all connectors (itself included) that leave the same lane}."""
    by_lane = {}
    for link in network.links:
        if network.sections[link.to_section].kind == SectionKind.CONNECTOR:
            by_lane.setdefault((link.from_section, link.from_slot), []).append(link.to_section)
    return {c: tuple(group) for group in by_lane.values() for c in group}


def _crosswalk_intervals(geom: SceneGeometry) -> dict:
    """{(section, slot, crosswalk): (first, last) station of the lane centre inside the crosswalk polygon}."""
    network = geom.network
    intervals = {}
    if not network.crosswalks:
        return intervals
    boxes = np.array([[polygon.min(0) - 5.0, polygon.max(0) + 5.0] for polygon in network.crosswalks])
    for i, sec in enumerate(network.sections):
        if sec.kind == SectionKind.WALKWAY:
            continue
        lo, hi = sec.points.min(0), sec.points.max(0)
        near = np.flatnonzero(np.all(hi >= boxes[:, 0], axis=1) & np.all(lo <= boxes[:, 1], axis=1))
        if not len(near):
            continue
        stations = np.arange(len(sec.points)) * sec.spacing
        centres, _ = sec.pose(stations[None, :], sec.slot_offset[:, None])  # [slots, Q, 2]
        for c in near:
            # Candidates: centre points within the polygon's bounding box (no point outside it is inside).
            polygon = network.crosswalks[c]
            in_box = np.all((centres >= polygon.min(0)) & (centres <= polygon.max(0)), axis=-1)
            slots, samples = np.nonzero(in_box)  # every slot's candidates at once, in (slot, station) order
            inside = geometry.point_in_polygon(centres[slots, samples], network.crosswalks[c])
            slots, samples = slots[inside], samples[inside]
            for slot in np.unique(slots):
                here = samples[slots == slot]
                intervals[(i, int(slot), int(c))] = (stations[here[0]], stations[here[-1]])
    return intervals


def _profile_samples(populations: list[Population]) -> int:
    """Samples per desired-speed profile: the longest route's, or as far as any driver can get if that is less."""
    path_lengths = [sum(s.exit_station - s.entry_station for s in r) for pop in populations for r in pop.routes]
    # Beyond what the fastest driver can cover in the simulation the profile is never read (it clamps to its end).
    reach = roads.ROUTE_SPEED_MARGIN * roads.HIGHWAY_LIMITS.max() * SIM_DURATION
    return int(np.ceil(min(max(path_lengths), reach) / CAP_SPACING)) + 2


def _padded_arrays(B: int, NS: int, NC: int, NSLOT: int, QP: int) -> dict:
    """The arrays :func:`pack` fills, holding padding values that the simulation treats as absent or inert."""
    R, P, K = ROAD_USER_CAPACITY, PEDESTRIAN_CAPACITY, ROUTE_STEPS
    total_steps = WARMUP_STEPS + LOG_PAST_STEPS + LOG_FUTURE_STEPS
    f = lambda shape, value=0.0: np.full((B,) + shape, value, np.float64)  # noqa: E731
    i = lambda shape, value=0: np.full((B,) + shape, value, np.int64)  # noqa: E731
    out = dict(
        exists=np.zeros((B, R), bool), kind=i((R,)), width=f((R,)), front=f((R,)), rear=f((R,)), bias=f((R,)),
        spawn_step=i((R,), 10**9), queue_prev=i((R,), -1), speed0=f((R,)), max_speed=f((R,), np.inf),
        desire_slot=i((R,), -1), desire_step=i((R,), 10**9), wander=f((R, total_steps), 1.0),
        route_sec=i((R, K)), route_entry=f((R, K)), route_slot=i((R, K)), route_exit_slot=i((R, K), -1),
        route_exit=f((R, K)), path_start=f((R, K + 1), np.inf), path_length=f((R,)),
        offset_table=f((R, NS), np.nan), planned_d=f((R, NS)), cap=f((R, QP), 0.5),
        stop_p=f((R, STOP_LINES), np.inf), stop_light=i((R, STOP_LINES)), stop_conn=i((R, STOP_LINES)),
        cw_entry=f((R, NC), np.nan), cw_exit=f((R, NC), np.nan),
        slot_offset=f((NS, NSLOT)), slot_width=f((NS, NSLOT)), slot_start=f((NS, NSLOT), np.inf),
        slot_end=f((NS, NSLOT), -np.inf), num_slots=i((NS,)), section_kind=i((NS,), SectionKind.WALKWAY),
        conflict=np.zeros((B, NS, NS), bool), lights=np.full((B, 4, total_steps), Light.UNKNOWN, np.int8),
        ped_exists=np.zeros((B, P), bool), ped_speed=f((P,), 1.0), ped_length=f((P,)), ped_cw=i((P,)),
        ped_cw_entry=f((P,), np.nan), ped_cw_exit=f((P,), np.nan), ped_path_length=f((P,)),
        ped_section=i((P,)),
    )
    out["path_start"][..., 0] = 0.0  # padding rows sit at the start of an empty route
    for name in drivers.PARAMETER_NAMES:
        out[name] = f((R,), 1.0)
    return out


def _pack_road_users(out: dict, b: int, pop: Population) -> None:
    """Scene b's per-road-user rows: sizes, spawning, lane-change intent, speed wander and driver parameters."""
    n = len(pop.routes)
    out["exists"][b, :n] = True
    for name in ("kind", "width", "front", "rear", "bias", "spawn_step", "queue_prev", "speed0", "max_speed",
                 "desire_slot", "desire_step"):
        out[name][b, :n] = getattr(pop, name)
    out["wander"][b, :n] = pop.wander
    for name in drivers.PARAMETER_NAMES:
        out[name][b, :n] = pop.params[name]


def _pack_sections(out: dict, b: int, geom: SceneGeometry) -> None:
    """Scene b's lane slots per section, which connectors conflict, and the light states at every step."""
    total_steps = WARMUP_STEPS + LOG_PAST_STEPS + LOG_FUTURE_STEPS
    ns = len(geom.length)
    out["slot_offset"][b, :ns], out["slot_width"][b, :ns] = geom.slot_offset, geom.slot_width
    out["slot_start"][b, :ns], out["slot_end"][b, :ns] = geom.slot_start, geom.slot_end
    out["num_slots"][b, :ns], out["section_kind"][b, :ns] = geom.num_slots, geom.kind
    out["conflict"][b, :ns, :ns] = _conflicting_connectors(geom)
    if geom.network.lights is not None:
        out["lights"][b] = geom.network.lights.states(total_steps, DT)


def _pack_route(out: dict, b: int, r: int, route: list, bias: float, geom: SceneGeometry, intervals: dict,
                siblings: dict) -> None:
    """Road user r's route in scene b: its steps, where each section lies on it, its stop lines and crosswalks.

    Positions along the route (``path_start``, ``stop_p``, ``cw_entry`` ...) are in route coordinates: metres of
    station travelled since the route's start.
    """
    start, stops = 0.0, 0
    for k, step in enumerate(route):
        out["route_sec"][b, r, k], out["route_entry"][b, r, k] = step.section, step.entry_station
        out["route_slot"][b, r, k], out["route_exit_slot"][b, r, k] = step.entry_slot, step.exit_slot
        out["route_exit"][b, r, k], out["path_start"][b, r, k] = step.exit_station, start
        # Connectors leaving the same lane overlap where they start: a vehicle on a sibling connector
        # counts as being on this route there (so it is followed, not driven into).
        for section in siblings.get(step.section, (step.section,)):
            out["offset_table"][b, r, section] = start - step.entry_station
            out["planned_d"][b, r, section] = geom.slot_offset[step.section, step.entry_slot] + bias
        light = geom.light[step.section]
        if light >= 0 and stops < STOP_LINES:
            out["stop_p"][b, r, stops], out["stop_light"][b, r, stops] = start, light
            out["stop_conn"][b, r, stops] = step.section
            stops += 1
        for c in range(len(geom.network.crosswalks)):
            interval = intervals.get((step.section, step.entry_slot, c))
            if interval is not None and interval[1] > step.entry_station:
                out["cw_entry"][b, r, c] = interval[0] - step.entry_station + start
                out["cw_exit"][b, r, c] = interval[1] - step.entry_station + start
        start += step.exit_station - step.entry_station
    out["path_start"][b, r, len(route)] = start
    out["path_length"][b, r] = start
    out["route_sec"][b, r, len(route):] = route[-1].section  # padding never reached (p < path_length)


def _pack_pedestrians(out: dict, b: int, pop: Population, geom: SceneGeometry) -> None:
    """Scene b's pedestrians: walking speed, size, walkway section and the crosswalk stretch of it (if any)."""
    for q, route in enumerate(pop.pedestrian_routes):
        out["ped_exists"][b, q] = True
        out["ped_speed"][b, q] = pop.pedestrian_speed[q]
        out["ped_length"][b, q] = pop.pedestrian_size[q, 1]
        out["ped_section"][b, q] = route.section
        out["ped_cw"][b, q] = max(route.crosswalk, 0)
        out["ped_cw_entry"][b, q], out["ped_cw_exit"][b, q] = route.crosswalk_entry, route.crosswalk_exit
        out["ped_path_length"][b, q] = geom.length[route.section]


def pack(populations: list[Population], geoms: list[SceneGeometry]) -> dict:
    """Pads a batch of scenes into the arrays :func:`simulate` reads (leading axis = scene)."""
    NS = max(len(g.length) for g in geoms)
    NC = max(1, max(len(g.network.crosswalks) for g in geoms))
    NSLOT = geoms[0].slot_offset.shape[1]
    QP = _profile_samples(populations)
    out = _padded_arrays(len(populations), NS, NC, NSLOT, QP)
    for b, (pop, geom) in enumerate(zip(populations, geoms)):
        _pack_road_users(out, b, pop)
        _pack_sections(out, b, geom)
        intervals = _crosswalk_intervals(geom)
        siblings = _sibling_connectors(geom.network)
        for r, route in enumerate(pop.routes):
            _pack_route(out, b, r, route, pop.bias[r], geom, intervals, siblings)
        out["cap"][b, : len(pop.routes)] = _desired_speed_profiles(pop, geom, out, b, QP)
        _pack_pedestrians(out, b, pop, geom)
    return out


def _desired_speed_profiles(pop: Population, geom: SceneGeometry, packed: dict, b: int, num_samples: int):
    """[R, Q] desired speed (station units) along each road user's route, sampled every CAP_SPACING metres.

    The cap is min(style ratio x limit, the user's top speed, the comfortable curve speed), divided by the lane's
    stretch factor 1 - curvature x offset (speeds are in reference-station units), and then made anticipatory: the
    driver starts slowing for a lower cap ahead at a gentle deceleration (60 % of its comfortable one).
    """
    n = len(pop.routes)
    p = np.arange(num_samples) * CAP_SPACING
    starts = packed["path_start"][b, :n]  # [n, K+1]
    k = (p >= starts[:, 1:2]).astype(np.int64)  # the route step at each sample
    for step in range(2, ROUTE_STEPS):
        k += p >= starts[:, step : step + 1]
    step_index = np.arange(n)[:, None] * ROUTE_STEPS + k  # flat [n, K] index of each sample's route step
    section = packed["route_sec"][b, :n].reshape(-1).take(step_index)
    step_start = starts[:, :ROUTE_STEPS].reshape(-1).take(step_index)
    station = p[None] - step_start + packed["route_entry"][b, :n].reshape(-1).take(step_index)
    station = np.minimum(np.maximum(station, 0.0), geom.length.take(section))
    slot = packed["route_slot"][b, :n].reshape(-1).take(step_index)
    offset = geom.slot_offset.reshape(-1).take(section * geom.slot_offset.shape[1] + slot) + pop.bias[:, None]
    curvature = geom.curvature_at(section, station)
    stretch = np.minimum(np.maximum(1.0 - curvature * offset, 0.5), 1.5)
    lane_curvature = np.abs(curvature) / stretch
    limit, _ = geom.limit_at(section, station)
    cap = np.minimum(pop.params["desired_speed_ratio"][:, None] * limit, pop.max_speed[:, None])
    cap = np.minimum(cap, np.sqrt(pop.params["lateral_accel"][:, None] / np.maximum(lane_curvature, 1e-4)))
    cap = cap / stretch
    decel = 0.6 * pop.params["comfortable_decel"][:, None]
    # v(p)^2 = min over p' >= p of cap(p')^2 + 2 decel (p' - p): a reversed running minimum.
    reach = cap**2 + 2 * decel * p[None]
    reach = np.minimum.accumulate(reach[:, ::-1], axis=1)[:, ::-1]
    return np.sqrt(np.maximum(reach - 2 * decel * p[None], 0.25))


# ----------------------------------------------------------------------------------------------------------------
# The simulation.


class _Gather:
    """Flat-index gathers over a [B, R] batch of scenes x road users (much cheaper than take_along_axis)."""

    def __init__(self, num_scenes: int, num_agents: int):
        self.agent_row = np.arange(num_scenes * num_agents).reshape(num_scenes, num_agents)  # intp, as take wants
        self.scene_row = np.arange(num_scenes)[:, None]

    def agent(self, table: np.ndarray, index: np.ndarray) -> np.ndarray:
        """table[b, r, index[b, r]] for a contiguous [B, R, X] table."""
        return table.reshape(-1).take(self.agent_row * table.shape[-1] + index)

    def scene(self, table: np.ndarray, index: np.ndarray) -> np.ndarray:
        """table[b, index[b, ...]] for a contiguous [B, Y] table."""
        scene_row = self.scene_row.reshape((-1,) + (1,) * (index.ndim - 1))
        return table.reshape(-1).take(scene_row * table.shape[-1] + index)

    def nearest(self, gaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(index, value) of the row minimum of [B, R, R] gaps."""
        index = np.argmin(gaps, axis=2)
        return index, gaps.reshape(-1)[self.agent_row * gaps.shape[-1] + index]


def _connector_occupied(section, station, k, p, dist_stop, active, rear, x, g, section_is_connector):
    """[B, R] the connector each road user occupies, -1 for none.

    A vehicle occupies a connector from the moment its front crosses the stop line until its rear has left the
    connector (a long truck's centre may already be on the exit arm while its tail still blocks the box).
    """
    on_connector = g.scene(section_is_connector, section) > 0
    previous = g.agent(x["route_sec"], np.maximum(k - 1, 0))
    tail_inside = (k > 0) & (g.scene(section_is_connector, previous) > 0) & (station - rear < 0)
    entering = (dist_stop < 0) & (p[..., None] < x["stop_p"])  # front over the line, reference not yet
    entering_connector = _reduce_last(np.maximum, np.where(entering, x["stop_conn"], -1))
    box = np.where(on_connector, section, np.where(tail_inside, previous, entering_connector))
    return np.where(active, box, -1)


def _claims(announce, slot, forced_direction, section, slot_offset, bias, lo, hi, width32, lo_ij, hi_ij, ahead,
            gap_ij, yield_to, num_slots, g):
    """(claimant, gap to it, gap to the current yield_to) [B, R]: the nearest driver ahead claiming one's lane.

    A claimant (``announce``) occupies the span up to the lane it claims; the search runs over the claimants'
    columns of the pairwise arrays only (there are few). With no claimant the claimant is 0 at an infinite gap (as
    an argmin over all-infinite gaps gives); the yield gap is infinite unless ``yield_to`` still claims.
    """
    B, R = announce.shape
    cb, cj = np.nonzero(announce)  # claimants in (scene, row) order
    if not len(cb):
        return np.zeros((B, R), np.int64), np.full((B, R), np.inf), np.full((B, R), np.inf)
    target = np.minimum(np.maximum(slot[cb, cj] + forced_direction[cb, cj], 0), num_slots - 1)
    claim_d = (slot_offset[cb, section[cb, cj] * num_slots + target] + bias[cb, cj]).astype(np.float32)
    claim_lo = np.minimum(lo[cb, cj], claim_d - width32[cb, cj])[:, None]
    claim_hi = np.maximum(hi[cb, cj], claim_d + width32[cb, cj])[:, None]
    claims = (claim_lo < hi_ij[cb, :, cj]) & (claim_hi > lo_ij[cb, :, cj]) & ahead[cb, :, cj]
    claims &= np.arange(R) != cj[:, None]
    gaps = np.where(claims, gap_ij[cb, :, cj], np.inf)  # [claimants, R followers]
    # Per scene, its claimants in layers (ascending row, so the first minimum is the lowest row, as in argmin).
    rank = np.arange(len(cb)) - np.searchsorted(cb, cb)
    layers = np.full((rank.max() + 1, B, R), np.inf, np.float32)
    layers[rank, cb] = gaps
    claimant_row = np.full((rank.max() + 1, B), -1)
    claimant_row[rank, cb] = cj
    claim_gap, claimant = layers[0], claimant_row[0][:, None].repeat(R, axis=1)
    yield_gap = np.where(claimant_row[0][:, None] == yield_to, layers[0], np.inf)
    for layer, rows in zip(layers[1:], claimant_row[1:]):
        nearer = layer < claim_gap
        claim_gap, claimant = np.where(nearer, layer, claim_gap), np.where(nearer, rows[:, None], claimant)
        yield_gap = np.where(rows[:, None] == yield_to, layer, yield_gap)
    claim_gap = claim_gap.astype(np.float64)
    claimant = np.where(np.isfinite(claim_gap), claimant, 0)
    yield_gap = yield_gap.astype(np.float64)
    return claimant, claim_gap, yield_gap


def _reduce_last(op, values: np.ndarray) -> np.ndarray:
    """op.reduce(values, axis=-1) for a short last axis, e.g. np.minimum (numpy's reduction over one is slow)."""
    out = values[..., 0]
    for n in range(1, values.shape[-1]):
        out = op(out, values[..., n])
    return out


def _idm_terms(v, v_lead, gap, s0, headway, sqrt_ab):
    """(s*/s)^2 of the IDM for one obstacle; 0 where the gap is infinite."""
    s_star = s0 + np.maximum(0.0, v * headway + v * (v - v_lead) / (2 * sqrt_ab))
    return np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)


def _time_to_red(lights: np.ndarray) -> np.ndarray:
    """Seconds until each light next shows red (0 while red) at every step, for the yellow decision."""
    time_to_red = np.zeros(lights.shape)
    time_to_red[..., -1] = np.where(lights[..., -1] == Light.RED, 0.0, 1e6)  # "not within the simulation"
    for t in range(lights.shape[-1] - 2, -1, -1):
        time_to_red[..., t] = np.where(lights[..., t] == Light.RED, 0.0, time_to_red[..., t + 1] + DT)
    return time_to_red


class _SignalScenes:
    """The packed tables restricted to the scenes with stop lines (intersections), the only ones their logic needs.

    ``rows`` are those scenes' indices in the batch; every other table here has them as its leading axis.
    """

    def __init__(self, x: dict, NS: int):
        B, R = x["exists"].shape
        lights = x["lights"]
        stop_light_rows = x["stop_light"] * lights.shape[-1]
        time_to_red = _time_to_red(lights)
        conflict_base = x["stop_conn"] * NS
        flat_conflict = x["conflict"].reshape(B, NS * NS).astype(np.int8)
        section_is_connector = (x["section_kind"] == SectionKind.CONNECTOR).astype(np.int8)
        rows = self.rows = np.flatnonzero(np.isfinite(x["stop_p"]).any(axis=(1, 2)))
        self.g = _Gather(len(rows), R)
        self.x = {name: x[name][rows] for name in ("stop_p", "stop_conn", "route_sec", "yellow_stop_decel")}
        self.lights, self.time_to_red = (
            table[rows].reshape(len(rows), lights[0].size) for table in (lights, time_to_red)
        )
        self.stop_light_rows, self.conflict_base = stop_light_rows[rows], conflict_base[rows]
        self.flat_conflict, self.section_is_connector = flat_conflict[rows], section_is_connector[rows]
        self.front, self.rear = x["front"][rows], x["rear"][rows]


class _Batch:
    """The packed arrays of a batch and what the simulation derives from them once (nothing here changes per step)."""

    def __init__(self, x: dict):
        f32 = np.float32
        self.x = x
        B, R = self.B, self.R = x["exists"].shape
        NS, NSLOT = self.NS, self.NSLOT = x["slot_offset"].shape[1:]
        self.QP = x["cap"].shape[-1]
        g = self.g = _Gather(B, R)
        agent_index = np.arange(R)
        self.not_self = ~np.eye(R, dtype=bool)[None]
        # At equal positions the higher row counts as ahead (a 1 mm nudge), so two level vehicles never both lead.
        self.tie_break = np.where(agent_index[None, None, :] > agent_index[None, :, None], 1e-3, 0.0).astype(f32)
        self.half_width = x["width"] / 2
        self.reach = np.maximum(x["front"], x["rear"])  # how far a yawed box can swing out sideways
        # Long vehicles change lanes more gently, even when they must.
        self.min_forced_length = np.maximum(MIN_FORCED_LANE_CHANGE_LENGTH, 1.5 * (x["front"] + x["rear"]))
        self.front, self.rear = x["front"], x["rear"]
        # Pairwise [B, R, R] quantities are float32 (half the memory traffic; centimetre-exact at 1 km).
        self.rear_j = self.rear[:, None, :].astype(f32)
        self.front32, self.rear32 = self.front.astype(f32), self.rear.astype(f32)
        self.lateral_margin = f32(LATERAL_MARGIN)
        self.sqrt_ab = np.sqrt(x["max_accel"] * x["comfortable_decel"])
        self.is_cyclist = x["kind"] == AgentType.BICYCLE
        self.section_is_road = (x["section_kind"] == SectionKind.ROAD).astype(np.int8)
        self.slot_offset, self.slot_start, self.slot_end = (
            x[name].reshape(B, NS * NSLOT) for name in ("slot_offset", "slot_start", "slot_end")
        )
        self.route_tables = {name: np.ascontiguousarray(x[name]) for name in (
            "route_slot", "route_sec", "path_start", "route_entry", "route_exit", "route_exit_slot")}
        self.path_bounds = x["path_start"][..., 1:ROUTE_STEPS]
        # Per (road user i, section s): the offset of s's stations on i's route (NaN: s not on it), and the lateral
        # span i would occupy on s at its planned offset (lo, hi) -- except on i's own section, where the leader
        # search overwrites that entry with i's current span for the step. One row gather [B, R, R, 3] then serves
        # both.
        self.offset32 = x["offset_table"].astype(f32)
        planned32 = x["planned_d"].astype(f32)
        hw_i = self.half_width.astype(f32)[:, :, None] + self.lateral_margin
        self.section_spans = np.stack([self.offset32, planned32 - hw_i, planned32 + hw_i], axis=-1).reshape(-1, 3)
        self.span_values = self.section_spans.reshape(-1)  # flat view: entry e's lo at 3 e + 1, hi at 3 e + 2
        self.planned_lo, self.planned_hi = self.span_values[1::3].copy(), self.span_values[2::3].copy()
        self.pair_rows = (g.agent_row * NS)[:, :, None]
        self.signals = _SignalScenes(x, NS)
        self._crosswalk_tables(x)

    def _crosswalk_tables(self, x: dict) -> None:
        """Each pedestrian's crosswalk, and every road user's entry and exit on it ([B, P, R])."""
        R, NC = self.R, x["cw_entry"].shape[-1]
        self.has_cw = np.isfinite(x["ped_cw_entry"])
        self.ped_cw_onehot = (x["ped_cw"][..., None] == np.arange(NC)) & self.has_cw[..., None]
        ped_rows = x["ped_cw"][..., None]
        rows = np.broadcast_to(ped_rows, ped_rows.shape[:2] + (R,))
        self.cw_entry_q = np.take_along_axis(np.swapaxes(x["cw_entry"], 1, 2), rows, 1)
        self.cw_exit_q = np.take_along_axis(np.swapaxes(x["cw_exit"], 1, 2), rows, 1)
        self.cw_relevant = np.isfinite(self.cw_entry_q)


class _State:
    """What carries over from one step to the next.

    Road users' motion and lane changes in progress, drivers' standing decisions (yellow lights, whom to yield to,
    the leader) and the pedestrians' walking and commitment to cross.
    """

    def __init__(self, x: dict, num_signal_scenes: int):
        B, R = x["exists"].shape
        self.active = x["exists"] & (x["spawn_step"] == 0)
        self.ever_active = self.active.copy()
        self.done = np.zeros((B, R), bool)
        self.p = np.zeros((B, R))
        self.v = np.where(self.active, x["speed0"], 0.0)
        self.a = np.zeros((B, R))
        self.slot = x["route_slot"][..., 0].copy()
        self.k_prev = np.zeros((B, R), np.int64)
        self.lc_active = np.zeros((B, R), bool)
        self.lc_from, self.lc_to, self.lc_s0 = np.zeros((B, R)), np.zeros((B, R)), np.zeros((B, R))
        self.lc_len = np.ones((B, R))
        self.lc_slot = self.slot.copy()
        self.yellow_choice = np.zeros((num_signal_scenes, R, STOP_LINES), np.int8)  # 0 undecided, 1 stop, 2 go
        self.yield_to = np.full((B, R), -1)  # the lane claimant a driver is letting in, -1 for none
        self.leader, self.lead_gap = np.zeros((B, R), np.int64), np.full((B, R), np.inf)
        self.ped_p = np.zeros(x["ped_exists"].shape)
        self.ped_v = np.where(x["ped_exists"], x["ped_speed"], 0.0)
        self.ped_active = x["ped_exists"].copy()
        self.committed = np.zeros(self.ped_p.shape, bool)  # pedestrians who have decided to cross


class _Place(typing.NamedTuple):
    """Where each road user is this step ([B, R] each)."""

    k: np.ndarray  # route step
    section: np.ndarray
    station: np.ndarray
    exit_station: np.ndarray  # where the route leaves the section
    exit_slot: np.ndarray  # the slot the route leaves it from, -1 for any
    slot_index: np.ndarray  # flat (section, slot) index of the current lane
    d: np.ndarray  # lateral offset
    dd: np.ndarray  # lateral offset per station metre


class _MandatoryChange(typing.NamedTuple):
    """This step's lane changes that a road user's lane or route forces on it ([B, R] each)."""

    lane_ends: np.ndarray  # the lane ends before the route leaves the section
    wrong_slot: np.ndarray  # the route leaves the section from another lane
    deadline: np.ndarray  # station by which the driver must be out of its lane (inf: none)
    gap_deadline: np.ndarray  # gap to where it waits for a gap if still in that lane (inf: none)
    forced_direction: np.ndarray  # -1 left, +1 right, 0 none
    announce: np.ndarray  # the driver claims the next lane (zipper merge)


class _Pairs(typing.NamedTuple):
    """The pairwise [B, R, R] view of a full-search step: road user j (last axis) as seen from road user i."""

    station32: np.ndarray  # [B, R] station (float32)
    width32: np.ndarray  # [B, R] half width (float32)
    lo: np.ndarray  # [B, R] lateral span occupied (float32)
    hi: np.ndarray
    lo_ij: np.ndarray  # i's span where j is
    hi_ij: np.ndarray
    p_ij: np.ndarray  # j's position in i's route coordinate (NaN: not on it)
    p_i: np.ndarray  # [B, R, 1] i's own position
    lateral: np.ndarray  # j is active and overlaps i's span
    ahead: np.ndarray  # j is ahead of i
    gap_ij: np.ndarray  # bumper-to-bumper gap from i to j along i's route


_RECORD_NAMES = ("p", "v", "d", "dd", "k", "slot", "active", "ped_p", "ped_v", "ped_active")


def _empty_records(num_steps: int, state: _State) -> dict:
    """Zeroed per-step records (leading axis = step) for :func:`simulate` to fill."""
    return {name: np.zeros((num_steps,) + (state.ped_p.shape if name.startswith("ped") else state.p.shape),
                           bool if name.endswith("active") else np.int64 if name in ("k", "slot") else np.float64)
            for name in _RECORD_NAMES}


def _locate(batch: _Batch, state: _State) -> _Place:
    """Route step, section, station, lane and lateral offset of every road user.

    Entering a new route step takes its entry lane and ends a lane change; a lane change that has covered its
    length lands in its target lane.
    """
    g, x, NSLOT = batch.g, batch.x, batch.NSLOT
    route_tables, path_bounds = batch.route_tables, batch.path_bounds
    p, lc_s0, lc_len, lc_from, lc_to = state.p, state.lc_s0, state.lc_len, state.lc_from, state.lc_to
    k = (p >= path_bounds[..., 0]).astype(np.int64)
    for bound in range(1, ROUTE_STEPS - 1):
        k += p >= path_bounds[..., bound]
    entered = k > state.k_prev
    state.k_prev = k
    slot = np.where(entered, g.agent(route_tables["route_slot"], k), state.slot)
    state.lc_active &= ~entered
    section = g.agent(route_tables["route_sec"], k)
    station = p - g.agent(route_tables["path_start"], k) + g.agent(route_tables["route_entry"], k)
    exit_station = g.agent(route_tables["route_exit"], k)
    exit_slot = g.agent(route_tables["route_exit_slot"], k)
    progress = (station - lc_s0) / lc_len
    finished = state.lc_active & (progress >= 1.0)
    slot = state.slot = np.where(finished, state.lc_slot, slot)
    state.lc_active &= ~finished
    lc_active = state.lc_active
    blend, blend_rate = geometry.smoothstep5(progress)
    slot_index = section * NSLOT + slot
    lane_d = g.scene(batch.slot_offset, slot_index) + x["bias"]
    d = np.where(lc_active, lc_from + (lc_to - lc_from) * blend, lane_d)
    dd = np.where(lc_active, (lc_to - lc_from) * blend_rate / lc_len, 0.0)
    return _Place(k, section, station, exit_station, exit_slot, slot_index, d, dd)


def _record(records: dict, t: int, state: _State, place: _Place) -> None:
    """Stores step t's state (before this step's update) in the records."""
    values = (state.p, state.v, place.d, place.dd, place.k, state.slot, state.active, state.ped_p, state.ped_v,
              state.ped_active)
    for name, value in zip(_RECORD_NAMES, values):
        records[name][t] = value


def _mandatory_lane_change(batch: _Batch, state: _State, place: _Place) -> _MandatoryChange:
    """Lane changes a driver must make: its lane ends, or its route needs another lane before the section ends."""
    g, slot, station, slot_index = batch.g, state.slot, place.station, place.slot_index
    exit_station, exit_slot = place.exit_station, place.exit_slot
    current_end = g.scene(batch.slot_end, slot_index)
    lane_ends = current_end < exit_station - 0.5
    wrong_slot = (exit_slot >= 0) & (slot != exit_slot)
    deadline = np.minimum(np.where(lane_ends, current_end, np.inf), np.where(wrong_slot, exit_station, np.inf))
    # A driver in the wrong lane stops well before the section's end, so a short change still fits before it;
    # one whose lane ends waits 4 m short of the end: at 1 m its corners swept within 0.1 m of the end's corner
    # as it pulled out, and a replay of its log tracked within 0.3 m left the road there.
    stop_margin = np.where(lane_ends, LANE_END_STOP_MARGIN, batch.min_forced_length + 6.0)
    gap_deadline = np.where(~state.lc_active, deadline - station - batch.front - stop_margin, np.inf)
    left_slot_end = g.scene(batch.slot_end, np.maximum(slot_index - 1, 0))
    end_direction = np.where((slot > 0) & (left_slot_end > current_end), -1, 1)
    forced_direction = np.where(wrong_slot, np.sign(exit_slot - slot), np.where(lane_ends, end_direction, 0))
    # A driver near the end of its lane claims the next lane (zipper merge): see the courtesy term.
    announce = state.active & ~state.lc_active & (forced_direction != 0) & (deadline - station < ANNOUNCE_DISTANCE)
    return _MandatoryChange(lane_ends, wrong_slot, deadline, gap_deadline, forced_direction, announce)


def _gap_to(batch: _Batch, state: _State, place: _Place, other: np.ndarray) -> np.ndarray:
    """Gap from each road user to road user ``other`` if it is ahead on its route (else inf)."""
    g, p = batch.g, state.p
    on_route = g.scene(place.station, other) + g.agent(batch.offset32, g.scene(place.section, other))
    gap = on_route - p - batch.front - g.scene(batch.rear, other)
    return np.where(g.scene(state.active, other) & (on_route > p) & np.isfinite(gap), gap, np.inf)


def _pairwise(batch: _Batch, state: _State, place: _Place) -> _Pairs:
    """Every road user as seen from every other: position on the other's route, lateral overlap, gap.

    Both sides use the span up to a lane change's target: a follower reacts when the lane change starts, and a lane
    changer already minds the lane it is moving into.
    """
    f32 = np.float32
    g, NS, lateral_margin, half_width = batch.g, batch.NS, batch.lateral_margin, batch.half_width
    span_values, section_spans = batch.span_values, batch.section_spans
    d, dd, section, lc_active = place.d, place.dd, place.section, state.lc_active
    station32, p32 = place.station.astype(f32), state.p.astype(f32)
    # Lateral half-extent of each box: a vehicle yawed by a lane change reaches further sideways (dd = 0,
    # no yaw, for everyone else).
    half_extent = half_width.copy()
    changing = np.flatnonzero(lc_active)
    yaw = np.arctan(dd.reshape(-1)[changing])
    half_extent.reshape(-1)[changing] = (
        half_width.reshape(-1)[changing] * np.cos(yaw) + batch.reach.reshape(-1)[changing] * np.abs(np.sin(yaw))
    )
    target_d = np.where(lc_active, state.lc_to, d)
    # The lateral span a road user occupies: its (yawed) box now and its plain box at a lane change's target.
    width32 = half_width.astype(f32)
    lo = np.minimum(d - half_extent, target_d - half_width).astype(f32)
    hi = np.maximum(d + half_extent, target_d + half_width).astype(f32)
    # i's span where j is: i's own span with a margin if they share a section, else i's planned span there.
    own = (g.agent_row * NS + section).reshape(-1)
    own_lo, own_hi = 3 * own + 1, 3 * own + 2
    span_values[own_lo] = (lo - lateral_margin).reshape(-1)
    span_values[own_hi] = (hi + lateral_margin).reshape(-1)
    spans_ij = section_spans.take(batch.pair_rows + section[:, None, :], axis=0)
    span_values[own_lo], span_values[own_hi] = batch.planned_lo[own], batch.planned_hi[own]
    p_ij = station32[:, None, :] + spans_ij[..., 0]
    lo_ij, hi_ij = spans_ij[..., 1], spans_ij[..., 2]
    lo_j, hi_j = lo[:, None, :], hi[:, None, :]
    lateral = (lo_j < hi_ij) & (hi_j > lo_ij) & (state.active[:, None, :] & batch.not_self)
    p_i = p32[:, :, None]
    ahead = p_ij + batch.tie_break > p_i
    gap_ij = p_ij - (p32 + batch.front32)[:, :, None] - batch.rear_j
    return _Pairs(station32, width32, lo, hi, lo_ij, hi_ij, p_ij, p_i, lateral, ahead, gap_ij)


def _follow_leaders(batch: _Batch, state: _State, place: _Place, pairs: _Pairs | None) -> np.ndarray:
    """Updates each road user's leader and gap to it; returns the leaders' speeds [B, R].

    The leader is the nearest road user ahead on one's route that overlaps one's lane laterally, searched on
    full-search steps (``pairs``); in between, each driver re-measures the gap to the leader it found (a 0.1 s
    reaction time to new ones).
    """
    if pairs is not None:
        state.leader, lead_gap = batch.g.nearest(np.where(pairs.lateral & pairs.ahead, pairs.gap_ij, np.inf))
        state.lead_gap = lead_gap.astype(np.float64)
    else:
        state.lead_gap = np.where(np.isfinite(state.lead_gap), _gap_to(batch, state, place, state.leader), np.inf)
    return batch.g.scene(state.v, state.leader)


def _occupied_crosswalks(batch: _Batch, state: _State) -> np.ndarray:
    """[B, NC] crosswalks a pedestrian is crossing, after updating who commits to cross.

    A pedestrian at the kerb commits when every approaching vehicle is past the crosswalk or can stop for it.
    """
    x, p, v, active = batch.x, state.p, state.v, state.active
    ped_p, ped_active, committed = state.ped_p, state.ped_active, state.committed
    at_kerb = ped_active & batch.has_cw & ~committed & (x["ped_cw_entry"] - ped_p < 2.5)
    if at_kerb.any():
        kb = np.flatnonzero(at_kerb.any(axis=1))
        vehicle_v = v[kb, None, :]
        passed = (p[kb] - batch.rear[kb])[:, None, :] > batch.cw_exit_q[kb]
        stopping = vehicle_v**2 / (2 * CROSSWALK_STOP_DECEL) + 0.8 * vehicle_v + 3.0
        can_stop = batch.cw_entry_q[kb] - (p[kb] + batch.front[kb])[:, None, :] > stopping
        clear = np.all(~(active[kb, None, :] & batch.cw_relevant[kb]) | passed | can_stop, axis=2)
        committed[kb] |= at_kerb[kb] & clear
    on_crosswalk = committed & ped_active & (ped_p < x["ped_cw_exit"])
    return np.any(batch.ped_cw_onehot & on_crosswalk[..., None], axis=1)


def _crosswalk_gaps(batch: _Batch, state: _State, occupied: np.ndarray) -> np.ndarray:
    """[B, R] gap to the nearest occupied crosswalk ahead on one's route (inf: none)."""
    p, front, x = state.p, batch.front, batch.x
    gap_cw = np.full((batch.B, batch.R), np.inf)
    if occupied.any():
        ob = np.flatnonzero(occupied.any(axis=1))
        dist_cw = x["cw_entry"][ob] - (p[ob] + front[ob])[..., None]
        gap_cw[ob] = np.where(occupied[ob, None, :] & (dist_cw > -0.5), dist_cw, np.inf).min(-1)
    return gap_cw


def _decide_on_yellow(signals: _SignalScenes, state: _State, dist_stop, yellow, t: int) -> None:
    """Updates the drivers' yellow-light choices [B_l, R, STOP_LINES] (0 undecided, 1 stop, 2 go).

    Stop if that is comfortable for the driver's style; otherwise go, but only while the front still reaches the
    line before red at the current speed; a driver who cannot make it stops if it still can.
    """
    rows, yellow_choice = signals.rows, state.yellow_choice
    v_l, a_l = state.v[rows], state.a[rows]
    need = v_l[..., None] ** 2 / (2 * np.maximum(dist_stop, 0.1))
    remaining = signals.g.scene(signals.time_to_red, signals.stop_light_rows + t)
    slowing = np.minimum(a_l, 0.0)[..., None]
    stop_time = np.where(slowing < 0, v_l[..., None] / np.maximum(-slowing, 1e-6), np.inf)
    horizon = np.minimum(remaining, stop_time)  # distance reachable before red at the current deceleration
    can_clear = dist_stop <= v_l[..., None] * horizon + 0.5 * slowing * horizon**2 - 0.5
    can_stop = (need <= DILEMMA_DECEL) & (dist_stop > 0)
    comfortable = (need <= signals.x["yellow_stop_decel"][..., None]) & (dist_stop > 0)
    first_choice = np.where(comfortable | (~can_clear & can_stop), 1, 2).astype(np.int8)
    yellow_choice = np.where(yellow_choice == 0, first_choice, yellow_choice)
    yellow_choice = np.where((yellow_choice == 2) & ~can_clear & can_stop, 1, yellow_choice)
    state.yellow_choice = np.where(yellow, yellow_choice, 0).astype(np.int8)


def _box_blocked(signals: _SignalScenes, state: _State, place: _Place, dist_stop) -> np.ndarray:
    """[B_l, R, STOP_LINES]: a vehicle from another approach still occupies a connector crossing this stop line's.

    Only vehicles close to a stop line look for conflicting traffic in the box.
    """
    rows = signals.rows
    p_l, active_l = state.p[rows], state.active[rows]
    blocked = np.zeros(dist_stop.shape, bool)
    near_b, near_i, near_n = np.nonzero(active_l[..., None] & (dist_stop < BOX_LOOKAHEAD) & (dist_stop > -0.5))
    if len(near_b):
        box = _connector_occupied(place.section[rows], place.station[rows], place.k[rows], p_l, dist_stop,
                                  active_l, signals.rear, signals.x, signals.g, signals.section_is_connector)
        rows_b = near_b[:, None]
        columns = signals.conflict_base[near_b, near_i, near_n][:, None] + np.maximum(box[near_b], 0)
        conflict = signals.flat_conflict[rows_b, columns] > 0
        blocked[near_b, near_i, near_n] = np.any(conflict & (box[near_b] >= 0), axis=-1)
    return blocked


def _stop_line_gaps(batch: _Batch, state: _State, place: _Place, t: int) -> np.ndarray:
    """[B, R] gap to the stop line one must stop at: red, yellow-and-stopping, or a blocked box (inf: none)."""
    gap_stop = np.full((batch.B, batch.R), np.inf)
    signals = batch.signals
    if len(signals.rows):
        rows = signals.rows
        dist_stop = signals.x["stop_p"] - (state.p[rows] + signals.front)[..., None]
        light = signals.g.scene(signals.lights, signals.stop_light_rows + t)
        yellow = light == Light.YELLOW
        _decide_on_yellow(signals, state, dist_stop, yellow, t)
        blocked = _box_blocked(signals, state, place, dist_stop)
        must_stop = (light == Light.RED) | (yellow & (state.yellow_choice == 1)) | blocked
        must_stop &= (dist_stop > -0.5) & np.isfinite(dist_stop)
        gap_stop_l = np.where(must_stop, dist_stop, np.inf)
        gap_stop[rows] = _reduce_last(np.minimum, gap_stop_l)
    return gap_stop


def _desired_speed(batch: _Batch, state: _State, t: int) -> np.ndarray:
    """[B, R] the speed each driver wants here: its route's speed profile at p, times its slow wander."""
    x, p, QP, wander, g = batch.x, state.p, batch.QP, batch.x["wander"], batch.g
    cap_position = np.clip(p / CAP_SPACING, 0.0, QP - 1.001)
    cap_index = cap_position.astype(np.int64)
    cap_frac = cap_position - cap_index
    cap = g.agent(x["cap"], cap_index) * (1 - cap_frac) + g.agent(x["cap"], cap_index + 1) * cap_frac
    return np.maximum(cap * wander[:, :, min(t, wander.shape[-1] - 1)], 0.5)


def _obstacle_accel(batch: _Batch, v, free, obstacle_gap) -> np.ndarray:
    """IDM acceleration for a fixed obstacle (stop line, occupied crosswalk, lane end) at ``obstacle_gap``.

    It never brakes harder than 1.2x the constant deceleration that stops 1 m short (IDM's headway term
    over-brakes for them). At a standstill that bound is 0, which holds the vehicle where it is.
    """
    x = batch.x
    obstacle_accel = x["max_accel"] * (free - _idm_terms(v, 0.0, obstacle_gap, x["min_gap"], x["time_headway"],
                                                          batch.sqrt_ab))
    stopping_accel = -1.2 * v**2 / (2 * np.maximum(obstacle_gap - 1.0, 0.05))
    return np.maximum(obstacle_accel, stopping_accel)


def _courtesy(batch: _Batch, state: _State, place: _Place, change: _MandatoryChange, pairs: _Pairs | None, free,
              interaction) -> np.ndarray:
    """The IDM interaction term with yielding to a lane claimant added; updates whom each driver yields to.

    A vehicle behind a driver claiming its lane slows for it as for a leader. It starts to yield only if that needs
    no more than its comfortable deceleration (decided at 5 Hz with the leader search), then keeps yielding to that
    driver until it stops claiming (it has started its lane change, which the leader search then covers).
    """
    x, g, v, yield_to, announce, sqrt_ab = batch.x, batch.g, state.v, state.yield_to, change.announce, batch.sqrt_ab
    if pairs is not None:
        claimant, claim_gap, yield_gap = _claims(announce, state.slot, change.forced_direction, place.section,
                                                 batch.slot_offset, x["bias"], pairs.lo, pairs.hi, pairs.width32,
                                                 pairs.lo_ij, pairs.hi_ij, pairs.ahead, pairs.gap_ij, yield_to,
                                                 batch.NSLOT, g)
    else:
        claimant, claim_gap = np.maximum(yield_to, 0), np.full(yield_to.shape, np.inf)  # no new yields
        yield_gap = np.where(g.scene(announce, np.maximum(yield_to, 0)),
                             _gap_to(batch, state, place, np.maximum(yield_to, 0)), np.inf)
    term = _idm_terms(v, g.scene(v, claimant), claim_gap, x["min_gap"], x["time_headway"], sqrt_ab)
    comfortable = x["max_accel"] * (free - term) > -x["comfortable_decel"]
    courtesy = _idm_terms(v, g.scene(v, np.maximum(yield_to, 0)), yield_gap, x["min_gap"], x["time_headway"], sqrt_ab)
    # Keep yielding while it still claims and costs at most 1.5x the comfortable deceleration.
    bearable = x["max_accel"] * (free - courtesy) > -1.5 * x["comfortable_decel"]
    keep = (yield_to >= 0) & np.isfinite(yield_gap) & bearable
    start_yield = ~keep & comfortable & np.isfinite(claim_gap)
    yield_to = state.yield_to = np.where(keep, yield_to, np.where(start_yield, claimant, -1))
    courtesy = np.where(start_yield, term, courtesy)
    return np.maximum(interaction, np.where(yield_to >= 0, courtesy, 0.0))


def _jerk_limited(batch: _Batch, state: _State, a_idm) -> np.ndarray:
    """The acceleration the vehicle reaches this step: the IDM command through the driver's lag and jerk limit.

    Braking beyond comfortable skips the lag and builds up at FIRM_JERK; real emergencies at EMERGENCY_JERK.
    """
    x, a, v = batch.x, state.a, state.v
    firm = a_idm < -x["comfortable_decel"]
    emergency = a_idm < -(x["comfortable_decel"] + 2.0)
    lagged = a + (a_idm - a) * DT / (x["accel_time_constant"] + DT)
    a_target = np.where(firm, a_idm, lagged)
    down = np.where(emergency, EMERGENCY_JERK, np.where(firm, np.maximum(FIRM_JERK, x["max_jerk"]), x["max_jerk"])) * DT
    a_new = a + np.clip(a_target - a, -down, x["max_jerk"] * DT)
    return np.maximum(a_new, -v / DT)  # a stopped vehicle does not roll back


def _longitudinal_accel(batch: _Batch, state: _State, place: _Place, change: _MandatoryChange, pairs: _Pairs | None,
                        lead_v, gap_stop, gap_cw, t: int) -> tuple[np.ndarray, np.ndarray]:
    """(new acceleration, desired speed) [B, R]: the IDM against the leader, a lane claimant and fixed obstacles."""
    x, v, sqrt_ab = batch.x, state.v, batch.sqrt_ab
    desired = _desired_speed(batch, state, t)
    free = 1.0 - (v / desired) ** 4
    interaction = _idm_terms(v, lead_v, state.lead_gap, x["min_gap"], x["time_headway"], sqrt_ab)
    obstacle_gap = np.minimum(np.minimum(gap_stop, gap_cw), change.gap_deadline)
    obstacle_accel = _obstacle_accel(batch, v, free, obstacle_gap)
    if change.announce.any() or (state.yield_to >= 0).any():
        interaction = _courtesy(batch, state, place, change, pairs, free, interaction)
    a_idm = np.minimum(x["max_accel"] * (free - interaction), obstacle_accel)
    a_idm = np.clip(a_idm, -EMERGENCY_DECEL, x["max_accel"])
    return _jerk_limited(batch, state, a_idm), desired


def _lane_change_wish(batch: _Batch, state: _State, place: _Place, change: _MandatoryChange, lead_v, desired,
                      t: int) -> tuple[np.ndarray, np.ndarray]:
    """(direction each driver wants to change lanes in, -1 / 0 / +1; whether that is to overtake) [B, R].

    Mandatory first, then a scripted intent, then overtaking; leftward and rightward wishes count on alternate
    decision steps, so two vehicles never start into the same gap from both sides at once.
    """
    x, slot, v, lead_gap = batch.x, state.slot, state.v, state.lead_gap
    want = change.forced_direction
    desired_lane = (x["desire_slot"] >= 0) & (t >= x["desire_step"]) & (place.k == 0) & (slot != x["desire_slot"])
    want = np.where((want == 0) & desired_lane, np.sign(x["desire_slot"] - slot), want)
    # Overtake only in moving traffic and where the route does not need this lane (not in a turn queue).
    overtaking = (want == 0) & (lead_gap < 40.0) & (lead_v < desired - x["overtake_speed_gain"]) & (slot > 0)
    overtaking &= (v > MIN_OVERTAKE_SPEED) & (lead_v > MIN_OVERTAKE_SPEED / 2) & (place.exit_slot < 0)
    want = np.where(overtaking, -1, want)
    # Decisions at 5 Hz, leftward and rightward on alternate decision steps.
    want = np.where(want < 0, want * (t % 4 == 0), want * (t % 4 == 2))
    return want, overtaking


def _lane_change_length(batch: _Batch, state: _State, place: _Place, change: _MandatoryChange) -> np.ndarray:
    """[B, R] station length of a lane change started now: the driver's lane-change time at its speed, bounded.

    A forced change may be short (sharp at low speed) and end a few metres past the lane's end.
    """
    lc_length = np.clip(state.v * batch.x["lane_change_time"], MIN_LANE_CHANGE_LENGTH, 80.0)
    room = change.deadline - place.station + np.where(change.lane_ends, 5.0, -4.0)
    forced_length = np.clip(np.minimum(lc_length, room), batch.min_forced_length, 80.0)
    return np.where(np.isfinite(change.deadline), forced_length, lc_length)


def _feasible_lane_changes(batch: _Batch, state: _State, place: _Place, change: _MandatoryChange, want, target,
                           target_index, lc_length) -> np.ndarray:
    """[B, R] road users who may start the lane change they want now.

    The target lane must exist along the whole change, which must be long enough for the speed and end before the
    route leaves the section; cyclists never change lanes.
    """
    g, x, v, station = batch.g, batch.x, state.v, place.station
    feasible = state.active & ~state.lc_active & (want != 0) & (v > 1.0) & ~batch.is_cyclist
    if feasible.any():
        num_slots = g.scene(x["num_slots"], place.section)
        feasible &= (
            (g.scene(batch.section_is_road, place.section) > 0)
            & (target >= 0) & (target < num_slots)
            & (lc_length >= MIN_LANE_CHANGE_TIME * v)
            & ((v > MIN_OVERTAKE_SPEED) | change.wrong_slot | change.lane_ends)
            & (g.scene(batch.slot_start, target_index) <= station)
            & (g.scene(batch.slot_end, target_index) >= station + lc_length)
            & (station + lc_length < place.exit_station - 3.0)
        )
    return feasible


def _target_lane_neighbours(batch: _Batch, state: _State, place: _Place, pairs: _Pairs, feasible, d_target):
    """(new leader, gap to it, new follower, gap to it) [B, R] in the target lane of a change.

    Searched only in the rows that may start a change (the others keep leader 0 at an infinite gap and are masked
    out by ``feasible``).
    """
    f32 = np.float32
    B, R, active, section = batch.B, batch.R, state.active, place.section
    station32, front32, rear32 = pairs.station32, batch.front32, batch.rear32
    fb, fi = np.nonzero(feasible)
    t_d = d_target[fb, fi].astype(f32)[:, None]
    hw_f = (pairs.width32[fb, fi] + batch.lateral_margin)[:, None]
    same_section = section[fb] == section[fb, fi][:, None]
    in_target = (same_section & active[fb] & batch.not_self[0, fi] & (pairs.hi[fb] > t_d - hw_f)
                 & (pairs.lo[fb] < t_d + hw_f))
    ds = station32[fb] - station32[fb, fi][:, None]
    ahead_gap = np.where(in_target & (ds > 0), ds - front32[fb, fi][:, None] - rear32[fb], np.inf)
    behind_gap = np.where(in_target & (ds <= 0), -ds - rear32[fb, fi][:, None] - front32[fb], np.inf)
    new_leader, new_follower = np.zeros((B, R), np.int64), np.zeros((B, R), np.int64)
    new_lead_gap, new_follow_gap = np.full((B, R), np.inf), np.full((B, R), np.inf)
    new_leader[fb, fi] = np.argmin(ahead_gap, axis=1)
    new_lead_gap[fb, fi] = np.min(ahead_gap, axis=1)
    new_follower[fb, fi] = np.argmin(behind_gap, axis=1)
    new_follow_gap[fb, fi] = np.min(behind_gap, axis=1)
    return new_leader, new_lead_gap, new_follower, new_follow_gap


def _safe_lane_changes(batch: _Batch, state: _State, place: _Place, change: _MandatoryChange, desired,
                       new_leader, new_lead_gap, new_follower, new_follow_gap) -> np.ndarray:
    """[B, R] MOBIL's safety criterion for starting a lane change now.

    Neither the changer (behind its new leader) nor its new follower may have to brake harder than a share of its
    comfortable deceleration. A forced change may ask more of the follower (most when the lane is about to end), never more than comfortable
    of the changer.
    """
    g, x, v, sqrt_ab = batch.g, batch.x, state.v, batch.sqrt_ab
    new_lead_v, follower_v = g.scene(v, new_leader), g.scene(v, new_follower)
    forced = change.wrong_slot | change.lane_ends
    share = np.where(forced, np.where(change.deadline - place.station < 40.0, 1.5, 1.0), 0.5)
    self_share = np.where(forced, 1.0, 0.5)
    self_accel = x["max_accel"] * (
        1.0 - (v / desired) ** 4
        - _idm_terms(v, new_lead_v, new_lead_gap, x["min_gap"], x["time_headway"], sqrt_ab)
    )
    follower = {name: g.scene(x[name], new_follower) for name in ("max_accel", "min_gap", "time_headway")}
    follower_decel = g.scene(x["comfortable_decel"], new_follower)
    follower_free = 1.0 - (follower_v / g.scene(desired, new_follower)) ** 4
    follower_accel = follower["max_accel"] * (
        follower_free
        - _idm_terms(follower_v, v, new_follow_gap, follower["min_gap"], follower["time_headway"],
                     np.sqrt(follower["max_accel"] * follower_decel))
    )
    safe = (self_accel > -self_share * x["comfortable_decel"]) & (new_lead_gap > 1.0)
    safe &= (follower_accel > -share * follower_decel) & (new_follow_gap > 1.0)
    return safe


def _start_lane_changes(batch: _Batch, state: _State, place: _Place, change: _MandatoryChange, pairs: _Pairs,
                        lead_v, desired, t: int) -> None:
    """Starts the lane changes that are wanted, feasible, safe and (for overtaking) worth it.

    Runs on full-search steps only: between them no direction is allowed, so nobody starts a change.
    """
    g, NSLOT, slot, section = batch.g, batch.NSLOT, state.slot, place.section
    want, overtaking = _lane_change_wish(batch, state, place, change, lead_v, desired, t)
    target = slot + want
    target_index = section * NSLOT + np.clip(target, 0, NSLOT - 1)
    lc_length = _lane_change_length(batch, state, place, change)
    feasible = _feasible_lane_changes(batch, state, place, change, want, target, target_index, lc_length)
    if not feasible.any():
        return
    d_target = g.scene(batch.slot_offset, target_index) + batch.x["bias"]
    neighbours = _target_lane_neighbours(batch, state, place, pairs, feasible, d_target)
    new_leader, new_lead_gap = neighbours[:2]
    safe = _safe_lane_changes(batch, state, place, change, desired, *neighbours)
    worthwhile = ~overtaking | (new_lead_gap > state.lead_gap + 15.0) | (g.scene(state.v, new_leader) > lead_v + 2.0)
    start = feasible & safe & worthwhile
    state.lc_active |= start
    state.lc_from = np.where(start, place.d, state.lc_from)
    state.lc_to = np.where(start, d_target, state.lc_to)
    state.lc_s0 = np.where(start, place.station, state.lc_s0)
    state.lc_len = np.where(start, lc_length, state.lc_len)
    state.lc_slot = np.where(start, target, state.lc_slot)


def _pedestrian_accel(batch: _Batch, state: _State) -> np.ndarray:
    """[B, P] pedestrians' acceleration: walk, waiting at the kerb until they have committed to cross."""
    x, ped_p, ped_v = batch.x, state.ped_p, state.ped_v
    kerb_gap = np.where(batch.has_cw & ~state.committed, x["ped_cw_entry"] - ped_p - 0.35, np.inf)
    ped_interaction = _idm_terms(ped_v, 0.0, kerb_gap, 0.3, 0.5, np.sqrt(PEDESTRIAN_ACCEL * PEDESTRIAN_DECEL))
    ped_a = PEDESTRIAN_ACCEL * (1.0 - (ped_v / x["ped_speed"]) ** 4 - ped_interaction)
    return np.maximum(np.clip(ped_a, -3.0, PEDESTRIAN_ACCEL), -ped_v / DT)


def _integrate(batch: _Batch, state: _State, a_new, ped_a) -> None:
    """Advances everyone by DT at constant acceleration and retires those at the end of their route or walkway."""
    x, active, ped_active = batch.x, state.active, state.ped_active
    p, v = state.p, state.v
    p = state.p = np.where(active, p + v * DT + 0.5 * a_new * DT**2, p)
    state.v = np.where(active, np.maximum(v + a_new * DT, 0.0), v)
    state.a = np.where(active, a_new, 0.0)
    finished_route = active & (p >= x["path_length"])
    state.done |= finished_route
    active &= ~finished_route
    ped_p, ped_v = state.ped_p, state.ped_v
    ped_p = state.ped_p = np.where(ped_active, ped_p + ped_v * DT + 0.5 * ped_a * DT**2, ped_p)
    state.ped_v = np.where(ped_active, np.maximum(ped_v + ped_a * DT, 0.0), ped_v)
    ped_active &= ped_p < x["ped_path_length"]


def _admit_arrivals(batch: _Batch, state: _State, pairs: _Pairs | None, lead_v, t: int, full_search: bool) -> None:
    """Lets in the vehicles due at the world's edges (on full-search steps), once their entry is clear.

    A vehicle queued behind an earlier arrival on its entry lane waits until that one has entered.
    """
    x, g = batch.x, batch.g
    queue_ok = (x["queue_prev"] < 0) | g.scene(state.ever_active, np.maximum(x["queue_prev"], 0))
    arriving = x["exists"] & ~state.active & ~state.done & (x["spawn_step"] <= t + 1) & queue_ok & full_search
    if arriving.any():
        # Like the leader search, but a road user level with the entry also blocks it (no tie-break).
        ab, ai = np.nonzero(arriving)
        entry_gap = np.where(pairs.lateral[ab, ai] & (pairs.p_ij[ab, ai] >= pairs.p_i[ab, ai]), pairs.gap_ij[ab, ai],
                             np.inf).min(axis=1)
        arriving[ab, ai] = entry_gap > 8.0 + 1.5 * x["speed0"][ab, ai]
    if arriving.any():
        state.active |= arriving
        state.ever_active |= arriving
        state.p = np.where(arriving, 0.0, state.p)
        state.v = np.where(arriving, np.minimum(x["speed0"], lead_v + 3.0), state.v)
        state.a = np.where(arriving, 0.0, state.a)
        state.slot = np.where(arriving, x["route_slot"][..., 0], state.slot)
        state.k_prev = np.where(arriving, 0, state.k_prev)


def simulate(packed: dict, num_steps: int) -> dict:
    """Runs the batch for ``num_steps`` steps of DT; returns per-step records (leading axis = step).

    Records: road users ``p``, ``v``, ``d`` (lateral offset), ``dd`` (d offset per station metre), ``k`` (route step),
    ``slot`` (lane slot; the origin slot during a lane change), ``active``; pedestrians ``ped_p``, ``ped_v``,
    ``ped_active``.
    """
    batch = _Batch(packed)
    state = _State(packed, len(batch.signals.rows))
    records = _empty_records(num_steps, state)
    for t in range(num_steps):
        place = _locate(batch, state)
        _record(records, t, state, place)
        change = _mandatory_lane_change(batch, state, place)
        # The full pairwise search runs at 5 Hz (even steps, where lane-change decisions and arrivals are made).
        full_search = t % 2 == 0
        pairs = _pairwise(batch, state, place) if full_search else None
        lead_v = _follow_leaders(batch, state, place, pairs)
        occupied = _occupied_crosswalks(batch, state)
        gap_stop = _stop_line_gaps(batch, state, place, t)
        gap_cw = _crosswalk_gaps(batch, state, occupied)
        a_new, desired = _longitudinal_accel(batch, state, place, change, pairs, lead_v, gap_stop, gap_cw, t)
        if full_search:
            _start_lane_changes(batch, state, place, change, pairs, lead_v, desired, t)
        ped_a = _pedestrian_accel(batch, state)
        _integrate(batch, state, a_new, ped_a)
        _admit_arrivals(batch, state, pairs, lead_v, t, full_search)
    return records
