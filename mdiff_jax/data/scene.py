"""The scene format: the Diffusion Planner npz layout, sized by the config.

One scene is a mapping from these keys to arrays (one npz file per scene on disk; a leading batch axis in memory).
Channel meanings (``shared/design/reference_architecture.md`` §8), ego frame at the current rear-axle pose, x forward,
y left, metres, float32 unless noted:

==============================  ==========================  ==========================================================
key                             shape                       channels
==============================  ==========================  ==========================================================
ego_current_state               (ego_state_dim=10,)         x, y, cos h, sin h, vx, vy, ax, ay, steering, yaw rate
neighbor_agents_past            (agent_num, time_len, 11)   x, y, cos h, sin h, vx, vy, width, length,
                                                            one-hot vehicle / pedestrian / bicycle; all-zero = padding
static_objects                  (static_objects_num, 10)    x, y, cos h, sin h, width, length,
                                                            one-hot czone_sign / barrier / traffic_cone / generic
lanes                           (lane_num, lane_len, 12)    x, y, dx, dy, left-centre (x, y), right-centre (x, y),
                                                            one-hot light green / yellow / red / unknown
lanes_speed_limit               (lane_num, 1)               m/s, 0 where unknown
lanes_has_speed_limit           (lane_num, 1) bool
route_lanes                     (route_num, route_len, 12)  as lanes, for the lanes on the route
route_lanes_speed_limit         (route_num, 1)
route_lanes_has_speed_limit     (route_num, 1) bool
ego_agent_future                (future_len, 3)             x, y, heading
neighbor_agents_future          (agent_num, future_len, 3)  x, y, heading; zero where absent
==============================  ==========================  ==========================================================

Files may carry extra keys (``sim_*`` replay records, ``meta_*`` generator metadata, ``map_name``/``token``); the
model never reads them and :func:`scene_spec` does not require them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

INPUT_KEYS = (
    "ego_current_state",
    "neighbor_agents_past",
    "static_objects",
    "lanes",
    "lanes_speed_limit",
    "lanes_has_speed_limit",
    "route_lanes",
    "route_lanes_speed_limit",
    "route_lanes_has_speed_limit",
)
# What the network reads: every input but the route lanes' speed limits (unused by the reference model).
MODEL_INPUT_KEYS = INPUT_KEYS[:7]
TARGET_KEYS = ("ego_agent_future", "neighbor_agents_future")
SCENE_KEYS = INPUT_KEYS + TARGET_KEYS

BOOL_KEYS = frozenset({"lanes_has_speed_limit", "route_lanes_has_speed_limit"})


class FieldSpec(NamedTuple):
    """Expected shape (without the batch axis) and dtype of one scene field."""

    shape: tuple[int, ...]
    dtype: np.dtype


def scene_spec(data_config) -> dict[str, FieldSpec]:
    """Shapes and dtypes of every scene key, from ``config.data``."""
    c = data_config
    f32, boolean = np.dtype(np.float32), np.dtype(np.bool_)
    return {
        "ego_current_state": FieldSpec((c.ego_state_dim,), f32),
        "neighbor_agents_past": FieldSpec((c.agent_num, c.time_len, c.agent_state_dim), f32),
        "static_objects": FieldSpec((c.static_objects_num, c.static_objects_state_dim), f32),
        "lanes": FieldSpec((c.lane_num, c.lane_len, c.lane_state_dim), f32),
        "lanes_speed_limit": FieldSpec((c.lane_num, 1), f32),
        "lanes_has_speed_limit": FieldSpec((c.lane_num, 1), boolean),
        "route_lanes": FieldSpec((c.route_num, c.route_len, c.route_state_dim), f32),
        "route_lanes_speed_limit": FieldSpec((c.route_num, 1), f32),
        "route_lanes_has_speed_limit": FieldSpec((c.route_num, 1), boolean),
        "ego_agent_future": FieldSpec((c.future_len, 3), f32),
        "neighbor_agents_future": FieldSpec((c.agent_num, c.future_len, 3), f32),
    }


def stack_scenes(scenes: list[Mapping[str, np.ndarray]], keys=SCENE_KEYS) -> dict[str, np.ndarray]:
    """Stacks per-scene mappings into one batch (leading axis) for the given keys."""
    return {k: np.stack([s[k] for s in scenes]) for k in keys}
