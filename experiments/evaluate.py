"""Evaluation program. ``--mode=closed_loop``: nuPlan-style closed-loop scores (closed_loop_metrics.md §2 - §9) of
every strategy head plus the log-replay and constant-velocity baselines.

    python -m experiments.evaluate --mode=closed_loop --agents=nonreactive --workdir=/tmp/tiny \
        --data=/tmp/simdata --out=/tmp/eval/cls_nr.json --num=16

Without a trained model, ``--random_init_config=experiments/configs/tiny.py`` plans with freshly initialised
parameters (a smoke test of the pipeline, not a score). Writes FILE.json and a Markdown table FILE.md.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags, logging

from mdiff_jax.eval import closed_loop
from mdiff_jax.sim import rollout, scenario
from mdiff_jax.training.run_dir import load_model

_MODE = flags.DEFINE_enum("mode", "closed_loop", ["closed_loop", "open_loop"],
                          "closed_loop: nuPlan-style score (Table 2); open_loop: motion statistics (Table 1)")
_AGENTS = flags.DEFINE_enum("agents", "nonreactive", ["nonreactive", "reactive"], "CLS-NR or CLS-R agents")
_WORKDIR = flags.DEFINE_string("workdir", None, "pre-training workdir (config.json + checkpoints/)")
_RANDOM_INIT = flags.DEFINE_string("random_init_config", None, "config file: plan with random parameters instead")
_DATA = flags.DEFINE_string("data", None, "directory of scene npz files with sim_* keys")
_OUT = flags.DEFINE_string("out", None, "output JSON file (a Markdown table is written beside it)")
_NUM = flags.DEFINE_integer("num", None, "number of scenarios (default: all)")
_BATCH = flags.DEFINE_integer("batch", 16, "scenarios per rollout batch")
_STEPS = flags.DEFINE_integer("steps", None, "simulated samples T (default: 149 = a 15 s scenario, or fewer if the "
                              "scenes' sim_ logs are shorter, e.g. 80 for 8 s windows of real scenes)")
_INTERVAL = flags.DEFINE_integer("plan_interval", 1, "planner call interval in 0.1 s steps (1 = 10 Hz, 5 = 0.5 s)")
_BASELINES = flags.DEFINE_bool("baselines", True, "also score log replay and constant velocity")
_SEED = flags.DEFINE_integer("seed", 0, "planner noise seed")

COLUMNS = ("score", "no_collision", "drivable", "direction", "progress", "ttc", "speed_limit", "comfort", "mean_speed")


def evaluate_planner(planner, scenarios, *, data_config, strategy_id=0, reactive=False, num_steps=rollout.NUM_STEPS,
                     plan_interval=1, batch=16, seed=0):
    """Rolls ``planner`` out on every scenario (in batches, the last one padded) and scores it.

    Returns:
      (summary over scenarios, per-scenario metric arrays).
    """
    current = int(scenarios[0]["current_index"])
    fn = rollout.make_rollout(planner, data_config=data_config, current=current, num_steps=num_steps,
                              plan_interval=plan_interval, reactive=reactive)
    schedule = jnp.full((num_steps,), strategy_id, jnp.int32)
    per = []
    for start in range(0, len(scenarios), batch):
        chunk = scenarios[start:start + batch]
        n = len(chunk)
        chunk = chunk + [chunk[-1]] * (batch - n) if len(scenarios) > batch else chunk
        ep = fn(scenario.stack(chunk), schedule, jax.random.key(seed + start))
        res = jax.device_get(closed_loop.score_batch(ep))
        per.append({k: np.asarray(v)[:n] for k, v in res.items()})
    per_scenario = {k: np.concatenate([p[k] for p in per]) for k in per[0]}
    return closed_loop.summarize(per_scenario), per_scenario


def markdown_table(result: dict) -> str:
    """The results as a Markdown table (one row per strategy / baseline)."""
    rows = dict(result["strategies"])
    for name in ("log_replay", "constant_velocity"):
        if name in result:
            rows[name] = result[name]
    lines = [f"Closed loop ({result['agents']}), {result['num_scenarios']} scenarios; score ×100, metrics 0-1, "
             "mean speed m/s", "", "| planner | " + " | ".join(COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for name, row in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.2f}" for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def closed_loop_main():
    if (_WORKDIR.value is None) == (_RANDOM_INIT.value is None):
        raise app.UsageError("give exactly one of --workdir and --random_init_config")
    if not _DATA.value or not _OUT.value:
        raise app.UsageError("--data and --out are required")
    config, params = load_model(_WORKDIR.value, _RANDOM_INIT.value)
    raw, paths = scenario.load_dir(_DATA.value, _NUM.value)
    scenarios = [scenario.from_scene(s) for s in raw]
    available = min(s["ego_state"].shape[0] - int(s["current_index"]) - 1 for s in scenarios)
    num_steps = min(rollout.NUM_STEPS, available) if _STEPS.value is None else _STEPS.value
    if num_steps > available:
        raise app.UsageError(f"--steps={num_steps}, but the scenes' sim_ logs hold {available} steps after the "
                             "current one")
    reactive = _AGENTS.value == "reactive"
    common = dict(data_config=config.data, reactive=reactive, num_steps=num_steps, batch=_BATCH.value,
                  seed=_SEED.value)
    keep = lambda s: {k: s[k] for k in COLUMNS}
    result = {"num_scenarios": len(scenarios), "agents": _AGENTS.value, "plan_interval": _INTERVAL.value,
              "num_steps": num_steps, "scenarios": [Path(p).stem for p in paths], "strategies": {},
              "per_scenario_score": {}}
    from mdiff_jax.model import network

    model = rollout.model_planner(params, config)
    for sid, name in enumerate(network.strategy_names(config)):
        summary, per = evaluate_planner(model, scenarios, strategy_id=sid, plan_interval=_INTERVAL.value, **common)
        result["strategies"][name] = keep(summary)
        result["per_scenario_score"][name] = [round(100.0 * float(v), 3) for v in per["score"]]
        logging.info("%s: %s", name, result["strategies"][name])
    if _BASELINES.value:
        for name, planner in (("log_replay", rollout.log_replay_planner),
                              ("constant_velocity", rollout.constant_velocity_planner)):
            summary, per = evaluate_planner(planner, scenarios, plan_interval=1, **common)
            result[name] = keep(summary)
            result["per_scenario_score"][name] = [round(100.0 * float(v), 3) for v in per["score"]]
            logging.info("%s: %s", name, result[name])
    out = Path(_OUT.value)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown_table(result))
    print(markdown_table(result))


def open_loop_main():
    from mdiff_jax.data.loader import SceneDataset
    from mdiff_jax.eval import open_loop

    if bool(_WORKDIR.value) == bool(_RANDOM_INIT.value):
        raise app.UsageError("give exactly one of --workdir and --random_init_config")
    if not _DATA.value or not _OUT.value:
        raise app.UsageError("--data and --out are required")
    config, params = load_model(_WORKDIR.value, _RANDOM_INIT.value)
    dataset = SceneDataset(_DATA.value, config.data)
    result = open_loop.evaluate_open_loop(config, params, dataset, num=_NUM.value, batch_size=_BATCH.value,
                                          seed=_SEED.value)
    out = Path(_OUT.value)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    out.with_suffix(".md").write_text(open_loop.table1_markdown(result))
    print(open_loop.table1_markdown(result))


def main(argv):
    del argv
    if _MODE.value == "closed_loop":
        closed_loop_main()
    else:
        open_loop_main()


if __name__ == "__main__":
    app.run(main)
