"""The route's centre line: the chain of lanes a rule-based planner follows (PDM-Closed's centre line, in JAX).

nuPlan gives every planner the route as roadblocks and the map as a lane graph; PDM-Closed searches that graph for a
chain of lanes through the route. Here the chain starts at the route lane under the ego and follows successors that
are route lanes; where a lane ends without one (a lane drop, a lane the route leaves), it moves to the route lane of
the same roadblock that goes on, as a driver changes lanes. The chain's centre lines are resampled at a fixed
spacing; a lane change is a smooth blend from one lane's centre line into the other's over the stretch before the
lane ends.

One scenario at a time (``vmap`` over a batch); fixed shapes throughout, so it runs inside the rollout's jit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mdiff_jax.sim.geometry import wrap_angle

SPACING = 1.0  # m between the path's points
NUM_POINTS = 400  # the path's length: 400 m from the start lane's beginning
MAX_LANES = 24  # lanes of the chain (25-45 m each in the synthetic maps and in nuPlan's)
MAX_HEADING_ERROR = jnp.pi / 3  # a start lane may point at most this far from the ego's heading


def _start_lane(scn, pose, is_route):
    """The route lane nearest the rear axle ``pose`` [3] among those heading within 60 degrees of it."""
    centre, valid = scn["lane_centerline"], scn["lane_valid"]
    d = jnp.linalg.norm(centre - pose[:2], axis=-1)
    d = jnp.where(valid, d, jnp.inf)
    nearest = jnp.argmin(d, axis=-1)
    step = jnp.take_along_axis(jnp.diff(centre, axis=1), jnp.minimum(nearest, centre.shape[1] - 2)[:, None, None],
                               axis=1)[:, 0]
    aligned = jnp.abs(wrap_angle(jnp.arctan2(step[:, 1], step[:, 0]) - pose[2])) < MAX_HEADING_ERROR
    ok = valid.any(-1) & aligned
    cost = jnp.where(ok & is_route, d.min(-1), jnp.inf)
    fallback = jnp.where(ok, d.min(-1), jnp.inf)  # no route lane under the ego: the nearest aligned lane
    return jnp.where(jnp.isfinite(cost.min()), jnp.argmin(cost), jnp.argmin(fallback))


def _route_successor(scn, lane, is_route, used):
    """The straightest successor of ``lane`` that is an unused route lane, or -1."""
    succ = scn["lane_successors"][lane]
    ok = (succ >= 0) & is_route[jnp.maximum(succ, 0)] & ~used[jnp.maximum(succ, 0)]
    centre = scn["lane_centerline"]
    end = centre[lane, -1] - centre[lane, -2]
    start = centre[jnp.maximum(succ, 0), 1] - centre[jnp.maximum(succ, 0), 0]
    turn = jnp.abs(wrap_angle(jnp.arctan2(start[:, 1], start[:, 0]) - jnp.arctan2(end[1], end[0])))
    return jnp.where(ok.any(), succ[jnp.argmin(jnp.where(ok, turn, jnp.inf))], -1)


def lane_chain(scn, pose) -> tuple[jax.Array, jax.Array]:
    """The route's lanes from the one under ``pose``: ([MAX_LANES] lane rows, -1 once the chain ends; [MAX_LANES] the
    lane each one blends into, itself unless the route changes lanes there).

    A lane without a route successor blends into the route lane of its roadblock (the parallel lanes of one
    stretch) that has one, nearest first; the chain goes on from that lane's successor.
    """
    num = scn["lane_centerline"].shape[0]
    is_route = jnp.zeros(num, bool).at[jnp.maximum(scn["route_lanes"], 0)].max(scn["route_lanes"] >= 0)
    lanes = jnp.arange(num)

    def step(used, lane):
        here = jnp.maximum(lane, 0)
        ahead = _route_successor(scn, here, is_route, used)
        onward = jax.vmap(lambda other: _route_successor(scn, other, is_route, used))(lanes)
        parallel = ((scn["lane_roadblock"] == scn["lane_roadblock"][here]) & is_route & (onward >= 0)
                    & (lanes != here))
        gap = jnp.linalg.norm(scn["lane_centerline"][:, 0] - scn["lane_centerline"][here, 0], axis=-1)
        other = jnp.argmin(jnp.where(parallel, gap, jnp.inf))
        change = (ahead < 0) & parallel.any()
        blend = jnp.where(change, other, here)
        nxt = jnp.where(lane < 0, -1, jnp.where(change, onward[other], ahead))
        used = used.at[jnp.maximum(nxt, 0)].max(nxt >= 0)
        return used, (lane, jnp.where(lane < 0, -1, blend), nxt)

    def body(carry, _):
        used, lane = carry
        used, (row, blend, nxt) = step(used, lane)
        return (used, nxt), (row, blend)

    first = _start_lane(scn, pose, is_route)
    used = jnp.zeros(num, bool).at[first].set(True)
    _, (chain, blend) = jax.lax.scan(body, (used, first), None, length=MAX_LANES)
    return chain, blend


def route_path(scn, pose) -> jax.Array:
    """The route's centre line [NUM_POINTS, 3] (x, y, heading) in the scenario frame from the start of the lane under
    ``pose``; a lane change is a smoothstep blend over one lane's length; past the chain's end it goes straight on."""
    chain, blend = lane_chain(scn, pose)
    here = scn["lane_centerline"][jnp.maximum(chain, 0)]  # [K, Q, 2]
    there = scn["lane_centerline"][jnp.maximum(blend, 0)]
    u = jnp.linspace(0.0, 1.0, here.shape[1])
    weight = jnp.where((blend != chain)[:, None], u * u * u * (10 - 15 * u + 6 * u * u), 0.0)[..., None]
    points = (1 - weight) * here + weight * there
    ok = scn["lane_valid"][jnp.maximum(chain, 0)] & (chain >= 0)[:, None]
    points, ok = points.reshape(-1, 2), ok.reshape(-1)
    step = jnp.linalg.norm(jnp.diff(points, axis=0), axis=-1)
    step = jnp.where(ok[1:] & ok[:-1], step, 0.0)
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(step)])
    # Resampling by arc length: invalid points repeat the last valid one, so they add no length.
    points = points[jax.lax.cummax(jnp.where(ok, jnp.arange(ok.shape[0]), 0))]
    total = cum[-1]
    s = jnp.arange(NUM_POINTS) * SPACING
    xy = jnp.stack([jnp.interp(jnp.minimum(s, total), cum, points[:, i]) for i in range(2)], -1)
    end = jnp.stack([jnp.interp(jnp.array([jnp.maximum(total - 2.0, 0.0), total]), cum, points[:, i])
                     for i in range(2)], -1)
    direction = (end[1] - end[0]) / jnp.maximum(jnp.linalg.norm(end[1] - end[0]), 1e-6)
    xy = xy + jnp.maximum(s - total, 0.0)[:, None] * direction
    d = jnp.gradient(xy, axis=0)
    return jnp.concatenate([xy, jnp.arctan2(d[:, 1], d[:, 0])[:, None]], -1)
