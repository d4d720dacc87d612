"""A drive: one closed-loop episode whose strategy head follows what the user says.

The conversation (:mod:`mdiff_jax.intent.script`) gives one head id per simulation step; the simulator
(:func:`mdiff_jax.sim.rollout.make_rollout`) takes that schedule as a traced array, so the heads switch
mid-episode inside one compiled ``lax.scan``, with no reloading or recompilation. The log (``decisions.json``) holds
every utterance with its decision and the per-step time, ego speed and head id; :mod:`mdiff_jax.eval.plot_drive`
draws the speed with the switch points.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.intent import script
from mdiff_jax.sim import rollout, scenario, tracker

LOG_FILE = "decisions.json"
PLOT_FILE = "speed.png"


def load_scenario(path) -> dict:
    """The scenario pytree (numpy, no batch axis) of one scene file with ``sim_*`` keys.

    Raises:
        FileNotFoundError: no such file. ``scenario.ScenarioError``: a missing or malformed ``sim_*`` key (named).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such scenario file: {path}")
    with np.load(path, allow_pickle=False) as archive:
        scene = {key: archive[key] for key in archive.files if archive[key].dtype.kind != "U"}
    scenario.validate(scene, str(path))
    return scenario.from_scene(scene)


def max_steps(scn: Mapping) -> int:
    """The most simulation steps the scenario's log allows (the rollout needs the log at ``current + T``)."""
    return int(np.shape(scn["ego_state"])[0]) - int(scn["current_index"]) - 1


def run_episode(config, params, scn: Mapping, ids: np.ndarray, *, plan_interval: int = 1, reactive: bool = False,
                seed: int = 0) -> dict:
    """Simulates one scenario with the model planning under the per-step head ``ids``.

    Args:
        config: the model config (``config.data`` sizes the observation).
        params: the model parameters.
        scn: one scenario (:func:`load_scenario`).
        ids: ``[T]`` head id per step (:func:`mdiff_jax.intent.script.schedule`).
        plan_interval: plan every this many steps.
        reactive: IDM agents instead of log replay.
        seed: planner noise seed.

    Returns:
        ``{"time_s", "speed", "strategy_id"}`` numpy arrays of length T.
    """
    ids = np.asarray(ids, np.int32)
    num_steps = len(ids)
    if num_steps > max_steps(scn):
        raise ValueError(f"{num_steps} steps asked but the scenario's log allows at most {max_steps(scn)}")
    fn = rollout.make_rollout(rollout.model_planner(params, config), data_config=config.data,
                              current=int(scn["current_index"]), num_steps=num_steps, plan_interval=plan_interval,
                              reactive=reactive)
    episode = fn(scenario.stack([scn]), jnp.asarray(ids), jax.random.key(seed))
    speed = np.asarray(jax.device_get(episode["ego_speed"]))[0]
    return {"time_s": np.arange(num_steps) * tracker.DT, "speed": speed, "strategy_id": ids}


def drive_log(decisions: Sequence[script.TimedDecision], episode: Mapping, strategies: Sequence[str],
              **info) -> dict:
    """The JSON log: ``info`` (scenario, model, settings), the decisions, the switches and the per-step record."""
    ids = np.asarray(episode["strategy_id"])
    return {
        **info,
        "strategies": list(strategies),
        "dt": tracker.DT,
        "num_steps": int(len(ids)),
        "decisions": [timed.to_json(tracker.DT) for timed in decisions],
        "switches": [{"step": step, "time_s": round(step * tracker.DT, 6), "strategy": strategies[sid],
                      "strategy_id": sid} for step, sid in script.switches(ids)],
        "steps": {
            "time_s": [round(float(t), 6) for t in episode["time_s"]],
            "speed": [round(float(v), 4) for v in episode["speed"]],
            "strategy_id": [int(i) for i in ids],
            "strategy": [strategies[int(i)] for i in ids],
        },
    }


def write_log(out_dir, log: Mapping) -> Path:
    """Writes ``decisions.json`` into ``out_dir`` (created) and returns its path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LOG_FILE
    path.write_text(json.dumps(log, indent=2) + "\n")
    return path
