"""Head selection of a GRPO run (a ``selection`` block with ``every`` > 0; ``grpo_tiny`` has one).

The last ``selection.validation_scenes`` training scenes are left out of GRPO's batches and serve as a validation
set (:func:`split_validation`). Before the first step and after every ``selection.every`` steps, the EMA head plans
them (the deterministic planner, ``eval.seed``'s noise) and is scored by the strategy's own reward
(:func:`score_candidate`). At the strategy's last step its EMA head is replaced by the best one scored (the earliest
of equal ones), which is then the head the run reports, saves and evaluates; ``results/<strategy>.json`` gives the
``selected_step`` and the ``validation_rewards`` (:func:`selection_record`). The candidate and its score are part of
the checkpoint, so a resumed run selects as an uninterrupted one. A finished strategy's EMA head is the selected one,
so such a run cannot be extended (Table 3 and the trade-off sweep, which extend runs epoch by epoch, select
nothing). The trained (non-EMA) tree keeps the last step's head.
"""

from __future__ import annotations

import logging

import jax
import numpy as np

from mdiff_jax.data.loader import SceneDataset
from mdiff_jax.eval.head_eval import evaluate_head
from mdiff_jax.rl import masking
from mdiff_jax.training.distributed import to_host


def split_validation(train_set: SceneDataset, count: int) -> tuple[SceneDataset, SceneDataset]:
    """(GRPO's training scenes, the validation scenes): the last ``count`` files of ``train_set`` validate."""
    if not 0 < count < len(train_set):
        raise ValueError(f"selection.validation_scenes = {count} must leave training scenes: the run has "
                         f"{len(train_set)}")

    def subset(files):
        return SceneDataset(files, train_set.data_config, train_set.skip_bad, train_set.keys, train_set.extra_prefixes)

    return subset(train_set.files[:-count]), subset(train_set.files[-count:])


def _step_array(step: int) -> np.ndarray:
    return np.asarray(step, np.int32)  # a 0-d array, as every step of the checkpoint


def fresh_selection(config, head) -> dict:
    """No candidate scored yet: a score slot per selection point (steps 0, every, 2 every, ...), none filled.

    Unfilled slots are 0 with ``scored`` False (a checkpoint holds only finite values)."""
    points = int(config.train.num_steps) // int(config.selection.every) + 1
    return {"rewards": np.zeros((points,), np.float32), "scored": np.zeros((points,), bool), "step": _step_array(0),
            "head": jax.tree.map(np.asarray, head)}


def score_candidate(config, selection: dict, core: dict, strategy: str, validation: SceneDataset, done: int) -> dict:
    """``selection`` after scoring the EMA head at strategy step ``done``: the best score is kept, the earliest of
    equal ones. A non-finite score (a diverged head) is logged and never selected."""
    e = config.eval
    reward = float(evaluate_head(config, core["ema_params"], strategy, validation, batch_size=int(e.batch_size),
                                 seed=int(e.seed))["reward"])
    every = int(config.selection.every)
    if not np.isfinite(reward):
        logging.warning("%s step %d: validation reward %s, not a candidate", strategy, done, reward)
        return selection
    scores, scored = np.array(selection["rewards"], copy=True), np.array(selection["scored"], copy=True)
    scores[done // every], scored[done // every] = reward, True
    chosen = int(selection["step"]) // every
    better = not selection["scored"][chosen] or reward > scores[chosen]
    logging.info("%s step %d: validation reward %.4g on %d scenes%s", strategy, done, reward, len(validation),
                 " (the best so far)" if better else "")
    if not better:
        return dict(selection, rewards=scores, scored=scored)
    return {"rewards": scores, "scored": scored, "step": _step_array(done),
            "head": to_host(masking.get_head(core["ema_params"], strategy))}


def selection_record(config, selection: dict) -> dict:
    """The result file's view of a strategy's selection: the selected step and every score, by step."""
    every = int(config.selection.every)
    return {"selected_step": int(selection["step"]),
            "validation_rewards": {str(i * every): float(r)
                                   for i, (r, scored) in enumerate(zip(selection["rewards"], selection["scored"]))
                                   if scored}}
