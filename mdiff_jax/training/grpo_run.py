"""GRPO post-training of strategy heads as one resumable run (paper §3.4, Appendix A.2 Algorithm 2).

``run_grpo(config, init_workdir, workdir)`` loads a K-head run (``experiments.transfer_heads`` output, or any run
directory), and trains the heads named by ``config.strategy`` one after another into ONE workdir: each with
:func:`mdiff_jax.rl.grpo.make_grpo_step` on batches of the training scenes (a step samples its groups once with
pi_old and takes ``grpo.updates_per_batch`` updates on them, the head's EMA after each), pi_old synchronised after
every ``grpo.steps_per_epoch`` steps (0 = one pass over the training scenes). The final checkpoint holds every
trained head; every other leaf is the init's, bitwise.

Config (``experiments/configs/grpo_tiny.py``, read by :func:`mdiff_jax.training.grpo_run_config.make_run_config`):
``strategy`` (a head, comma-separated heads, or ``all`` = every head but ``base``), ``seed``, ``init_from``
(``ema_params`` | ``params``: the tree of the init checkpoint GRPO starts from; both the trained and the EMA tree
start as it), ``grpo`` (:func:`mdiff_jax.rl.config.grpo_config`), ``train`` (``batch_size`` scenes per step,
``num_steps`` per strategy, ``log_every``, ``checkpoint_every``, ``keep_checkpoints``, ``async_checkpoints``),
``eval`` (``num_scenes`` held-out scenes, ``batch_size``, ``seed``, ``sde_samples``) and optionally ``data`` /
``model`` / ``diffusion``. The model, the data layout and the diffusion settings are the init run's (its
``config.json``); a field the GRPO config states explicitly must equal the init's, or the run stops naming it, except
the data source fields (:data:`DATA_SOURCE_FIELDS`; an empty ``dir`` / ``eval_dir`` keeps the init's). The training
and held-out scenes are the pre-training ones: ``data.dir`` when set, else the synthetic scenes found in the init run
or the runs it descends from (``init.json`` records), else generated into ``<workdir>/data`` (the same scenes: same
count, seed and layout).

Workdir (the run-directory layout of :mod:`mdiff_jax.training.run_dir`, so ``load_params`` and
``experiments.evaluate --workdir`` read it): ``config.json`` (the init's model / data / diffusion + the GRPO
blocks), ``init.json``, ``checkpoints/<global step>/state`` (the tree of :mod:`mdiff_jax.training.grpo_state`),
``metrics.jsonl`` (one line per log step: ``strategy``, ``strategy_step``, every metric of the step: reward terms,
ratio statistics, clip fraction, ``kl_old``, ``kl_ref``), ``results/<strategy>.json`` (written when a strategy is
done) and ``summary.json`` (all strategies; :mod:`mdiff_jax.training.grpo_results`).

Data parallelism: each batch's scenes, each with its G group members, are split over a 1-D mesh of every device
(:func:`mdiff_jax.training.distributed.data_mesh`); the step's state is replicated and XLA inserts the reductions
over the batch. A group never spans two devices, so its advantages are the one-device ones. With several processes
each reads its rows of every batch and all save the checkpoints together; process 0 alone writes the records.

Head selection (a ``selection`` block with ``every`` > 0): each strategy ends with the EMA head that scored best on
validation scenes held back from the training ones (:mod:`mdiff_jax.training.head_selection`).

Resume: a workdir with checkpoints continues from the latest readable one; a strategy with its results file whose
training the checkpoint covers is not rerun; the strategy in progress continues from its step, data position, old
head and optimizer state, bit for bit as an uninterrupted run. A larger ``train.num_steps`` extends the checkpoint's
strategy the same way (``run_grpo`` again with more steps = one longer run; the strategies before it cannot be
extended). Each strategy's randomness is ``fold_in(key(seed), strategy id)`` and its data order starts at the first
batch, so a head's result does not depend on which other heads the run trains, nor in which order.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import NamedTuple

import jax
import ml_collections
from jax.sharding import Mesh

from mdiff_jax.data.loader import BatchIterator, DataPosition, SceneDataset
from mdiff_jax.rl import grpo, masking
from mdiff_jax.training import checkpoint as ckpt
from mdiff_jax.training import distributed
from mdiff_jax.training.distributed import (batch_putter, batch_sharding, data_mesh, local_rows, put_replicated,
                                            replicated_sharding, to_host)
from mdiff_jax.training.grpo_results import (RESULTS_DIR, finished_results, held_out_result, record_result,
                                             run_summary)
from mdiff_jax.training.grpo_run_config import (ALL, BASE, DATA_SOURCE_FIELDS, INIT_FROM, RUN_KEYS, make_run_config,
                                                policy_epoch_steps, resolve_strategies)
from mdiff_jax.training.grpo_state import (core_state, fresh_checkpoint, new_core_state, restore_or_fresh,
                                           saved_position, to_checkpoint, with_selected_head)
from mdiff_jax.training.grpo_workdir import load_init, prepare_workdir
from mdiff_jax.training.head_selection import fresh_selection, score_candidate, selection_record, split_validation
from mdiff_jax.training.metrics import MetricsLog, Progress, write_json_atomic

__all__ = ["ALL", "BASE", "DATA_SOURCE_FIELDS", "INIT_FROM", "RESULTS_DIR", "RUN_KEYS", "make_run_config",
           "policy_epoch_steps", "resolve_strategies", "run_grpo", "selection_record", "split_validation"]


class _Run(NamedTuple):  # what every strategy of a run shares
    config: ml_collections.ConfigDict
    workdir: Path
    init_params: dict
    train_set: SceneDataset
    validation: SceneDataset | None
    eval_set: SceneDataset
    epoch_steps: int
    checkpointer: ckpt.Checkpointer
    metrics_log: MetricsLog | None  # process 0's alone
    progress: Progress
    mesh: Mesh  # what each batch is split over (the state is replicated on it)


def _train_strategy(run: _Run, strategy: str, index: int, core: dict, saved: dict, global_step: int,
                    position: DataPosition):
    """Runs ``strategy`` from ``core['step']`` to ``train.num_steps``; returns (core, saved, global step).

    With a ``selection`` block, ``run.validation`` holds its scenes and ``saved['selection']`` the candidate so far."""
    config, t = run.config, run.config.train
    batch_size, num_steps = int(t.batch_size), int(t.num_steps)
    step_fn, start = grpo.make_grpo_step(config, strategy), int(core["step"])
    if start >= num_steps:
        return core, saved, global_step
    every = int(config.selection.every) if "selection" in config else 0
    core = put_replicated(core, replicated_sharding(run.mesh))
    if every and start == 0:
        fresh = fresh_selection(config, masking.get_head(core["ema_params"], strategy))
        saved = dict(saved, selection=_score(run, fresh, core, strategy, 0))
    t_window, examples_window = time.perf_counter(), 0
    rows = batch_sharding(run.mesh, batch_size, "train.batch_size")
    with BatchIterator(run.train_set, batch_size, seed=int(config.seed), start=position,
                       prefetch=config.data.prefetch, num_workers=config.data.num_workers,
                       to_device=batch_putter(rows, batch_size), rows=local_rows(rows, batch_size)) as batches:
        for k in range(start, num_steps):
            batch, position = next(batches)
            if k == start and jax.process_count() > 1:  # step_fn: a partial of the jitted grpo.grpo_step
                step_fn = distributed.compiled_together(step_fn.func, core, batch, name="grpo:compiled",
                                                        **step_fn.keywords)
            core, metrics = step_fn(core, batch)
            done, global_step = k + 1, global_step + 1
            synced = done % run.epoch_steps == 0
            if synced:
                core = grpo.sync_old_policy(core, strategy)
            examples_window += batch_size
            log_now = done % int(t.log_every) == 0 or done == num_steps
            if log_now and run.metrics_log is not None:  # every figure of grpo.make_grpo_step
                metrics = {name: float(v) for name, v in jax.device_get(metrics).items()}
                now = time.perf_counter()
                metrics["examples_per_sec"] = examples_window / max(now - t_window, 1e-9)
                t_window, examples_window = now, 0
                run.metrics_log.write({"step": global_step, "strategy": strategy, "strategy_step": done,
                                       "policy_epoch": done // run.epoch_steps, "old_policy_synced": synced, **metrics})
                logging.info("%s %s", strategy, run.progress.line(
                    global_step, reward=metrics["reward_mean"], clip=metrics["clip_fraction"],
                    kl_old=metrics["kl_old"], kl_ref=metrics["kl_ref"], degenerate=metrics["degenerate_fraction"]))
            if every and done % every == 0:  # num_steps is a multiple of every (validated)
                saved = dict(saved, selection=_score(run, saved["selection"], core, strategy, done))
                if done == num_steps:  # the strategy's result is the selected EMA head
                    core = with_selected_head(core, saved["selection"], strategy)
                    logging.info("%s: the EMA head of step %d is selected", strategy, int(saved["selection"]["step"]))
            if done % int(t.checkpoint_every) == 0 or done == num_steps:
                saved = to_checkpoint(saved, core, index, strategy, global_step, position)
                run.checkpointer.save(global_step, saved)
    return core, saved, global_step


def _score(run: _Run, selection: dict, core: dict, strategy: str, done: int) -> dict:
    """:func:`score_candidate` of the EMA head on one device: from host copies, as the held-out evaluation (a state
    replicated over several devices would have each of them plan every validation scene)."""
    return score_candidate(run.config, selection, {"ema_params": to_host(core["ema_params"])}, strategy,
                           run.validation, done)


def _run_strategy(run: _Run, strategy: str, index: int, saved: dict, global_step: int) -> tuple[dict, dict, int]:
    """Trains (or finishes) one strategy and evaluates it; returns (its result, the checkpoint tree, global step).

    With several processes all of them train, process 0 alone evaluates and records (the others' result: None)."""
    t_strategy, current = time.perf_counter(), int(saved["grpo"]["strategy"])
    core = None  # trained before the checkpoint's strategy, results lost: its head in ``saved`` is final
    if index == current:
        core, position = core_state(saved, strategy), saved_position(saved)
    elif index > current:
        core, position = new_core_state(run.config, saved, strategy), DataPosition()
    if core is not None:
        core, saved, global_step = _train_strategy(run, strategy, index, core, saved, global_step, position)
        if int(saved["grpo"]["strategy"]) != index:  # nothing left to train: record that the strategy is done
            saved = to_checkpoint(saved, core, index, strategy, global_step, position)
            run.checkpointer.save(global_step, saved)
    run.checkpointer.wait()
    if not distributed.is_primary():  # process 0 evaluates and records the result meanwhile
        distributed.barrier("grpo:result")
        return None, saved, global_step
    logged = [r for r in run.metrics_log.read() if r.get("strategy") == strategy]
    result = held_out_result(run.config, strategy, run.init_params, saved["ema_params"], run.eval_set, logged)
    ours = int(saved["grpo"]["strategy"]) == index
    result["steps"] = int(saved["grpo"]["step"]) if ours else int(run.config.train.num_steps)
    if "selection" in run.config and ours:
        result.update(selection_record(run.config, saved["selection"]))
    result["wall_s"] = time.perf_counter() - t_strategy
    result = record_result(run.workdir, result)
    distributed.barrier("grpo:result")
    return result, saved, global_step


def _remaining_steps(strategies, results: dict, saved: dict, num_steps: int) -> int:
    """The GRPO steps left to the strategies without results (the checkpoint's one is ``saved``'s step in)."""
    current = int(saved["grpo"]["strategy"])
    remaining = sum(num_steps - (int(saved["grpo"]["step"]) if i == current else 0)
                    for i, s in enumerate(strategies) if s not in results)
    return max(remaining, 0)


def run_grpo(config, init_workdir, workdir) -> dict:
    """GRPO of the heads ``config.strategy`` from the run ``init_workdir`` into ``workdir`` (resumed if it holds
    checkpoints); returns ``summary.json``'s dict (on processes other than 0: the step count and parameter hash,
    which every process must agree on). See the module docstring."""
    workdir, init_workdir = Path(workdir), Path(init_workdir)
    config = make_run_config(config, init_workdir)
    strategies = resolve_strategies(config.strategy, config.model.strategies)
    t = config.train
    mesh = data_mesh()
    batch_sharding(mesh, int(t.batch_size), "train.batch_size")  # refused before the workdir is touched
    init_params, init_step = load_init(config, init_workdir, strategies)
    train_set, validation, eval_set = prepare_workdir(config, init_workdir, workdir, init_step)

    checkpointer = ckpt.Checkpointer(workdir, int(t.keep_checkpoints), bool(t.async_checkpoints))
    metrics_log = MetricsLog(workdir) if distributed.is_primary() else None
    saved, resumed_from = restore_or_fresh(checkpointer, fresh_checkpoint(config, init_params, strategies))
    start_step = 0 if resumed_from is None else resumed_from
    if metrics_log is not None:
        metrics_log.truncate_after(start_step)  # lines logged after the checkpoint (or before the first one)
    if resumed_from is not None:
        logging.info("resumed from %s at step %d", checkpointer.directory / str(start_step), start_step)
    results = finished_results(workdir, strategies, None if resumed_from is None else saved, int(t.num_steps),
                               "selection" in config)
    total_steps = start_step + _remaining_steps(strategies, results, saved, int(t.num_steps))
    run = _Run(config, workdir, init_params, train_set, validation, eval_set,
               policy_epoch_steps(config, len(train_set)), checkpointer, metrics_log,
               Progress(total_steps, start_step, int(t.batch_size)), mesh)
    logging.info("each batch of %d scenes (x %d group members) is split over %d devices", int(t.batch_size),
                 int(config.grpo.group_size), mesh.size)

    t_start, global_step = time.perf_counter(), start_step
    for index, strategy in enumerate(strategies):
        if strategy in results:
            logging.info("%s: already finished in this workdir, not rerun", strategy)
            continue
        results[strategy], saved, global_step = _run_strategy(run, strategy, index, saved, global_step)
    checkpointer.close()
    if not distributed.is_primary():
        distributed.barrier("grpo:summary")
        return {"process_index": jax.process_index(), "steps": int(saved["step"]),
                "params_sha256": ckpt.tree_sha256(saved["ema_params"], saved["params"])}
    summary = run_summary(config, strategies, results, saved, init_step=init_step, epoch_steps=run.epoch_steps,
                          started=t_start, resumed_from_step=resumed_from, num_devices=mesh.size,
                          num_processes=jax.process_count())
    write_json_atomic(workdir / "summary.json", summary)
    distributed.barrier("grpo:summary")
    return summary
