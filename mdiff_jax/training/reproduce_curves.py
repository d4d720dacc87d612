"""The reproduction's stages (f) and (f'): GRPO runs scored along their length. Table 3 runs one GRPO run per reward
design for ``table3_strategy`` and the trade-off sweep one per ``tradeoff_variants`` entry for ``tradeoff_strategy``;
each run is extended step count by step count (``run_grpo`` again with a larger ``train.num_steps`` continues it) and
its EMA head scored for its open-loop behaviour (the GRPO run's own held-out evaluation) and its non-reactive
closed-loop score. Table 3 adds the price of the speed change alone (:func:`speed_cost`)."""

from __future__ import annotations

import logging
from pathlib import Path

import ml_collections

from mdiff_jax.training import run_dir
from mdiff_jax.training.reproduce_inputs import ReproductionInputs
from mdiff_jax.training.reproduce_stage import cached


def transferred_point(inputs: ReproductionInputs, g, num_scenarios: int) -> dict:
    """The behaviour / score point of ``g.strategy``'s head before GRPO (the transferred head), evaluated as
    ``g``'s GRPO run evaluates its own (``g.eval``)."""
    from mdiff_jax.eval.head_eval import evaluate_head
    from mdiff_jax.eval.reproduce import behaviour_point
    from mdiff_jax.training.grpo_run_config import make_run_config

    run_config, e = make_run_config(g, inputs.dir("heads")), g.eval
    stats = evaluate_head(run_config, inputs.params("heads"), g.strategy, inputs.data.eval, num=int(e.num_scenes),
                          batch_size=int(e.batch_size), seed=int(e.seed))
    score, scenario_scores = inputs.head_score(inputs.params("heads"), g.strategy, num_scenarios)
    return behaviour_point(stats, score, steps=0, scenario_scores=scenario_scores)


def trained_point(inputs: ReproductionInputs, g, directory: Path, steps: int, num_scenarios: int) -> dict:
    """The point of ``g``'s GRPO run in ``directory`` after ``steps`` steps: the run is started or extended to
    that length (``run_grpo`` continues its checkpoint), then its EMA head is scored.

    Raises:
        RuntimeError: the run in ``directory`` is already past ``steps``.
    """
    from mdiff_jax.eval.reproduce import behaviour_point
    from mdiff_jax.training.grpo_run import run_grpo

    g = ml_collections.ConfigDict(g.to_dict())
    g.train.num_steps = steps
    summary = run_grpo(g, inputs.dir("heads"), directory)
    if int(summary["steps"]) != steps:
        raise RuntimeError(f"{directory}: the GRPO run is at step {summary['steps']}, not at step {steps}: use "
                           "a new --workdir")
    _, params = run_dir.load_params(directory)
    score, scenario_scores = inputs.head_score(params, g.strategy, num_scenarios)
    return dict(behaviour_point(summary["after"], score, steps=steps, scenario_scores=scenario_scores),
                reward=summary["reward_after"])


def curves(inputs: ReproductionInputs, directory: Path, configs: dict, lengths: dict, num_scenarios: int) -> dict:
    """``{run: {label: point}}``: each GRPO config of ``configs`` run in ``directory/<run>`` and scored after
    each of ``lengths`` (``{label: steps}``, steps 0 = the transferred head, shared by the runs). Every point is
    cached in ``directory/points``, so an interrupted stage resumes at the next one."""
    points = directory / "points"
    points.mkdir(exist_ok=True)
    rows = {name: {} for name in configs}
    if any(steps == 0 for steps in lengths.values()):
        first = next(iter(configs.values()))
        logging.info(" %s head before GRPO (the transferred head)", first.strategy)
        point = cached(points / "steps_0.json", lambda: transferred_point(inputs, first, num_scenarios))
        for name in rows:
            rows[name].update({label: point for label, steps in lengths.items() if steps == 0})
    for name, g in configs.items():
        for label, steps in sorted(lengths.items(), key=lambda item: item[1]):
            if steps == 0:
                continue
            logging.info(" %s: %s (GRPO step %d)", name, label, steps)
            point = cached(points / f"{name}_{steps}.json",
                           lambda g=g, n=name, k=steps: trained_point(inputs, g, directory / n, k, num_scenarios))
            logging.info("  avg speed %.4f m/s, score %.2f", point["avg_speed"], point["score"])
            rows[name][label] = point
    return rows


def table3(inputs: ReproductionInputs, directory: Path) -> dict:
    """Table 3's rows (``{design: {epoch: point}}``) and the speed change's cost."""
    c, t3 = inputs.config, inputs.config.table3
    configs = {design: inputs.scored_grpo_config(c.table3_strategy, design, t3.num_scenes)
               for design in c.table3_designs}
    epochs = {str(e): e * int(t3.epoch_steps) for e in sorted({int(e) for e in t3.epochs})}
    rows = curves(inputs, directory, configs, epochs, int(t3.num_scenarios))
    return {"rows": rows, "speed_cost": speed_cost(inputs, directory, rows, int(t3.num_scenarios))}


def speed_cost(inputs: ReproductionInputs, directory: Path, rows: dict, num_scenarios: int) -> dict:
    """What each design's speed change alone costs a planner that drives as the log does
    (:func:`mdiff_jax.eval.reproduce.speed_cost_summary`), on Table 3's closed-loop scenarios; {} with fewer
    than two epochs."""
    from mdiff_jax.eval.reproduce import speed_cost_summary, table3_speed_ratio

    if any(len(points) < 2 for points in rows.values()):
        return {}
    fractions = (1.0, *(table3_speed_ratio(points) for points in rows.values()))

    def evaluate():
        logging.info(" the log's path at the speed ratios %s", ", ".join(f"{f:.3f}" for f in fractions))
        return inputs.closed_loop(inputs.model_config, None, num_scenarios, False, strategies=(), baselines=False,
                                  log_replay_fractions=fractions)

    result = cached(directory / "speed_cost.json", evaluate)
    return speed_cost_summary(result["log_replay_at"], rows)


def tradeoff(inputs: ReproductionInputs, directory: Path) -> dict:
    """The sweep's rows (``{variant: {steps: point}}``), none without ``tradeoff.steps``."""
    t = inputs.config.tradeoff
    if not t.steps:
        return {"rows": {}}
    lengths = {str(n): n for n in sorted({0, *(int(n) for n in t.steps)})}
    return {"rows": curves(inputs, directory, inputs.tradeoff_configs, lengths, int(t.num_scenarios))}
