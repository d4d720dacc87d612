"""GRPO's run directory: the init checkpoint it starts from, and the workdir's records and scenes.

With several processes every one checks the workdir, process 0 writes the records and generates the scenes, and the
others read them once it has (:mod:`mdiff_jax.training.distributed`).
"""

from __future__ import annotations

from pathlib import Path

import ml_collections

from mdiff_jax.training import distributed, run_dir
from mdiff_jax.training.grpo_run_config import RUN_KEYS
from mdiff_jax.training.head_selection import split_validation
from mdiff_jax.training.pretrain import prepare_data


def load_init(config, init_workdir: Path, strategies) -> tuple[dict, int]:
    """(The init checkpoint's ``config.init_from`` tree as host arrays, its step).

    Raises:
        ValueError: the checkpoint lacks a head of ``strategies``.
    """
    init_state, init_step = run_dir.load_state_tree(init_workdir)
    init_params = init_state[config.init_from]
    missing = [s for s in strategies if s not in init_params["decoder"]["heads"]]
    if missing:
        raise ValueError(f"{init_workdir}: the checkpoint has no head {missing[0]!r}")
    return init_params, int(init_step)


def prepare_workdir(config, init_workdir: Path, workdir: Path, init_step: int):
    """Checks or creates ``workdir``'s records (process 0 writes them); returns (GRPO's training scenes, validation
    scenes or None, held-out scenes)."""
    workdir.mkdir(parents=True, exist_ok=True)
    run_dir.check_workdir(config, workdir, keys=RUN_KEYS)
    distributed.barrier("grpo:checked")  # every process has checked the workdir before process 0 writes to it
    data_config = ml_collections.ConfigDict({"seed": config.data_seed, "data": config.data.to_dict()})
    search = run_dir.init_chain(init_workdir)
    if distributed.is_primary():
        run_dir.write_config(workdir, config)
        run_dir.write_init_record(workdir, init_workdir, init_step=init_step, init_from=config.init_from)
    run_data = distributed.primary_first("grpo:data", lambda: prepare_data(data_config, workdir, search=search))
    train_set, validation = run_data.train, None
    if "selection" in config:
        train_set, validation = split_validation(run_data.train, int(config.selection.validation_scenes))
    return train_set, validation, run_data.eval
