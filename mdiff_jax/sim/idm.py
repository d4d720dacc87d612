"""Reactive agents for CLS-R: IDM along fixed logged paths (closed_loop_metrics.md §6.2 and its [impl] notes).

[dev] (as the spec's [impl] approximation, plus): each IDM agent's rail is its own LOGGED centre path from the
current step on (not the map baselines with greedy successor extension); past the end of its log the agent stops at
the path end (nuPlan: "no lead -> gap = progress to the path end"). Traffic-light stop lines are NOT modelled: an
IDM agent that falls behind its log can reach a light after it turned red and drive through it. Lead search in
each agent's tangent frame (a straight corridor of the agent's width along its heading) instead of Frenet
coordinates on a curved path; Jacobi update of all agents from the previous footprints; radius culling as a
sticky alive mask.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

TARGET_VELOCITY = 10.0
MIN_GAP = 1.0
HEADWAY = 1.5
MAX_ACCEL = 1.0
MAX_DECEL = 2.0
EXPONENT = 4.0
RADIUS = 100.0
VEHICLE = 0


class IDMPaths(NamedTuple):
    """Per-agent rails: logged centres [A, Q, 2], headings [A, Q], cumulative length [A, Q], agent is IDM [A]."""

    xy: jnp.ndarray
    heading: jnp.ndarray
    cum: jnp.ndarray
    is_idm: jnp.ndarray
    target_speed: jnp.ndarray


class IDMState(NamedTuple):
    progress: jnp.ndarray  # [A]
    speed: jnp.ndarray  # [A]
    alive: jnp.ndarray  # [A]


def build_paths(scn, current) -> tuple[IDMPaths, IDMState]:
    """§6.2 initialisation for one scenario: every vehicle valid at ``current`` (a static int) becomes an IDM agent
    on its logged path (invalid later steps repeat the last valid pose); speed |v| from the log; target speed the
    lane limit under the agent (10 m/s if none)."""
    st = scn["agent_state"][:, current:]
    valid = scn["agent_valid"][:, current:]
    t = jnp.arange(st.shape[1])
    last = jax.lax.cummax(jnp.where(valid, t[None], 0), axis=1)
    st = jnp.take_along_axis(st, last[..., None], axis=1)
    xy, heading = st[..., :2], st[..., 2]
    seg = jnp.linalg.norm(jnp.diff(xy, axis=1), axis=-1)
    cum = jnp.concatenate([jnp.zeros_like(seg[:, :1]), jnp.cumsum(seg, axis=1)], axis=1)
    is_idm = (scn["agent_type"] == VEHICLE) & scn["agent_valid"][:, current]
    lane = scn["agent_lane"][:, current]
    has = (lane >= 0) & scn["lane_has_speed_limit"][jnp.maximum(lane, 0)]
    limit = scn["lane_speed_limit"][jnp.maximum(lane, 0)]
    target = jnp.where(has & (limit > 0), limit, TARGET_VELOCITY)
    speed = jnp.linalg.norm(scn["agent_state"][:, current, 3:5], axis=-1)
    return IDMPaths(xy, heading, cum, is_idm, target), IDMState(jnp.zeros_like(speed), speed, is_idm)


def pose_at(paths: IDMPaths, progress):
    """Centre xy [A, 2] and heading [A] at arc length ``progress`` [A] (clamped to the path)."""

    def one(xy, heading, cum, s):
        s = jnp.clip(s, 0.0, cum[-1])
        k = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, cum.shape[0] - 2)
        f = jnp.clip((s - cum[k]) / jnp.maximum(cum[k + 1] - cum[k], 1e-6), 0.0, 1.0)
        dh = jnp.arctan2(jnp.sin(heading[k + 1] - heading[k]), jnp.cos(heading[k + 1] - heading[k]))
        return xy[k] * (1 - f) + xy[k + 1] * f, heading[k] + f * dh

    return jax.vmap(one)(paths.xy, paths.heading, paths.cum, progress)


def states(paths: IDMPaths, state: IDMState) -> jnp.ndarray:
    """[A, 5] centre x, y, heading, vx, vy of the IDM agents."""
    xy, h = pose_at(paths, state.progress)
    vel = state.speed[:, None] * jnp.stack([jnp.cos(h), jnp.sin(h)], -1)
    return jnp.concatenate([xy, h[:, None], vel], -1)


def step(paths: IDMPaths, state: IDMState, size, ego_center, ego_speed, ego_size, others, others_valid, dt=0.1):
    """§6.2 one IDM step of every agent (Jacobi), seeing the ego at t and the open-loop objects at t + 1.

    Args:
      size: [A, 2] agent width, length.
      ego_center: [3] ego box centre pose; ego_speed: scalar; ego_size: (width, length).
      others: [A, 5] open-loop objects' states (zero speed is used for them, as nuPlan); others_valid: [A].
    """
    me = states(paths, state)
    # Obstacles: the ego, the other IDM agents, the open-loop objects.
    ob_xy = jnp.concatenate([ego_center[None, :2], me[:, :2], others[:, :2]], 0)
    ob_h = jnp.concatenate([ego_center[None, 2], me[:, 2], others[:, 2]], 0)
    ob_w = jnp.concatenate([jnp.array([ego_size[0]]), size[:, 0], size[:, 0]], 0)
    ob_l = jnp.concatenate([jnp.array([ego_size[1]]), size[:, 1], size[:, 1]], 0)
    ob_v = jnp.concatenate([jnp.array([ego_speed]), state.speed, jnp.zeros_like(state.speed)], 0)
    ob_ok = jnp.concatenate([jnp.array([True]), state.alive, others_valid], 0)
    n = size.shape[0]
    not_self = jnp.concatenate([jnp.ones((n, 1), bool), ~jnp.eye(n, dtype=bool), jnp.ones((n, n), bool)], 1)

    c, s = jnp.cos(me[:, 2])[:, None], jnp.sin(me[:, 2])[:, None]
    d = ob_xy[None] - me[:, None, :2]
    lon = c * d[..., 0] + s * d[..., 1]
    lat = -s * d[..., 0] + c * d[..., 1]
    in_corridor = (jnp.abs(lat) < (size[:, :1] + ob_w[None]) / 2) & (lon > 0) & ob_ok[None] & not_self
    reach = size[:, 1:] / 2 + state.speed[:, None] * HEADWAY  # projected-footprint quirk
    gap = jnp.maximum(0.0, lon - ob_l[None] / 2 - reach)
    gap = jnp.where(in_corridor, gap, jnp.inf)
    lead = jnp.argmin(gap, axis=1)
    has_lead = jnp.isfinite(gap.min(1))
    dtheta = ob_h[lead] - me[:, 2]
    v_lead = jnp.where(has_lead, ob_v[lead] * jnp.cos(dtheta), 0.0)
    to_end = paths.cum[:, -1] - state.progress
    gap_used = jnp.where(has_lead, gap.min(1), to_end)
    rear_len = jnp.where(has_lead, 0.0, size[:, 1] / 2)

    v = state.speed
    s_star = MIN_GAP + v * HEADWAY + v * (v - v_lead) / (2 * jnp.sqrt(MAX_ACCEL * MAX_DECEL))
    s_alpha = jnp.maximum(gap_used - rear_len, MIN_GAP)
    acc = MAX_ACCEL * (1 - (v / paths.target_speed) ** EXPONENT - (s_star / s_alpha) ** 2)
    acc = jnp.clip(acc, -MAX_DECEL, MAX_ACCEL)
    progress = jnp.minimum(state.progress + v * dt, paths.cum[:, -1])
    speed = jnp.maximum(v + acc * dt, 0.0)
    alive = state.alive & (jnp.linalg.norm(me[:, :2] - ego_center[None, :2], axis=-1) <= RADIUS)
    return IDMState(jnp.where(state.alive, progress, state.progress), jnp.where(state.alive, speed, 0.0), alive)
