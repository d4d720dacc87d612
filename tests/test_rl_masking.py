"""Head-only optimisation with optax: the mask, exact freezing, optimizer state, and the naive-masking failure.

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


def test_head_mask_is_python_bools_on_the_head_subtree(params):
    mask = flat(masking.head_mask(params, STRATEGY))
    assert set(mask) == set(flat(params))
    assert all(type(m) is bool for m in mask.values())
    assert all(m == is_head(path) for path, m in mask.items())
    assert sum(mask.values()) == len(flat(params["decoder"]["heads"][STRATEGY]))
    # Abstract trees work too (checkpoint restore targets), and an unknown head is named.
    assert masking.head_mask(network.abstract_params(CFG), STRATEGY) == masking.head_mask(params, STRATEGY)
    with pytest.raises(ValueError, match="sporty"):
        masking.head_mask(params, "sporty")


def _run(tx, params, steps=3, apply=optax.apply_updates):
    state = tx.init(params)
    grads = constant_grads(params)
    update = jax.jit(tx.update)
    for _ in range(steps):
        updates, state = update(grads, state, params)
        params = apply(params, updates)
    return params, updates, state


def test_head_optimizer_updates_only_the_head(params):
    inner = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(0.1, weight_decay=0.5))
    tx = masking.make_head_optimizer(inner, params, STRATEGY)
    apply = jax.jit(lambda p, u: masking.apply_head_updates(p, u, STRATEGY))
    new, updates, _ = _run(tx, params, apply=apply)
    for path, u in flat(updates).items():
        if not is_head(path):
            assert np.all(np.asarray(u) == 0.0), path  # exactly zero updates (set_to_zero)
    before, after = flat(params), flat(new)
    for path in before:
        if is_head(path):
            assert not np.array_equal(before[path], after[path]), path
        else:
            assert np.array_equal(bits(before[path]), bits(after[path])), path  # bitwise, -0.0 included


def test_frozen_leaves_hold_no_optimizer_state(params):
    tx = masking.make_head_optimizer(optax.adamw(1e-3), params, STRATEGY)
    state = tx.init(params)
    head_size = network.count_params(params["decoder"]["heads"][STRATEGY])
    arrays = masking.opt_state_arrays(state)
    # Adam mu and nu for the head only, plus scalar step counters.
    assert sum(int(a.size) for a in arrays if a.ndim > 0) == 2 * head_size
    adam = state.inner_states[masking.TRAIN].inner_state[0]
    for path, leaf in flat(adam.mu).items():
        assert isinstance(leaf, optax.MaskedNode) != is_head(path), path
    assert not jax.tree.leaves(state.inner_states[masking.FREEZE].inner_state)  # set_to_zero: empty state


def test_clipping_and_weight_decay_see_only_the_head(params):
    tx = masking.make_head_optimizer(optax.chain(optax.clip_by_global_norm(1e-3), optax.sgd(1.0)), params, STRATEGY)
    _, updates, _ = _run(tx, params, steps=1)
    np.testing.assert_allclose(optax.tree.norm(updates), 1e-3, rtol=1e-5)  # not shrunk by frozen gradients


def test_naive_masked_adamw_moves_frozen_leaves(params):
    """optax.masked(adamw, mask) alone: unmasked leaves receive the raw incoming gradient as their update."""
    mask = masking.head_mask(params, STRATEGY)
    tx = optax.masked(optax.adamw(0.1, weight_decay=0.5), mask)
    grads = constant_grads(params)
    updates, state = jax.jit(tx.update)(grads, tx.init(params), params)
    for path, u in flat(updates).items():
        if not is_head(path):
            assert np.array_equal(np.asarray(u), np.asarray(flat(grads)[path])), path  # passed through untouched
    new, _, _ = _run(tx, params, steps=3)
    before, after = flat(params), flat(new)
    path = ("decoder", "trunk") + next(p for p in flat(params["decoder"]["trunk"]))
    np.testing.assert_allclose(after[path], before[path] + 3 * 0.5, rtol=1e-6)  # p <- p + g every step

    # Zeroing frozen gradients BEFORE adamw still decays the frozen leaves (decoupled decay reads params).
    zero_first = optax.chain(optax.masked(optax.set_to_zero(), jax.tree.map(lambda m: not m, mask)),
                             optax.adamw(0.1, weight_decay=0.5))
    decayed = flat(_run(zero_first, params, steps=3)[0])
    assert not np.allclose(decayed[path], before[path])


def test_exact_zero_update_is_not_bitwise_identity():
    """-0.0 + 0.0 == +0.0: why apply_head_updates never touches frozen leaves."""
    p = {"w": jnp.array([-0.0])}
    moved = optax.apply_updates(p, {"w": jnp.zeros(1)})
    assert bits(moved["w"])[0] != bits(p["w"])[0]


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
    assert head_only < 0.8 * both  # measured: 0.59 (trunk weight gradients ~ 1.2 forward passes of the chain)
    # The head-only gradient tree has exactly the head's structure: nothing else is differentiated.
    assert jax.tree.structure(jax.eval_shape(jax.grad(loss), head, rest)) == jax.tree.structure(head)
