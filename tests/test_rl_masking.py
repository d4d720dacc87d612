"""Head-only optimisation with optax.masked: the masks, exact freezing, optimizer state, and each pitfall of
mdiff_jax.rl.masking's docstring as a wrong-then-right pair.

Runs on the real parameter tree of a tiny model (hidden 32, depth 1) with synthetic gradients; the GRPO step's own
freezing is tested in test_rl_grpo.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

from conftest import small_data_config
from mdiff_jax.config import get_base_config
from mdiff_jax.model import network
from mdiff_jax.rl import masking

STRATEGY = "aggressive"


def tiny_config():
    c = get_base_config()
    c.data = small_data_config()
    c.model.hidden_dim, c.model.encoder_depth, c.model.decoder_depth, c.model.num_heads = 32, 1, 1, 2
    return c


CFG = tiny_config()


@pytest.fixture(scope="module")
def params():
    p = network.init_params(CFG, jax.random.key(0))
    # Non-zero everywhere (adaLN-Zero leaves start at 0), and a frozen head of -0.0 for the sign-of-zero pitfall.
    p = jax.tree.map(lambda x: x + 0.1, p)
    negative_zero = jax.tree.map(lambda x: jnp.full_like(x, -0.0), p["decoder"]["heads"]["base"])
    return masking.replace_head(p, "base", negative_zero)


def constant_grads(params, value=0.5):
    return jax.tree.map(lambda x: jnp.full_like(x, value), params)


def flat(tree):
    return traverse_util.flatten_dict(tree)


def is_head(path):
    return path[:3] == ("decoder", "heads", STRATEGY)


def bits(x):
    return np.asarray(x).view(np.uint32)


def test_masks_are_python_bools_on_the_head_and_its_complement(params):
    train, frozen = (flat(m) for m in masking.freeze_masks(params, STRATEGY))
    assert set(train) == set(frozen) == set(flat(params))
    assert all(type(m) is bool for m in train.values())
    assert all(train[path] == is_head(path) and frozen[path] != train[path] for path in train)
    assert sum(train.values()) == len(flat(params["decoder"]["heads"][STRATEGY]))
    # Abstract trees work too (checkpoint restore targets), and an unknown head is named.
    assert masking.head_mask(network.abstract_params(CFG), STRATEGY) == masking.head_mask(params, STRATEGY)
    with pytest.raises(ValueError, match="sporty"):
        masking.freeze_masks(params, "sporty")


def _run(tx, params, steps=3, apply=optax.apply_updates):
    state = tx.init(params)
    grads = constant_grads(params)
    update = jax.jit(tx.update)
    for _ in range(steps):
        updates, state = update(grads, state, params)
        params = apply(params, updates)
    return params, updates, state


def _trunk_leaf(params):
    return ("decoder", "trunk") + next(p for p in flat(params["decoder"]["trunk"]))


def _head_apply(params):
    train = masking.head_mask(params, STRATEGY)
    return jax.jit(lambda p, u: masking.apply_updates(p, u, train))


def test_masked_alone_passes_the_raw_gradient_to_frozen_leaves_and_set_to_zero_stops_it(params):
    mask = masking.head_mask(params, STRATEGY)
    path = _trunk_leaf(params)
    # Wrong: optax.masked(adamw, mask) alone. Unmasked leaves get the incoming gradient as their update, untouched,
    # and apply_updates adds it: p <- p + g every step.
    alone = optax.masked(optax.adamw(0.1, weight_decay=0.5), mask)
    updates, _ = jax.jit(alone.update)(constant_grads(params), alone.init(params), params)
    assert np.array_equal(np.asarray(flat(updates)[path]), np.full(flat(params)[path].shape, 0.5, np.float32))
    moved = flat(_run(alone, params)[0])
    np.testing.assert_allclose(moved[path], flat(params)[path] + 3 * 0.5, rtol=1e-6)
    # Right: chained with optax.masked(set_to_zero(), complement), the frozen updates are exactly zero.
    tx = masking.head_optimizer(optax.adamw(0.1, weight_decay=0.5), params, STRATEGY)
    new, updates, _ = _run(tx, params, apply=_head_apply(params))
    for leaf_path, u in flat(updates).items():
        assert is_head(leaf_path) or np.all(np.asarray(u) == 0.0), leaf_path
    before, after = flat(params), flat(new)
    for leaf_path in before:
        if is_head(leaf_path):
            assert not np.array_equal(before[leaf_path], after[leaf_path]), leaf_path
        else:
            assert np.array_equal(bits(before[leaf_path]), bits(after[leaf_path])), leaf_path  # bitwise, -0.0 too


def test_zeroing_gradients_before_adamw_still_decays_and_keeps_momentum_and_masking_adamw_does_not(params):
    mask = masking.head_mask(params, STRATEGY)
    frozen = jax.tree.map(lambda m: not m, mask)
    path = _trunk_leaf(params)
    before = flat(params)[path]
    # Wrong: frozen gradients zeroed first, AdamW over the whole tree: decoupled weight decay reads the parameters.
    zero_first = optax.chain(optax.masked(optax.set_to_zero(), frozen), optax.adamw(0.1, weight_decay=0.5))
    assert not np.allclose(flat(_run(zero_first, params)[0])[path], before)
    # Wrong: moments from earlier training keep moving a leaf once its gradient is zeroed.
    adam = optax.adamw(0.1)
    trained, _, state = _run(adam, params, steps=2)
    zeros = jax.tree.map(jnp.zeros_like, params)
    updates, _ = adam.update(zeros, state, trained)
    assert np.any(np.asarray(flat(updates)[path]) != 0.0)
    # Right: inside optax.masked, AdamW never sees a frozen leaf: no decay, no moments.
    tx = masking.head_optimizer(optax.adamw(0.1, weight_decay=0.5), params, STRATEGY)
    np.testing.assert_array_equal(flat(_run(tx, params, apply=_head_apply(params))[0])[path], before)


def test_optimizer_state_exists_for_the_head_only(params):
    tx = masking.head_optimizer(optax.adamw(1e-3), params, STRATEGY)
    state = tx.init(params)
    head_size = network.count_params(params["decoder"]["heads"][STRATEGY])
    full_size = network.count_params(params)
    arrays = masking.opt_state_arrays(state)
    # Adam mu and nu for the head only (plus scalar step counters): 2 x head, not 2 x the whole tree.
    assert sum(int(a.size) for a in arrays if a.ndim > 0) == 2 * head_size < full_size
    masked_adam = state[0].inner_state[0]
    for leaf_path, leaf in flat(masked_adam.mu).items():
        assert isinstance(leaf, optax.MaskedNode) != is_head(leaf_path), leaf_path
    assert not jax.tree.leaves(state[1].inner_state)  # set_to_zero: empty state
    plain = sum(int(a.size) for a in masking.opt_state_arrays(optax.adamw(1e-3).init(params)) if a.ndim > 0)
    assert plain == 2 * full_size


def test_clipping_counts_the_head_only_inside_the_mask(params):
    frozen = jax.tree.map(lambda m: not m, masking.head_mask(params, STRATEGY))
    # Wrong: clipping the whole tree counts the frozen gradients and shrinks the head's step.
    whole = optax.chain(optax.clip_by_global_norm(1e-3), optax.sgd(1.0), optax.masked(optax.set_to_zero(), frozen))
    _, updates, _ = _run(whole, params, steps=1)
    assert optax.tree.norm(updates) < 0.5e-3
    # Right: clipping inside the head's mask.
    tx = masking.head_optimizer(optax.chain(optax.clip_by_global_norm(1e-3), optax.sgd(1.0)), params, STRATEGY)
    _, updates, _ = _run(tx, params, steps=1)
    np.testing.assert_allclose(optax.tree.norm(updates), 1e-3, rtol=1e-5)


def test_a_mask_must_be_static_bools_of_the_params_structure(params):
    mask = masking.head_mask(params, STRATEGY)
    grads = constant_grads(params)
    # Wrong: a mask missing a key is a tree-structure error.
    short = {k: v for k, v in mask.items() if k != "encoder"}
    tx = optax.masked(optax.sgd(1.0), short)
    with pytest.raises(ValueError):
        tx.update(grads, tx.init(params), params)
    # Wrong: a traced bool leaf cannot decide, under jit, which leaves to transform.
    def traced(flag):
        m = jax.tree.map(lambda leaf: flag if leaf else False, mask)
        t = optax.masked(optax.sgd(1.0), m)
        return t.update(grads, t.init(params), params)[0]
    with pytest.raises(jax.errors.TracerBoolConversionError):
        jax.jit(traced)(jnp.array(True))
    # Right: the masks of freeze_masks, Python bools of the same structure.
    tx = masking.head_optimizer(optax.sgd(1.0), params, STRATEGY)
    assert jax.tree.structure(tx.update(grads, tx.init(params), params)[0]) == jax.tree.structure(params)


def test_a_zero_update_is_not_a_bitwise_no_op_and_apply_updates_skips_frozen_leaves():
    """-0.0 + 0.0 == +0.0: why masking.apply_updates never adds to frozen leaves."""
    p = {"w": jnp.array([-0.0]), "h": jnp.array([1.0])}
    zero = {"w": jnp.zeros(1), "h": jnp.full(1, 0.5)}
    assert bits(optax.apply_updates(p, zero)["w"])[0] != bits(p["w"])[0]
    applied = masking.apply_updates(p, zero, {"w": False, "h": True})
    assert applied["w"] is p["w"] and float(applied["h"][0]) == 1.5


def test_gradient_wrt_head_only_skips_backbone_parameter_gradients(params):
    """The GRPO pattern: differentiate a two-step denoising chain w.r.t. the head subtree only (trunk closed over).

    Compared with also differentiating the trunk, the program JAX builds for the head-only gradient (lowered, before
    any XLA dead-code elimination) has no trunk weight-gradient matmuls; it still back-propagates through the
    trunk's activations, as the unrolled sampler requires."""
    cond = jax.jit(lambda p, s: network.precompute_condition(p, CFG, network.encode(p, CFG, s)))(
        params, network.dummy_scene(CFG, 2))
    x = jax.random.normal(jax.random.key(1), (2, 1 + CFG.data.predicted_neighbor_num, 1 + CFG.data.future_len, 4))
    rest = masking.replace_head(params, STRATEGY, None)

    def loss(head, rest):
        full = masking.replace_head(rest, STRATEGY, head)
        y = x
        for t in (0.9, 0.5):
            y = network.denoise_with_head(full, CFG, cond, y, jnp.full((2,), t), head)
        return jnp.sum(y**2)

    def flops(fn):  # of the lowered program, before XLA optimises anything: what JAX's autodiff itself built
        return jax.jit(fn).lower(head, rest).cost_analysis()["flops"]

    head = params["decoder"]["heads"][STRATEGY]
    head_only, both = flops(jax.grad(loss)), flops(jax.grad(loss, argnums=(0, 1)))
    # A head-only gradient that still built the trunk's weight gradients (the failure this catches) gives 1.0: the
    # lowered program is counted before any dead-code elimination. Done right it saves the trunk's dW = x^T g
    # products, one per trunk matmul, as many FLOPs as the trunk's forward pass (0.59 here); 0.8 lies between and
    # leaves room for configurations whose heads weigh more.
    assert head_only < 0.8 * both
    # The head-only gradient tree has exactly the head's structure: nothing else is differentiated.
    assert jax.tree.structure(jax.eval_shape(jax.grad(loss), head, rest)) == jax.tree.structure(head)
