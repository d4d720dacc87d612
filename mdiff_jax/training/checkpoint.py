"""Checkpoints under ``<workdir>/checkpoints/``: one orbax ``CheckpointManager``, one item named ``state``.

The item holds the whole train state (``params``, ``ema_params``, ``opt_state``, ``step``, ``rng`` and the data
position), so a resumed run continues exactly where the saved one stood. Orbax writes each step into a temporary
folder and renames it when complete, so a run killed mid-save leaves the previous checkpoints intact; a checkpoint
that still fails to restore (corrupted on disk) is skipped with a warning naming it, and the one before it is used.

This module is the only one that talks to orbax, so a move to orbax's v1 API stays local.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

CHECKPOINT_DIR = "checkpoints"  # under a run directory

STATE_ITEM = "state"


class Checkpointer:
    """Saves and restores train states in ``<workdir>/checkpoints``.

    Args:
      workdir: the run directory.
      max_to_keep: how many of the latest checkpoints to keep.
      async_save: write in a background thread (call :meth:`wait` before reading the files).
    """

    def __init__(self, workdir, max_to_keep: int = 3, async_save: bool = True):
        self.directory = Path(workdir).absolute() / CHECKPOINT_DIR
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=True, enable_async_checkpointing=async_save,
            cleanup_tmp_directories=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=(STATE_ITEM,))

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        steps = self.all_steps()
        return steps[-1] if steps else None

    def saved_tree(self, step: int) -> dict:
        """The structure of checkpoint ``step``'s state (nested dicts, leaves orbax's array metadata), read
        without restoring it; empty if it cannot be read (:meth:`restore` then says why)."""
        checkpointer = ocp.StandardCheckpointer()
        try:
            return state_metadata(checkpointer, self.directory / str(step) / STATE_ITEM)
        except Exception as e:  # orbax/tensorstore raise many types for a damaged checkpoint
            logging.warning("no metadata for checkpoint %s (%s)", self.directory / str(step), type(e).__name__)
            return {}
        finally:
            checkpointer.close()

    def save(self, step: int, state: Any) -> None:
        """Saves ``state`` as checkpoint ``step`` (overwriting nothing: a step already saved is left as it is).

        With several processes every process calls this with the same (replicated) state: orbax writes the
        files from process 0 and commits the step once all processes have arrived.
        """
        if step in self._manager.all_steps():
            return
        self._manager.save(step, args=ocp.args.Composite(**{STATE_ITEM: ocp.args.StandardSave(state)}), force=True)

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, int] | None:
        """Restores the latest readable checkpoint (or ``step``) into the structure of ``abstract_state``.

        Args:
          abstract_state: a pytree of arrays or ``jax.ShapeDtypeStruct`` with the saved structure (from
            ``jax.eval_shape`` on the state constructor); restoring into it keeps optax's NamedTuple states.
          step: a specific step; by default the latest one that restores.

        Returns:
          ``(state, step)``, or None when there is no checkpoint.
        """
        steps = [step] if step is not None else self.all_steps()[::-1]
        for candidate in steps:
            try:
                restored = self._manager.restore(
                    candidate, args=ocp.args.Composite(**{STATE_ITEM: ocp.args.StandardRestore(abstract_state)}))
                state = restored[STATE_ITEM]
                _check_finite(state)
                return state, candidate
            except Exception as e:  # orbax/tensorstore raise many types for a damaged checkpoint
                if step is not None:
                    raise
                logging.warning("checkpoint %s is unreadable (%s: %s); falling back to the one before it",
                                self.directory / str(candidate), type(e).__name__, str(e).splitlines()[0][:300])
        return None

    def wait(self) -> None:
        """Blocks until pending asynchronous saves are on disk."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def state_metadata(checkpointer: ocp.StandardCheckpointer, path) -> dict:
    """The structure of the state item at ``path`` (nested dicts, leaves orbax's array metadata: shape, dtype),
    read without restoring it; empty where it holds none. Raises what orbax raises for an unreadable item."""
    metadata = checkpointer.metadata(path)
    tree = getattr(metadata, "item_metadata", metadata)
    return dict(tree) if tree is not None else {}


def _check_finite(state) -> None:
    for path, leaf in jax.tree_util.tree_leaves_with_path(state):
        arr = np.asarray(leaf)
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise ValueError(f"non-finite values in {jax.tree_util.keystr(path)}")


def tree_sha256(*trees) -> str:
    """SHA-256 over every array's bytes, leaves in sorted key-path order (the ``params_sha256`` of a run)."""
    leaves = []
    for index, tree in enumerate(trees):
        leaves += [(index, jax.tree_util.keystr(p), leaf) for p, leaf in jax.tree_util.tree_leaves_with_path(tree)]
    digest = hashlib.sha256()
    for _, name, leaf in sorted(leaves, key=lambda item: (item[0], item[1])):
        arr = np.ascontiguousarray(np.asarray(leaf))
        digest.update(name.encode())
        digest.update(str(arr.dtype).encode() + str(arr.shape).encode())
        digest.update(arr.tobytes())
    return digest.hexdigest()
