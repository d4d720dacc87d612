"""The opt-in CPU kernels (``mdiff_jax.model.cpu_kernels``) against the plain layers they stand in for: forward
values and gradients, parameter trees, and the whole model with ``config.model.cpu_kernels`` on.

Tolerances. A kernel computes the same sums as its plain layer in another order (chunked contractions, means as
products instead of reductions). The rounding error of a float32 sum of n terms grows like sqrt(n) * 2^-24 of the
terms' magnitude in practice (n * 2^-24 at worst): ~1e-5 relative for the 16,384-term kernel gradients below, far
less for the forward values. Hence ``rtol`` 1e-5 plus an ``atol`` of 1e-5 of the largest entry (entries near zero
are differences of large terms); LayerNorm gradients, which subtract two means of products, get 1e-4. Whole-model
outputs pass ~10 such layers and compare at 1e-4, the parity tolerance.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from mdiff_jax.model import cpu_kernels, network
from mdiff_jax.model.cpu_kernels import (
    ROW_CHUNK,
    WEIGHT_GRADIENT_CHUNK,
    _chunk_count,
    _gradient_chunks,
    bernoulli_mask,
    contract_in_chunks,
    hashed_bits,
    hashed_dropout,
    leading_axis_dense,
)
from mdiff_jax.model.layers import TorchLayerNorm
from mdiff_jax.model.mixer import mix_and_pool
from test_model import CFG, F, P, PARITY_TOL, assert_close, noisy_trajectories, padded_scenes, reference  # noqa: F401

ON_CPU = jax.default_backend() == "cpu"
SUM_ORDER_RTOL = 1e-5


def _assert_close(name, ours, plain, rtol=SUM_ORDER_RTOL, scale=None):
    """``ours`` equal to ``plain`` within ``rtol``, plus ``rtol`` of ``scale`` (default: the largest |plain|)."""
    ours, plain = np.asarray(ours), np.asarray(plain)
    assert ours.shape == plain.shape and ours.dtype == plain.dtype, name
    scale = float(np.abs(plain).max()) if scale is None else scale
    np.testing.assert_allclose(ours, plain, rtol=rtol, atol=rtol * scale, err_msg=name)


def _gradients(fn, args, weights):
    """Jitted gradients of sum(tanh(fn(*args)) * weights) with respect to every argument."""
    return jax.jit(jax.grad(lambda *a: jnp.sum(jnp.tanh(fn(*a)) * weights), tuple(range(len(args)))))(*args)


def _has_loop(fn, *args) -> bool:
    return "scan" in str(jax.make_jaxpr(fn)(*args))  # a fori_loop with static bounds is a scan


# ------------------------------------------------------------------------------------------------------------
# Linear layers
# ------------------------------------------------------------------------------------------------------------


def test_token_mixer_dense_equals_the_plain_dense_on_swapped_axes():
    """The leading-axis Linear on [tokens, ...] is nn.Dense on the reference's transposed layout [..., tokens]:
    same values and gradients, with the kernel gradient summed over two chunks of the 16,384 trailing columns."""
    x = jax.random.normal(jax.random.key(0), (16, 4, 32, 128))
    assert _chunk_count(x[0].size, WEIGHT_GRADIENT_CHUNK) == 2
    kernel = jax.random.normal(jax.random.key(1), (16, 12)) / 4
    bias = jax.random.normal(jax.random.key(2), (12,))
    weights = jax.random.normal(jax.random.key(3), (12,) + x.shape[1:])

    def plain(x, kernel, bias):
        out = nn.Dense(12).apply({"params": {"kernel": kernel, "bias": bias}}, jnp.moveaxis(x, 0, -1))
        return jnp.moveaxis(out, -1, 0)

    _assert_close("value", leading_axis_dense(x, kernel, bias), plain(x, kernel, bias))
    ours, theirs = _gradients(leading_axis_dense, (x, kernel, bias), weights), _gradients(plain, (x, kernel, bias),
                                                                                          weights)
    for name, a, b in zip(("x", "kernel", "bias"), ours, theirs):
        _assert_close(name, a, b)
    assert _has_loop(jax.grad(lambda k: jnp.sum(leading_axis_dense(x, k, bias))), kernel) == ON_CPU


def test_channel_mixer_dense_equals_nn_dense():
    """The kernel Dense over 8,192 rows (two chunks of 4,096) against nn.Dense with the same parameters."""
    x = jax.random.normal(jax.random.key(0), (8, 4, 256, 24))
    assert _gradient_chunks(x.size // x.shape[-1], ROW_CHUNK) == (2 if ON_CPU else 1)
    params = {"kernel": jax.random.normal(jax.random.key(1), (24, 20)) / 4,
              "bias": jax.random.normal(jax.random.key(2), (20,))}
    weights = jax.random.normal(jax.random.key(3), x.shape[:-1] + (20,))
    assert jax.tree.map(jnp.shape, cpu_kernels.Dense(20).init(jax.random.key(0), x)["params"]) == \
        jax.tree.map(jnp.shape, nn.Dense(20).init(jax.random.key(0), x)["params"])

    def run(module):
        return lambda x, p: module.apply({"params": p}, x)

    _assert_close("value", run(cpu_kernels.Dense(20))(x, params), run(nn.Dense(20))(x, params))
    ours = _gradients(run(cpu_kernels.Dense(20)), (x, params), weights)
    plain = _gradients(run(nn.Dense(20)), (x, params), weights)
    _assert_close("x", ours[0], plain[0])
    for name in ("kernel", "bias"):
        _assert_close(name, ours[1][name], plain[1][name])


def test_dense_takes_the_chunked_backward_only_where_rows_fill_two_chunks():
    """Small Linears (the DiT's, the heads GRPO trains) keep autodiff's single contraction."""
    def kernel_gradient_has_loop(rows):
        x = jnp.ones((rows, 16))
        params = cpu_kernels.Dense(8).init(jax.random.key(0), x)
        return _has_loop(jax.grad(lambda p: jnp.sum(cpu_kernels.Dense(8).apply(p, x) ** 2)), params)

    assert kernel_gradient_has_loop(2 * ROW_CHUNK) == ON_CPU
    assert not kernel_gradient_has_loop(2 * ROW_CHUNK - 1)


def test_chunked_contraction_and_its_chunk_choice():
    assert _chunk_count(286_720, 8192) == 35  # the paper's lanes at batch 32: 64 tokens x (32 x 70 x 128)
    assert _chunk_count(131_072, 8192) == 16
    assert _chunk_count(16_000, 8192) == 1  # shorter than two chunks: one contraction
    assert _chunk_count(2 * 65_537, 8192) == 1  # twice a prime: chunks of 2 or 65,537 columns are no use
    x = jax.random.normal(jax.random.key(0), (5, 3 * 1024))
    g = jax.random.normal(jax.random.key(1), (7, 3 * 1024))
    for axis, (a, b) in ((1, (x, g)), (0, (x.T, g.T))):
        product, sums = contract_in_chunks(a, b, axis=axis, chunk=1024)
        np.testing.assert_allclose(product, np.asarray(x) @ np.asarray(g).T, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(sums, np.asarray(g).sum(1), rtol=1e-5, atol=1e-4)


# ------------------------------------------------------------------------------------------------------------
# LayerNorm
# ------------------------------------------------------------------------------------------------------------


def test_layer_norm_kernel_equals_torch_layer_norm():
    """Values and gradients (x, scale, bias) of the written-out backward pass against autodiff through the plain
    LayerNorm; the gradient w.r.t. x of a normalisation is orthogonal to the constant and x_hat directions."""
    x = 3.0 * jax.random.normal(jax.random.key(0), (4, 6, 48)) + 1.5
    params = {"scale": 1.0 + jax.random.normal(jax.random.key(1), (48,)) / 4,
              "bias": jax.random.normal(jax.random.key(2), (48,))}
    weights = jax.random.normal(jax.random.key(3), x.shape)

    def run(module):
        return lambda x, p: module.apply({"params": p}, x)

    kernel, plain = run(cpu_kernels.LayerNorm()), run(TorchLayerNorm())
    _assert_close("value", kernel(x, params), plain(x, params))
    ours, theirs = _gradients(kernel, (x, params), weights), _gradients(plain, (x, params), weights)
    _assert_close("x", ours[0], theirs[0], rtol=1e-4)
    for name in ("scale", "bias"):
        _assert_close(name, ours[1][name], theirs[1][name], rtol=1e-4)
    x_hat = kernel(x, {"scale": jnp.ones(48), "bias": jnp.zeros(48)})
    np.testing.assert_allclose(jnp.sum(ours[0], -1), 0.0, atol=1e-4)
    np.testing.assert_allclose(jnp.sum(ours[0] * x_hat, -1), 0.0, atol=1e-3)


# ------------------------------------------------------------------------------------------------------------
# Dropout
# ------------------------------------------------------------------------------------------------------------


def test_hashed_dropout_recomputes_its_mask_for_autodiffs_gradient():
    """The value of ``where(mask, x / p, 0)`` with ``bernoulli_mask``'s mask, and a gradient equal to autodiff's
    through the same mask, bit for bit; the mask is not among the forward pass's residuals."""
    key = jax.random.key(7)
    x = jax.random.normal(jax.random.key(0), (32, 5, 24))
    weights = jax.random.normal(jax.random.key(1), x.shape)
    seed = jax.random.bits(key, (2,), jnp.uint32)
    keep = bernoulli_mask(key, 0.9, x.shape)

    def plain(x):
        return jnp.where(keep, x / jnp.float32(0.9), jnp.float32(0.0))

    np.testing.assert_array_equal(hashed_dropout(x, seed, 0.9), plain(x))
    ours, vjp = jax.vjp(lambda x: hashed_dropout(jnp.sin(x), seed, 0.9), x)
    expected, plain_vjp = jax.vjp(lambda x: plain(jnp.sin(x)), x)
    np.testing.assert_array_equal(ours, expected)
    np.testing.assert_array_equal(vjp(weights)[0], plain_vjp(weights)[0])
    residual_shapes = [r.shape for r in jax.tree.leaves(vjp)]
    assert keep.shape in residual_shapes  # sin's cos(x), not a mask
    assert not any(r.dtype == jnp.bool_ for r in jax.tree.leaves(vjp))


@pytest.mark.parametrize("dropout", [cpu_kernels.Dropout, nn.Dropout])
def test_kernel_dropout_behaves_as_nn_dropout(dropout):
    """Both layers (their masks differ) zero elements at the rate, scale survivors by 1/(1 - rate), keep the
    expectation, pass the gradient through their own mask, and are the identity when deterministic."""
    x = jnp.full((300, 200), 2.0)
    rngs = {"dropout": jax.random.key(0)}
    out = np.asarray(dropout(0.2).apply({}, x, deterministic=False, rngs=rngs))
    assert set(np.unique(out)) <= {np.float32(0.0), np.float32(2.0) / np.float32(0.8)}
    assert abs((out == 0).mean() - 0.2) < 4 * np.sqrt(0.2 * 0.8 / out.size)
    grad = jax.grad(lambda x: jnp.sum(dropout(0.2).apply({}, x, deterministic=False, rngs=rngs)))(x)
    np.testing.assert_allclose(np.asarray(grad), out / 2.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(dropout(0.2).apply({}, x, deterministic=True)), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(dropout(1.0).apply({}, x, deterministic=False, rngs=rngs)), 0.0)


def test_hashed_dropout_mask_statistics():
    """The counter-hash mask keeps elements with the requested probability, independently of their neighbours and
    of the leading / trailing axes, differs between keys, and repeats for the same key."""
    shape = (64, 50, 40)
    key = jax.random.key(3)
    mask = np.asarray(bernoulli_mask(key, 0.9, shape))
    n = mask.size
    assert abs(mask.mean() - 0.9) < 4 * np.sqrt(0.09 / n)
    for axis in range(3):  # no drift along any axis
        per_slice = mask.mean(axis=tuple(a for a in range(3) if a != axis))
        assert np.abs(per_slice - 0.9).max() < 6 * np.sqrt(0.09 * shape[axis] / n)
    flat = mask.ravel().astype(np.float64) - mask.mean()
    for lag in (1, 40, 2000):  # neighbours along the last, middle and first axes
        assert abs((flat[:-lag] * flat[lag:]).mean() / flat.var()) < 0.02
    np.testing.assert_array_equal(mask, np.asarray(bernoulli_mask(key, 0.9, shape)))
    other = np.asarray(bernoulli_mask(jax.random.key(4), 0.9, shape))
    assert abs((mask == other).mean() - (0.9**2 + 0.1**2)) < 0.01  # independent masks agree at chance level
    bits = np.asarray(hashed_bits(key, (200_000,)))
    for bit in (0, 13, 31):
        assert abs(((bits >> bit) & 1).mean() - 0.5) < 0.01


def test_dropout_key_is_an_unsafe_rbg_key_derived_from_the_callers():
    key = jax.random.key(5)
    derived = cpu_kernels.dropout_key(key)
    assert jax.random.key_impl(derived) == cpu_kernels.DROPOUT_PRNG_IMPL
    np.testing.assert_array_equal(jax.random.key_data(cpu_kernels.dropout_key(key)), jax.random.key_data(derived))
    assert cpu_kernels.dropout_key(derived) is derived
    other = jax.random.key_data(cpu_kernels.dropout_key(jax.random.key(6)))
    assert not np.array_equal(other, jax.random.key_data(derived))


# ------------------------------------------------------------------------------------------------------------
# The mixer stem and the whole model
# ------------------------------------------------------------------------------------------------------------


class _Stem(nn.Module):
    cpu_kernels: bool

    @nn.compact
    def __call__(self, x, train=False):
        return mix_and_pool(x, mixer_tokens=16, mixer_channels=24, block_names=["blocks_0", "blocks_1"],
                            dropout_rate=0.1, train=train, cpu_kernels=self.cpu_kernels)


def test_tokens_leading_mixer_stem_equals_the_plain_stem():
    """Same parameter tree; the same token means and gradients (eval mode) from the same parameters."""
    x = jax.random.normal(jax.random.key(0), (3, 5, 20, 8))
    plain_params = _Stem(False).init(jax.random.key(1), x)["params"]
    kernel_params = _Stem(True).init(jax.random.key(1), x)["params"]
    assert jax.tree.map(jnp.shape, kernel_params) == jax.tree.map(jnp.shape, plain_params)
    params = jax.tree.map(lambda p: p + 0.1 * jnp.cos(jnp.arange(p.size).reshape(p.shape)), plain_params)
    weights = jax.random.normal(jax.random.key(2), (3, 5, 24))

    def run(flag):
        return lambda p, x: _Stem(flag).apply({"params": p}, x)

    _assert_close("value", run(True)(params, x), run(False)(params, x))
    ours, plain = _gradients(run(True), (params, x), weights), _gradients(run(False), (params, x), weights)
    _assert_close("x", ours[1], plain[1])
    flat_ours, flat_plain = traverse_util.flatten_dict(ours[0], sep="/"), traverse_util.flatten_dict(plain[0], sep="/")
    for name in flat_plain:
        _assert_close(name, flat_ours[name], flat_plain[name])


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
    """Eval-mode loss gradients w.r.t. every parameter, kernels on against off (dropout off: its masks differ)."""
    kernels = _kernel_config()
    params, scene = network.random_params(CFG, seed=1), padded_scenes()
    x_t, t = noisy_trajectories(), jnp.array([0.5, 0.3])

    def loss(config):
        def fn(p):
            return jnp.sum(jnp.tanh(network.denoise(p, config, network.encode(p, config, scene), x_t, t, 1)))
        return jax.jit(jax.value_and_grad(fn))

    (plain_loss, plain), (kernel_loss, ours) = loss(CFG)(params), loss(kernels)(params)
    np.testing.assert_allclose(kernel_loss, plain_loss, rtol=1e-5)
    flat_ours, flat_plain = traverse_util.flatten_dict(ours, sep="/"), traverse_util.flatten_dict(plain, sep="/")
    assert flat_ours.keys() == flat_plain.keys()
    # Some gradients are zero but for rounding (a bias followed by a LayerNorm over the axis it is constant on), so
    # the absolute tolerance scales with the largest gradient of the whole tree, not of each leaf.
    largest = max(float(np.abs(g).max()) for g in flat_plain.values())
    for name in flat_plain:
        _assert_close(name, flat_ours[name], flat_plain[name], rtol=PARITY_TOL, scale=largest)
