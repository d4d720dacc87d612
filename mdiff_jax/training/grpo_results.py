"""What a GRPO run reports: each strategy's ``results/<strategy>.json`` (written when it is done), which strategies a
resumed run need not train again, and ``summary.json``'s dict."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from mdiff_jax.data.loader import SceneDataset
from mdiff_jax.eval.head_eval import evaluate_head
from mdiff_jax.training import checkpoint as ckpt
from mdiff_jax.training.metrics import write_json_atomic

RESULTS_DIR = "results"


def result_path(workdir: Path, strategy: str) -> Path:
    return workdir / RESULTS_DIR / f"{strategy}.json"


def finished_results(workdir: Path, strategies, saved: dict | None, num_steps: int, selecting: bool) -> dict:
    """{strategy: result} of the strategies whose results exist and whose training ``saved`` covers.

    A result of fewer than ``num_steps`` steps is not finished when it is the checkpoint's strategy: its training is
    extended (the run was made with a smaller ``train.num_steps``).

    Raises:
        ValueError: a strategy trained before the checkpoint's one has fewer than ``num_steps`` steps (its optimizer,
            old head and PRNG key are gone, so only the checkpoint's strategy can be extended), or the checkpoint's
            strategy finished with its EMA head selected (``selecting``) and ``num_steps`` asks for more.
    """
    done = {}
    index = -1 if saved is None else int(saved["grpo"]["strategy"])
    step = 0 if saved is None else int(saved["grpo"]["step"])
    for i, name in enumerate(strategies):
        try:
            result = json.loads(result_path(workdir, name).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        steps = int(result.get("steps", 0))
        if selecting and i == index and step < num_steps:
            raise ValueError(f"{workdir}: strategy {name!r} finished at {step} steps with its EMA head selected; "
                             f"train.num_steps={num_steps} cannot extend it: use a new --workdir")
        if i < index and steps < num_steps:
            raise ValueError(f"{workdir}: strategy {name!r} finished at {steps} steps, before "
                             f"{strategies[index]!r}; train.num_steps={num_steps} can extend only the last strategy "
                             "of a run: use a new --workdir")
        if i < index or (i == index and step >= steps >= num_steps):
            done[name] = result
    return done


def held_out_result(config, strategy: str, init_params, params, eval_set: SceneDataset, logged: list) -> dict:
    """The strategy's result: before / after figures on the held-out scenes (``eval/head_eval.py``) and the first
    and last training reward of ``logged`` (the strategy's ``metrics.jsonl`` lines)."""
    e = config.eval
    stats = evaluate_head(config, {"before": init_params, "after": params}, strategy, eval_set,
                          num=int(e.num_scenes), batch_size=int(e.batch_size), seed=int(e.seed),
                          sde_samples=int(e.sde_samples))
    before, after = stats["before"], stats["after"]
    result = {"strategy": strategy, "reward_before": before["reward"], "reward_after": after["reward"],
              "before": before, "after": after, "eval_num_scenes": before["num_scenes"],
              "train_reward_first": logged[0]["reward_mean"] if logged else None,
              "train_reward_last": logged[-1]["reward_mean"] if logged else None}
    if "reward_sde" in before:
        result["reward_sde_before"], result["reward_sde_after"] = before["reward_sde"], after["reward_sde"]
    return result


def record_result(workdir: Path, result: dict) -> dict:
    """Writes ``results/<strategy>.json``; returns it as read back (what a resumed run reads)."""
    path = result_path(workdir, result["strategy"])
    (workdir / RESULTS_DIR).mkdir(exist_ok=True)
    write_json_atomic(path, result)
    logging.info("%s: reward %.4g -> %.4g on %d held-out scenes", result["strategy"], result["reward_before"],
                 result["reward_after"], result["eval_num_scenes"])
    return json.loads(path.read_text())


def run_summary(config, strategies, results: dict, saved: dict, *, init_step: int, epoch_steps: int,
                started: float, resumed_from_step: int | None, num_devices: int, num_processes: int) -> dict:
    """``summary.json``'s dict: every strategy's result and the run's figures (``saved``: the final checkpoint,
    ``started``: the run's ``time.perf_counter()`` at its start, ``num_devices``: what each batch was split over, by
    ``num_processes``)."""
    summary = {
        "strategy": config.strategy, "strategies": {s: results[s] for s in strategies}, "init": config.init,
        "init_step": int(init_step), "init_from": config.init_from, "steps": int(saved["step"]),
        "policy_epoch_steps": epoch_steps, "updates_per_batch": int(config.grpo.get("updates_per_batch", 1)),
        "params_sha256": ckpt.tree_sha256(saved["ema_params"], saved["params"]),
        "wall_s": time.perf_counter() - started, "resumed_from_step": resumed_from_step,
        "num_devices": int(num_devices), "num_processes": int(num_processes),
    }
    if len(strategies) == 1:  # a one-head run also has that head's figures at the top level
        summary.update({k: v for k, v in results[strategies[0]].items() if k != "strategy"})
    return summary
