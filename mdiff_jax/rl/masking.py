"""Updating ONE strategy head with optax while the backbone and the other heads stay bit-for-bit frozen.

Paper §3.4: during GRPO only ``params['decoder']['heads'][strategy]`` is trained. The tree layout makes that a
subtree, so every mask here is a tree of *Python bools* built from key paths before ``jit``.

Pitfalls (reproduced in ``tests/test_rl_masking.py``):

1. ``optax.masked(adamw, mask)`` alone does NOT freeze: leaves where the mask is False get the incoming update
   passed through untouched, i.e. the raw gradient, and ``apply_updates`` then adds it (p <- p + g, a gradient
   *ascent* step of size 1 on every "frozen" leaf).
2. Zeroing frozen gradients before ``adamw`` is not enough: decoupled weight decay reads the parameters, and Adam
   moments accumulated earlier keep moving a leaf after its gradient becomes zero.
3. ``clip_by_global_norm`` over the whole tree counts the frozen gradients, shrinks the head's step, and forces XLA
   to compute the backbone's parameter gradients; log the head's gradient norm only.
4. Masks must be static Python bools with the params' exact container structure (a traced ``jnp.bool_`` raises
   ``TracerBoolConversionError``; a dict mask over a ``FrozenDict`` is a structure error).
5. Exactly zero updates are not quite bitwise identity: ``-0.0 + 0.0 == +0.0``. Frozen leaves should not go
   through ``apply_updates`` at all.

What to do (:func:`make_head_optimizer`): partition the tree into {'train': the head, 'freeze': the rest} with
``optax.multi_transform``; the train partition runs the inner transformation (clip + adamw) on the head only, so
clipping, weight decay and Adam state see only the head, and the freeze partition is ``optax.set_to_zero()``
(EXACTLY zero updates, no state). Frozen leaves hold ``optax.MaskedNode`` in the inner state. Then
:func:`apply_head_updates` adds the updates to the head subtree only and returns every other leaf as the same array,
and the gradient itself is taken w.r.t. the head subtree only (``jax.grad`` of a function of the head, the rest
closed over), so the backbone's parameter backward pass is never built (``mdiff_jax.rl.grpo``).

The optimizer state layout depends on ``strategy`` (where the MaskedNodes sit): build a checkpoint restore target
from ``make_head_optimizer(tx, abstract_params, strategy).init(abstract_params)``.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import optax

TRAIN, FREEZE = "train", "freeze"
HEAD_PATH = ("decoder", "heads")


def _key_name(entry) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def _check_strategy(params: Mapping, strategy: str) -> None:
    heads = params["decoder"]["heads"]
    if strategy not in heads:
        raise ValueError(f"no head {strategy!r}; params['decoder']['heads'] has {tuple(heads)}")


def head_mask(params: Any, strategy: str) -> Any:
    """Python bools with the structure of ``params``: True exactly on ``params['decoder']['heads'][strategy]``.

    Works on concrete or abstract (``ShapeDtypeStruct``) trees; the leaves are plain bools (static under ``jit``).

    Raises:
        ValueError: if there is no head ``strategy``.
    """
    _check_strategy(params, strategy)
    prefix = HEAD_PATH + (strategy,)

    def is_head(path, _):
        names = tuple(_key_name(p) for p in path)
        return names[: len(prefix)] == prefix

    return jax.tree_util.tree_map_with_path(is_head, params)


def head_labels(params: Any, strategy: str) -> Any:
    """``'train'`` on the head's leaves, ``'freeze'`` elsewhere (labels for ``optax.multi_transform``)."""
    return jax.tree.map(lambda m: TRAIN if m else FREEZE, head_mask(params, strategy))


def make_head_optimizer(tx: optax.GradientTransformation, params: Any, strategy: str) -> optax.GradientTransformation:
    """``tx`` on ``params['decoder']['heads'][strategy]`` only; every other leaf gets exactly zero updates.

    Args:
        tx: the inner transformation, e.g. ``optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(1e-5))``. It
            only ever sees the head's leaves (clip norm, weight decay and moments are head-only).
        params: the full parameter tree (or its abstract shapes), for the labels.
        strategy: head name.

    Returns:
        ``optax.multi_transform({'train': tx, 'freeze': optax.set_to_zero()}, labels)``. Its state holds moments for
        the head only (``optax.MaskedNode`` on every frozen leaf).
    """
    return optax.multi_transform({TRAIN: tx, FREEZE: optax.set_to_zero()}, head_labels(params, strategy))


def get_head(params: Mapping, strategy: str) -> Any:
    """The subtree ``params['decoder']['heads'][strategy]``."""
    _check_strategy(params, strategy)
    return params["decoder"]["heads"][strategy]


def replace_head(params: Mapping, strategy: str, head: Any) -> dict:
    """A new tree equal to ``params`` with head ``strategy`` replaced; every other subtree is the same object."""
    _check_strategy(params, strategy)
    decoder = params["decoder"]
    heads = {**decoder["heads"], strategy: head}
    return {**params, "decoder": {**decoder, "heads": heads}}


def embed_head(params: Mapping, strategy: str, head_tree: Any, fill=None) -> dict:
    """A full-structure tree with ``head_tree`` at the head and ``fill`` (default: zeros like ``params``) elsewhere.

    Turns head-only gradients into the gradient tree a :func:`make_head_optimizer` transformation expects; the
    fill values are never read by it (MaskedNode / set_to_zero), so under ``jit`` they cost nothing.
    """
    rest = jax.tree.map(jax.numpy.zeros_like, params) if fill is None else fill
    return replace_head(rest, strategy, head_tree)


def apply_head_updates(params: Mapping, updates: Mapping, strategy: str) -> dict:
    """``optax.apply_updates`` on the head subtree only; frozen leaves are returned unchanged (bitwise, pitfall 5)."""
    head = optax.apply_updates(get_head(params, strategy), get_head(updates, strategy))
    return replace_head(params, strategy, head)


def opt_state_arrays(opt_state: Any) -> list:
    """The array leaves of an optimizer state (``MaskedNode`` and empty states contribute none)."""
    return [x for x in jax.tree.leaves(opt_state) if hasattr(x, "shape")]
