"""A rule-based anchor in the style of PDM-Closed (Dauner et al., tuplan_garage; closed_loop_metrics.md §11).

Each planning step:

1. the route's centre line (:mod:`mdiff_jax.sim.route`, the observation's ``route_path``) and two copies shifted
   1 m to either side;
2. along each, IDM (PDM's constants: 1.5 m/s^2, 3 m/s^2, 1 m, 1.5 s) towards five target speeds, 0.2 .. 1.0 of
   the speed limit (15 m/s where the map has none), behind the nearest obstacle in the path's corridor: the other
   road users forecast at constant velocity, static objects, and the stop line of a red connector;
3. the 15 proposals scored over their first 4 s by the simulator's own metrics (:mod:`mdiff_jax.sim.metrics`:
   at-fault collisions and drivable area as multipliers, progress, time to collision and comfort weighted 5 / 5 / 2
   as PDM's scorer, progress relative to the best proposal's), the best one planned.

[dev] PDM simulates each proposal through the LQR and the bicycle model before scoring it; here the proposals'
poses are scored as they are (15 LQR rollouts per step cost more than the planner itself). The proposals follow the
centre line from the ego's place on it, so the plan's pose now is that place and the tracker steers back onto the
line (:mod:`mdiff_jax.sim.rollout`'s planner contract). The map the metrics see is the observation's: the 70
nearest lanes, without the intersection polygon or lane successors.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mdiff_jax.constants import DT
from mdiff_jax.sim import geometry, metrics
from mdiff_jax.sim.route import SPACING

OFFSETS = (0.0, -1.0, 1.0)  # m, left positive
SPEED_FRACTIONS = (1.0, 0.8, 0.6, 0.4, 0.2)
FALLBACK_SPEED_LIMIT = 15.0
IDM_ACCEL, IDM_DECEL, IDM_MIN_GAP, IDM_HEADWAY, IDM_EXPONENT = 1.5, 3.0, 1.0, 1.5, 4.0
SCORED_STEPS = 40  # 4 s ...
SCORED_STRIDE = 2  # ... sampled every 0.2 s: half the cost, and a proposal's 4 s are smooth enough for it
SCORED_LANES = 20  # the nearest lanes the scorer's map holds
CORRIDOR_MARGIN = 0.3  # m beyond the two half-widths within which an obstacle is in the ego's way
REAR_AXLE_TO_FRONT = geometry.EGO_REAR_AXLE_TO_CENTER + geometry.EGO_LENGTH / 2
RED = 10  # the red light's channel of a lane point (x, y, dx, dy, left, right, green, yellow, red, unknown)
WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0}
CURVE_LATERAL_ACCEL = 3.0  # m/s^2 in curves, and the braking that gets the speed down before them:
CURVE_BRAKING = 2.0  # the target speed never asks for more (see curve_speed_limits)


def _project(points, path):
    """Arc length and signed lateral offset (left positive) of points [..., 2] on ``path`` [N, 3] (1 m spacing)."""
    d = points[..., None, :] - path[:, :2]
    i = jnp.argmin(jnp.sum(d * d, -1), axis=-1)
    heading = path[i, 2]
    rel = points - path[i, :2]
    along = rel[..., 0] * jnp.cos(heading) + rel[..., 1] * jnp.sin(heading)
    lateral = -rel[..., 0] * jnp.sin(heading) + rel[..., 1] * jnp.cos(heading)
    return i.astype(jnp.float32) + along, lateral, heading


def _at(path, s):
    """Poses [..., 3] at arc lengths ``s`` on ``path`` (linear; headings interpolated on the circle)."""
    n = path.shape[0]
    i = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, n - 2)
    f = jnp.clip(s - i, 0.0, None)[..., None]
    xy = path[i, :2] * (1 - f) + path[i + 1, :2] * f
    dh = geometry.wrap_angle(path[i + 1, 2] - path[i, 2])
    return jnp.concatenate([xy, (path[i, 2] + f[..., 0] * dh)[..., None]], -1)


def _offset(path, offset):
    normal = jnp.stack([-jnp.sin(path[:, 2]), jnp.cos(path[:, 2])], -1)
    return jnp.concatenate([path[:, :2] + offset * normal, path[:, 2:]], -1)


class Obstacles:
    """Everything the ego may have to stop for, forecast at constant velocity: centre xy [O, H, 2] at the planning
    steps, heading [O], width and length [O], speed [O], type (the metrics' codes) [O], valid [O]."""

    def __init__(self, obs, horizon: int):
        agents = obs["neighbor_agents_past"][:, -1]
        statics = obs["static_objects"]
        lanes = obs["lanes"]
        red = (lanes[:, 0, RED] > 0.5) & jnp.any(lanes[:, 0, :2] != 0, -1)
        t = jnp.arange(horizon + 1) * DT
        moving = agents[:, None, :2] + agents[:, None, 4:6] * t[None, :, None]
        still = lambda xy: jnp.broadcast_to(xy[:, None], (xy.shape[0], horizon + 1, 2))  # noqa: E731
        kind = jnp.argmax(agents[:, 8:11], -1)
        self.xy = jnp.concatenate([moving, still(statics[:, :2]), still(lanes[:, 0, :2])], 0)
        self.heading = jnp.concatenate([jnp.arctan2(agents[:, 3], agents[:, 2]), jnp.arctan2(statics[:, 3],
                                        statics[:, 2]), jnp.arctan2(lanes[:, 0, 3], lanes[:, 0, 2])], 0)
        # A stop line is a point on its lane's centre line: only a path through it stops there (the lane beside
        # ours may show red while ours is green).
        self.size = jnp.concatenate([agents[:, 6:8], statics[:, 4:6], jnp.zeros((lanes.shape[0], 2))])
        self.speed = jnp.concatenate([jnp.linalg.norm(agents[:, 4:6], axis=-1),
                                      jnp.zeros(statics.shape[0] + lanes.shape[0])])
        self.kind = jnp.concatenate([kind, jnp.full(statics.shape[0], metrics.STATIC), jnp.full(lanes.shape[0], -1)])
        self.valid = jnp.concatenate([jnp.any(agents[:, :2] != 0, -1) | jnp.any(agents[:, 4:8] != 0, -1),
                                      jnp.any(statics[:, 4:6] != 0, -1), red])
        self.num_agents = agents.shape[0]


class Projection:
    """The obstacles on the route path: arc length, lateral offset (left positive) and speed along the path
    [O, H + 1], computed once and shared by every proposal."""

    def __init__(self, obstacles: Obstacles, path):
        n = obstacles.num_agents
        moving = _project(obstacles.xy[:n], path)
        still = _project(obstacles.xy[n:, 0], path)
        steps = obstacles.xy.shape[1]
        widen = lambda a: jnp.broadcast_to(a[:, None], (a.shape[0], steps))  # noqa: E731
        self.s, self.d, heading = (jnp.concatenate([m, widen(t)], 0) for m, t in zip(moving, still))
        self.along = obstacles.speed[:, None] * jnp.cos(obstacles.heading[:, None] - heading)
        self.rear = self.s - obstacles.size[:, None, 1] / 2
        self.half_width = obstacles.size[:, 0] / 2
        self.valid = obstacles.valid


def curve_speed_limits(path) -> jax.Array:
    """[N] the speed at each point of ``path`` from which the curves ahead can be taken at CURVE_LATERAL_ACCEL,
    braking at CURVE_BRAKING before them: v_i^2 = min(a / |kappa_i|, v_{i+1}^2 + 2 b ds).

    [dev] PDM-Closed has no such limit: it drives every proposal through the tracker before scoring it, and a
    proposal taken too fast leaves the road there. Scoring the proposals' own poses (module docstring) needs it.
    """
    kappa = jnp.abs(jnp.gradient(jnp.unwrap(path[:, 2]))) / SPACING
    v2 = CURVE_LATERAL_ACCEL / jnp.maximum(kappa, 1e-4)

    def back(ahead, here):
        allowed = jnp.minimum(here, ahead + 2 * CURVE_BRAKING * SPACING)
        return allowed, allowed

    _, allowed = jax.lax.scan(back, v2[-1], v2, reverse=True)
    return jnp.sqrt(allowed)


def _idm_profile(on_path: Projection, offset, s0, v0, target, horizon, curve_limits):
    """Arc lengths [horizon + 1] of the rear axle under IDM behind the nearest obstacle in the corridor of the path
    shifted by ``offset``, towards ``target`` or the curve speed limit at the rear axle, whichever is lower."""
    in_way = jnp.abs(on_path.d - offset) < geometry.EGO_WIDTH / 2 + on_path.half_width[:, None] + CORRIDOR_MARGIN
    in_way = in_way & on_path.valid[:, None]

    def step(carry, k):
        s, v = carry
        gap = jnp.where(in_way[:, k] & (on_path.s[:, k] > s), on_path.rear[:, k] - (s + REAR_AXLE_TO_FRONT), jnp.inf)
        lead = jnp.argmin(gap)
        has_lead = jnp.isfinite(gap[lead])
        v_lead = jnp.where(has_lead, jnp.maximum(on_path.along[lead, k], 0.0), 0.0)
        s_star = IDM_MIN_GAP + v * IDM_HEADWAY + v * (v - v_lead) / (2 * jnp.sqrt(IDM_ACCEL * IDM_DECEL))
        interaction = jnp.where(has_lead, (s_star / jnp.maximum(gap[lead], 0.1)) ** 2, 0.0)
        desired = jnp.minimum(target, jnp.interp(s, jnp.arange(curve_limits.shape[0]) * SPACING, curve_limits))
        acc = IDM_ACCEL * (1 - (v / jnp.maximum(desired, 0.1)) ** IDM_EXPONENT - interaction)
        v_next = jnp.maximum(v + jnp.clip(acc, -IDM_DECEL, IDM_ACCEL) * DT, 0.0)
        return (s + v * DT, v_next), s

    _, s = jax.lax.scan(step, (s0, v0), jnp.arange(horizon + 1))
    return s


def _scorer_map(obs):
    """The observation's nearest lanes as the metrics' lane tables (no successors, connectors or junction)."""
    lanes = obs["lanes"][:SCORED_LANES]
    valid = jnp.any(lanes[..., :2] != 0, -1) | jnp.any(lanes[..., 4:8] != 0, -1)
    count = lanes.shape[0]
    return {
        "lane_centerline": lanes[..., :2], "lane_left": lanes[..., :2] + lanes[..., 4:6],
        "lane_right": lanes[..., :2] + lanes[..., 6:8], "lane_valid": valid,
        "lane_speed_limit": obs["lanes_speed_limit"][:SCORED_LANES, 0],
        "lane_has_speed_limit": obs["lanes_has_speed_limit"][:SCORED_LANES, 0],
        "lane_successors": jnp.full((count, 4), -1, jnp.int32), "lane_is_connector": jnp.zeros(count, bool),
        "intersection_polygon": jnp.zeros((1, 3, 2)), "intersection_valid": jnp.zeros((1, 3), bool),
    }


def _episode(poses, obstacles: Obstacles, lane_tables):
    """The metrics' episode of a proposal's first 4 s (rear-axle poses every SCORED_STRIDE steps), the road users
    forecast at constant velocity."""
    poses = poses[:SCORED_STEPS:SCORED_STRIDE]
    dt = DT * SCORED_STRIDE
    speed = jnp.linalg.norm(jnp.diff(poses[:, :2], axis=0), axis=-1) / dt
    speed = jnp.concatenate([speed, speed[-1:]])
    accel = jnp.gradient(speed) / dt
    n = obstacles.num_agents
    xy = obstacles.xy[:n, :SCORED_STEPS:SCORED_STRIDE]
    heading = jnp.broadcast_to(obstacles.heading[:n, None, None], xy.shape[:2] + (1,))
    velocity = obstacles.speed[:n, None, None] * jnp.concatenate([jnp.cos(heading), jnp.sin(heading)], -1)
    return {
        "ego_pose": poses, "ego_speed": speed, "ego_accel_lon": accel, "ego_accel_lat": jnp.zeros_like(speed),
        "ego_accel_rear": jnp.abs(accel), "valid": jnp.ones(poses.shape[0], bool),
        "agent_state": jnp.concatenate([xy, heading, velocity], -1),
        "agent_valid": jnp.broadcast_to(obstacles.valid[:n, None], xy.shape[:2]), "agent_size": obstacles.size[:n],
        "agent_type": jnp.where(obstacles.valid[:n], obstacles.kind[:n], -1), "expert_pose": poses, **lane_tables,
    }


def _score(poses, obstacles, lane_tables):
    """PDM's score parts of one proposal from the simulator's metrics: (the at-fault-collision and drivable-area
    multiplier, the weighted time-to-collision and comfort terms)."""
    ep = _episode(poses, obstacles, lane_tables)
    ctx = metrics.map_context(ep)
    collisions = metrics.no_at_fault_collisions(ep, ctx)
    gates = collisions.metric.value * metrics.drivable_area_compliance(ep, ctx).value
    rest = (WEIGHTS["ttc"] * metrics.time_to_collision(ep, ctx, collisions).value
            + WEIGHTS["comfort"] * metrics.comfort(ep, DT * SCORED_STRIDE)[0].value)
    return gates, rest


def plan_one(obs, horizon: int) -> jax.Array:
    """The plan [horizon + 1, 4] (x, y, cos, sin; its pose now first) of one scene's observation (ego frame)."""
    path = obs["route_path"]
    s0 = jnp.maximum(_project(jnp.zeros(2), path)[0], 0.0)
    v0 = obs["ego_current_state"][4]
    nearest_route = jnp.argmin(jnp.linalg.norm(obs["route_lanes"][:, :, :2], axis=-1).min(-1)
                               + jnp.where(jnp.any(obs["route_lanes"][:, :, :2] != 0, (-1, -2)), 0.0, jnp.inf))
    route_limit = obs["route_lanes_speed_limit"][nearest_route, 0]
    known = obs["route_lanes_has_speed_limit"][nearest_route, 0] & (route_limit > 0)
    limit = jnp.where(known, route_limit, FALLBACK_SPEED_LIMIT)
    obstacles = Obstacles(obs, horizon)
    on_path = Projection(obstacles, path)
    lane_tables = _scorer_map(obs)

    curve_limits = curve_speed_limits(path)

    def proposal(offset, fraction):
        s = _idm_profile(on_path, offset, s0, v0, fraction * limit, horizon, curve_limits)
        return _at(_offset(path, offset), s), s[SCORED_STEPS - 1] - s0

    offsets = jnp.repeat(jnp.array(OFFSETS), len(SPEED_FRACTIONS))
    fractions = jnp.tile(jnp.array(SPEED_FRACTIONS), len(OFFSETS))
    poses, progress = jax.vmap(proposal)(offsets, fractions)
    gates, rest = jax.vmap(lambda p: _score(p, obstacles, lane_tables))(poses)
    best_progress = jnp.max(jnp.where(gates > 0, progress, 0.0))
    relative = jnp.where(best_progress > 1.0, jnp.clip(progress / jnp.maximum(best_progress, 1e-6), 0.0, 1.0), 1.0)
    score = gates * (WEIGHTS["progress"] * relative + rest) / sum(WEIGHTS.values())
    best = jnp.argmax(score)
    chosen = poses[best]
    return jnp.concatenate([chosen[:, :2], jnp.cos(chosen[:, 2:3]), jnp.sin(chosen[:, 2:3])], -1)


def pdm_closed_planner(obs, strategy_id, rng):
    """The rule-based planner (module docstring) as a :mod:`mdiff_jax.sim.rollout` planner: [B, 1, F + 1, 4]."""
    del strategy_id, rng
    horizon = obs["log_future"].shape[1] - 1
    return jax.vmap(lambda o: plan_one(o, horizon))(obs)[:, None]
