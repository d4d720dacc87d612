"""Evaluation program. ``--mode=closed_loop``: nuPlan-style closed-loop scores (closed_loop_metrics.md §2 - §9) of
every strategy head plus the log-replay, constant-velocity and rule-based (PDM-Closed style) baselines
(:mod:`mdiff_jax.eval.closed_loop_eval`), and with ``--log_replay_fractions`` the log's path driven slower or faster.
FILE.md holds the table, the log-replay scenarios below 80 with the metric that failed, and the failure breakdown by
scenario kind (:mod:`mdiff_jax.eval.failures`); FILE_worst.png the three worst rollouts of each planner.

    python -m experiments.evaluate --mode=closed_loop --agents=nonreactive --workdir=/tmp/tiny \
        --data=/tmp/simdata --out=/tmp/eval/cls_nr.json --num=16

Without a trained model, ``--random_init_config=experiments/configs/tiny.py`` plans with freshly initialised
parameters (a smoke test of the pipeline, not a score). Writes FILE.json, FILE.md and FILE_worst.png.
"""

from __future__ import annotations

import json
from pathlib import Path

from absl import app, flags, logging

from mdiff_jax.diffusion import guidance
from mdiff_jax.eval import closed_loop_eval, closed_loop_report
from mdiff_jax.training.metrics import write_evaluation_events
from mdiff_jax.training.run_dir import load_model

_MODE = flags.DEFINE_enum("mode", "closed_loop", ["closed_loop", "open_loop"],
                          "closed_loop: nuPlan-style score (Table 2); open_loop: motion statistics (Table 1)")
_AGENTS = flags.DEFINE_enum("agents", "nonreactive", ["nonreactive", "reactive"], "CLS-NR or CLS-R agents")
_WORKDIR = flags.DEFINE_string("workdir", None, "pre-training workdir (config.json + checkpoints/)")
_RANDOM_INIT = flags.DEFINE_string("random_init_config", None, "config file: plan with random parameters instead")
_STEP = flags.DEFINE_integer("step", None, "the workdir's checkpoint at this step (default: the latest)")
_DATA = flags.DEFINE_string("data", None, "directory of scene npz files with sim_* keys")
_OUT = flags.DEFINE_string("out", None, "output JSON file (a Markdown table is written beside it)")
_NUM = flags.DEFINE_integer("num", None, "number of scenarios (default: all)")
_BATCH = flags.DEFINE_integer("batch", 16, "scenarios per rollout batch")
_STEPS = flags.DEFINE_integer("steps", None, "simulated samples T (default: 149 = a 15 s scenario, or fewer if the "
                              "scenes' sim_ logs are shorter, e.g. 80 for 8 s windows of real scenes)")
_INTERVAL = flags.DEFINE_integer("plan_interval", 1, "planner call interval in 0.1 s steps (1 = 10 Hz, 5 = 0.5 s)")
_BASELINES = flags.DEFINE_bool("baselines", True, "also score log replay and constant velocity")
_SEED = flags.DEFINE_integer("seed", 0, "planner noise seed")
_GUIDANCE = flags.DEFINE_string("guidance", None, "classifier guidance energies, e.g. collision+drivable "
                                "(diffusion.guidance; default: the run's config, off unless it says otherwise)")
_GUIDANCE_SCALE = flags.DEFINE_float("guidance_scale", None, "diffusion.guidance_scale (default: the run's config)")
_LOG_REPLAY_AT = flags.DEFINE_list(
    "log_replay_fractions", [], "closed_loop: also the log's path driven at these fractions of the log's pace, "
    "e.g. 0.9,0.8 (what a speed change alone costs a planner that drives as the log does)")


def _fractions() -> tuple[float, ...]:
    try:
        fractions = tuple(float(f) for f in _LOG_REPLAY_AT.value)
    except ValueError:
        raise app.UsageError(f"--log_replay_fractions must be numbers, got {','.join(_LOG_REPLAY_AT.value)}") from None
    if any(not f > 0.0 for f in fractions):
        raise app.UsageError(f"--log_replay_fractions must be positive, got {','.join(_LOG_REPLAY_AT.value)}")
    return fractions


def _with_sampler_flags(config):
    """The run's config with --guidance / --guidance_scale applied (sampler options: the weights are unchanged)."""
    if _GUIDANCE.value is not None:
        config.diffusion.guidance = _GUIDANCE.value
    if _GUIDANCE_SCALE.value is not None:
        config.diffusion.guidance_scale = _GUIDANCE_SCALE.value
    try:
        guidance.parse_energies(str(config.diffusion.get("guidance", "")))
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    return config


def closed_loop_main():
    if (_WORKDIR.value is None) == (_RANDOM_INIT.value is None):
        raise app.UsageError("give exactly one of --workdir and --random_init_config")
    if not _DATA.value or not _OUT.value:
        raise app.UsageError("--data and --out are required")
    fractions = _fractions()
    config, params = load_model(_WORKDIR.value, _RANDOM_INIT.value, step=_STEP.value)
    config = _with_sampler_flags(config)
    scenarios, paths = closed_loop_eval.load_scenarios(_DATA.value, _NUM.value)
    try:
        num_steps = closed_loop_eval.resolve_num_steps(scenarios, _STEPS.value)
    except ValueError as e:
        raise app.UsageError(f"--{e}") from None
    out = Path(_OUT.value)
    report = closed_loop_report.evaluate_and_report(
        config, params, scenarios, paths, out, reactive=_AGENTS.value == "reactive", num_steps=num_steps,
        plan_interval=_INTERVAL.value, batch=_BATCH.value, seed=_SEED.value, baselines=_BASELINES.value,
        log=lambda name, row: logging.info("%s: %s", name, row), log_replay_fractions=fractions)
    write_evaluation_events(out, report.result, workdir=_WORKDIR.value, step=_STEP.value)  # TensorBoard beside it
    print(report.markdown)
    logging.info("wrote %s, %s and %s", out, out.with_suffix(".md"), report.worst_figure)


def open_loop_main():
    from mdiff_jax.data.loader import SceneDataset
    from mdiff_jax.eval import open_loop

    if bool(_WORKDIR.value) == bool(_RANDOM_INIT.value):
        raise app.UsageError("give exactly one of --workdir and --random_init_config")
    if not _DATA.value or not _OUT.value:
        raise app.UsageError("--data and --out are required")
    config, params = load_model(_WORKDIR.value, _RANDOM_INIT.value, step=_STEP.value)
    config = _with_sampler_flags(config)
    dataset = SceneDataset(_DATA.value, config.data)
    result = open_loop.evaluate_open_loop(config, params, dataset, num=_NUM.value, batch_size=_BATCH.value,
                                          seed=_SEED.value)
    out = Path(_OUT.value)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    write_evaluation_events(out, result, workdir=_WORKDIR.value)  # TensorBoard scalars beside it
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
