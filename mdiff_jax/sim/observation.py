"""Planner input tensors from the simulated state (closed_loop_metrics.md §7 "One step: observe"), the same layout
``mdiff_jax.data.synthetic.assembly.assemble`` writes (``mdiff_jax.data.scene``), built by jittable code for one
scenario (``vmap`` over a batch).

[dev] Differences from the offline assembly: the 10-vulnerable-road-user cap of the neighbour selection is not
applied (plain nearest first); an agent's frames before its first valid history frame copy that frame (gaps inside
the history keep their own rows); lanes are the 21-point ``sim_lane_*`` polylines resampled to ``lane_len`` points
(they are equally spaced by arc length, so the resampling is linear in the index).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mdiff_jax.constants import EGO_WHEELBASE, MIN_SPEED_FOR_STEERING, STEERING_LIMIT, YAW_RATE_LIMIT, wrap_angle

QUERY_RADIUS = 100.0


def to_frame(points, pose):
    """Points [..., 2] in the frame of rear-axle ``pose`` (3,)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = points - pose[:2]
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def rotate(vectors, angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * vectors[..., 0] - s * vectors[..., 1], s * vectors[..., 0] + c * vectors[..., 1]], -1)


def _nearest(distance, ok, count):
    """Indices of the ``count`` nearest rows with ``ok`` (nearest first) and their mask."""
    d = jnp.where(ok, distance, jnp.inf)
    idx = jnp.argsort(d)[:count]
    return idx, jnp.isfinite(d[idx])


def _resample(line, num):
    """[L, Q, 2] equally spaced polylines resampled to ``num`` points."""
    q = line.shape[-2]
    u = jnp.linspace(0.0, q - 1.0, num)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, q - 2)
    f = (u - i0)[:, None]
    return line[..., i0, :] * (1 - f) + line[..., i0 + 1, :] * f


def ego_current_state(speed, accel, steering, yaw_rate):
    """[10] x, y, cos, sin, vx, vy, ax, ay, steering, yaw rate in the ego's own frame, with the reference's clips.

    (ax, ay) is the velocity vector's rate of change seen from the current frame, as the logs give it: the
    longitudinal acceleration and the centripetal v w.
    """
    omega = jnp.clip(yaw_rate, -YAW_RATE_LIMIT, YAW_RATE_LIMIT)
    steer = jnp.clip(jnp.arctan(omega * EGO_WHEELBASE / jnp.maximum(speed, 1e-6)), -STEERING_LIMIT, STEERING_LIMIT)
    slow = speed < MIN_SPEED_FOR_STEERING
    z = jnp.zeros_like(speed)
    return jnp.stack([z, z, z + 1, z, speed, z, accel, speed * yaw_rate, jnp.where(slow, 0.0, steer),
                      jnp.where(slow, 0.0, omega)])


def _lane_block(scn, rows, ok, pose, light_now, num_points):
    centre = to_frame(_resample(scn["lane_centerline"][rows], num_points), pose)
    left = to_frame(_resample(scn["lane_left"][rows], num_points), pose)
    right = to_frame(_resample(scn["lane_right"][rows], num_points), pose)
    delta = jnp.concatenate([jnp.diff(centre, axis=1), jnp.zeros_like(centre[:, :1])], axis=1)
    light = jnp.clip(light_now[rows], 0, 3)
    one_hot = jnp.broadcast_to(jax.nn.one_hot(light, 4)[:, None, :], centre.shape[:2] + (4,))
    feat = jnp.concatenate([centre, delta, left - centre, right - centre, one_hot], -1)
    feat = jnp.where(ok[:, None, None], feat, 0.0)
    has = scn["lane_has_speed_limit"][rows] & ok
    limit = jnp.where(has, scn["lane_speed_limit"][rows], 0.0)
    return feat, limit[:, None], has[:, None]


def observe(scn, agent_hist, agent_hist_valid, ego_pose, ego_current, t_log, data_config) -> dict:
    """The planner's input tensors (``scene.INPUT_KEYS``) for one scenario at log index ``t_log``.

    Args:
      scn: the scenario pytree (:mod:`mdiff_jax.sim.scenario`, no batch axis).
      agent_hist: [A, time_len, 5] the agents' last ``time_len`` centre states (scenario frame), current last.
      agent_hist_valid: [A, time_len].
      ego_pose: [3] current rear-axle pose (scenario frame); ego_current: [10] from :func:`ego_current_state`.
      t_log: traced log index of the current step (traffic lights).
      data_config: ``config.data`` (static sizes).
    """
    c = data_config
    kind = scn["agent_type"]
    now_xy = to_frame(agent_hist[:, -1, :2], ego_pose)
    dist = jnp.linalg.norm(now_xy, axis=-1)
    valid_now = agent_hist_valid[:, -1]
    rows, ok = _nearest(dist, valid_now & (kind >= 0) & (kind <= 2), c.agent_num)
    hist = agent_hist[rows]
    hv = agent_hist_valid[rows]
    first = jnp.argmax(hv, axis=1)
    frame_idx = jnp.maximum(jnp.arange(c.time_len)[None], first[:, None])
    hist = jnp.take_along_axis(hist, frame_idx[..., None], axis=1)
    xy = to_frame(hist[..., :2], ego_pose)
    h = wrap_angle(hist[..., 2] - ego_pose[2])
    vel = rotate(hist[..., 3:5], -ego_pose[2])
    size = jnp.broadcast_to(scn["agent_size"][rows][:, None, :], h.shape + (2,))
    one_hot = jnp.broadcast_to(jax.nn.one_hot(jnp.clip(kind[rows], 0, 2), 3)[:, None, :], h.shape + (3,))
    past = jnp.concatenate([xy, jnp.cos(h)[..., None], jnp.sin(h)[..., None], vel, size, one_hot], -1)
    out = {"ego_current_state": ego_current, "neighbor_agents_past": jnp.where(ok[:, None, None], past, 0.0)}

    srows, sok = _nearest(dist, valid_now & (kind == 3), c.static_objects_num)
    sh = wrap_angle(agent_hist[srows, -1, 2] - ego_pose[2])
    static = jnp.concatenate([now_xy[srows], jnp.cos(sh)[:, None], jnp.sin(sh)[:, None], scn["agent_size"][srows],
                              jax.nn.one_hot(jnp.clip(scn["agent_static_type"][srows], 0, 3), 4)], -1)
    out["static_objects"] = jnp.where(sok[:, None], static, 0.0)

    lane_pts = to_frame(scn["lane_centerline"], ego_pose)
    lane_dist = jnp.where(scn["lane_valid"], jnp.linalg.norm(lane_pts, axis=-1), jnp.inf).min(-1)
    light_now = jax.lax.dynamic_index_in_dim(scn["traffic_light"], t_log, axis=1, keepdims=False)
    near = lane_dist <= QUERY_RADIUS
    lrows, lok = _nearest(lane_dist, near, c.lane_num)
    out["lanes"], out["lanes_speed_limit"], out["lanes_has_speed_limit"] = _lane_block(
        scn, lrows, lok, ego_pose, light_now, c.lane_len)
    route = scn["route_lanes"]
    route_ok = (route >= 0)
    route_dist = jnp.where(route_ok, lane_dist[jnp.maximum(route, 0)], jnp.inf)
    r_idx, rok = _nearest(route_dist, route_ok & (route_dist <= QUERY_RADIUS), c.route_num)
    out["route_lanes"], out["route_lanes_speed_limit"], out["route_lanes_has_speed_limit"] = _lane_block(
        scn, jnp.maximum(route[r_idx], 0), rok, ego_pose, light_now, c.route_len)
    return out
