"""From a simulated world to a scene: world tracks, validity checks, and the scene arrays in the ego frame.

The Diffusion Planner keys follow ``shared/design/reference_architecture.md`` §8; the ``sim_*`` and ``meta_*`` keys are
documented in :mod:`mdiff_jax.data.synthetic`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mdiff_jax.constants import MIN_SPEED_FOR_STEERING, STEERING_LIMIT, YAW_RATE_LIMIT
from mdiff_jax.data.synthetic import clock, drivers, geometry, roads, traffic
from mdiff_jax.data.synthetic.roads import Light, SectionKind
from mdiff_jax.data.synthetic.traffic import AgentType

# Fixed sim_ sizes, so scenes of one dataset batch.
SIM_NUM_AGENTS = 64
SIM_NUM_LANES = 160
SIM_LANE_POINTS = 21
SIM_ROUTE_LANES = 64
SIM_SUCCESSORS = 4
SIM_CROSSWALKS = 4
SIM_INTERSECTION_VERTICES = 8

QUERY_RADIUS = 100.0  # m, lanes and route lanes within this of the ego
MAX_VULNERABLE_NEIGHBOURS = 10  # pedestrians + bicycles among the neighbours, unless slots would stay empty
DENSE_LANE_POINTS = 40  # samples per lane segment before resampling by arc length


@dataclasses.dataclass
class Tracks:
    """World-frame trajectories over the log window (T steps) for the ego and every other agent (N rows).

    Non-ego rows: road users 1.. (vehicles, cyclists), then pedestrians, then parked vehicles and static objects.
    ``lane_key`` / ``lane_station`` locate road users on lane slots (section * MAX_SLOTS + slot; -1 elsewhere).
    """

    ego_xy: np.ndarray  # [T, 2] rear axle
    ego_heading: np.ndarray  # [T]
    ego_velocity: np.ndarray  # [T, 2]
    ego_lane_key: np.ndarray  # [T]
    ego_lane_station: np.ndarray  # [T]
    xy: np.ndarray  # [N, T, 2] box centres
    heading: np.ndarray  # [N, T]
    velocity: np.ndarray  # [N, T, 2]
    valid: np.ndarray  # [N, T]
    size: np.ndarray  # [N, 2] width, length
    kind: np.ndarray  # [N] AgentType
    static_type: np.ndarray  # [N] StaticType or -1
    lane_key: np.ndarray  # [N, T]
    lane_station: np.ndarray  # [N, T]


def build_tracks(geom, packed: dict, b: int, records: dict, pop: traffic.Population, start: int, steps: int) -> Tracks:
    """Converts scene ``b``'s simulated route coordinates into world poses and velocities for the log window."""
    n = len(pop.routes)
    window = slice(start, start + steps)
    rec = {name: np.swapaxes(records[name][window, b], 0, 1) for name in records}  # [agents, T]
    p, k, d, dd, v = rec["p"][:n], rec["k"][:n], rec["d"][:n], rec["dd"][:n], rec["v"][:n]
    rows = np.arange(n)[:, None]
    section = packed["route_sec"][b, :n][rows, k]
    station = p - packed["path_start"][b, :n][rows, k] + packed["route_entry"][b, :n][rows, k]
    # geom.pose(section, station, d), sharing the sines and cosines with the velocity below (same arithmetic).
    index, frac = geom._locate(section, station)
    ref_heading = geom._interpolate(geom.heading, index, frac)
    curvature = geom._interpolate(geom.curvature, index, frac)
    ref_xy = geom._interpolate(geom.points, index, frac)
    cos_ref, sin_ref = np.cos(ref_heading), np.sin(ref_heading)
    xy = _planar(ref_xy[..., 0] + d * -sin_ref, ref_xy[..., 1] + d * cos_ref)
    stretch = 1.0 - curvature * d
    velocity = _planar(v * (stretch * cos_ref + dd * -sin_ref), v * (stretch * sin_ref + dd * cos_ref))
    heading = geometry.wrap_angle(ref_heading + np.arctan2(dd, stretch))
    road_valid = rec["active"][:n]
    # The simulated point is the rear axle; other agents are reported by their box centre (position and velocity:
    # the centre also moves with the yaw rate), the ego by its axle.
    offset = ((pop.front - pop.rear) / 2)[:, None]
    cos_h, sin_h = np.cos(heading), np.sin(heading)
    centre = _planar(xy[..., 0] + offset * cos_h, xy[..., 1] + offset * sin_h)
    turn = offset * _yaw_rate(heading, road_valid)
    centre_velocity = _planar(velocity[..., 0] + turn * -sin_h, velocity[..., 1] + turn * cos_h)
    lane_key = np.where(road_valid, section * geom.slot_offset.shape[1] + rec["slot"][:n], -1)

    q = len(pop.pedestrian_routes)
    ped_section = packed["ped_section"][b, :q, None] + np.zeros((1, steps), np.int64)
    ped_xy, ped_heading, _ = geom.pose(ped_section, rec["ped_p"][:q])
    ped_velocity = rec["ped_v"][:q, :, None] * np.stack([np.cos(ped_heading), np.sin(ped_heading)], -1)

    s = len(pop.static_pose)
    static_xy = np.broadcast_to(pop.static_pose[:, None, :2], (s, steps, 2))
    static_heading = np.broadcast_to(pop.static_pose[:, None, 2], (s, steps))

    def others(road, ped, static):
        return np.concatenate([road[1:], ped, static])

    return Tracks(
        ego_xy=xy[0],
        ego_heading=heading[0],
        ego_velocity=velocity[0],
        ego_lane_key=lane_key[0],
        ego_lane_station=station[0],
        xy=others(centre, ped_xy, static_xy),
        heading=others(heading, geometry.wrap_angle(ped_heading), static_heading),
        velocity=others(centre_velocity, ped_velocity, np.zeros((s, steps, 2))),
        valid=others(road_valid, rec["ped_active"][:q], np.ones((s, steps), bool)),
        size=others(np.stack([pop.width, pop.length], -1), pop.pedestrian_size, pop.static_size),
        kind=others(pop.kind, np.full(q, AgentType.PEDESTRIAN), pop.static_kind),
        static_type=others(np.full(n, -1), np.full(q, -1), pop.static_type),
        lane_key=others(lane_key, np.full((q, steps), -1), np.full((s, steps), -1)),
        lane_station=others(station, np.zeros((q, steps)), np.zeros((s, steps))),
    )


def _planar(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """[..., 2] from x and y components."""
    out = np.empty(x.shape + (2,), np.result_type(x, y))
    out[..., 0], out[..., 1] = x, y
    return out


def _yaw_rate(heading: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[N, T] yaw rate from headings: centred differences where both neighbours are valid, one-sided otherwise."""
    rate = np.diff(geometry.unwrap(heading, axis=1), axis=1) / clock.DT  # between steps t and t + 1
    pair = valid[:, 1:] & valid[:, :-1] & np.isfinite(rate)
    # Mean of the valid one-sided rates on either side of each step (0 with none).
    total, count = np.zeros(heading.shape), np.zeros(heading.shape, np.int64)
    total[:, :-1] = np.where(pair, rate, 0.0)
    total[:, 1:] += np.where(pair, rate, 0.0)
    count[:, :-1] = pair
    count[:, 1:] += pair
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def ego_box_centres(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Ego box centres from rear-axle positions (the box centre is 1.461 m ahead of the rear axle)."""
    return xy + traffic.EGO_REAR_AXLE_TO_CENTER * np.stack([np.cos(heading), np.sin(heading)], -1)


def ego_collisions(tracks: Tracks, margin: float = 0.0) -> np.ndarray:
    """[N, T] bool: the ego's box overlaps agent n's box at step t (separating-axis test on oriented boxes)."""
    centre = ego_box_centres(tracks.ego_xy, tracks.ego_heading)
    reach = np.hypot(traffic.EGO_WIDTH, traffic.EGO_LENGTH) / 2 + np.hypot(*tracks.size.T)[:, None] / 2 + margin
    gap = tracks.xy - centre[None]
    near = tracks.valid & (np.sqrt(gap[..., 0] ** 2 + gap[..., 1] ** 2) < reach)
    hits = np.zeros_like(near)
    if near.any():
        n, t = np.nonzero(near)
        ego = geometry.box_corners(centre[t], tracks.ego_heading[t], traffic.EGO_WIDTH, traffic.EGO_LENGTH)
        other = geometry.box_corners(tracks.xy[n, t], tracks.heading[n, t], tracks.size[n, 0], tracks.size[n, 1])
        hits[n, t] = geometry.boxes_overlap(ego, other, margin)
    return hits


# ----------------------------------------------------------------------------------------------------------------
# Lane segments.


@dataclasses.dataclass
class LaneTable:
    """Every lane and connector segment of a network (L rows), in world coordinates."""

    section: np.ndarray
    slot: np.ndarray
    start: np.ndarray  # station range on the section
    end: np.ndarray
    width: np.ndarray
    roadblock: np.ndarray
    is_connector: np.ndarray
    light: np.ndarray  # traffic-light controller id or -1
    speed_limit: np.ndarray
    limit_known: np.ndarray
    dense: np.ndarray  # [L, DENSE_LANE_POINTS, 2]
    successors: np.ndarray  # [L, SIM_SUCCESSORS] -1 padded
    left_neighbor: np.ndarray
    right_neighbor: np.ndarray
    lookup_keys: np.ndarray  # sorted section*slots+slot keys ...
    lookup_starts: np.ndarray  # ... and segment starts, for locating agents
    lookup_rows: np.ndarray
    _resampled: dict = dataclasses.field(default_factory=dict)

    def polylines(self, num_points: int):
        """(centre, left, right) [L, num_points, 2], centre resampled by arc length, boundaries at +-width/2."""
        if num_points not in self._resampled:
            centre = geometry.resample_polylines(self.dense, num_points)
            heading = geometry.tangent_headings(centre)
            normal = np.stack([-np.sin(heading), np.cos(heading)], -1) * (self.width[:, None, None] / 2)
            self._resampled[num_points] = (centre, centre + normal, centre - normal)
        return self._resampled[num_points]

    def locate(self, key: np.ndarray, station: np.ndarray) -> np.ndarray:
        """Lane-segment row for lane keys (section * MAX_SLOTS + slot) at stations; -1 where none."""
        combined = self.lookup_keys * 1e5 + self.lookup_starts
        pos = np.searchsorted(combined, key * 1e5 + station + 1e-6, side="right") - 1
        pos = np.clip(pos, 0, len(combined) - 1)
        row = self.lookup_rows[pos]
        ok = (key >= 0) & (self.lookup_keys[pos] == key) & (station <= self.end[row] + 0.5)
        return np.where(ok, row, -1)


def lane_table(geom: traffic.SceneGeometry) -> LaneTable:
    """Cuts every road and connector slot of the network into lane segments at its section's breaks."""
    network = geom.network
    max_slots = geom.slot_offset.shape[1]
    parts = []  # per section: (section, slot, start, end, break index) of its segments, slot-major
    for i, sec in enumerate(network.sections):
        if sec.kind == SectionKind.WALKWAY:
            continue
        s0 = np.maximum(sec.breaks[None, :-1], sec.slot_start[:, None])  # [slots, breaks - 1]
        s1 = np.minimum(sec.breaks[None, 1:], sec.slot_end[:, None])
        slots, js = np.nonzero(s1 - s0 >= 1.0)
        parts.append((np.full(len(slots), i), slots, s0[slots, js], s1[slots, js], js))
    section, slot, start, end, break_index = (np.concatenate(col) for col in zip(*parts))
    section, slot, break_index = section.astype(np.int64), slot.astype(np.int64), break_index.astype(np.int64)
    stations = start[:, None] + (end - start)[:, None] * np.linspace(0.0, 1.0, DENSE_LANE_POINTS)[None]
    dense, _, _ = geom.pose(np.broadcast_to(section[:, None], stations.shape), stations, geom.slot_offset[section, slot][:, None])
    limit, known = geom.limit_at(section, (start + end) / 2)
    is_connector = geom.kind[section] == SectionKind.CONNECTOR

    # Roadblocks: parallel slots over the same station range; connectors grouped by (approach, exit) arms.
    exit_arm = {link.from_section: network.sections[link.to_section].arm for link in network.links}
    keys = [
        ("connector", geom.arm[s], exit_arm.get(int(s), -1)) if c else ("road", int(s), int(j))
        for s, j, c in zip(section, break_index, is_connector)
    ]
    ids = {key: n for n, key in enumerate(dict.fromkeys(keys))}
    roadblock = np.array([ids[key] for key in keys])

    links_from = {}
    for link in network.links:
        links_from.setdefault((link.from_section, link.from_slot), []).append(link)
    by_lane = {}
    for n, (s, l) in enumerate(zip(section, slot)):
        by_lane.setdefault((int(s), int(l)), []).append(n)
    successors = np.full((len(section), SIM_SUCCESSORS), -1)
    for (s, l), members in by_lane.items():
        for a, b in zip(members[:-1], members[1:]):
            successors[a, 0] = b
        last = members[-1]
        nexts = []
        for link in links_from.get((s, l), ()):
            for m in by_lane.get((link.to_section, link.to_slot), []):
                if start[m] - 0.01 <= link.to_station < end[m] - 0.01:
                    nexts.append(m)
        successors[last, : min(len(nexts), SIM_SUCCESSORS)] = nexts[:SIM_SUCCESSORS]
    # Neighbours: the segment of the slot to the left / right over the same break interval, -1 if none.
    lane_keys = section * max_slots + slot
    num_breaks = int(break_index.max()) + 1
    segment_keys = lane_keys * num_breaks + break_index
    key_order = np.argsort(segment_keys)
    sorted_keys = segment_keys[key_order]

    def find(keys, valid):
        pos = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
        return np.where(valid & (sorted_keys[pos] == keys), key_order[pos], -1)

    left = find(segment_keys - num_breaks, slot >= 1)
    right = find(segment_keys + num_breaks, slot + 1 < max_slots)
    order = np.lexsort((start, lane_keys))
    return LaneTable(
        section=section, slot=slot, start=start, end=end, width=geom.slot_width[section, slot],
        roadblock=roadblock, is_connector=is_connector, light=geom.light[section], speed_limit=limit,
        limit_known=known, dense=dense, successors=successors, left_neighbor=left, right_neighbor=right,
        lookup_keys=lane_keys[order], lookup_starts=start[order], lookup_rows=order,
    )


def route_roadblocks(lanes: LaneTable, route: list[roads.RouteStep]) -> list[int]:
    """Roadblocks the ego's route passes, in route order (including 100 m behind its start)."""
    blocks = []
    for n, step in enumerate(route):
        lo = step.entry_station - (100.0 if n == 0 else 0.0)
        here = (lanes.section == step.section) & (lanes.end > lo) & (lanes.start < step.exit_station)
        for row in np.flatnonzero(here)[np.argsort(lanes.start[here], kind="stable")]:
            if lanes.roadblock[row] not in blocks:
                blocks.append(int(lanes.roadblock[row]))
    return blocks


# ----------------------------------------------------------------------------------------------------------------
# The scene arrays.


@dataclasses.dataclass(frozen=True)
class EgoFrame:
    """The ego frame at the current step: origin at the rear axle, x along the ego's heading."""

    origin: np.ndarray
    theta: float

    def points(self, points):
        return geometry.to_frame(points, self.origin, self.theta)

    def vectors(self, vectors):
        return geometry.rotate_vectors(vectors, -self.theta)

    def headings(self, headings):
        return geometry.wrap_angle(headings - self.theta)


def padded(rows: np.ndarray, count: int, fill=0, dtype=np.float32) -> np.ndarray:
    """``rows`` [n, ...] in a [count, ...] array padded with ``fill`` (n <= count)."""
    shape = (count,) + rows.shape[1:]
    out = np.zeros(shape, dtype) if fill == 0 else np.full(shape, fill, dtype)
    out[: len(rows)] = rows[:count]
    return out


def lane_features(centre, left, right, light_state) -> np.ndarray:
    """[L, P, 12] x, y, dx, dy, left-centre, right-centre, light one-hot (ego frame)."""
    delta = np.concatenate([np.diff(centre, axis=1), np.zeros_like(centre[:, :1])], axis=1)
    one_hot = np.broadcast_to(np.eye(4)[light_state][:, None, :], centre.shape[:2] + (4,))
    return np.concatenate([centre, delta, left - centre, right - centre, one_hot], axis=-1)


def fill_lane_slots(scene: dict, data_config, frame, polylines, lane_distance: np.ndarray, on_route: np.ndarray,
                    light_state: np.ndarray, speed_limit: np.ndarray, limit_known: np.ndarray) -> None:
    """Writes ``lanes`` / ``route_lanes`` and their speed-limit keys: the lanes within :data:`QUERY_RADIUS` of the
    ego, nearest first, cut to the slot count, resampled to the slot's points, in the ego frame.

    Shared by the synthetic scenes and the ScenarioNet converter, so both fill the slots by one rule.

    Args:
        scene: the scene dict being built (written in place).
        data_config: ``config.data`` (slot counts and points per lane).
        frame: the :class:`EgoFrame` at the current step.
        polylines: ``points -> (centre, left, right)`` world polylines [L, points, 2] of every lane.
        lane_distance: [L] distance from the ego to each lane (m).
        on_route: [L] bool, the lane belongs to the route.
        light_state, speed_limit, limit_known: [L] per lane, at the current step.
    """
    c = data_config
    for prefix, count, points, member in (
        ("lanes", c.lane_num, c.lane_len, np.ones(len(lane_distance), bool)),
        ("route_lanes", c.route_num, c.route_len, on_route),
    ):
        rows = np.flatnonzero(member & (lane_distance <= QUERY_RADIUS))
        rows = rows[np.argsort(lane_distance[rows], kind="stable")][:count]
        centre, left, right = (frame.points(poly[rows]) for poly in polylines(points))
        scene[prefix] = padded(lane_features(centre, left, right, light_state[rows]), count)
        known = limit_known[rows]
        scene[f"{prefix}_speed_limit"] = padded(np.where(known, speed_limit[rows], 0.0)[:, None], count)
        scene[f"{prefix}_has_speed_limit"] = padded(known[:, None], count, False, bool)


def nearest_fill(valid: np.ndarray) -> np.ndarray:
    """Index of the nearest valid frame for each frame of rows [N, T] (every row has a valid frame)."""
    t = np.arange(valid.shape[1])
    last_valid = np.maximum.accumulate(np.where(valid, t, -1), axis=1)
    next_valid = np.minimum.accumulate(np.where(valid, t, valid.shape[1])[:, ::-1], axis=1)[:, ::-1]
    use_next = (last_valid < 0) | ((next_valid < valid.shape[1]) & (next_valid - t < t - last_valid))
    return np.where(use_next, next_valid, last_valid)


def select_neighbours(kind: np.ndarray, valid_now: np.ndarray, distance: np.ndarray, slots: int) -> np.ndarray:
    """Rows for the neighbour slots, nearest first: at most 10 pedestrians + bicycles unless slots would stay empty."""
    dynamic = np.flatnonzero(valid_now & (kind != AgentType.STATIC))
    dynamic = dynamic[np.argsort(distance[dynamic], kind="stable")]
    vulnerable = (kind[dynamic] == AgentType.PEDESTRIAN) | (kind[dynamic] == AgentType.BICYCLE)
    first_vru = dynamic[vulnerable][:MAX_VULNERABLE_NEIGHBOURS]
    vehicles = dynamic[~vulnerable][: slots - len(first_vru)]
    more_vru = dynamic[vulnerable][MAX_VULNERABLE_NEIGHBOURS:][: slots - len(first_vru) - len(vehicles)]
    chosen = np.concatenate([first_vru, vehicles, more_vru]).astype(np.int64)
    return chosen[np.argsort(distance[chosen], kind="stable")]


def ego_log(tracks: Tracks, frame: EgoFrame) -> dict:
    """The ego's rear-axle log in the ego frame: xy, heading, velocity, acceleration, yaw rate."""
    velocity = frame.vectors(tracks.ego_velocity)
    heading = frame.headings(tracks.ego_heading)
    return {
        "xy": frame.points(tracks.ego_xy),
        "heading": heading,
        "velocity": velocity,
        "accel": np.gradient(velocity, clock.DT, axis=0),
        "yaw_rate": np.gradient(geometry.unwrap(heading), clock.DT),
    }


def ego_current_state(ego: dict, now: int) -> np.ndarray:
    """[x, y, cos, sin, vx, vy, ax, ay, steering, yaw rate] with the reference's clips (§8)."""
    speed = float(np.linalg.norm(ego["velocity"][now]))
    omega = float(np.clip(ego["yaw_rate"][now], -YAW_RATE_LIMIT, YAW_RATE_LIMIT))
    steering = float(np.clip(np.arctan(omega * traffic.EGO_WHEELBASE / max(speed, 1e-6)), -STEERING_LIMIT, STEERING_LIMIT))
    if speed < MIN_SPEED_FOR_STEERING:
        omega = steering = 0.0
    return np.array([0, 0, 1, 0, *ego["velocity"][now], *ego["accel"][now], steering, omega], np.float32)


def assemble(
    data_config,
    tracks: Tracks,
    lanes: LaneTable,
    route_blocks: list[int],
    network: roads.RoadNetwork,
    lights: np.ndarray,
    meta: dict,
    now: int | None = None,
) -> dict:
    """All scene arrays (the Diffusion Planner keys, ``sim_*`` and ``meta_*``) for one simulated world.

    Args:
      data_config: ``config.data`` (tensor sizes).
      tracks: the log window's tracks (T steps; the current step is ``data_config.time_len - 1``).
      lanes: the network's lane segments.
      route_blocks: the ego route's roadblocks in order.
      network: the road network (crosswalks, intersection).
      lights: [num_arms, T] light states over the log window.
      meta: ``meta_*`` and string entries, stored as they are.
      now: the log step that is the scene's current one (default: ``time_len - 1``, the log's own). A later one
        gives a training window further into the same drive: its Diffusion Planner keys and ``meta_*`` only, since
        the log then holds less than the closed loop's 15 s after it.
    """
    c = data_config
    window = now is not None and now != c.time_len - 1
    now = c.time_len - 1 if now is None else now
    frame = EgoFrame(tracks.ego_xy[now], float(tracks.ego_heading[now]))
    ego = ego_log(tracks, frame)
    future = slice(now + 1, now + 1 + c.future_len)
    scene = {
        "ego_current_state": ego_current_state(ego, now),
        "ego_agent_future": np.concatenate([ego["xy"], ego["heading"][:, None]], -1)[future].astype(np.float32),
    }

    # Neighbours: agents present now, nearest first; past frames before an agent appeared copy its nearest state.
    xy, heading, velocity = frame.points(tracks.xy), frame.headings(tracks.heading), frame.vectors(tracks.velocity)
    distance_now = np.linalg.norm(xy[:, now], axis=-1)
    chosen = select_neighbours(tracks.kind, tracks.valid[:, now], distance_now, c.agent_num)
    past = np.arange(now - c.time_len + 1, now + 1)
    frames = past[nearest_fill(tracks.valid[chosen][:, past])]
    rows = chosen[:, None]
    h = heading[rows, frames]
    sizes = np.broadcast_to(tracks.size[chosen][:, None, :], h.shape + (2,))
    one_hot = np.broadcast_to(np.eye(3)[tracks.kind[chosen]][:, None, :], h.shape + (3,))
    past_rows = np.concatenate([xy[rows, frames], np.cos(h)[..., None], np.sin(h)[..., None], velocity[rows, frames], sizes, one_hot], -1)
    scene["neighbor_agents_past"] = padded(past_rows.reshape(len(chosen), c.time_len, -1), c.agent_num)
    future_rows = np.concatenate([xy[chosen, future], heading[chosen, future][..., None]], -1)
    future_rows = np.where(tracks.valid[chosen, future][..., None], future_rows, 0.0)
    scene["neighbor_agents_future"] = padded(future_rows.reshape(len(chosen), c.future_len, 3), c.agent_num)

    statics = np.flatnonzero((tracks.kind == AgentType.STATIC) & tracks.valid[:, now])
    statics = statics[np.argsort(distance_now[statics], kind="stable")][: c.static_objects_num]
    h = heading[statics, now]
    static_rows = np.concatenate(
        [xy[statics, now], np.cos(h)[:, None], np.sin(h)[:, None], tracks.size[statics], np.eye(4)[tracks.static_type[statics]]], -1
    )
    scene["static_objects"] = padded(static_rows.reshape(len(statics), c.static_objects_state_dim), c.static_objects_num)

    # Lanes and route lanes: within 100 m, nearest first, 20 points by arc length, light state now.
    dense = frame.points(lanes.dense)
    lane_distance = np.sqrt(dense[..., 0] ** 2 + dense[..., 1] ** 2).min(axis=1)
    light_state = np.where(lanes.light >= 0, lights[np.maximum(lanes.light, 0), now], Light.UNKNOWN)
    on_route = np.isin(lanes.roadblock, route_blocks)
    fill_lane_slots(scene, c, frame, lanes.polylines, lane_distance, on_route, light_state, lanes.speed_limit,
                    lanes.limit_known)

    if not window:
        lane_index = _sim_lane_records(scene, lanes, route_blocks, lights, frame, ego["xy"])
        _sim_agent_records(scene, tracks, lanes, lane_index, chosen, statics, ego, xy, heading, velocity)
        _sim_map_records(scene, network, frame)
    scene.update(meta)
    return scene


def _sim_lane_records(scene, lanes: LaneTable, route_blocks, lights, frame: EgoFrame, ego_path) -> np.ndarray:
    """Adds the ``sim_lane_*``, ``sim_traffic_light`` and ``sim_route_lanes`` keys.

    Returns:
      [L + 1] map from lane-table row (and -1, the last entry) to the sim lane row, -1 where not kept.
    """
    # Distance to the logged path (every 1 s), from every 4th dense lane point: ranking only needs metres.
    samples = frame.points(lanes.dense[:, ::4])
    path = ego_path[::10]
    squared = (samples[:, :, None, 0] - path[:, 0]) ** 2 + (samples[:, :, None, 1] - path[:, 1]) ** 2
    path_distance = np.sqrt(squared.min(axis=(1, 2)))
    keep = np.argsort(path_distance, kind="stable")[:SIM_NUM_LANES]
    new_index = np.full(len(path_distance) + 1, -1)
    new_index[keep] = np.arange(len(keep))
    remap = lambda rows: new_index[rows]  # noqa: E731  (rows of -1 hit the last entry, which stays -1)

    centre, left, right = (frame.points(poly[keep]) for poly in lanes.polylines(SIM_LANE_POINTS))
    scene["sim_lane_centerline"] = padded(centre, SIM_NUM_LANES)
    scene["sim_lane_left"] = padded(left, SIM_NUM_LANES)
    scene["sim_lane_right"] = padded(right, SIM_NUM_LANES)
    scene["sim_lane_valid"] = padded(np.ones(centre.shape[:2], bool), SIM_NUM_LANES, False, bool)
    scene["sim_lane_speed_limit"] = padded(np.where(lanes.limit_known, lanes.speed_limit, 0.0)[keep], SIM_NUM_LANES)
    scene["sim_lane_has_speed_limit"] = padded(lanes.limit_known[keep], SIM_NUM_LANES, False, bool)
    scene["sim_lane_successors"] = padded(remap(lanes.successors[keep]), SIM_NUM_LANES, -1, np.int32)
    scene["sim_lane_left_neighbor"] = padded(remap(lanes.left_neighbor[keep]), SIM_NUM_LANES, -1, np.int32)
    scene["sim_lane_right_neighbor"] = padded(remap(lanes.right_neighbor[keep]), SIM_NUM_LANES, -1, np.int32)
    scene["sim_lane_roadblock"] = padded(lanes.roadblock[keep], SIM_NUM_LANES, -1, np.int32)
    scene["sim_lane_is_connector"] = padded(lanes.is_connector[keep], SIM_NUM_LANES, False, bool)
    light_log = np.where(lanes.light[keep, None] >= 0, lights[np.maximum(lanes.light[keep], 0)], Light.UNKNOWN)
    scene["sim_traffic_light"] = padded(light_log, SIM_NUM_LANES, Light.UNKNOWN, np.int8)
    route = []
    for block in route_blocks:
        members = np.flatnonzero(lanes.roadblock[keep] == block)
        route += list(members[np.argsort(lanes.slot[keep][members], kind="stable")])
    scene["sim_route_lanes"] = padded(np.array(route, np.int64), SIM_ROUTE_LANES, -1, np.int32)
    return new_index


def _sim_agent_records(scene, tracks, lanes, lane_index, chosen, statics, ego, xy, heading, velocity):
    """Adds the ``sim_ego_*``, ``sim_agent_*`` and timing keys."""
    steps = tracks.ego_xy.shape[0]
    ego_lane = lane_index[lanes.locate(tracks.ego_lane_key, tracks.ego_lane_station)]
    scene["sim_ego_state"] = np.concatenate(
        [ego["xy"], ego["heading"][:, None], ego["velocity"], ego["accel"]], -1
    ).astype(np.float32)
    scene["sim_ego_lane"] = ego_lane.astype(np.int32)
    scene["sim_ego_size"] = np.array([traffic.EGO_WIDTH, traffic.EGO_LENGTH], np.float32)
    scene["sim_ego_rear_axle_to_center"] = np.float32(traffic.EGO_REAR_AXLE_TO_CENTER)
    scene["sim_ego_wheelbase"] = np.float32(traffic.EGO_WHEELBASE)

    # Rows: the neighbour slots first (row i = slot i), then every other agent, nearest to the ego's path first.
    gap = tracks.xy - tracks.ego_xy[None]
    distance = np.where(tracks.valid, np.sqrt(gap[..., 0] ** 2 + gap[..., 1] ** 2), np.inf).min(axis=1)
    others = np.isfinite(distance)
    others[chosen] = False
    rest = np.flatnonzero(others)  # np.setdiff1d(np.flatnonzero(np.isfinite(distance)), chosen)
    rest = rest[np.argsort(distance[rest], kind="stable")]
    rows = np.concatenate([chosen, rest])[:SIM_NUM_AGENTS].astype(np.int64)
    valid = tracks.valid[rows]
    state = np.zeros((SIM_NUM_AGENTS, steps, 5), np.float32)  # rows, then zero padding; zero where invalid
    n = len(rows)
    state[:n, :, :2], state[:n, :, 2], state[:n, :, 3:] = xy[rows], heading[rows], velocity[rows]
    state[:n][~valid] = 0.0
    scene["sim_agent_state"] = state
    agent_lane = lane_index[lanes.locate(tracks.lane_key[rows], tracks.lane_station[rows])]
    write_sim_agent_rows(scene, rows, chosen, statics, valid, tracks.size[rows], tracks.kind[rows],
                         tracks.static_type[rows], np.where(valid, agent_lane, -1))
    scene["sim_num_steps"] = np.int32(steps)
    scene["sim_current_index"] = np.int32(scene["neighbor_agents_past"].shape[1] - 1)
    scene["sim_dt"] = np.float32(clock.DT)


def write_sim_agent_rows(scene: dict, rows: np.ndarray, chosen: np.ndarray, statics: np.ndarray, valid: np.ndarray,
                         size: np.ndarray, kind: np.ndarray, static_type: np.ndarray, agent_lane: np.ndarray) -> None:
    """Writes the ``sim_agent_*`` keys other than the state, padded to :data:`SIM_NUM_AGENTS` rows.

    Shared by the synthetic scenes and the ScenarioNet converter.

    Args:
        rows: source row of each sim agent: the neighbour slots first (row i = slot i), then the others.
        chosen: the source rows in the neighbour slots; statics: the source rows in the static-object slots.
        valid, size, kind, static_type, agent_lane: per sim agent (``agent_lane`` -1 where unknown or invalid).
    """
    scene["sim_agent_valid"] = padded(valid, SIM_NUM_AGENTS, False, bool)
    scene["sim_agent_size"] = padded(size, SIM_NUM_AGENTS)
    scene["sim_agent_type"] = padded(kind, SIM_NUM_AGENTS, -1, np.int32)
    scene["sim_agent_static_type"] = padded(static_type, SIM_NUM_AGENTS, -1, np.int32)
    slot = np.full(len(rows), -1)
    slot[: len(chosen)] = np.arange(len(chosen))
    scene["sim_agent_slot"] = padded(slot, SIM_NUM_AGENTS, -1, np.int32)
    static_slot = np.full(len(rows), -1)
    for n, row in enumerate(statics):
        static_slot[rows == row] = n
    scene["sim_agent_static_slot"] = padded(static_slot, SIM_NUM_AGENTS, -1, np.int32)
    scene["sim_agent_lane"] = padded(agent_lane, SIM_NUM_AGENTS, -1, np.int32)


def _sim_map_records(scene, network: roads.RoadNetwork, frame: EgoFrame) -> None:
    """Adds the crosswalk and intersection polygons."""
    crosswalks = np.zeros((SIM_CROSSWALKS, 4, 2), np.float32)
    crosswalk_valid = np.zeros(SIM_CROSSWALKS, bool)
    for n, polygon in enumerate(network.crosswalks[:SIM_CROSSWALKS]):
        crosswalks[n], crosswalk_valid[n] = frame.points(polygon), True
    scene["sim_crosswalk_polygon"], scene["sim_crosswalk_valid"] = crosswalks, crosswalk_valid
    polygon = np.zeros((1, SIM_INTERSECTION_VERTICES, 2), np.float32)
    polygon_valid = np.zeros((1, SIM_INTERSECTION_VERTICES), bool)
    if network.intersection is not None:
        vertices = network.intersection[:SIM_INTERSECTION_VERTICES]
        polygon[0, : len(vertices)], polygon_valid[0, : len(vertices)] = frame.points(vertices), True
    scene["sim_intersection_polygon"], scene["sim_intersection_valid"] = polygon, polygon_valid


def sim_key_spec(num_steps: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of every ``sim_*`` key for a log of ``num_steps`` steps (fixed per dataset)."""
    f32, i32, boolean, i8 = np.dtype(np.float32), np.dtype(np.int32), np.dtype(np.bool_), np.dtype(np.int8)
    T, A, L, P = num_steps, SIM_NUM_AGENTS, SIM_NUM_LANES, SIM_LANE_POINTS
    return {
        "sim_num_steps": ((), i32),
        "sim_current_index": ((), i32),
        "sim_dt": ((), f32),
        "sim_ego_state": ((T, 7), f32),
        "sim_ego_lane": ((T,), i32),
        "sim_ego_size": ((2,), f32),
        "sim_ego_rear_axle_to_center": ((), f32),
        "sim_ego_wheelbase": ((), f32),
        "sim_agent_state": ((A, T, 5), f32),
        "sim_agent_valid": ((A, T), boolean),
        "sim_agent_size": ((A, 2), f32),
        "sim_agent_type": ((A,), i32),
        "sim_agent_static_type": ((A,), i32),
        "sim_agent_slot": ((A,), i32),
        "sim_agent_static_slot": ((A,), i32),
        "sim_agent_lane": ((A, T), i32),
        "sim_lane_centerline": ((L, P, 2), f32),
        "sim_lane_left": ((L, P, 2), f32),
        "sim_lane_right": ((L, P, 2), f32),
        "sim_lane_valid": ((L, P), boolean),
        "sim_lane_speed_limit": ((L,), f32),
        "sim_lane_has_speed_limit": ((L,), boolean),
        "sim_lane_successors": ((L, SIM_SUCCESSORS), i32),
        "sim_lane_left_neighbor": ((L,), i32),
        "sim_lane_right_neighbor": ((L,), i32),
        "sim_lane_roadblock": ((L,), i32),
        "sim_lane_is_connector": ((L,), boolean),
        "sim_traffic_light": ((L, T), i8),
        "sim_route_lanes": ((SIM_ROUTE_LANES,), i32),
        "sim_crosswalk_polygon": ((SIM_CROSSWALKS, 4, 2), f32),
        "sim_crosswalk_valid": ((SIM_CROSSWALKS,), boolean),
        "sim_intersection_polygon": ((1, SIM_INTERSECTION_VERTICES, 2), f32),
        "sim_intersection_valid": ((1, SIM_INTERSECTION_VERTICES), boolean),
    }


def meta_key_spec() -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of every ``meta_*`` key."""
    spec = {f"meta_{name}": ((), np.dtype(np.int32)) for name in
            ("style", "road_type", "ego_maneuver", "traffic_density", "seed", "index", "attempt", "window")}
    spec.update({f"meta_{name}": ((), np.dtype(np.float32)) for name in drivers.PARAMETER_NAMES})
    return spec
