"""Closed-loop driving in highway-env: the planner drives, one JSON line of metrics per strategy head.

    pip install -e '.[highway]'
    python -m experiments.highway --workdir=runs/tiny_heads --env=highway-v0 --episodes=10 --strategy=all

Episode i uses seed i (the env's ``reset(seed=i)`` and the planner's noise), so every strategy drives the same
traffic. Each printed line holds ``strategy``, ``env``, ``collision_rate``, ``offroad_rate``, ``mean_speed`` (m/s),
``progress_m``, ``mean_abs_jerk`` (m/s^3) and counts (definitions: :mod:`mdiff_jax.sim.highway`). Without a trained
model, ``--random_init_config=experiments/configs/tiny.py`` plans with random parameters (``network.random_params``:
every head different; ``--heads=base,aggressive`` sets the heads of such a model): a smoke test, not a result.
``--env_config='{"vehicles_count": 20}'`` and ``--duration`` override highway-env's config; ``--baseline`` adds a
``constant_velocity`` line (straight ahead at the current speed, no model).
"""

from __future__ import annotations

import json
import time

import jax
from absl import app, flags, logging

from mdiff_jax.training.run_dir import load_model

_WORKDIR = flags.DEFINE_string("workdir", None, "pre-training / GRPO workdir (config.json + checkpoints/)")
_RANDOM_INIT = flags.DEFINE_string("random_init_config", None, "config file: plan with random parameters instead")
_HEADS = flags.DEFINE_list("heads", None, "with --random_init_config: the strategy heads (default: the config's)")
_ENV = flags.DEFINE_string("env", "highway-v0", "highway-env environment id")
_EPISODES = flags.DEFINE_integer("episodes", 3, "episodes per strategy (episode i uses seed i)")
_STRATEGY = flags.DEFINE_string("strategy", "base", "strategy head name, or 'all'")
_DURATION = flags.DEFINE_float("duration", None, "episode length in seconds (default: the env's, 40 s for highway-v0)")
_ENV_CONFIG = flags.DEFINE_string("env_config", None, "JSON object merged into the highway-env config")
_REPLAN = flags.DEFINE_integer("replan_steps", 5, "replan every this many 0.1 s steps (5 = 0.5 s)")
_BASELINE = flags.DEFINE_bool("baseline", False, "also drive the constant-velocity baseline (straight ahead at the "
                               "current speed, no model) and print its line")
_OUT = flags.DEFINE_string("out", None, "also append the JSON lines to this file")


def main(argv):
    del argv
    if (_WORKDIR.value is None) == (_RANDOM_INIT.value is None):
        raise app.UsageError("give exactly one of --workdir and --random_init_config")
    from mdiff_jax.model import network
    from mdiff_jax.planner import Planner
    from mdiff_jax.sim import highway

    config, params = load_model(_WORKDIR.value, _RANDOM_INIT.value, _HEADS.value)
    names = network.strategy_names(config)
    strategies = names if _STRATEGY.value == "all" else (_STRATEGY.value,)
    for name in strategies:
        network.strategy_index(config, name)  # an unknown name fails before any driving
    overrides = json.loads(_ENV_CONFIG.value) if _ENV_CONFIG.value else {}
    if _DURATION.value is not None:
        overrides["duration"] = _DURATION.value
    env = highway.make_env(_ENV.value, overrides)
    adapter = highway.HighwayAdapter(config.data)
    planner = Planner(config)
    params = jax.device_put(params)
    runs = [(name, highway.model_plan_fn(planner, params, network.strategy_index(config, name)))
            for name in strategies]
    if _BASELINE.value:
        runs.append(("constant_velocity", highway.constant_velocity_plan_fn(config.data.future_len)))
    for name, plan_fn in runs:
        start = time.time()
        episodes = []
        for seed in range(_EPISODES.value):
            episode = highway.run_episode(env, adapter, plan_fn, seed, replan_steps=_REPLAN.value)
            logging.info("%s seed %d: %d steps, collided %s, off road %d steps, progress %.1f m", name, seed,
                         episode.steps, episode.collided, episode.offroad_steps, episode.progress_m)
            episodes.append(episode)
        line = {"strategy": name, "env": _ENV.value, **highway.summarize(episodes),
                "wall_s": round(time.time() - start, 1)}
        text = json.dumps(line)
        print(text, flush=True)
        if _OUT.value:
            with open(_OUT.value, "a") as f:
                f.write(text + "\n")
    env.close()


if __name__ == "__main__":
    app.run(main)
