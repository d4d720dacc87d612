"""GRPO post-training of strategy heads as one resumable run (paper §3.4, Appendix A.2 Algorithm 2).

``run_grpo(config, init_workdir, workdir)`` loads a K-head run (``experiments.transfer_heads`` output, or any run
directory), and trains the heads named by ``config.strategy`` one after another into ONE workdir: each with
:func:`mdiff_jax.rl.grpo.make_grpo_step` on batches of the training scenes (a step samples its groups once with
pi_old and takes ``grpo.updates_per_batch`` updates on them, the head's EMA after each), pi_old synchronised after
every ``grpo.steps_per_epoch`` steps (0 = one pass over the training scenes). The final checkpoint holds every
trained head; every other leaf is the init's, bitwise.

Config (``experiments/configs/grpo_tiny.py``): ``strategy`` (a head, comma-separated heads, or ``all`` = every head
but ``base``), ``seed``, ``init_from`` (``ema_params`` | ``params``: the tree of the init checkpoint GRPO starts
from; both the trained and the EMA tree start as it), ``grpo`` (:func:`mdiff_jax.rl.config.grpo_config`),
``train`` (``batch_size`` scenes per step, ``num_steps`` per strategy, ``log_every``, ``checkpoint_every``,
``keep_checkpoints``, ``async_checkpoints``), ``eval`` (``num_scenes`` held-out scenes, ``batch_size``, ``seed``,
``sde_samples``) and optionally ``data`` / ``model`` / ``diffusion``. The model, the data layout and the diffusion
settings are the init run's (its ``config.json``); a field the GRPO config states explicitly must equal the init's,
or the run stops naming it, except the data source fields (:data:`DATA_SOURCE_FIELDS`; an empty ``dir`` /
``eval_dir`` keeps the init's). The training and held-out scenes are the pre-training ones: ``data.dir`` when set,
else the synthetic scenes found in the init run or the runs it descends from (``init.json`` records), else
generated into ``<workdir>/data`` (the same scenes: same count, seed and layout).

Workdir (the run-directory layout of :mod:`mdiff_jax.training.run_dir`, so ``load_params`` and
``experiments.evaluate --workdir`` read it): ``config.json`` (the init's model / data / diffusion + the GRPO
blocks), ``init.json``, ``checkpoints/<global step>/state``, ``metrics.jsonl`` (one line per log step: ``strategy``,
``strategy_step``, every metric of the step: reward terms, ratio statistics, clip fraction, ``kl_old``, ``kl_ref``),
``results/<strategy>.json`` (written when a strategy is done) and
``summary.json`` (all strategies). The checkpointed state is the pre-training layout (``params``, ``ema_params``,
``opt_state``, ``step``, ``rng``, ``data_position``) plus ``old_head``, ``ref_head`` and ``grpo`` (the strategy in
progress, its step and PRNG key); ``opt_state`` holds one head optimizer state per strategy of the run, so the
saved structure does not depend on which strategy is in progress.

Head selection (a ``selection`` block with ``every`` > 0; ``grpo_tiny`` has one): the last
``selection.validation_scenes`` training scenes are left out of GRPO's batches and serve as a validation set. Before
the first step and after every ``selection.every`` steps, the EMA head plans them (the deterministic planner,
``eval.seed``'s noise) and is scored by the strategy's own reward. At the strategy's last step its EMA head is
replaced by the best one scored (the earliest of equal ones), which is then the head the run reports, saves and
evaluates; ``results/<strategy>.json`` gives the ``selected_step`` and the ``validation_rewards``. The candidate and
its score are part of the checkpoint, so a resumed run selects as an uninterrupted one. A finished strategy's EMA
head is the selected one, so such a run cannot be extended (Table 3 and the trade-off sweep, which extend runs epoch
by epoch, select nothing). The trained (non-EMA) tree keeps the last step's head.

Resume: a workdir with checkpoints continues from the latest readable one; a strategy with its results file whose
training the checkpoint covers is not rerun; the strategy in progress continues from its step, data position, old
head and optimizer state, bit for bit as an uninterrupted run. A larger ``train.num_steps`` extends the checkpoint's
strategy the same way (``run_grpo`` again with more steps = one longer run; the strategies before it cannot be
extended). Each strategy's randomness is ``fold_in(key(seed), strategy id)`` and its data order starts at the first
batch, so a head's result does not depend on which other heads the run trains, nor in which order.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from mdiff_jax.data.loader import BatchIterator, DataPosition, SceneDataset, steps_per_epoch
from mdiff_jax.eval.head_eval import evaluate_head
from mdiff_jax.model import network
from mdiff_jax.rl import grpo, masking, rewards
from mdiff_jax.rl.config import validate_grpo_config
from mdiff_jax.training import checkpoint as ckpt
from mdiff_jax.training import run_dir
from mdiff_jax.training.metrics import MetricsLog, Progress, write_json_atomic
from mdiff_jax.training.pretrain import prepare_data, to_host

ALL = "all"
BASE = "base"
INIT_FROM = ("ema_params", "params")
# config.data fields a GRPO config may set to something else than the init run's (where the scenes are read from);
# every other data field is the layout, which must match.
DATA_SOURCE_FIELDS = ("dir", "eval_dir", "skip_bad", "prefetch", "num_workers")
# What a resumed run must share with the run that created the workdir.
RUN_KEYS = ("model", "data", "diffusion", "grpo", "strategy", "init", "init_from", "seed", "selection")
RESULTS_DIR = "results"


# ----------------------------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------------------------


def resolve_strategies(spec: str, heads) -> tuple[str, ...]:
    """The heads a run trains, in order: ``spec`` is a head name, comma-separated names, or ``all`` (every head of
    ``heads`` except ``base``).

    Raises:
        ValueError: naming a strategy that is not one of ``heads`` (and listing them), or an empty / repeated one.
    """
    heads = tuple(heads)
    if str(spec).strip() == ALL:
        names = tuple(h for h in heads if h != BASE)
    else:
        names = tuple(n.strip() for n in str(spec).split(",") if n.strip())
    if not names:
        raise ValueError(f"strategy {spec!r} names no head to train; the heads are {', '.join(heads)}")
    for name in names:
        if name not in heads:
            raise ValueError(f"strategy {name!r} is not a head of the init run (its heads: {', '.join(heads)})")
    if len(set(names)) != len(names):
        raise ValueError(f"strategy {spec!r} names a head twice")
    return names


def _check_explicit(block: str, given, init) -> None:
    for key in given:
        if key not in init:
            raise ValueError(f"{block}.{key} is not a field of the init run's config")
        mine, theirs = given[key], init[key]
        if isinstance(mine, (list, tuple)) and isinstance(theirs, (list, tuple)):
            mine, theirs = list(mine), list(theirs)
        if mine != theirs:
            raise ValueError(f"{block}.{key} = {given[key]!r} differs from the init run's {init[key]!r}: the model "
                             "config comes from --init; drop the field or use a matching init")


def make_run_config(config, init_workdir) -> ml_collections.ConfigDict:
    """The config of the GRPO run: the init run's ``model``, ``data`` (layout and source) and ``diffusion``, with
    the GRPO config's ``grpo``, ``train``, ``eval``, ``strategy``, ``seed``, ``init_from`` and data source overrides.

    Raises:
        ValueError: a field the GRPO config states differs from the init run's (named), or an invalid setting.
    """
    init_config = run_dir.read_config(init_workdir)
    for block in ("model", "diffusion"):
        if block in config:
            _check_explicit(block, config[block], init_config[block])
    out = ml_collections.ConfigDict(init_config.to_dict())
    data = out.data
    for key, value in (config.data.items() if "data" in config else ()):
        if key in DATA_SOURCE_FIELDS:
            if value or key not in ("dir", "eval_dir"):
                data[key] = value
        else:
            _check_explicit("data", {key: value}, init_config.data)
    out.model.strategies = tuple(init_config.model.strategies)
    out.data_seed = int(init_config.get("data_seed", init_config.seed))  # the synthetic scenes' seed
    out.seed = int(config.seed)
    out.init = str(Path(init_workdir).absolute())
    out.init_from = str(config.init_from)
    out.strategy = str(config.strategy)
    for block in ("grpo", "train", "eval"):
        out[block] = ml_collections.ConfigDict(config[block].to_dict())
    if "selection" in config and int(config.selection.every) > 0:  # absent = no selection (and old run configs)
        out.selection = ml_collections.ConfigDict(config.selection.to_dict())
    _validate(out)
    return out


def _validate(config) -> None:
    validate_grpo_config(config.grpo)
    if config.init_from not in INIT_FROM:
        raise ValueError(f"init_from must be one of {INIT_FROM}, got {config.init_from!r}")
    for name in resolve_strategies(config.strategy, config.model.strategies):
        rewards.strategy_weights(config.grpo.rewards, name)  # every trained head has reward weights
    t = config.train
    for key in ("batch_size", "num_steps", "log_every", "checkpoint_every"):
        if int(t[key]) < 1:
            raise ValueError(f"train.{key} must be >= 1, got {t[key]}")
    if int(config.eval.num_scenes) < 1:
        raise ValueError(f"eval.num_scenes must be >= 1, got {config.eval.num_scenes}")
    if "selection" in config:
        if int(config.selection.validation_scenes) < 1:
            raise ValueError(f"selection.validation_scenes must be >= 1, got {config.selection.validation_scenes}")
        if int(t.num_steps) % int(config.selection.every):
            raise ValueError(f"train.num_steps = {t.num_steps} must be a multiple of selection.every = "
                             f"{config.selection.every} (the last step is a selection point)")


# ----------------------------------------------------------------------------------------------------------------
# Head selection on the validation scenes
# ----------------------------------------------------------------------------------------------------------------


def split_validation(train_set: SceneDataset, count: int) -> tuple[SceneDataset, SceneDataset]:
    """(GRPO's training scenes, the validation scenes): the last ``count`` files of ``train_set`` validate."""
    if not 0 < count < len(train_set):
        raise ValueError(f"selection.validation_scenes = {count} must leave training scenes: the run has "
                         f"{len(train_set)}")

    def subset(files):
        return SceneDataset(files, train_set.data_config, train_set.skip_bad, train_set.keys, train_set.extra_prefixes)

    return subset(train_set.files[:-count]), subset(train_set.files[-count:])


def _fresh_selection(config, head) -> dict:
    """No candidate scored yet: a score slot per selection point (steps 0, every, 2 every, ...), none filled.

    Unfilled slots are 0 with ``scored`` False (a checkpoint holds only finite values)."""
    points = int(config.train.num_steps) // int(config.selection.every) + 1
    return {"rewards": np.zeros((points,), np.float32), "scored": np.zeros((points,), bool), "step": _int(0),
            "head": jax.tree.map(np.asarray, head)}


def _score_candidate(config, selection: dict, core: dict, strategy: str, validation: SceneDataset, done: int) -> dict:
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
    return {"rewards": scores, "scored": scored, "step": _int(done),
            "head": to_host(masking.get_head(core["ema_params"], strategy))}


def selection_record(config, selection: dict) -> dict:
    """The result file's view of a strategy's selection: the selected step and every score, by step."""
    every = int(config.selection.every)
    return {"selected_step": int(selection["step"]),
            "validation_rewards": {str(i * every): float(r)
                                   for i, (r, scored) in enumerate(zip(selection["rewards"], selection["scored"]))
                                   if scored}}


# ----------------------------------------------------------------------------------------------------------------
# Checkpointed state <-> the GRPO step's state
# ----------------------------------------------------------------------------------------------------------------


def _int(value: int) -> np.ndarray:
    return np.asarray(value, np.int32)  # a 0-d array (orbax restores into arrays, not numpy scalars)


def _fresh_checkpoint(config, params, strategies) -> dict:
    """The checkpoint structure of a run (host arrays), before any step: also the restore target."""
    params = jax.tree.map(np.asarray, params)
    head = params["decoder"]["heads"][strategies[0]]
    key = lambda k: np.asarray(jax.random.key_data(k))  # noqa: E731
    return {
        "params": params,
        "ema_params": params,
        "opt_state": {s: to_host(grpo.make_grpo_optimizer(config, params, s).init(params)) for s in strategies},
        "old_head": head,
        "ref_head": head,
        "step": _int(0),
        "rng": key(jax.random.key(int(config.seed))),
        "data_position": {"epoch": _int(0), "index": _int(0)},
        "grpo": {"strategy": _int(-1), "step": _int(0), "rng": key(jax.random.key(int(config.seed)))},
        **({"selection": _fresh_selection(config, head)} if "selection" in config else {}),
    }


def _strategy_rng(config, strategy: str) -> jax.Array:
    return jax.random.fold_in(jax.random.key(int(config.seed)), network.strategy_index(config, strategy))


def _copy_to_device(tree):
    """Fresh device buffers (the step donates its state; a view of host memory must never be donated)."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def _core_state(saved: dict, strategy: str) -> dict:
    """The GRPO step's state for ``strategy`` from a checkpoint of the same strategy."""
    return _copy_to_device({
        "params": saved["params"], "ema_params": saved["ema_params"], "opt_state": saved["opt_state"][strategy],
        "old_head": saved["old_head"], "ref_head": saved["ref_head"], "step": saved["grpo"]["step"],
        "rng": saved["grpo"]["rng"],
    })


def _new_core_state(config, saved: dict, strategy: str) -> dict:
    """The GRPO step's state at the start of ``strategy``: the current trees, fresh optimizer / old / ref heads."""
    state = grpo.init_grpo_state(config, _copy_to_device(saved["params"]), strategy, _strategy_rng(config, strategy))
    state["ema_params"] = _copy_to_device(saved["ema_params"])
    return state


def _to_checkpoint(saved: dict, core: dict, index: int, strategy: str, global_step: int,
                   position: DataPosition) -> dict:
    """The checkpoint tree (host copies) after a step of ``strategy``."""
    host = to_host(core)
    return dict(
        saved,
        params=host["params"], ema_params=host["ema_params"],
        opt_state={**saved["opt_state"], strategy: host["opt_state"]},
        old_head=host["old_head"], ref_head=host["ref_head"],
        step=_int(global_step),
        data_position={"epoch": _int(position.epoch), "index": _int(position.index)},
        grpo={"strategy": _int(index), "step": host["step"], "rng": host["rng"]},
    )


# ----------------------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------------------


def _result_path(workdir: Path, strategy: str) -> Path:
    return workdir / RESULTS_DIR / f"{strategy}.json"


def _finished(workdir: Path, strategies, saved: dict | None, num_steps: int, selecting: bool) -> dict:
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
            result = json.loads(_result_path(workdir, name).read_text())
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


def policy_epoch_steps(config, num_train_scenes: int) -> int:
    """Steps between old-policy syncs: ``grpo.steps_per_epoch``, or one pass over the training scenes when 0."""
    steps = int(config.grpo.get("steps_per_epoch", 0))
    return steps if steps > 0 else max(1, steps_per_epoch(num_train_scenes, int(config.train.batch_size)))


class _Run(NamedTuple):  # what every strategy of a run shares
    config: ml_collections.ConfigDict
    workdir: Path
    init_params: dict
    train_set: SceneDataset
    validation: SceneDataset | None
    eval_set: SceneDataset
    epoch_steps: int
    checkpointer: ckpt.Checkpointer
    metrics_log: MetricsLog
    progress: Progress


def _evaluate(run: _Run, params, strategy: str) -> dict:
    """The strategy's result: before / after figures on the held-out scenes (``eval/head_eval.py``)."""
    e = run.config.eval
    stats = evaluate_head(run.config, {"before": run.init_params, "after": params}, strategy, run.eval_set,
                          num=int(e.num_scenes), batch_size=int(e.batch_size), seed=int(e.seed),
                          sde_samples=int(e.sde_samples))
    before, after = stats["before"], stats["after"]
    logged = [r for r in run.metrics_log.read() if r.get("strategy") == strategy]
    result = {"strategy": strategy, "reward_before": before["reward"], "reward_after": after["reward"],
              "before": before, "after": after, "eval_num_scenes": before["num_scenes"],
              "train_reward_first": logged[0]["reward_mean"] if logged else None,
              "train_reward_last": logged[-1]["reward_mean"] if logged else None}
    if "reward_sde" in before:
        result["reward_sde_before"], result["reward_sde_after"] = before["reward_sde"], after["reward_sde"]
    return result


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
    if every and start == 0:
        fresh = _fresh_selection(config, masking.get_head(core["ema_params"], strategy))
        saved = dict(saved, selection=_score_candidate(config, fresh, core, strategy, run.validation, 0))
    t_window, examples_window = time.perf_counter(), 0
    with BatchIterator(run.train_set, batch_size, seed=int(config.seed), start=position,
                       prefetch=config.data.prefetch, num_workers=config.data.num_workers) as batches:
        for k in range(start, num_steps):
            batch, position = next(batches)
            core, metrics = step_fn(core, batch)
            done, global_step = k + 1, global_step + 1
            synced = done % run.epoch_steps == 0
            if synced:
                core = grpo.sync_old_policy(core, strategy)
            examples_window += batch_size
            if done % int(t.log_every) == 0 or done == num_steps:  # every figure of grpo.make_grpo_step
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
                saved = dict(saved, selection=_score_candidate(config, saved["selection"], core, strategy,
                                                               run.validation, done))
                if done == num_steps:  # the strategy's result is the selected EMA head
                    core = dict(core, ema_params=masking.replace_head(
                        core["ema_params"], strategy, _copy_to_device(saved["selection"]["head"])))
                    logging.info("%s: the EMA head of step %d is selected", strategy, int(saved["selection"]["step"]))
            if done % int(t.checkpoint_every) == 0 or done == num_steps:
                saved = _to_checkpoint(saved, core, index, strategy, global_step, position)
                run.checkpointer.save(global_step, saved)
    return core, saved, global_step


def _run_strategy(run: _Run, strategy: str, index: int, saved: dict, global_step: int) -> tuple[dict, dict, int]:
    """Trains (or finishes) one strategy and evaluates it; returns (its result, the checkpoint tree, global step)."""
    t_strategy, current = time.perf_counter(), int(saved["grpo"]["strategy"])
    core = None  # trained before the checkpoint's strategy, results lost: its head in ``saved`` is final
    if index == current:
        core = _core_state(saved, strategy)
        position = DataPosition(int(saved["data_position"]["epoch"]), int(saved["data_position"]["index"]))
    elif index > current:
        core, position = _new_core_state(run.config, saved, strategy), DataPosition()
    if core is not None:
        core, saved, global_step = _train_strategy(run, strategy, index, core, saved, global_step, position)
        if int(saved["grpo"]["strategy"]) != index:  # nothing left to train: record that the strategy is done
            saved = _to_checkpoint(saved, core, index, strategy, global_step, position)
            run.checkpointer.save(global_step, saved)
    run.checkpointer.wait()
    result = _evaluate(run, saved["ema_params"], strategy)
    ours = int(saved["grpo"]["strategy"]) == index
    result["steps"] = int(saved["grpo"]["step"]) if ours else int(run.config.train.num_steps)
    if "selection" in run.config and ours:
        result.update(selection_record(run.config, saved["selection"]))
    result["wall_s"] = time.perf_counter() - t_strategy
    (run.workdir / RESULTS_DIR).mkdir(exist_ok=True)
    write_json_atomic(_result_path(run.workdir, strategy), result)
    logging.info("%s: reward %.4g -> %.4g on %d held-out scenes", strategy, result["reward_before"],
                 result["reward_after"], result["eval_num_scenes"])
    return json.loads(_result_path(run.workdir, strategy).read_text()), saved, global_step


def run_grpo(config, init_workdir, workdir) -> dict:
    """GRPO of the heads ``config.strategy`` from the run ``init_workdir`` into ``workdir`` (resumed if it holds
    checkpoints); returns ``summary.json``'s dict. See the module docstring."""
    workdir, init_workdir = Path(workdir), Path(init_workdir)
    config = make_run_config(config, init_workdir)
    strategies = resolve_strategies(config.strategy, config.model.strategies)
    init_state, init_step = run_dir.load_state_tree(init_workdir)
    init_params = jax.tree.map(np.asarray, init_state[config.init_from])
    missing = [s for s in strategies if s not in init_params["decoder"]["heads"]]
    if missing:
        raise ValueError(f"{init_workdir}: the checkpoint has no head {missing[0]!r}")

    workdir.mkdir(parents=True, exist_ok=True)
    run_dir.check_workdir(config, workdir, keys=RUN_KEYS)
    run_dir.write_config(workdir, config)
    run_dir.write_init_record(workdir, init_workdir, init_step=int(init_step), init_from=config.init_from)
    data_config = ml_collections.ConfigDict({"seed": config.data_seed, "data": config.data.to_dict()})
    run_data = prepare_data(data_config, workdir, search=run_dir.init_chain(init_workdir))
    train_set, validation = run_data.train, None
    if "selection" in config:
        train_set, validation = split_validation(run_data.train, int(config.selection.validation_scenes))

    t = config.train
    checkpointer = ckpt.Checkpointer(workdir, int(t.keep_checkpoints), bool(t.async_checkpoints))
    metrics_log = MetricsLog(workdir)
    saved = _fresh_checkpoint(config, init_params, strategies)
    restored = checkpointer.restore(saved) if checkpointer.latest_step() is not None else None
    if checkpointer.latest_step() is not None and restored is None:
        raise RuntimeError(f"{checkpointer.directory}: no checkpoint could be restored")
    saved, start_step = restored if restored is not None else (saved, 0)
    metrics_log.truncate_after(start_step)  # lines logged after the checkpoint (or before the first one)
    if restored is not None:
        logging.info("resumed from %s at step %d", checkpointer.directory / str(start_step), start_step)
    results = _finished(workdir, strategies, saved if restored else None, int(t.num_steps), "selection" in config)
    current = int(saved["grpo"]["strategy"])
    remaining = sum(int(t.num_steps) - (int(saved["grpo"]["step"]) if i == current else 0)
                    for i, s in enumerate(strategies) if s not in results)
    run = _Run(config, workdir, init_params, train_set, validation, run_data.eval,
               policy_epoch_steps(config, len(train_set)), checkpointer, metrics_log,
               Progress(start_step + max(remaining, 0), start_step, int(t.batch_size)))

    t_start, global_step = time.perf_counter(), start_step
    for index, strategy in enumerate(strategies):
        if strategy in results:
            logging.info("%s: already finished in this workdir, not rerun", strategy)
            continue
        results[strategy], saved, global_step = _run_strategy(run, strategy, index, saved, global_step)
    checkpointer.close()

    summary = {
        "strategy": config.strategy, "strategies": {s: results[s] for s in strategies}, "init": config.init,
        "init_step": int(init_step), "init_from": config.init_from, "steps": int(saved["step"]),
        "policy_epoch_steps": run.epoch_steps, "updates_per_batch": int(config.grpo.get("updates_per_batch", 1)),
        "params_sha256": ckpt.tree_sha256(saved["ema_params"], saved["params"]),
        "wall_s": time.perf_counter() - t_start, "resumed_from_step": start_step if restored is not None else None,
    }
    if len(strategies) == 1:  # a one-head run also has that head's figures at the top level
        summary.update({k: v for k, v in results[strategies[0]].items() if k != "strategy"})
    write_json_atomic(workdir / "summary.json", summary)
    return summary
