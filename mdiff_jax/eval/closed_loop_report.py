"""Closed-loop evaluation written out: the scores as JSON, the Markdown report, and the worst rollouts' figure.

One sequence for every program that evaluates closed loop and reports it (``experiments.evaluate
--mode=closed_loop``, ``experiments.results``): OUT.json, OUT.md and OUT_worst.png side by side.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

from mdiff_jax.eval import closed_loop_eval, failures, figures


class ClosedLoopReport(NamedTuple):
    result: dict  # evaluate_closed_loop's rows, per-scenario scores and gates
    markdown: str  # the tables, the log-replay failures and the failure breakdown
    worst_figure: Path  # the three worst rollouts of each planner


def evaluate_and_report(config, params, scenarios, paths, out, *, reactive: bool, num_steps: int,
                        **evaluate_kwargs) -> ClosedLoopReport:
    """Runs :func:`closed_loop_eval.evaluate_closed_loop` and writes ``out`` (JSON), its ``.md`` and ``_worst.png``.

    ``paths`` name the scenario files (their kinds tag the failure breakdown); ``evaluate_kwargs`` go to
    ``evaluate_closed_loop`` unchanged (batch, plan_interval, seed, baselines, log, log_replay_fractions).
    """
    out = Path(out)
    worst = {}
    result = closed_loop_eval.evaluate_closed_loop(
        config, params, scenarios, reactive=reactive, num_steps=num_steps, paths=paths,
        tags=failures.tags_of_files(paths, num_steps), worst=worst, **evaluate_kwargs)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    markdown = closed_loop_eval.markdown_report(result)
    out.with_suffix(".md").write_text(markdown)
    figure = out.with_name(out.stem + "_worst.png")
    figures.save_worst_rollouts(worst, result["scenarios"], result["per_scenario_gates"], figure)
    return ClosedLoopReport(result, markdown, figure)
