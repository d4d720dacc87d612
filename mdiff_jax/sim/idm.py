"""Reactive agents for CLS-R: the logged drive, corrected by IDM where the simulated scene differs from the log
(closed_loop_metrics.md §6.2 and its [impl] notes).

Every vehicle valid at the current step rides its own LOGGED centre path (invalid later steps repeat the last valid
pose; past the end of the log it stops at the path end). Its acceleration is

    a = min(a_track, a_logged_accel + a_idm(simulated scene) - a_idm(logged scene))

``a_track`` brings it to its logged progress and speed; ``a_logged_accel`` is what the log does at this step; the IDM
term (nuPlan's constants, §6.2) is evaluated twice, on the simulated obstacles (the ego, the other IDM agents, the
replayed objects) and on the same obstacles where the log has them. Where the scene is as logged the two IDM terms
cancel and the agent replays its log exactly; where the ego (or an agent that had to brake for it) is closer or
slower than in the log, the agent brakes as much harder as IDM asks for, and once the way is clear it catches up
with its log no faster than IDM allows.

[dev] nuPlan's CLS-R drives every vehicle by IDM alone from the first step. Its agents then leave their logs at once
(IDM's 1 m/s^2 acceleration, 1.5 s headway and a gap measured from v x 1.5 s ahead of the bumper brake far harder than
logged drivers), and a log replay through them scores 80 on Val14 against 94 non-reactive: it is judged for the
agents' departures from the log, not its own. Here log replay scores within a few points of its non-reactive score
(BUILD_NOTES, Closed loop), while an ego that brakes or blocks still makes the vehicles behind it brake.

Other approximations, as the spec's [impl]: traffic-light stop lines are not modelled; lead search in each agent's
tangent frame (a straight corridor of its width along its heading) instead of Frenet coordinates on a curved path;
Jacobi update of all agents from the previous footprints; radius culling as a sticky alive mask.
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
LOG_CATCH_UP = 1.0  # s: an agent behind (or ahead of) its logged place closes the gap at 1/this per second
SMALLEST_GAP = 0.05  # m: IDM's gap term grows without bound as the gap closes; this only keeps it finite
ACCEL_LIMITS = (-7.0, 4.0)  # m/s^2: the hardest an agent brakes (an emergency stop) and accelerates


class IDMPaths(NamedTuple):
    """Per-agent rails: logged centres [A, Q, 2], headings [A, Q], cumulative length [A, Q] (the logged progress at
    each step from the current one), agent is IDM [A], target speed [A]."""

    xy: jnp.ndarray
    heading: jnp.ndarray
    cum: jnp.ndarray
    is_idm: jnp.ndarray
    target_speed: jnp.ndarray


class IDMState(NamedTuple):
    progress: jnp.ndarray  # [A]
    speed: jnp.ndarray  # [A]
    alive: jnp.ndarray  # [A]
    step: jnp.ndarray  # () steps simulated since the current one


class Obstacles(NamedTuple):
    """What an agent may have to brake for: centre xy [N, 2], heading [N], width [N], length [N], speed [N], valid
    [N], and ``not_self`` [A, N] (obstacle n is not agent a itself)."""

    xy: jnp.ndarray
    heading: jnp.ndarray
    width: jnp.ndarray
    length: jnp.ndarray
    speed: jnp.ndarray
    valid: jnp.ndarray
    not_self: jnp.ndarray


def build_paths(scn, current) -> tuple[IDMPaths, IDMState]:
    """§6.2 initialisation for one scenario: every vehicle valid at ``current`` (a static int) becomes an IDM agent
    on its logged path; speed |v| from the log; target speed the lane limit under the agent (10 m/s if none)."""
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
    state = IDMState(jnp.zeros_like(speed), speed, is_idm, jnp.int32(0))
    return IDMPaths(xy, heading, cum, is_idm, target), state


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


def logged_progress(paths: IDMPaths, step):
    """Each agent's logged progress [A] and speed [A] at ``step`` steps after the current one (held past the log)."""
    last = paths.cum.shape[1] - 1
    now = paths.cum[:, jnp.minimum(step, last)]
    return now, (paths.cum[:, jnp.minimum(step + 1, last)] - now) / 0.1


def idm_acceleration(xy, heading, speed, size, to_end, target_speed, obstacles: Obstacles):
    """§6.2 IDM acceleration [A] of agents at ``xy`` [A, 2] / ``heading`` / ``speed``, ``size`` [A, 2] (width,
    length), ``to_end`` [A] path left: the nearest obstacle in a corridor of the agent's width ahead is its lead
    (bumper-to-bumper gap, lead speed along the agent's heading); with none, the path's end.

    [dev] Neither clipped to nuPlan's [-2, 1] m/s^2 nor with its gap measured from v x 1.5 s ahead of the bumper nor
    floored at the 1 m standstill gap: logged drivers follow closer than IDM's 1.5 s headway, so with any of these
    IDM brakes as hard as it may in the logged scene already, the difference to the simulated one, which
    :func:`step` uses, vanishes, and an agent creeps into a stopped ego."""
    c, s = jnp.cos(heading)[:, None], jnp.sin(heading)[:, None]
    d = obstacles.xy[None] - xy[:, None]
    lon = c * d[..., 0] + s * d[..., 1]
    lat = -s * d[..., 0] + c * d[..., 1]
    in_corridor = ((jnp.abs(lat) < (size[:, :1] + obstacles.width[None]) / 2) & (lon > 0) & obstacles.valid[None]
                   & obstacles.not_self)
    gap = jnp.where(in_corridor, jnp.maximum(0.0, lon - (obstacles.length[None] + size[:, 1:]) / 2), jnp.inf)
    lead = jnp.argmin(gap, axis=1)
    has_lead = jnp.isfinite(gap.min(1))
    v_lead = jnp.where(has_lead, obstacles.speed[lead] * jnp.cos(obstacles.heading[lead] - heading), 0.0)
    gap_used = jnp.where(has_lead, gap.min(1), to_end)
    rear_len = jnp.where(has_lead, 0.0, size[:, 1] / 2)
    s_star = MIN_GAP + speed * HEADWAY + speed * (speed - v_lead) / (2 * jnp.sqrt(MAX_ACCEL * MAX_DECEL))
    s_alpha = jnp.maximum(gap_used - rear_len, SMALLEST_GAP)
    return MAX_ACCEL * (1 - (speed / target_speed) ** EXPONENT - (s_star / s_alpha) ** 2)


def _obstacles(ego_center, ego_speed, ego_size, agents, agents_speed, agents_ok, others, others_valid, size):
    """The ego, then the agents, then the open-loop objects (zero speed, as nuPlan) as :class:`Obstacles`."""
    n = size.shape[0]
    return Obstacles(
        xy=jnp.concatenate([ego_center[None, :2], agents[:, :2], others[:, :2]], 0),
        heading=jnp.concatenate([ego_center[None, 2], agents[:, 2], others[:, 2]], 0),
        width=jnp.concatenate([jnp.array([ego_size[0]]), size[:, 0], size[:, 0]], 0),
        length=jnp.concatenate([jnp.array([ego_size[1]]), size[:, 1], size[:, 1]], 0),
        speed=jnp.concatenate([jnp.array([ego_speed]), agents_speed, jnp.zeros(n)], 0),
        valid=jnp.concatenate([jnp.array([True]), agents_ok, others_valid], 0),
        not_self=jnp.concatenate([jnp.ones((n, 1), bool), ~jnp.eye(n, dtype=bool), jnp.ones((n, n), bool)], 1),
    )


def step(paths: IDMPaths, state: IDMState, size, ego_center, ego_speed, ego_size, others, others_valid,
         logged_ego_center, logged_ego_speed, dt=0.1):
    """§6.2 one step of every agent (Jacobi), seeing the ego at t and the open-loop objects at t + 1 (module
    docstring: the logged drive plus IDM's response to where the scene differs from the log).

    Args:
      size: [A, 2] agent width, length.
      ego_center: [3] ego box centre pose; ego_speed: scalar; ego_size: (width, length).
      others: [A, 5] open-loop objects' states; others_valid: [A].
      logged_ego_center, logged_ego_speed: the ego's logged box centre pose [3] and speed at t.
    """
    me = states(paths, state)
    to_end = paths.cum[:, -1] - state.progress
    simulated = _obstacles(ego_center, ego_speed, ego_size, me, state.speed, state.alive, others, others_valid, size)
    a_sim = idm_acceleration(me[:, :2], me[:, 2], state.speed, size, to_end, paths.target_speed, simulated)

    s_log, v_log = logged_progress(paths, state.step)
    log_xy, log_heading = pose_at(paths, s_log)
    logged_agents = jnp.concatenate([log_xy, log_heading[:, None]], -1)
    logged = _obstacles(logged_ego_center, logged_ego_speed, ego_size, logged_agents, v_log, state.alive, others,
                        others_valid, size)
    a_logged = idm_acceleration(log_xy, log_heading, v_log, size, paths.cum[:, -1] - s_log, paths.target_speed, logged)

    progress = jnp.minimum(state.progress + state.speed * dt, paths.cum[:, -1])
    s_next, v_next = logged_progress(paths, state.step + 1)
    v_want = jnp.maximum(v_next + (s_next - progress) / LOG_CATCH_UP, 0.0)
    a_track = (v_want - state.speed) / dt
    a_react = (v_next - v_log) / dt + a_sim - a_logged
    acc = jnp.clip(jnp.minimum(a_track, a_react), *ACCEL_LIMITS)
    speed = jnp.maximum(state.speed + acc * dt, 0.0)
    alive = state.alive & (jnp.linalg.norm(me[:, :2] - ego_center[None, :2], axis=-1) <= RADIUS)
    return IDMState(jnp.where(state.alive, progress, state.progress), jnp.where(state.alive, speed, 0.0), alive,
                    state.step + 1)
