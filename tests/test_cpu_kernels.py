"""The opt-in CPU kernels (``mdiff_jax.model.cpu_kernels``) against the plain layers they stand in for: forward
values and gradients, and the whole model with ``config.model.cpu_kernels`` on.

The dropout kernel draws ``nn.Dropout``'s own masks, so values and gradients are compared exactly where only
dropout differs; whole-model outputs, whose jitted graphs XLA fuses differently, compare at 1e-4 (the parity
tolerance).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from mdiff_jax.model import cpu_kernels, network
from mdiff_jax.model.cpu_kernels import hashed_dropout, keep_mask
from mdiff_jax.model.dropout_prng import dropout_key
from mdiff_jax.model.mixer import mix_and_pool
from test_model import CFG, F, P, PARITY_TOL, assert_close, noisy_trajectories, padded_scenes, reference  # noqa: F401

# ------------------------------------------------------------------------------------------------------------
# Dropout
# ------------------------------------------------------------------------------------------------------------


def test_hashed_dropout_recomputes_its_mask_for_autodiffs_gradient():
    """The value of ``where(mask, x / p, 0)`` with ``keep_mask``'s mask, and a gradient equal to autodiff's through
    the same mask, bit for bit; the mask is not among the forward pass's residuals."""
    key_data = jax.random.key_data(dropout_key(jax.random.key(7)))
    x = jax.random.normal(jax.random.key(0), (32, 5, 24))
    weights = jax.random.normal(jax.random.key(1), x.shape)
    keep = keep_mask(key_data, 0.9, x.shape)

    def plain(x):
        return jnp.where(keep, x / jnp.float32(0.9), jnp.float32(0.0))

    np.testing.assert_array_equal(hashed_dropout(x, key_data, 0.9), plain(x))
    ours, vjp = jax.vjp(lambda x: hashed_dropout(jnp.sin(x), key_data, 0.9), x)
    expected, plain_vjp = jax.vjp(lambda x: plain(jnp.sin(x)), x)
    np.testing.assert_array_equal(ours, expected)
    np.testing.assert_array_equal(vjp(weights)[0], plain_vjp(weights)[0])
    residual_shapes = [r.shape for r in jax.tree.leaves(vjp)]
    assert keep.shape in residual_shapes  # sin's cos(x), not a mask
    assert not any(r.dtype == jnp.bool_ for r in jax.tree.leaves(vjp))


@pytest.mark.parametrize("rate", [0.1, 0.2, 0.37, 0.5, 1.0])
def test_kernel_dropout_is_nn_dropout_bit_for_bit(rate):
    """On the model's dropout keys, the same values and gradients as nn.Dropout (its mask thresholds the same random
    words), and the identity when deterministic; the masks drop elements at the rate (within 4 binomial standard
    deviations)."""
    x = jax.random.normal(jax.random.key(0), (300, 200)) + 2.0
    rngs = {"dropout": dropout_key(jax.random.key(3))}  # the model's dropout stream

    def run(layer):
        return lambda x: layer.apply({}, x, deterministic=False, rngs=rngs)

    ours, plain = run(cpu_kernels.Dropout(rate)), run(nn.Dropout(rate))
    np.testing.assert_array_equal(np.asarray(ours(x)), np.asarray(plain(x)))
    # Autodiff scales the cotangent by 1/p, the kernel divides it by p: one float32 rounding apart.
    np.testing.assert_allclose(np.asarray(jax.grad(lambda x: jnp.sum(jnp.sin(ours(x))))(x)),
                               np.asarray(jax.grad(lambda x: jnp.sum(jnp.sin(plain(x))))(x)), rtol=0, atol=2e-6)
    dropped = float((np.asarray(ours(x)) == 0).mean())
    assert abs(dropped - rate) < 4 * np.sqrt(rate * (1 - rate) / x.size) + 1e-9
    np.testing.assert_array_equal(np.asarray(cpu_kernels.Dropout(rate).apply({}, x, deterministic=True)),
                                  np.asarray(x))


# ------------------------------------------------------------------------------------------------------------
# The mixer stem and the whole model
# ------------------------------------------------------------------------------------------------------------


class _Stem(nn.Module):
    cpu_kernels: bool

    @nn.compact
    def __call__(self, x, train=False):
        return mix_and_pool(x, mixer_tokens=16, mixer_channels=24, block_names=["blocks_0", "blocks_1"],
                            dropout_rate=0.1, train=train, cpu_kernels=self.cpu_kernels)


def test_mixer_stem_with_kernels_equals_the_plain_stem():
    """Same parameter tree; in training, with the same dropout key, the same token means and gradients."""
    x = jax.random.normal(jax.random.key(0), (3, 5, 20, 8))
    plain_params = _Stem(False).init(jax.random.key(1), x)["params"]
    kernel_params = _Stem(True).init(jax.random.key(1), x)["params"]
    assert jax.tree.map(jnp.shape, kernel_params) == jax.tree.map(jnp.shape, plain_params)
    params = jax.tree.map(lambda p: p + 0.1 * jnp.cos(jnp.arange(p.size).reshape(p.shape)), plain_params)
    weights = jax.random.normal(jax.random.key(2), (3, 5, 24))
    rngs = {"dropout": dropout_key(jax.random.key(3))}

    def run(flag):
        return lambda p, x: _Stem(flag).apply({"params": p}, x, train=True, rngs=rngs)

    def gradients(fn):
        return jax.jit(jax.grad(lambda p, x: jnp.sum(jnp.tanh(fn(p, x)) * weights), argnums=(0, 1)))(params, x)

    np.testing.assert_array_equal(run(True)(params, x), run(False)(params, x))  # the same operations, unjitted
    assert not np.allclose(run(False)(params, x), _Stem(False).apply({"params": params}, x))  # dropout acted
    ours, plain = gradients(run(True)), gradients(run(False))
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(plain)):  # jitted graphs fuse differently: rounding
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(np.abs(b).max()))


def _kernel_config():
    config = CFG.copy_and_resolve_references()
    config.model.cpu_kernels = True
    return config


def test_model_with_kernels_keeps_the_parameter_tree_and_reference_parity(reference):
    """The flag changes no parameter path or shape, and the model with kernels reproduces the reference fixture."""
    kernels = _kernel_config()
    assert jax.tree.map(jnp.shape, network.abstract_params(kernels)) == \
        jax.tree.map(jnp.shape, network.abstract_params(CFG))
    params = reference["params"]
    enc = jax.jit(lambda p, s: network.encode(p, kernels, s))(params, reference["inputs"])
    assert_close("encoding", enc.encoding, reference["encoder"]["encoding"])
    io = reference["denoiser"]
    batch = io["x_t"].shape[0]
    x_t = jnp.asarray(io["x_t"].reshape(batch, P, F, 4))
    enc = network.EncoderOutput(
        encoding=jnp.asarray(io["cross_c"]), token_invalid=jnp.zeros(io["cross_c"].shape[:2], bool),
        current_states=x_t[:, :, 0], neighbor_current_mask=jnp.asarray(io["neighbor_current_mask"]),
        route_lanes=jnp.asarray(io["route_lanes"]), ego_state=jnp.zeros((batch, CFG.data.ego_state_dim)))
    out = jax.jit(lambda p, e, x, t: network.denoise(p, kernels, e, x, t, jnp.int32(0)))(
        params, enc, x_t, jnp.asarray(io["t"]))
    assert_close("output", out.reshape(batch, P, -1), io["output"])


def test_model_gradients_with_kernels_equal_the_plain_models():
    """Training-mode loss gradients w.r.t. every parameter, kernels on against off, with the same dropout key (the
    kernel draws nn.Dropout's masks)."""
    kernels = _kernel_config()
    params, scene = network.random_params(CFG, seed=1), padded_scenes()
    x_t, t = noisy_trajectories(), jnp.array([0.5, 0.3])

    def loss(config):
        def fn(p, rng):
            enc_rng, dec_rng = jax.random.split(rng)
            enc = network.encode(p, config, scene, train=True, rng=enc_rng)
            return jnp.sum(jnp.tanh(network.denoise(p, config, enc, x_t, t, 1, train=True, rng=dec_rng)))
        return jax.jit(jax.value_and_grad(fn))

    rng = jax.random.key(2)
    (plain_loss, plain), (kernel_loss, ours) = loss(CFG)(params, rng), loss(kernels)(params, rng)
    np.testing.assert_allclose(kernel_loss, plain_loss, rtol=1e-5)
    flat_ours, flat_plain = traverse_util.flatten_dict(ours, sep="/"), traverse_util.flatten_dict(plain, sep="/")
    assert flat_ours.keys() == flat_plain.keys()
    # Some gradients are zero but for rounding (a bias followed by a LayerNorm over the axis it is constant on), so
    # the absolute tolerance scales with the largest gradient of the whole tree, not of each leaf.
    largest = max(float(np.abs(g).max()) for g in flat_plain.values())
    for name in flat_plain:
        np.testing.assert_allclose(flat_ours[name], flat_plain[name], rtol=PARITY_TOL, atol=PARITY_TOL * largest,
                                   err_msg=name)
