"""Closed-loop scenarios built by hand: a road along a path, the ego's log driving it, optional other vehicles.

Each builder returns the scenario pytree of :func:`mdiff_jax.sim.scenario.from_scene` (numpy, no batch axis) in the
frame of the ego's pose at the current step, so the tests can say exactly what the log does and where the road is.
"""

from __future__ import annotations

import numpy as np

DT = 0.1
CURRENT = 20
LOG_STEPS = 171  # the synthetic scenes' log: 2 s of past, the current step, 15 s of future
LANE_POINTS = 21
LANE_SLOTS = 80  # lanes padded to this many rows (more than the planner's 70 lane slots)
AGENT_SLOTS = 40  # more rows than the planner's 32 neighbour and 5 static slots


def arc_path(segments, step: float = 0.25) -> np.ndarray:
    """A dense polyline [N, 3] (x, y, heading) from the origin along ``segments`` of (length m, curvature 1/m).
    Keep a curve's road (with 40 m before and 60 m after the path) shorter than its circle: a road that comes
    round to itself has lanes on top of each other."""
    kappa = np.concatenate([np.full(int(round(length / step)), k) for length, k in segments])
    heading = np.concatenate([[0.0], np.cumsum(kappa * step)])
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(step * np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], -1), 0)])
    return np.concatenate([xy, heading[:, None]], -1)


def _along(path: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses [..., 3] at arc lengths ``s`` along ``path`` [N, 3] (linear, heading unwrapped)."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1))])
    return np.stack([np.interp(s, cum, path[:, i]) for i in range(3)], -1)


def drive(path: np.ndarray, speeds: np.ndarray, start: float = 0.0) -> np.ndarray:
    """Rear-axle states [T, 7] (x, y, heading, vx, vy, ax, ay) of a car moving along ``path`` at ``speeds`` [T]
    from arc length ``start`` at step 0."""
    s = start + np.concatenate([[0.0], np.cumsum(speeds[:-1] * DT)])
    pose = _along(path, s)
    velocity = speeds[:, None] * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
    accel = np.gradient(velocity, DT, axis=0)
    return np.concatenate([pose, velocity, accel], -1)


def _lane_rows(path: np.ndarray, width: float, lane_length: float):
    """Centre / left / right polylines [L, 21, 2] of the lanes cutting ``path`` into ~``lane_length`` pieces, and
    the arc length of each lane's midpoint along ``path`` [L]."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1))])
    cuts = np.linspace(0.0, cum[-1], max(int(np.ceil(cum[-1] / lane_length)), 1) + 1)
    rows = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        pose = _along(path, np.linspace(a, b, LANE_POINTS))
        normal = np.stack([-np.sin(pose[:, 2]), np.cos(pose[:, 2])], -1) * (width / 2)
        rows.append((pose[:, :2], pose[:, :2] + normal, pose[:, :2] - normal))
    return [np.stack(part) for part in zip(*rows)] + [(cuts[:-1] + cuts[1:]) / 2]


def road_scenario(path: np.ndarray, speeds: np.ndarray, *, width: float = 3.5, lane_length: float = 30.0,
                  speed_limit: float = 25.0, connectors=(), junction=None, agents=()) -> dict:
    """A one-lane road along ``path`` whose log drives it at ``speeds`` [LOG_STEPS] from ``path``'s start.

    The road starts 40 m behind the log's first pose and ends 60 m past its last. ``connectors``: (start, end) arc
    lengths along the log's path whose lanes are intersection connectors; ``junction``: the intersection polygon
    [V <= 8, 2] in the path's frame. ``agents``: (kind, width, length, states [LOG_STEPS, 5] centre x, y, heading, vx,
    vy in the path's frame, valid [LOG_STEPS]).
    """
    back = np.stack([np.linspace(-40.0, 0.0, 161), np.zeros(161), np.zeros(161)], -1)[:-1]
    end = path[-1]
    ahead = end + np.linspace(0.0, 60.0, 241)[1:, None] * np.array([np.cos(end[2]), np.sin(end[2]), 0.0])
    road = np.concatenate([back, path, ahead])
    ego = drive(road, speeds, start=40.0)
    centre, left, right, middle = _lane_rows(road, width, lane_length)
    num = len(centre)
    is_connector = np.zeros(num, bool)
    for a, b in connectors:
        is_connector |= (middle - 40.0 >= a) & (middle - 40.0 <= b)
    scn = _frame({"ego_state": ego, "centre": centre, "left": left, "right": right}, ego[CURRENT])
    lanes = {
        "lane_centerline": scn["centre"], "lane_left": scn["left"], "lane_right": scn["right"],
        "lane_valid": np.ones((num, LANE_POINTS), bool), "lane_speed_limit": np.full(num, speed_limit, np.float32),
        "lane_has_speed_limit": np.ones(num, bool), "lane_roadblock": np.arange(num, dtype=np.int32),
        "lane_is_connector": is_connector,
        "lane_successors": np.concatenate([np.arange(1, num + 1)[:, None], np.full((num, 3), -1)], 1),
        "traffic_light": np.full((num, LOG_STEPS), 3, np.int32),
    }
    lanes["lane_successors"][-1, 0] = -1
    lanes = {k: _pad(v, LANE_SLOTS, fill) for k, v, fill in
             ((k, v, -1 if k == "lane_successors" else (3 if k == "traffic_light" else 0)) for k, v in lanes.items())}
    polygon = np.zeros((1, 8, 2), np.float32)
    polygon_valid = np.zeros((1, 8), bool)
    if junction is not None:
        polygon[0, :len(junction)] = _points_to_frame(np.asarray(junction, np.float64), ego[CURRENT])
        polygon_valid[0, :len(junction)] = True
    out = {
        "ego_state": scn["ego_state"].astype(np.float32), **lanes,
        "route_lanes": _pad(np.arange(num, dtype=np.int32), 64, -1),
        "intersection_polygon": polygon, "intersection_valid": polygon_valid,
        "current_index": np.int32(CURRENT),
    }
    out.update(_agent_rows(agents, ego[CURRENT]))
    return _typed(out)


def _rotation(origin):
    c, s = np.cos(origin[2]), np.sin(origin[2])
    return np.array([[c, s], [-s, c]])


def _points_to_frame(points, origin):
    return (points - origin[:2]) @ _rotation(origin).T


def _frame(parts: dict, origin) -> dict:
    """Everything in the frame of the rear-axle pose ``origin`` (x, y, heading, ...)."""
    rot = _rotation(origin)
    ego = parts["ego_state"].copy()
    ego[:, :2] = _points_to_frame(ego[:, :2], origin)
    ego[:, 2] = ego[:, 2] - origin[2]
    ego[:, 3:5] = ego[:, 3:5] @ rot.T
    ego[:, 5:7] = ego[:, 5:7] @ rot.T
    return {"ego_state": ego, **{k: _points_to_frame(parts[k], origin) for k in ("centre", "left", "right")}}


def _agent_rows(agents, origin) -> dict:
    rot = _rotation(origin)
    state = np.zeros((AGENT_SLOTS, LOG_STEPS, 5))
    valid = np.zeros((AGENT_SLOTS, LOG_STEPS), bool)
    size = np.zeros((AGENT_SLOTS, 2))
    kind = np.full(AGENT_SLOTS, -1)
    for n, (agent_kind, width, length, states, ok) in enumerate(agents):
        state[n, :, :2] = _points_to_frame(states[:, :2], origin)
        state[n, :, 2] = states[:, 2] - origin[2]
        state[n, :, 3:5] = states[:, 3:5] @ rot.T
        valid[n], size[n], kind[n] = ok, (width, length), agent_kind
    return {"agent_state": state, "agent_valid": valid, "agent_size": size, "agent_type": kind,
            "agent_static_type": np.full(AGENT_SLOTS, -1), "agent_lane": np.where(valid, 0, -1)}


def _pad(rows: np.ndarray, count: int, fill) -> np.ndarray:
    out = np.full((count,) + rows.shape[1:], fill, rows.dtype)
    out[:len(rows)] = rows
    return out


def _typed(scn: dict) -> dict:
    """The dtypes of :func:`mdiff_jax.sim.scenario.from_scene`."""
    out = {}
    for k, v in scn.items():
        v = np.asarray(v)
        if v.dtype.kind == "f":
            v = v.astype(np.float32)
        elif v.dtype.kind in "iu":
            v = v.astype(np.int32)
        out[k] = v
    return out


def car_following(path: np.ndarray, ego_speeds: np.ndarray, lead_start: float, lead_speeds: np.ndarray,
                  width: float = 2.0, length: float = 4.8) -> tuple:
    """A vehicle (``agents`` entry of :func:`road_scenario`) that drives the road's path at ``lead_speeds`` from
    ``lead_start`` metres ahead of the ego's logged first pose (box centre on the path)."""
    back = np.stack([np.linspace(-40.0, 0.0, 161), np.zeros(161), np.zeros(161)], -1)[:-1]
    end = path[-1]
    ahead = end + np.linspace(0.0, 200.0, 801)[1:, None] * np.array([np.cos(end[2]), np.sin(end[2]), 0.0])
    road = np.concatenate([back, path, ahead])
    rows = drive(road, lead_speeds, start=40.0 + lead_start)
    return (0, width, length, np.concatenate([rows[:, :3], rows[:, 3:5]], -1), np.ones(len(rows), bool))
