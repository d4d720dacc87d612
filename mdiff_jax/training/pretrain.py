"""Single-head pre-training (paper §3.3, Eq. 1): the train state, the jitted step and the resumable loop.

The state is a plain dict pytree ``{params, ema_params, opt_state, step, rng, data_position}``; the step is one
jitted function of (state, batch) that donates the old state. Randomness for step ``k`` is ``fold_in(rng, k)``, and
the data order is a function of (seed, epoch), so a run interrupted at any point and resumed from its last
checkpoint computes bit for bit what an uninterrupted run computes.

Data parallelism (:mod:`mdiff_jax.training.distributed`): the batch is sharded over a 1-D mesh of all devices
(axis ``data``) and the state is replicated; XLA inserts the gradient all-reduce. On one CPU the mesh has one device
and the same code runs. With several processes the mesh spans every process's devices: each process
reads only its rows of each global batch (the same data order, cut by rows), every process takes part in each
checkpoint save (orbax coordinates them), and process 0 alone writes ``config.json``, ``metrics.jsonl`` and
``summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding

from mdiff_jax.data.loader import BatchIterator, DataPosition, SceneDataset, steps_per_epoch
from mdiff_jax.diffusion.loss import check_time_sampling
from mdiff_jax.training import checkpoint as ckpt
from mdiff_jax.training import distributed, objective, run_dir
from mdiff_jax.training.distributed import (batch_putter, batch_sharding, data_mesh, local_rows, put_replicated,
                                            replicated_sharding, to_host)
from mdiff_jax.training.metrics import MetricsLog, Progress, write_json_atomic
from mdiff_jax.training.optim import ema_update, make_optimizer
from mdiff_jax.xla_options import training_compiler_options

CONFIG_FILE = "config.json"


def init_state(config, tx: optax.GradientTransformation, rng: jax.Array) -> dict:
    """A fresh train state (params and EMA identical at step 0)."""
    from mdiff_jax.model import network

    init_rng, train_rng = jax.random.split(rng)
    params = network.init_params(config, init_rng)
    return {
        "params": params,
        "ema_params": jax.tree.map(jnp.copy, params),
        "opt_state": tx.init(params),
        "step": jnp.zeros((), jnp.int32),
        "rng": jax.random.key_data(train_rng),
        # Where the data iterator stands and the seed of its epoch permutations (what a resumed run continues).
        "data_position": {"epoch": jnp.zeros((), jnp.int32), "index": jnp.zeros((), jnp.int32),
                          "seed": jnp.int32(config.seed)},
    }


def make_train_step(config, tx: optax.GradientTransformation, schedule):
    """Returns ``train_step(state, batch) -> (state, metrics)``, jitted with the state donated and
    ``xla_options.training_compiler_options(config.train.ynn_fusion)``."""
    loss_fn = objective.make_pretrain_loss(config)
    ema_decay = float(config.train.ema_decay)

    def train_step(state, batch):
        rng = jax.random.fold_in(jax.random.wrap_key_data(state["rng"]), state["step"])
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"], batch, rng, True)
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        new_state = dict(
            state,
            params=params,
            ema_params=ema_update(state["ema_params"], params, ema_decay),
            opt_state=opt_state,
            step=state["step"] + 1,
        )
        metrics = dict(aux, loss=loss, grad_norm=optax.tree.norm(grads), lr=schedule(state["step"]))
        return new_state, metrics

    return jax.jit(train_step, donate_argnums=0, compiler_options=training_compiler_options(config.train.ynn_fusion))


@dataclasses.dataclass
class RunData:
    train: SceneDataset
    eval: SceneDataset


def prepare_data(config, workdir: Path, search=()) -> RunData:
    """The training and held-out scene sets; synthetic scenes are generated into the workdir when no dir is given.

    ``search``: other run directories whose generated ``data/train`` and ``data/eval`` are reused when they hold
    the same scenes (:func:`find_synthetic`), e.g. the pre-training run that a GRPO run descends from; otherwise
    the scenes are generated into ``<workdir>/data`` (the same scenes: generation is a function of count, seed and
    layout).
    """
    data = config.data
    if data.dir:
        train = SceneDataset(data.dir, data, skip_bad=data.skip_bad)
        if data.eval_dir:
            held_out = SceneDataset(data.eval_dir, data, skip_bad=data.skip_bad)
        else:
            if len(train) <= data.num_eval:
                raise ValueError(f"{data.dir}: {len(train)} scenes, not more than data.num_eval={data.num_eval}")
            held_out = SceneDataset(train.files[-data.num_eval:], data, skip_bad=data.skip_bad)
            train = SceneDataset(train.files[:-data.num_eval], data, skip_bad=data.skip_bad)
        return RunData(train, held_out)
    from mdiff_jax.data import synthetic

    dirs = []
    windows = int(data.get("synthetic_windows", 1))
    for name, num, seed, per_world in (("train", data.num_synthetic, config.seed, windows),
                                       ("eval", data.num_eval, config.seed + 1, 1)):
        out = find_synthetic(search, name, num, seed, data, per_world) or workdir / "data" / name
        if not (out / "summary.json").exists():
            logging.info("generating %d synthetic worlds (%d scenes each) into %s", num, per_world, out)
            synthetic.write_dataset(out, num, seed=seed, data_config=data, windows=per_world)
        dirs.append(out)
    return RunData(SceneDataset(dirs[0], data), SceneDataset(dirs[1], data))


def find_synthetic(run_dirs, name: str, num: int, seed: int, data_config, windows: int = 1) -> Path | None:
    """The first ``<run_dir>/data/<name>`` holding synthetic scenes generated with this count, seed, windows per
    world and layout."""
    from mdiff_jax.config import data_config as layout_fields

    layout = {k: data_config[k] for k in layout_fields()}
    for directory in run_dirs:
        candidate = Path(directory) / "data" / name
        try:
            made = json.loads((candidate / "summary.json").read_text())
        except (OSError, json.JSONDecodeError):
            continue
        saved = made.get("data_config", {})
        if (made.get("num_scenes"), made.get("seed"), made.get("windows", 1)) == (num, seed, windows) and all(
                saved.get(k) == v for k, v in layout.items()):
            return candidate
    return None


def _check_workdir(config, workdir: Path) -> None:
    """Refuses to write into a workdir that holds anything but a run of this config.

    A workdir with our ``config.json`` is ours: it must match in ``model``, ``data`` and ``diffusion`` (the run is
    resumed, or restarted if it was killed before its first checkpoint). A workdir without one may hold only what a
    run writes before that file (the generated ``data``).
    """
    run_dir.check_workdir(config, workdir, keys=("model", "data", "diffusion"))


def train_and_evaluate(config, workdir) -> dict:
    """Pre-trains one head, resuming from ``<workdir>/checkpoints`` if present; returns ``summary.json``'s dict
    (on processes other than 0: the step count and parameter hash, which every process must agree on)."""
    check_time_sampling(config.train.time_sampling)  # here, not at the first trace: before the workdir is touched
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    checkpointer = ckpt.Checkpointer(workdir, config.train.keep_checkpoints, config.train.async_checkpoints)
    resuming = checkpointer.latest_step() is not None
    _check_workdir(config, workdir)
    run_data = _prepare_shared(config, workdir)
    mesh = data_mesh()
    global_batch = config.train.batch_size
    batch_sharding(mesh, global_batch, "train.batch_size")  # refuses a batch that does not divide over the devices
    per_epoch = steps_per_epoch(len(run_data.train), global_batch)
    if per_epoch == 0:
        raise ValueError(f"train.batch_size={global_batch} exceeds the {len(run_data.train)} training scenes")
    tx, schedule = make_optimizer(config.train, per_epoch)
    state, restored_step = _start_state(config, tx, checkpointer, replicated_sharding(mesh))
    metrics_log = MetricsLog(workdir) if distributed.is_primary() else None
    if metrics_log is not None:
        # Lines of the interrupted run past its last checkpoint (all of them if it was killed before one).
        metrics_log.truncate_after(restored_step or 0)
    start_step = int(state["step"])
    # Training seconds before this process (the interrupted runs'), so the log's train_s counts the whole run.
    trained_before = float(_last_logged(metrics_log, "train_s", 0.0)) if resuming and metrics_log is not None else 0.0

    t_start = time.perf_counter()
    state, last_metrics = _train_loop(config, state, run_data.train, mesh, checkpointer, metrics_log,
                                      make_train_step(config, tx, schedule), trained_before)
    checkpointer.wait()
    wall = time.perf_counter() - t_start
    if not distributed.is_primary():
        checkpointer.close()
        distributed.barrier("pretrain:summary")  # process 0 evaluates and writes the summary meanwhile
        return {"process_index": jax.process_index(), "steps": int(state["step"]),
                "params_sha256": ckpt.tree_sha256(state["ema_params"], state["params"])}
    summary = _summary(config, state, run_data, metrics_log, last_metrics, wall=wall, start_step=start_step,
                       resumed=resuming, num_devices=mesh.size)
    write_json_atomic(workdir / "summary.json", summary)
    checkpointer.close()
    distributed.barrier("pretrain:summary")
    return summary


def _prepare_shared(config, workdir: Path) -> RunData:
    """Writes ``config.json`` and the scene sets (process 0) and returns the scene sets (every process).

    Every process has checked the workdir before process 0 writes to it, and the others read the scenes only
    after process 0 has generated them.
    """
    distributed.barrier("pretrain:checked")
    if distributed.is_primary():
        (workdir / CONFIG_FILE).write_text(config.to_json(indent=2) + "\n")
    return distributed.primary_first("pretrain:data", lambda: prepare_data(config, workdir))


def _start_state(config, tx, checkpointer: ckpt.Checkpointer, replicated: NamedSharding) -> tuple[dict, int | None]:
    """The state to train from, on every device: the latest checkpoint's or a fresh one; and the restored step
    (None for a fresh state)."""
    state = put_replicated(init_state(config, tx, jax.random.key(config.seed)), replicated)
    latest = checkpointer.latest_step()
    if latest is None:
        return state, None
    target = jax.tree.map(np.asarray, state)
    # Checkpoints written before the data seed was part of the state (or by run_dir.write_params_run) lack it:
    # restore without it and continue with the config's seed, which is what those runs drew their order from.
    # An unreadable latest checkpoint says nothing: the ones before it are taken to be of this format.
    saved = checkpointer.saved_tree(latest)
    has_seed = "seed" in saved.get("data_position", {}) if saved else True
    if not has_seed:
        target["data_position"] = {k: v for k, v in target["data_position"].items() if k != "seed"}
    restored = checkpointer.restore(target)
    if restored is None:
        raise RuntimeError(f"{checkpointer.directory}: no checkpoint could be restored")
    state, step = restored
    if not has_seed:
        state["data_position"]["seed"] = np.int32(config.seed)
    elif int(state["data_position"]["seed"]) != config.seed:
        logging.warning("the checkpoint's data order was drawn with seed %d, not config.seed=%d: continuing it",
                        int(state["data_position"]["seed"]), config.seed)
    logging.info("resumed from %s at step %d", checkpointer.directory / str(step), step)
    return put_replicated(state, replicated), step


def _train_loop(config, state: dict, train: SceneDataset, mesh: Mesh, checkpointer: ckpt.Checkpointer,
                metrics_log: MetricsLog | None, train_step, trained_before: float) -> tuple[dict, dict]:
    """Steps from ``state["step"]`` to ``config.train.num_steps``, logging and checkpointing on the way; returns
    the final state and the last logged metrics (empty if none was logged)."""
    global_batch, num_steps = config.train.batch_size, config.train.num_steps
    replicated, rows_sharding = replicated_sharding(mesh), batch_sharding(mesh, global_batch, "train.batch_size")
    start_step = int(state["step"])
    position = DataPosition(int(state["data_position"]["epoch"]), int(state["data_position"]["index"]))
    progress = Progress(num_steps, start_step, global_batch)
    t_start, t_window, examples_window = time.perf_counter(), time.perf_counter(), 0
    last_metrics: dict[str, float] = {}
    with BatchIterator(train, global_batch, seed=int(state["data_position"]["seed"]), start=position,
                       prefetch=config.data.prefetch, num_workers=config.data.num_workers,
                       to_device=batch_putter(rows_sharding, global_batch),
                       rows=local_rows(rows_sharding, global_batch)) as batches:
        for step in range(start_step, num_steps):
            batch, position = next(batches)
            if step == start_step and jax.process_count() > 1:
                train_step = distributed.compiled_together(train_step, state, batch, name="pretrain:compiled")
            state, metrics = train_step(state, batch)
            # Placed like the rest of the state: an uncommitted scalar here would retrace and recompile the step.
            state["data_position"] = dict(state["data_position"], **jax.device_put(
                {"epoch": jnp.int32(position.epoch), "index": jnp.int32(position.index)}, replicated))
            examples_window += global_batch
            done = step + 1
            if metrics_log is not None and (done % config.train.log_every == 0 or done == num_steps):
                metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
                now = time.perf_counter()
                metrics["examples_per_sec"] = examples_window / max(now - t_window, 1e-9)
                metrics["train_s"] = trained_before + now - t_start
                t_window, examples_window = now, 0
                metrics_log.write({"step": done, **metrics})
                last_metrics = metrics
                logging.info(progress.line(done, loss=metrics["loss"], ego=metrics["ego_loss"],
                                           nbr=metrics["neighbor_loss"]))
            if done % config.train.checkpoint_every == 0 or done == num_steps:
                checkpointer.save(done, to_host(state))  # on every process: orbax coordinates the write
    return state, last_metrics


def _summary(config, state: dict, run_data: RunData, metrics_log: MetricsLog, last_metrics: dict, *, wall: float,
             start_step: int, resumed: bool, num_devices: int) -> dict:
    """``summary.json``: the final loss, throughput, the held-out open-loop ADE and the parameter hash."""
    from mdiff_jax.eval import open_loop

    # With several processes the parameters are global arrays; the evaluation runs on this process alone.
    ema_params = state["ema_params"] if jax.process_count() == 1 else to_host(state["ema_params"])
    ade = open_loop.ego_ade(config, ema_params, run_data.eval)
    steps = int(state["step"])
    return {
        "final_loss": last_metrics.get("loss", float("nan")) if last_metrics else _last_logged(metrics_log, "loss"),
        "steps": steps,
        "wall_s": wall,
        "examples_per_sec": (steps - start_step) * config.train.batch_size / max(wall, 1e-9),
        "ade_model": ade["model"],
        "ade_constant_velocity": ade["constant_velocity"],
        # The per-scene errors are heavy-tailed: whether the two means differ needs the paired figures.
        "ade_model_median": ade["model_median"],
        "ade_constant_velocity_median": ade["constant_velocity_median"],
        "ade_difference_stderr": ade["difference_stderr"],
        "ade_model_better_pct": ade["model_better_pct"],
        "ade_num_scenes": ade["num_scenes"],
        "params_sha256": ckpt.tree_sha256(state["ema_params"], state["params"]),
        "num_devices": num_devices,
        "num_processes": jax.process_count(),
        "resumed_from_step": start_step if resumed else None,
    }


def _last_logged(metrics_log: MetricsLog, key: str, default: Any = float("nan")) -> Any:
    records = metrics_log.read()
    return records[-1].get(key, default) if records else default
