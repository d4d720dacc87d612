"""The layers with their own backward pass: the leading-axis Linear (``mdiff_jax.model.layers.leading_axis_dense``),
the last-axis Linear over many rows (``many_rows_dense``), the LayerNorm (``layer_norm_affine``) and the hashed
dropout (``hashed_dropout``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.model.layers import (
    ROW_CHUNK,
    WEIGHT_GRADIENT_CHUNK,
    _chunk_count,
    _leading_axis_affine,
    LAYER_NORM_EPS,
    LayerNorm,
    Linear,
    bernoulli_mask,
    contract_in_chunks,
    hashed_dropout,
    layer_norm_affine,
    leading_axis_dense,
    many_rows_dense,
)


def _assert_gradients_match_autodiff(ours_fn, reference_fn, args, names, objective, rtol):
    """Jitted gradients of objective(ours_fn(*args)) against autodiff's of objective(reference_fn(*args)), for every
    argument: same shapes and dtypes, equal up to float32 summation order. Returns ours."""
    def grads(f):
        return jax.jit(jax.grad(lambda *a: objective(f(*a)), tuple(range(len(args)))))(*args)

    ours, autodiff = grads(ours_fn), grads(reference_fn)
    for name, a, b in zip(names, ours, autodiff):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-5 * float(jnp.abs(b).max()), err_msg=name)
    return ours


def test_leading_axis_dense_backward_is_autodiffs_in_chunks():
    """The token mixers' Linear: same value as the plain contraction, and gradients equal to autodiff's up to float32
    summation order, with the kernel gradient summed over chunks of the trailing axes."""
    x = jax.random.normal(jax.random.key(0), (16, 4, 32, 128))  # trailing length 16,384: two chunks of 8,192
    assert _chunk_count(x[0].size, WEIGHT_GRADIENT_CHUNK) == 2
    kernel = jax.random.normal(jax.random.key(1), (16, 12)) / 4
    bias = jax.random.normal(jax.random.key(2), (12,))
    weights = jax.random.normal(jax.random.key(3), (12,) + x.shape[1:])
    np.testing.assert_array_equal(leading_axis_dense(x, kernel, bias), _leading_axis_affine(x, kernel, bias))

    _assert_gradients_match_autodiff(leading_axis_dense, _leading_axis_affine, (x, kernel, bias),
                                     ("x", "kernel", "bias"), lambda y: jnp.sum(jnp.tanh(y) * weights), rtol=1e-5)


def test_chunked_contraction_and_its_chunk_choice():
    assert _chunk_count(286_720, 8192) == 35  # the paper's lanes at batch 32: 64 tokens x (32 x 70 x 128)
    assert _chunk_count(131_072, 8192) == 16
    assert _chunk_count(16_000, 8192) == 1  # shorter than two chunks: one contraction
    assert _chunk_count(2 * 65_537, 8192) == 1  # twice a prime: chunks of 2 or 65,537 columns are no use
    x = jax.random.normal(jax.random.key(0), (5, 3 * 1024))
    g = jax.random.normal(jax.random.key(1), (7, 3 * 1024))
    product, sums = contract_in_chunks(x, g, axis=1, chunk=1024)
    np.testing.assert_allclose(product, np.asarray(x) @ np.asarray(g).T, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(sums, np.asarray(g).sum(1), rtol=1e-5, atol=1e-4)
    product, sums = contract_in_chunks(x.T, g.T, axis=0, chunk=1024)
    np.testing.assert_allclose(product, np.asarray(x) @ np.asarray(g).T, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(sums, np.asarray(g).sum(1), rtol=1e-5, atol=1e-4)


def _plain_dense(x, kernel, bias):
    return x @ kernel + bias


def test_many_rows_dense_backward_is_autodiffs_in_row_chunks():
    """The channel mixers' Linear: the plain value, and gradients equal to autodiff's up to float32 summation order,
    with the kernel gradient summed over chunks of rows."""
    x = jax.random.normal(jax.random.key(0), (8, 4, 256, 24))  # 8,192 rows: two chunks of 4,096
    assert _chunk_count(x.size // x.shape[-1], ROW_CHUNK) == 2
    kernel = jax.random.normal(jax.random.key(1), (24, 20)) / 4
    bias = jax.random.normal(jax.random.key(2), (20,))
    weights = jax.random.normal(jax.random.key(3), x.shape[:-1] + (20,))
    np.testing.assert_array_equal(many_rows_dense(x, kernel, bias), _plain_dense(x, kernel, bias))
    _assert_gradients_match_autodiff(many_rows_dense, _plain_dense, (x, kernel, bias), ("x", "kernel", "bias"),
                                     lambda y: jnp.sum(jnp.tanh(y) * weights), rtol=1e-5)


def test_linear_takes_the_chunked_backward_only_for_many_rows():
    """A last-axis Linear over rows that fill two chunks differentiates through ``many_rows_dense``'s loop; a small
    one (the DiT's, the heads') keeps autodiff's single contraction. The values are the same expression either way."""
    def kernel_gradient_has_loop(rows):
        x = jnp.ones((rows, 16))
        params = Linear(8).init(jax.random.key(0), x)
        objective = lambda p: jnp.sum(Linear(8).apply(p, x) ** 2)
        return "scan" in str(jax.make_jaxpr(jax.grad(objective))(params))  # fori_loop with static bounds

    assert kernel_gradient_has_loop(2 * ROW_CHUNK)
    assert not kernel_gradient_has_loop(2 * ROW_CHUNK - 1)


def _autodiff_layer_norm(x, scale, bias):
    """The LayerNorm formula as PyTorch writes it, left to autodiff."""
    centred = x - jnp.mean(x, axis=-1, keepdims=True)
    variance = jnp.mean(centred * centred, axis=-1, keepdims=True)
    return centred * jax.lax.rsqrt(variance + LAYER_NORM_EPS) * scale + bias


def test_layer_norm_backward_is_the_closed_form_of_autodiffs():
    """Same value as the module always computed (parity does not move) and gradients equal to autodiff's of the plain
    formula up to float32 summation order, for x, scale and bias; the module's parameters get them too."""
    x = 3.0 * jax.random.normal(jax.random.key(0), (4, 6, 48)) + 1.5
    scale = 1.0 + jax.random.normal(jax.random.key(1), (48,)) / 4
    bias = jax.random.normal(jax.random.key(2), (48,))
    weights = jax.random.normal(jax.random.key(3), x.shape)
    np.testing.assert_allclose(layer_norm_affine(x, scale, bias), _autodiff_layer_norm(x, scale, bias),
                               rtol=1e-5, atol=1e-5)
    module_out = LayerNorm().apply({"params": {"scale": scale, "bias": bias}}, x)
    np.testing.assert_array_equal(module_out, layer_norm_affine(x, scale, bias))

    def objective(y):
        return jnp.sum(jnp.sin(y) * weights)

    ours = _assert_gradients_match_autodiff(layer_norm_affine, _autodiff_layer_norm, (x, scale, bias),
                                            ("x", "scale", "bias"), objective, rtol=1e-4)
    # The gradient w.r.t. x of a normalisation is orthogonal to the constant and to x_hat directions per row.
    x_hat = layer_norm_affine(x, jnp.ones(48), jnp.zeros(48))
    np.testing.assert_allclose(jnp.sum(ours[0], -1), 0.0, atol=1e-4)
    np.testing.assert_allclose(jnp.sum(ours[0] * x_hat, -1), 0.0, atol=1e-3)
    module_grads = jax.grad(lambda p: objective(LayerNorm().apply({"params": p}, x)))(
        {"scale": scale, "bias": bias})
    np.testing.assert_allclose(module_grads["scale"], ours[1], rtol=1e-5, atol=1e-5)  # eager against jitted
    np.testing.assert_allclose(module_grads["bias"], ours[2], rtol=1e-5, atol=1e-5)


def test_hashed_dropout_recomputes_its_mask_for_autodiffs_gradient():
    """The dropout that hashes its mask again in the backward pass: the value of ``where(mask, x / p, 0)`` with
    ``bernoulli_mask``'s mask, and a gradient equal to autodiff's through the same mask, bit for bit; the mask is not
    among the forward pass's residuals."""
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
