"""A pre-training run's results in one file: closed loop against the baselines, open loop, why plans fail, and the
learning curve, with their figures.

    python -m experiments.results --workdir=runs/tiny --out=RESULTS.md

Closed loop: every head of the run's latest checkpoint and the log-replay, constant-velocity and rule-based
(PDM-Closed style) baselines drive the scenes of ``make_synthetic --num=24 --seed=11`` (generated into the run's
``closed_loop_scenes/`` when ``--data`` is not given), with non-reactive and reactive agents; the failure breakdown
by scenario kind and the three worst rollouts of each planner follow. Open loop: Table 1's statistics on the run's held-out scenes. Learning
curve: each saved checkpoint drives the same scenes (non-reactive), when the run saved more than one.

Writes OUT (Markdown) and, in OUT's stem + ``_files/``, each section's JSON and the figures it links to.
"""

from __future__ import annotations

import datetime
import json
import platform
from pathlib import Path

import jax
from absl import app, flags, logging

from mdiff_jax.config import data_config
from mdiff_jax.data.loader import SceneDataset
from mdiff_jax.data.synthetic import write_dataset
from mdiff_jax.eval import closed_loop_eval, closed_loop_report, open_loop
from mdiff_jax.training import learning_curve
from mdiff_jax.training.run_dir import load_model

_WORKDIR = flags.DEFINE_string("workdir", None, "pre-training run directory", required=True)
_OUT = flags.DEFINE_string("out", "RESULTS.md", "the Markdown file to write")
_DATA = flags.DEFINE_string("data", None, "closed-loop scenes (npz with sim_* keys); default: generate the set below")
_NUM_SCENES = flags.DEFINE_integer("num_scenes", 24, "closed-loop scenes to generate (without --data)", lower_bound=1)
_SCENE_SEED = flags.DEFINE_integer("scene_seed", 11, "their make_synthetic seed")
_SIM_STEPS = flags.DEFINE_integer("sim_steps", None, "simulated 0.1 s steps (default: 149 = 15 s, or what the logs hold)")
_AGENTS = flags.DEFINE_list("agents", ["nonreactive", "reactive"], "closed-loop agent models to run")
_HELD_OUT = flags.DEFINE_string("held_out", None, "open-loop scenes (default: the run's data.eval_dir or data/eval)")
_NUM_HELD_OUT = flags.DEFINE_integer("num_held_out", 100, "open-loop scenes to use", lower_bound=1)
_CURVE = flags.DEFINE_bool("curve", True, "also the learning curve over the run's checkpoints (when there are two)")
_BATCH = flags.DEFINE_integer("batch", 16, "scenarios per rollout batch")


def closed_loop_scenes() -> Path:
    """``--data``, or the ``make_synthetic`` set of ``--num_scenes`` / ``--scene_seed`` (reference data layout),
    generated into the run's ``closed_loop_scenes/`` the first time."""
    if _DATA.value:
        return Path(_DATA.value)
    target = Path(_WORKDIR.value) / "closed_loop_scenes" / f"s{_SCENE_SEED.value}_n{_NUM_SCENES.value}"
    if not (target / "summary.json").exists():
        logging.info("generating %d closed-loop scenes (seed %d) into %s", _NUM_SCENES.value, _SCENE_SEED.value, target)
        write_dataset(target, _NUM_SCENES.value, seed=_SCENE_SEED.value, data_config=data_config(), num_workers=1)
    return target


def held_out_scenes(config) -> Path:
    """``--held_out``, else the run's own held-out set (``data.eval_dir``, or the ``data/eval`` it generated)."""
    if _HELD_OUT.value:
        return Path(_HELD_OUT.value)
    if config.data.get("eval_dir"):
        return Path(config.data.eval_dir)
    return Path(_WORKDIR.value) / "data" / "eval"


def closed_loop_section(config, params, scenarios, paths, files: Path, agents: str) -> str:
    """One agent model's table, log-replay failures and failure breakdown, and its worst-rollouts figure."""
    num_steps = closed_loop_eval.resolve_num_steps(scenarios, _SIM_STEPS.value)
    report = closed_loop_report.evaluate_and_report(
        config, params, scenarios, paths, files / f"closed_loop_{agents}.json", reactive=agents == "reactive",
        num_steps=num_steps, batch=_BATCH.value,
        log=lambda name, row: logging.info("%s %s: %s", agents, name, row["score"]))
    figure = f"{files.name}/{report.worst_figure.name}"
    return (f"## Closed loop, {agents} agents\n\n{report.markdown}\n"
            f"The three worst rollouts of each planner:\n\n![worst rollouts]({figure})\n")


def open_loop_section(config, params, files: Path) -> str:
    """Table 1's statistics of every head and the expert on the held-out scenes."""
    source = held_out_scenes(config)
    result = open_loop.evaluate_open_loop(config, params, SceneDataset(source, config.data),
                                          num=_NUM_HELD_OUT.value, batch_size=_BATCH.value)
    (files / "open_loop.json").write_text(json.dumps(result, indent=2) + "\n")
    return f"## Open loop, held-out scenes ({source})\n\n{open_loop.table1_markdown(result)}\n"


def curve_section(scenarios, paths, files: Path) -> str:
    """The non-reactive score of every saved checkpoint (empty with fewer than two)."""
    steps = learning_curve.checkpoint_steps(_WORKDIR.value)
    if not _CURVE.value or len(steps) < 2:
        return ""
    curve = learning_curve.learning_curve(_WORKDIR.value, scenarios, paths, steps=steps, batch=_BATCH.value,
                                          num_steps=closed_loop_eval.resolve_num_steps(scenarios, _SIM_STEPS.value))
    (files / "learning_curve.json").write_text(json.dumps(curve, indent=2) + "\n")
    learning_curve.save_figure(curve, files / "learning_curve.png", title=Path(_WORKDIR.value).name)
    return (f"## Learning curve\n\n{learning_curve.markdown(curve)}\n"
            f"![learning curve]({files.name}/learning_curve.png)\n")


def header(config, scenes: Path) -> str:
    summary_file = Path(_WORKDIR.value) / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    lines = [
        f"# Results of `{_WORKDIR.value}`", "",
        f"Written by `python -m experiments.results --workdir={_WORKDIR.value} --out={_OUT.value}` on "
        f"{datetime.date.today().isoformat()}: {platform.processor() or platform.machine()}, "
        f"{jax.device_count()} {jax.default_backend()} device(s). Scores are the nuPlan closed-loop score x 100 "
        f"on the scenes of `{scenes}`; they do not compare with the paper's nuPlan numbers, the orderings do.", "",
        f"Model: `{config.model.hidden_dim}`-wide, heads {', '.join(config.model.strategies)}, checkpoint step "
        f"{summary.get('steps', 'latest')}; parameters sha256 `{summary.get('params_sha256', '?')}`.", ""]
    return "\n".join(lines)


def main(argv):
    del argv
    if unknown := set(_AGENTS.value) - {"nonreactive", "reactive"}:
        raise app.UsageError(f"--agents: unknown {sorted(unknown)}; known: nonreactive, reactive")
    out = Path(_OUT.value)
    files = out.with_name(out.stem + "_files")
    files.mkdir(parents=True, exist_ok=True)
    config, params = load_model(_WORKDIR.value)
    scenes = closed_loop_scenes()
    scenarios, paths = closed_loop_eval.load_scenarios(scenes)
    sections = [header(config, scenes)]
    sections += [closed_loop_section(config, params, scenarios, paths, files, agents) for agents in _AGENTS.value]
    sections += [open_loop_section(config, params, files), curve_section(scenarios, paths, files)]
    out.write_text("\n".join(s for s in sections if s))
    logging.info("wrote %s and %s/", out, files)
    print(out.read_text())


if __name__ == "__main__":
    app.run(main)
