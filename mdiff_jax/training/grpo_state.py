"""A GRPO run's checkpoint tree and the GRPO step's state (:func:`mdiff_jax.rl.grpo.init_grpo_state`), one from the
other.

The checkpoint is the pre-training layout (``params``, ``ema_params``, ``opt_state``, ``step``, ``rng``,
``data_position``) plus ``old_head``, ``ref_head`` and ``grpo`` (the strategy in progress, its step and PRNG key);
``opt_state`` holds one head optimizer state per strategy of the run, so the saved structure does not depend on which
strategy is in progress. With head selection it also holds ``selection`` (:mod:`mdiff_jax.training.head_selection`).
The checkpoint's ``step`` is the run's global step; the step state's ``step`` and ``rng`` are the strategy's own.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.data.loader import DataPosition
from mdiff_jax.model import network
from mdiff_jax.rl import grpo, masking
from mdiff_jax.training import checkpoint as ckpt
from mdiff_jax.training.head_selection import fresh_selection
from mdiff_jax.training.distributed import to_host

# The step state's trees the checkpoint holds under the same names.
SHARED_TREES = ("params", "ema_params", "old_head", "ref_head")


def _int(value: int) -> np.ndarray:
    return np.asarray(value, np.int32)  # a 0-d array (orbax restores into arrays, not numpy scalars)


def fresh_checkpoint(config, params, strategies) -> dict:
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
        **({"selection": fresh_selection(config, head)} if "selection" in config else {}),
    }


def _strategy_rng(config, strategy: str) -> jax.Array:
    return jax.random.fold_in(jax.random.key(int(config.seed)), network.strategy_index(config, strategy))


def _copy_to_device(tree):
    """Fresh device buffers (the step donates its state; a view of host memory must never be donated)."""
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def saved_position(saved: dict) -> DataPosition:
    """Where the checkpoint's strategy is in its training scenes."""
    return DataPosition(int(saved["data_position"]["epoch"]), int(saved["data_position"]["index"]))


def core_state(saved: dict, strategy: str) -> dict:
    """The GRPO step's state for ``strategy`` from a checkpoint of the same strategy."""
    return _copy_to_device({**{name: saved[name] for name in SHARED_TREES}, "opt_state": saved["opt_state"][strategy],
                            "step": saved["grpo"]["step"], "rng": saved["grpo"]["rng"]})


def new_core_state(config, saved: dict, strategy: str) -> dict:
    """The GRPO step's state at the start of ``strategy``: the current trees, fresh optimizer / old / ref heads."""
    state = grpo.init_grpo_state(config, _copy_to_device(saved["params"]), strategy, _strategy_rng(config, strategy))
    state["ema_params"] = _copy_to_device(saved["ema_params"])
    return state


def to_checkpoint(saved: dict, core: dict, index: int, strategy: str, global_step: int,
                  position: DataPosition) -> dict:
    """The checkpoint tree (host copies) after a step of ``strategy``, the run's ``index``-th."""
    host = to_host(core)
    return dict(
        saved,
        **{name: host[name] for name in SHARED_TREES},
        opt_state={**saved["opt_state"], strategy: host["opt_state"]},
        step=_int(global_step),
        data_position={"epoch": _int(position.epoch), "index": _int(position.index)},
        grpo={"strategy": _int(index), "step": host["step"], "rng": host["rng"]},
    )


def with_selected_head(core: dict, selection: dict, strategy: str) -> dict:
    """``core`` with the selection's candidate as ``strategy``'s EMA head."""
    return dict(core, ema_params=masking.replace_head(core["ema_params"], strategy,
                                                      _copy_to_device(selection["head"])))


def restore_or_fresh(checkpointer: ckpt.Checkpointer, fresh: dict) -> tuple[dict, int | None]:
    """(The latest readable checkpoint and its step), or (``fresh``, None) in a workdir without checkpoints.

    Raises:
        RuntimeError: the workdir has checkpoints, none of them readable.
    """
    if checkpointer.latest_step() is None:
        return fresh, None
    restored = checkpointer.restore(fresh)
    if restored is None:
        raise RuntimeError(f"{checkpointer.directory}: no checkpoint could be restored")
    return restored
