"""Updating ONE strategy head with ``optax.masked`` while the backbone and the other heads stay bit-for-bit still.

Paper §3.4: during GRPO only ``params['decoder']['heads'][strategy]`` is trained. Every head is a subtree of its
own, so the two masks below are trees of Python bools built from key paths (:func:`freeze_masks`), and one
optimizer does the freezing (:func:`head_optimizer`):

    optax.chain(optax.masked(inner, train_mask), optax.masked(optax.set_to_zero(), frozen_mask))

The pitfalls a reader comes for, each reproduced as a wrong-then-right pair in ``tests/test_rl_masking.py``:

1. ``optax.masked(inner, train_mask)`` alone does NOT freeze. Where the mask is False it passes the incoming update
   through untouched, i.e. the raw gradient, and ``apply_updates`` adds it: p <- p + g on every "frozen" leaf, a
   gradient ascent step of size 1. Hence the second ``masked``, which sets exactly those updates to zero.
2. Freezing by zeroing the frozen gradients first and then running AdamW over the whole tree is not enough:
   decoupled weight decay reads the parameters, not the gradients, and Adam moments accumulated before keep moving
   a leaf whose gradient is now zero. Inside ``masked(inner, train_mask)`` AdamW never sees a frozen leaf: no decay,
   no moments (its state holds ``optax.MaskedNode`` there; optimizer memory is the head's alone).
3. ``clip_by_global_norm`` over the whole tree counts the frozen gradients and shrinks the head's step, and a
   whole-tree gradient norm in the logs makes XLA compute the backbone's parameter gradients. Clipping sits inside
   ``inner``, so it sees the head only; log the head's norm.
4. A mask must be static Python bools with exactly the params' container structure: a traced ``jnp.bool_`` leaf
   raises ``TracerBoolConversionError`` under ``jit``, and a mask missing a key or built over another container type
   is a tree-structure error.
5. A zero update is not quite a bitwise no-op: ``-0.0 + 0.0 == +0.0``. :func:`apply_updates` therefore adds the
   updates to the trainable leaves only and returns every frozen leaf as the same array.

The gradient: GRPO's losses read the head from ``params`` and run the trunk from the (closed-over) pre-trained
parameters, so ``jax.grad`` of ``loss(get_head(params))`` w.r.t. ``params`` is the head's gradient with zeros
elsewhere, and the backbone's weight gradients are never built (``mdiff_jax.rl.grpo``; measured in the tests).

The optimizer state's layout depends on ``strategy`` (where the ``MaskedNode`` leaves sit): build a checkpoint
restore target from ``head_optimizer(tx, abstract_params, strategy).init(abstract_params)``.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import optax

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


def freeze_masks(params: Any, strategy: str) -> tuple[Any, Any]:
    """(train mask, frozen mask): Python bools with the structure of ``params``, True exactly on
    ``params['decoder']['heads'][strategy]`` and exactly off it. Concrete or abstract (``ShapeDtypeStruct``) trees.

    Raises:
        ValueError: there is no head ``strategy``.
    """
    _check_strategy(params, strategy)
    prefix = HEAD_PATH + (strategy,)
    train = jax.tree_util.tree_map_with_path(
        lambda path, _: tuple(_key_name(p) for p in path)[: len(prefix)] == prefix, params)
    return train, jax.tree.map(lambda m: not m, train)


def head_mask(params: Any, strategy: str) -> Any:
    """The train mask of :func:`freeze_masks`."""
    return freeze_masks(params, strategy)[0]


def head_optimizer(inner: optax.GradientTransformation, params: Any, strategy: str) -> optax.GradientTransformation:
    """``inner`` on head ``strategy`` only, exactly zero updates everywhere else (module docstring).

    Args:
        inner: e.g. ``optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(1e-5))``; it only ever sees the head's
            leaves (clip norm, weight decay and moments are the head's).
        params: the full parameter tree (or its abstract shapes), for the masks.
        strategy: head name.
    """
    train, frozen = freeze_masks(params, strategy)
    return optax.chain(optax.masked(inner, train), optax.masked(optax.set_to_zero(), frozen))


def apply_updates(params: Any, updates: Any, train_mask: Any) -> Any:
    """``optax.apply_updates`` on the trainable leaves; every frozen leaf is returned as the same array (pitfall 5)."""
    return jax.tree.map(lambda p, u, m: optax.apply_updates(p, u) if m else p, params, updates, train_mask)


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


def opt_state_arrays(opt_state: Any) -> list:
    """The array leaves of an optimizer state (``MaskedNode`` and empty states contribute none)."""
    return [x for x in jax.tree.leaves(opt_state) if hasattr(x, "shape")]
