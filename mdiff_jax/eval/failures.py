"""Why a closed-loop plan fails: each scenario's kind, the gate that zeroed it, and the worst rollouts to look at.

A scenario's score is the product of four gates (at-fault collision, drivable area, driving direction, making
progress; :func:`mdiff_jax.sim.metrics.aggregate`) times its weighted terms. :func:`breakdown` counts, per scenario
kind and per planner, how often each gate zeroed a scenario; :func:`failing_gates` names them for one scenario.

Kinds are tags, a scenario may carry several: the road (synthetic scenes: their generator's road type and the ego's
manoeuvre; recorded scenes: ``turn``, ``curve`` or ``straight`` from the logged heading change), ``following`` (a
vehicle ahead in the ego's path at the start) and ``stop`` (the expert comes to a stop).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

GATES = {"no_collision": "at-fault collision", "drivable": "drivable area", "direction": "driving direction",
         "making_progress": "no progress"}
ROAD_TYPES = ("straight", "curve", "intersection", "merge")  # mdiff_jax.data.synthetic.roads.RoadType order
MANEUVERS = ("keep lane", "lane change", "lane change", "turn left", "straight through", "turn right", "merge in",
             "lane ends")  # roads.Maneuver order
TURN_DEGREES, CURVE_DEGREES = 45.0, 10.0
FOLLOWING_DISTANCE = 30.0  # m ahead along the logged path
STOP_SPEED = 0.5  # m/s


def _logged_tags(scene: Mapping, current: int, num_steps: int) -> list[str]:
    """Tags read from the log: the road by heading change, following, stop."""
    ego = np.asarray(scene["sim_ego_state"], np.float64)[current:current + num_steps + 1]
    turned = np.degrees(abs(np.unwrap(ego[:, 2])[-1] - ego[0, 2]))
    tags = ["turn" if turned > TURN_DEGREES else "curve" if turned > CURVE_DEGREES else "straight"]
    agents = np.asarray(scene["sim_agent_state"])[:, current, :2]
    ok = np.asarray(scene["sim_agent_valid"])[:, current] & (np.asarray(scene["sim_agent_type"]) == 0)
    path = ego[:, :2]
    d = np.linalg.norm(agents[:, None] - path[None], axis=-1)  # [A, T]
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    ahead = along[d.argmin(1)]
    if np.any(ok & (d.min(1) < 2.0) & (ahead > 0.5) & (ahead < FOLLOWING_DISTANCE)):
        tags.append("following")
    if np.linalg.norm(ego[:, 3:5], axis=-1).min() < STOP_SPEED:
        tags.append("stop")
    return tags


def scenario_tags(scene: Mapping, num_steps: int) -> list[str]:
    """The kinds of one scene with its ``sim_*`` keys (module docstring)."""
    current = int(scene["sim_current_index"])
    tags = _logged_tags(scene, current, num_steps)
    if "meta_road_type" in scene:
        tags[0] = ROAD_TYPES[int(scene["meta_road_type"])]
        maneuver = MANEUVERS[int(scene["meta_ego_maneuver"])]
        if maneuver not in ("keep lane", "straight through") and maneuver not in tags:
            tags.insert(1, maneuver)
    return tags


def tags_of_files(paths: Sequence, num_steps: int) -> list[list[str]]:
    """:func:`scenario_tags` of each scene file."""
    from mdiff_jax.sim import scenario

    return [scenario_tags(raw, num_steps) for raw in scenario.load_files(paths)]


def failing_gates(per_scenario: Mapping[str, np.ndarray], index: int) -> list[str]:
    """The gates (:data:`GATES` names) that are 0 for scenario ``index``."""
    return [GATES[g] for g in GATES if float(per_scenario[g][index]) == 0.0]


def breakdown(per_planner: Mapping[str, Mapping[str, np.ndarray]], tags: Sequence[Sequence[str]]) -> dict:
    """``{planner: {kind: {"scenarios", "score", <gate description>: share zeroed by it}}}``, ``"all"`` included;
    score x 100, shares in 0..1."""
    kinds = ["all"] + sorted({t for ts in tags for t in ts})
    out = {}
    for name, per in per_planner.items():
        rows = {}
        for kind in kinds:
            members = np.array([kind == "all" or kind in ts for ts in tags])
            if not members.any():
                continue
            row = {"scenarios": int(members.sum()), "score": 100.0 * float(np.mean(np.asarray(per["score"])[members]))}
            for gate, label in GATES.items():
                row[label] = float(np.mean(np.asarray(per[gate])[members] == 0.0))
            rows[kind] = row
        out[name] = rows
    return out


def breakdown_markdown(table: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """One Markdown table per planner: kinds as rows, the score and the share each gate zeroed."""
    labels = list(GATES.values())
    parts = []
    for name, rows in table.items():
        lines = [f"**{name}**: share of scenarios each gate zeroed", "",
                 "| kind | scenarios | score | " + " | ".join(labels) + " |", "|---|---|---|" + "---|" * len(labels)]
        for kind, row in rows.items():
            lines.append(f"| {kind} | {row['scenarios']} | {row['score']:.1f} | "
                         + " | ".join(f"{row[label]:.2f}" for label in labels) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def below(per_scenario: Mapping[str, np.ndarray], names: Sequence[str], threshold: float = 0.8) -> list[dict]:
    """The scenarios scoring below ``threshold`` (0..1): ``[{"scenario", "score" (x 100), "failed"}]``, where failed
    lists the zeroing gates, or, with none, the weighted metrics below 1."""
    rows = []
    for i, name in enumerate(names):
        score = float(per_scenario["score"][i])
        if score >= threshold:
            continue
        failed = failing_gates(per_scenario, i) or [
            k for k in ("progress", "ttc", "speed_limit", "comfort") if float(per_scenario[k][i]) < 1.0]
        rows.append({"scenario": name, "score": round(100.0 * score, 2), "failed": failed})
    return rows


def failure_step(episode: Mapping[str, np.ndarray]) -> int:
    """The step to show of a failed rollout: its first at-fault collision, else the first sample with a corner off
    the road, else its last step."""
    import jax

    from mdiff_jax.sim import metrics

    ctx = metrics.map_context(episode)
    collisions = metrics.no_at_fault_collisions(episode, ctx)
    at_fault, off_road = jax.device_get((collisions.atfault_t, ctx.far_corner))
    for events in (at_fault, off_road):
        if np.any(events):
            return int(np.argmax(events))
    return len(episode["ego_pose"]) - 1
