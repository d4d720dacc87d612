"""The batched closed-loop scenario pytree built from a scene's ``sim_*`` keys (closed_loop_metrics.md §7
"Scenario tensors").

All arrays are in the scenario's fixed frame (the ego frame at the log's current step). Time axis: the full log
(T = 171 steps, current index 20); the simulation covers steps ``current .. current + num_steps``.
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

from mdiff_jax.data.loader import list_scene_files

SIM_KEYS = (
    "sim_ego_state", "sim_agent_state", "sim_agent_valid", "sim_agent_size", "sim_agent_type", "sim_agent_static_type",
    "sim_agent_lane", "sim_lane_centerline", "sim_lane_left", "sim_lane_right", "sim_lane_valid",
    "sim_lane_speed_limit", "sim_lane_has_speed_limit", "sim_lane_successors", "sim_lane_roadblock",
    "sim_lane_is_connector", "sim_traffic_light", "sim_route_lanes", "sim_intersection_polygon",
    "sim_intersection_valid", "sim_current_index",
)


class ScenarioError(ValueError):
    """A scenario is missing a sim_ key or has inconsistent shapes."""


def validate(scene: Mapping, path="<memory>") -> None:
    """Checks the sim_ keys a rollout needs: presence, consistent T / agent / lane sizes, finite values."""
    for k in SIM_KEYS:
        if k not in scene:
            raise ScenarioError(f"{path}: missing key '{k}' (closed-loop evaluation needs the sim_* replay records)")
    t = scene["sim_ego_state"].shape[0]
    a = scene["sim_agent_state"].shape[0]
    l = scene["sim_lane_centerline"].shape[0]
    checks = {
        "sim_ego_state": (t, 7), "sim_agent_state": (a, t, 5), "sim_agent_valid": (a, t), "sim_agent_size": (a, 2),
        "sim_agent_type": (a,), "sim_lane_valid": (l, scene["sim_lane_centerline"].shape[1]),
        "sim_traffic_light": (l, t), "sim_lane_successors": (l, scene["sim_lane_successors"].shape[1]),
    }
    for k, shape in checks.items():
        if tuple(scene[k].shape) != shape:
            raise ScenarioError(f"{path}: key '{k}' has shape {tuple(scene[k].shape)}, expected {shape}")
    for k in SIM_KEYS:
        v = np.asarray(scene[k])
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise ScenarioError(f"{path}: key '{k}' holds non-finite values")


def from_scene(scene: Mapping) -> dict:
    """The scenario pytree (numpy) of one scene: sim_ keys without the prefix, dtypes fixed."""
    validate(scene)
    out = {k[4:]: np.asarray(scene[k]) for k in SIM_KEYS}
    for k in ("agent_valid", "lane_valid", "lane_has_speed_limit", "lane_is_connector", "intersection_valid"):
        out[k] = out[k].astype(bool)
    for k in ("agent_type", "agent_static_type", "agent_lane", "lane_successors", "lane_roadblock", "route_lanes",
              "current_index"):
        out[k] = out[k].astype(np.int32)
    out["traffic_light"] = out["traffic_light"].astype(np.int32)
    return out


def stack(scenarios: Iterable[Mapping]) -> dict:
    """Stacks scenario pytrees on a leading batch axis."""
    scenarios = list(scenarios)
    return {k: np.stack([s[k] for s in scenarios]) for k in scenarios[0]}


def load_dir(data_dir, num: int | None = None) -> tuple[list[dict], list[str]]:
    """Reads up to ``num`` scene npz files from ``data_dir`` (a folder, sorted, or a file list as
    ``data.loader.list_scene_files`` reads it): (raw scene dicts, paths)."""
    paths = [str(p) for p in list_scene_files(data_dir)][:num]
    if not paths:
        raise FileNotFoundError(f"no .npz scene files in {data_dir}")
    return load_files(paths), paths


def load_files(paths: Iterable) -> list[dict]:
    """The raw scene dicts of scene npz files (validated: the sim_ keys a rollout needs)."""
    scenes = []
    for p in paths:
        with np.load(p, allow_pickle=False) as z:
            scene = {k: z[k] for k in z.files if z[k].dtype.kind != "U"}
        validate(scene, p)
        scenes.append(scene)
    return scenes
