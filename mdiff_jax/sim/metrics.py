"""nuPlan closed-loop metrics and score over simulated episodes (closed_loop_metrics.md §8, §9).

One episode is a mapping of arrays for ONE scenario (``vmap`` :func:`score_episode` over a batch):

==================  ==========  =====================================================================================
key                 shape       meaning
==================  ==========  =====================================================================================
ego_pose            (T, 3)      rear-axle x, y, heading (scenario frame)
ego_speed           (T,)        |v_rear| (m/s)
ego_accel_lon       (T,)        centre longitudinal acceleration (§5 quirk: a + d(w^2 + dw/dt))
ego_accel_lat       (T,)        centre lateral acceleration (0 in simulation)
ego_accel_rear      (T,)        |rear-axle acceleration| (the jerk signal)
valid               (T,)        sample exists (fixed-length episodes: all True)
agent_state         (A, T, 5)   box centre x, y, heading, vx, vy (the metric observation: replayed or IDM agents)
agent_valid         (A, T)
agent_size          (A, 2)      width, length
agent_type          (A,)        0 vehicle, 1 pedestrian, 2 bicycle, 3 static object, -1 padding
expert_pose         (N, 3)      the logged expert rear-axle poses from the current step on (progress reference)
lane_*              ...         the scenario's ``sim_lane_*`` tables (centerline, left, right, valid, speed_limit,
                                has_speed_limit, successors, is_connector) and ``intersection_polygon/valid``
==================  ==========  =====================================================================================

Every metric returns a :class:`Metric` (value, valid). :func:`score_episode` returns all of them plus the
aggregated score (§9) and the mean speed; :func:`summarize` averages over scenarios (×100 for the score).
"""

from __future__ import annotations

import functools
from typing import Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.signal import savgol_filter

from mdiff_jax.sim import geometry as geo

STOPPED_SPEED = 0.05  # §8.1
TTC_STOPPED_SPEED = 5e-3  # §8.5
# nuPlan projects 29 steps (2.9 s), but the metric only asks whether the time to collision exceeds 0.95 s, which the
# first 9 decide: projecting further changes no score and costs three times as much.
TTC_STEPS = 9
TTC_DT = 0.1
TTC_THRESHOLD = 0.95
DRIVABLE_TOLERANCE = geo.DRIVABLE_TOLERANCE  # §8.2 (shared with the off-road reward)
DIRECTION_THRESHOLDS = (2.0, 6.0)  # §8.3
DIRECTION_HORIZON = 10  # samples in 1 s at 0.1 s
PROGRESS_MIN = 2.0  # §8.4 score_progress_threshold
MAKING_PROGRESS_MIN = 0.2
MAX_OVERSPEED = 2.23  # §8.6
COMFORT_BOUNDS = {  # §8.7
    "lon_accel": (-4.05, 2.40),
    "lat_accel": 4.89,
    "jerk": 8.37,
    "lon_jerk": 4.13,
    "yaw_rate": 0.95,
    "yaw_accel": 1.93,
}
METRIC_NAMES = ("no_collision", "drivable", "direction", "making_progress", "progress", "ttc", "speed_limit", "comfort")
VEHICLE, PEDESTRIAN, BICYCLE, STATIC = 0, 1, 2, 3


class Metric(NamedTuple):
    """A metric's value and whether it could be evaluated."""

    value: jax.Array
    valid: jax.Array


# ----------------------------------------------------------------------------------------------------------------
# Map and per-sample quantities (§8.0).


class MapContext(NamedTuple):
    """Per-sample containment and lane assignment of the ego (§8.0)."""

    corners: jax.Array  # (T, 4, 2)
    corner_in_lane: jax.Array  # (T, 4, L)
    assigned: jax.Array  # (T,) lane row of the centre, -1 none
    along: jax.Array  # (T,) arc length of the centre on its assigned lane's baseline
    common_or_connected: jax.Array  # (T,)
    in_intersection: jax.Array  # (T,)
    far_corner: jax.Array  # (T,) some corner >= 0.3 m from every drivable polygon


def _succ_matrix(successors, num_lanes):
    """S[p, q] = q is a successor of p."""
    one_hot = (successors[..., None] == jnp.arange(num_lanes)) & (successors[..., None] >= 0)
    return one_hot.any(-2)


def map_context(ep: Mapping) -> MapContext:
    """Containment, lane assignment, common-or-connected and drivable-area distances (§8.0, §8.2).

    Lane assignment [dev]: per sample, among the lanes / connectors containing the centre, the one with the smallest
    heading difference (no candidate-set carry-over).
    """
    pose = ep["ego_pose"]
    centre = geo.ego_center(pose)
    corners = geo.ego_corners(pose)
    poly, pvalid = geo.lane_polygons(ep["lane_left"], ep["lane_right"], ep["lane_valid"])
    lane_ok = ep["lane_valid"].any(-1)
    pvalid = pvalid & lane_ok[:, None]
    corner_in = geo.point_in_polygon(corners[:, :, None, :], poly, pvalid)  # (T, 4, L)
    centre_in = geo.point_in_polygon(centre[:, None, :2], poly, pvalid)  # (T, L)
    s, _, lane_heading = geo.project_polyline(centre[:, None, :2], ep["lane_centerline"], ep["lane_valid"])
    hdiff = jnp.abs(geo.wrap_angle(centre[:, None, 2] - lane_heading))
    cost = jnp.where(centre_in, hdiff, jnp.inf)
    best = jnp.argmin(cost, axis=-1)
    assigned = jnp.where(centre_in.any(-1), best, -1)
    along = jnp.take_along_axis(s, best[:, None], -1)[:, 0]

    num = poly.shape[0]
    succ = _succ_matrix(ep["lane_successors"], num)
    reach = succ | jnp.eye(num, dtype=bool)  # reach[p, q]: q is p or a successor of p
    all_in = corner_in.any(-1).all(-1)
    one_holds_all = corner_in.all(-2).any(-1)
    rear_l, rear_r = corner_in[:, 1], corner_in[:, 2]
    fi = lambda a: a.astype(jnp.float32)
    rear_pair = (fi(rear_l) @ fi(reach) * fi(rear_r)).sum(-1) + (fi(rear_r) @ fi(reach) * fi(rear_l)).sum(-1) > 0
    # q reachable from some polygon of each rear corner, and each front corner's polygon reachable from q.
    q_from_rear = (fi(rear_l) @ fi(reach) > 0) & (fi(rear_r) @ fi(reach) > 0)
    q_to_front = (fi(corner_in[:, 0]) @ fi(reach).T > 0) & (fi(corner_in[:, 3]) @ fi(reach).T > 0)
    cc = all_in & (one_holds_all | (rear_pair & (q_from_rear & q_to_front).any(-1)))

    inter = ep["intersection_polygon"]
    ivalid = ep["intersection_valid"]
    in_inter = geo.point_in_polygon(pose[:, None, :2], inter, ivalid).any(-1)
    d_lane = geo.point_polygon_distance(corners[:, :, None, :], poly, pvalid).min(-1)
    d_inter = geo.point_polygon_distance(corners[:, :, None, :], inter, ivalid).min(-1)
    far = (jnp.minimum(d_lane, d_inter) >= DRIVABLE_TOLERANCE).any(-1)
    return MapContext(corners, corner_in, assigned, along, cc, in_inter, far)


def _relative_angle(ego_pose, agent_xy):
    """|angle| between the ego heading and (agent centre - ego rear axle) (§7)."""
    d = agent_xy - ego_pose[..., :2]
    return jnp.abs(geo.wrap_angle(jnp.arctan2(d[..., 1], d[..., 0]) - ego_pose[..., 2]))


def _agent_corners(ep):
    st = ep["agent_state"]
    size = ep["agent_size"][:, None, :]
    return geo.box_corners(st[..., 0], st[..., 1], st[..., 2], jnp.broadcast_to(size[..., 0], st.shape[:2]),
                           jnp.broadcast_to(size[..., 1], st.shape[:2]))  # (A, T, 4, 2)


# ----------------------------------------------------------------------------------------------------------------
# §8.1 No at-fault collisions.


class Collisions(NamedTuple):
    metric: Metric
    atfault_t: jax.Array  # (T,) an at-fault first collision happens at t
    collided_by: jax.Array  # (A, T) track collided at or before t


def no_at_fault_collisions(ep: Mapping, ctx: MapContext) -> Collisions:
    """§8.1: one collision per track at its first overlap, classified STOPPED_EGO / STOPPED_TRACK / ACTIVE_REAR /
    ACTIVE_FRONT / ACTIVE_LATERAL; multiplier prod_c max(0, 1 - n_c / (thr_c + 1)) with thresholds VRU 0, vehicle 0,
    object 1."""
    t_len = ep["ego_pose"].shape[0]
    live = ep["agent_valid"] & (ep["agent_type"][:, None] >= 0) & ep["valid"][None, :]
    boxes = _agent_corners(ep)
    overlap = geo.convex_overlap(ctx.corners[None], boxes) & live  # (A, T)
    first = jnp.argmax(overlap, axis=1)
    hit = overlap.any(1)
    at = lambda arr: jnp.take_along_axis(arr, first[:, None], 1)[:, 0]
    st = ep["agent_state"]
    track_speed = at(jnp.linalg.norm(st[..., 3:5], axis=-1))
    ego_speed = ep["ego_speed"][first]
    ego_pose = ep["ego_pose"][first]
    stopped_ego = ego_speed <= STOPPED_SPEED
    stopped_track = (ep["agent_type"] == STATIC) | (track_speed <= STOPPED_SPEED)
    track_xy = jnp.stack([at(st[..., 0]), at(st[..., 1])], -1)
    rear = _relative_angle(ego_pose, track_xy) > np.deg2rad(150)
    bumper = ctx.corners[first][:, jnp.array([0, 3])]  # (A, 2, 2) FL -> FR
    box_at = jnp.take_along_axis(boxes, first[:, None, None, None], 1)[:, 0]
    front = geo.convex_overlap(bumper, box_at)
    cc = ctx.common_or_connected[first]
    at_fault_active = jnp.where(rear, False, jnp.where(front, True, ~cc))
    at_fault = hit & ~stopped_ego & (stopped_track | at_fault_active)
    kind = ep["agent_type"]
    n_vru = jnp.sum(at_fault & ((kind == PEDESTRIAN) | (kind == BICYCLE)))
    n_veh = jnp.sum(at_fault & (kind == VEHICLE))
    n_obj = jnp.sum(at_fault & (kind == STATIC))
    value = (jnp.maximum(0.0, 1.0 - n_vru / 1.0) * jnp.maximum(0.0, 1.0 - n_veh / 1.0)
             * jnp.maximum(0.0, 1.0 - n_obj / 2.0))
    steps = jnp.arange(t_len)
    atfault_t = ((first[:, None] == steps[None]) & at_fault[:, None]).any(0)
    collided_by = hit[:, None] & (steps[None] >= first[:, None])
    return Collisions(Metric(value, jnp.array(True)), atfault_t, collided_by)


# ----------------------------------------------------------------------------------------------------------------
# §8.2 - §8.6.


def drivable_area_compliance(ep: Mapping, ctx: MapContext) -> Metric:
    """§8.2: 0 if any corner is >= 0.3 m from every lane / connector / intersection polygon at any sample."""
    return Metric(1.0 - jnp.any(ctx.far_corner & ep["valid"]).astype(jnp.float32), jnp.array(True))


def driving_direction_compliance(ep: Mapping, ctx: MapContext) -> Metric:
    """§8.3: progress along the assigned baseline summed over 1 s windows; |min| < 2 m -> 1, < 6 m -> 0.5, else 0."""

    def step(carry, x):
        prev_id, prev_d = carry
        lane, d, ok = x
        has = (lane >= 0) & ok
        same = has & (lane == prev_id)
        delta = jnp.where(same & (prev_d >= 0) & (d != 0), d - prev_d, 0.0)
        new_id = jnp.where(has, lane, prev_id)
        new_d = jnp.where(has, d, prev_d)
        return (new_id, new_d), delta

    _, delta = jax.lax.scan(step, (jnp.int32(-1), jnp.float32(-1.0)), (ctx.assigned, ctx.along, ep["valid"]))
    delta = delta.at[0].set(0.0)
    c = jnp.concatenate([jnp.zeros(1), jnp.cumsum(delta)])
    t = jnp.arange(delta.shape[0])
    window = c[t + 1] - c[jnp.maximum(t - DIRECTION_HORIZON, 0)]
    m = jnp.abs(jnp.minimum(window.min(), 0.0))
    value = jnp.where(m < DIRECTION_THRESHOLDS[0], 1.0, jnp.where(m < DIRECTION_THRESHOLDS[1], 0.5, 0.0))
    return Metric(value, jnp.array(True))


def _path_progress(line, points, mask):
    """Progress of ``points`` along polyline ``line``: s(last valid) - s(first)."""
    valid = jnp.ones(line.shape[0], bool)
    s, _, _ = geo.project_polyline(points, line, valid)
    last = jnp.max(jnp.where(mask, jnp.arange(points.shape[0]), 0))
    return s[last] - s[0]


def ego_progress(ep: Mapping) -> tuple[Metric, Metric]:
    """§8.4 ego progress along the expert route and ego-is-making-progress.

    [dev] The route is the expert's driven centre path (a polyline of its logged box centres), not the chain of route
    roadblock baselines; progress = projection of the final centre - projection of the first.

    Returns:
      (ego_progress_along_expert_route ratio, ego_is_making_progress).
    """
    expert = geo.ego_center(ep["expert_pose"])[:, :2]
    ego = geo.ego_center(ep["ego_pose"])[:, :2]
    seg = jnp.linalg.norm(jnp.diff(expert, axis=0), axis=-1)
    expert_total = seg.sum()
    ego_total = _path_progress(expert, ego, ep["valid"])
    ratio = jnp.where(ego_total < -PROGRESS_MIN, 0.0,
                      jnp.minimum(1.0, jnp.maximum(ego_total, PROGRESS_MIN) / jnp.maximum(expert_total, PROGRESS_MIN)))
    return Metric(ratio, jnp.array(True)), Metric((ratio >= MAKING_PROGRESS_MIN).astype(jnp.float32), jnp.array(True))


def time_to_collision(ep: Mapping, ctx: MapContext, col: Collisions) -> Metric:
    """§8.5: constant-velocity projection of the ego centre box and every relevant track, k = 1..TTC_STEPS steps of
    0.1 s; 1 iff TTC > 0.95 s at every sample (an at-fault collision sets TTC = 0)."""
    centre = geo.ego_center(ep["ego_pose"])  # (T, 3)
    speed = ep["ego_speed"]
    k = jnp.arange(1, TTC_STEPS + 1) * TTC_DT  # (K,)
    ego_dir = jnp.stack([jnp.cos(centre[:, 2]), jnp.sin(centre[:, 2])], -1)
    ego_xy = centre[:, None, :2] + (speed[:, None, None] * ego_dir[:, None, :]) * k[None, :, None]  # (T, K, 2)
    tk = ego_xy.shape[:2]
    ego_box = geo.box_corners(ego_xy[..., 0], ego_xy[..., 1], jnp.broadcast_to(centre[:, None, 2], tk),
                              jnp.full(tk, geo.EGO_WIDTH), jnp.full(tk, geo.EGO_LENGTH))  # (T, K, 4, 2)
    st = ep["agent_state"]
    a_speed = jnp.where(ep["agent_type"][:, None] == STATIC, 0.0, jnp.linalg.norm(st[..., 3:5], axis=-1))
    a_dir = jnp.stack([jnp.cos(st[..., 2]), jnp.sin(st[..., 2])], -1)
    a_xy = st[:, :, None, :2] + (a_speed[..., None, None] * a_dir[:, :, None, :]) * k[None, None, :, None]
    shape = a_xy.shape[:3]
    size = ep["agent_size"]
    wide = lambda a: jnp.broadcast_to(a, shape)
    a_box = geo.box_corners(a_xy[..., 0], a_xy[..., 1], wide(st[:, :, None, 2]), wide(size[:, None, None, 0]),
                            wide(size[:, None, None, 1]))
    hits = geo.convex_overlap(ego_box[None], a_box)  # (A, T, K)
    angle = _relative_angle(ep["ego_pose"][None], st[..., :2])  # (A, T)
    ahead = angle < np.deg2rad(30)
    behind = angle > np.deg2rad(150)
    loose = (~ctx.common_or_connected | ctx.in_intersection)[None]
    relevant = (ep["agent_valid"] & (ep["agent_type"][:, None] >= 0) & ~col.collided_by
                & (ahead | (loose & ~behind)))
    any_hit = (hits & relevant[..., None]).any(0)  # (T, K)
    first_k = jnp.argmax(any_hit, axis=-1)
    ttc = jnp.where(any_hit.any(-1), k[first_k], jnp.inf)
    ttc = jnp.where(speed <= TTC_STOPPED_SPEED, jnp.inf, ttc)
    ttc = jnp.where(col.atfault_t, 0.0, ttc)
    ok = jnp.all((ttc > TTC_THRESHOLD) | ~ep["valid"])
    return Metric(ok.astype(jnp.float32), jnp.array(True))


def speed_limit_compliance(ep: Mapping, ctx: MapContext, dt: float = 0.1) -> Metric:
    """§8.6: overspeed w.r.t. the assigned lane's limit (connectors: max over their predecessors and successors;
    any missing limit -> no violation), score max(0, 1 - sum(viol) dt / (2.23 (t_end - t_0)))."""
    limit, has = ep["lane_speed_limit"], ep["lane_has_speed_limit"] & (ep["lane_speed_limit"] > 0)
    num = limit.shape[0]
    succ = _succ_matrix(ep["lane_successors"], num)
    adj = succ | succ.T
    adj_limit = jnp.where(adj, limit[None], -jnp.inf).max(-1)
    adj_ok = jnp.all(~adj | has[None], -1) & adj.any(-1)
    eff = jnp.where(ep["lane_is_connector"], adj_limit, limit)
    eff_ok = jnp.where(ep["lane_is_connector"], adj_ok, has)
    lane = jnp.maximum(ctx.assigned, 0)
    ok = (ctx.assigned >= 0) & eff_ok[lane] & ep["valid"]
    viol = jnp.where(ok, jnp.maximum(0.0, ep["ego_speed"] - eff[lane]), 0.0)
    duration = jnp.maximum((ep["valid"].sum() - 1) * dt, dt)
    value = jnp.maximum(0.0, 1.0 - viol.sum() * dt / (MAX_OVERSPEED * duration))
    return Metric(value, jnp.array(True))


# ----------------------------------------------------------------------------------------------------------------
# §8.7 Comfort: Savitzky-Golay filters as dense matrices built once per (T, window, order, deriv).


@functools.lru_cache(maxsize=None)
def savgol_matrix(t: int, window: int, order: int, deriv: int = 0, delta: float = 0.1) -> np.ndarray:
    """The [T, T] matrix M with M @ x == scipy savgol_filter(x, min(window, T), order, deriv, delta, mode='interp')."""
    w = min(window, t)
    p = min(order, w - 1)
    return savgol_filter(np.eye(t), w, p, deriv=deriv, delta=delta, axis=0, mode="interp").astype(np.float32)


def comfort(ep: Mapping, dt: float = 0.1) -> tuple[Metric, dict]:
    """§8.7: 1 iff lon / lat acceleration, jerk, lon jerk, yaw rate and yaw acceleration stay inside their bounds."""
    t = ep["ego_pose"].shape[0]
    sg = lambda x, w, p, d=0: jnp.asarray(savgol_matrix(t, w, p, d, dt)) @ x
    lon = sg(ep["ego_accel_lon"], 8, 2)
    lat = sg(ep["ego_accel_lat"], 8, 2)
    jerk = sg(sg(ep["ego_accel_rear"], 8, 2), 15, 2, 1)
    lon_jerk = sg(lon, 15, 2, 1)
    h = ep["ego_pose"][:, 2]
    dh = jnp.diff(h)
    unwrapped = h - 2 * jnp.pi * jnp.concatenate([jnp.zeros(1), jnp.cumsum(jnp.round(dh / (2 * jnp.pi)))])
    yaw_rate = sg(unwrapped, 5, 2, 1)
    yaw_accel = sg(unwrapped, 5, 3, 2)
    b = COMFORT_BOUNDS
    v = ep["valid"]
    inside = lambda ok: jnp.all(ok | ~v)
    parts = {
        "lon_accel": inside((lon > b["lon_accel"][0]) & (lon < b["lon_accel"][1])),
        "lat_accel": inside(jnp.abs(lat) < b["lat_accel"]),
        "jerk": inside(jnp.abs(jerk) < b["jerk"]),
        "lon_jerk": inside(jnp.abs(lon_jerk) < b["lon_jerk"]),
        "yaw_rate": inside(jnp.abs(yaw_rate) < b["yaw_rate"]),
        "yaw_accel": inside(jnp.abs(yaw_accel) < b["yaw_accel"]),
    }
    ok = functools.reduce(jnp.logical_and, parts.values())
    return Metric(ok.astype(jnp.float32), jnp.array(True)), parts


# ----------------------------------------------------------------------------------------------------------------
# §9 Aggregation.


def aggregate(m: Mapping[str, jax.Array]) -> jax.Array:
    """§9: (NC * DAC * MP * DDC) * (5 EP + 5 TTC + 4 SL + 2 C) / 16, in [0, 1]."""
    gates = m["no_collision"] * m["drivable"] * m["making_progress"] * m["direction"]
    return gates * (5 * m["progress"] + 5 * m["ttc"] + 4 * m["speed_limit"] + 2 * m["comfort"]) / 16


def score_episode(ep: Mapping, dt: float = 0.1) -> dict:
    """All §8 metrics of one episode, the §9 score and the mean speed: {name: value} and {name + '_valid': bool}."""
    ctx = map_context(ep)
    col = no_at_fault_collisions(ep, ctx)
    progress, making = ego_progress(ep)
    metrics = {
        "no_collision": col.metric,
        "drivable": drivable_area_compliance(ep, ctx),
        "direction": driving_direction_compliance(ep, ctx),
        "making_progress": making,
        "progress": progress,
        "ttc": time_to_collision(ep, ctx, col),
        "speed_limit": speed_limit_compliance(ep, ctx, dt),
        "comfort": comfort(ep, dt)[0],
    }
    out = {k: m.value for k, m in metrics.items()}
    out.update({k + "_valid": m.valid for k, m in metrics.items()})
    out["score"] = aggregate(out)
    v = ep["valid"]
    out["mean_speed"] = jnp.sum(ep["ego_speed"] * v) / jnp.maximum(v.sum(), 1)
    return out


score_batch = jax.jit(jax.vmap(score_episode))


def summarize(per_scenario: Mapping[str, np.ndarray]) -> dict:
    """Means over scenarios (score ×100, each metric's mean over the scenarios where it is valid)."""
    out = {}
    for k, v in per_scenario.items():
        if k.endswith("_valid"):
            continue
        v = np.asarray(v, np.float64)
        valid = np.asarray(per_scenario.get(k + "_valid", np.ones_like(v, bool)), bool)
        mean = float(v[valid].mean()) if valid.any() else float("nan")
        out[k] = 100.0 * mean if k == "score" else mean
    return out
