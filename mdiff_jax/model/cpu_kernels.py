"""Opt-in XLA:CPU speed kernels, switched on by ``config.model.cpu_kernels``; the model is complete without them.

Each kernel is a twin of a plain layer of :mod:`mdiff_jax.model.layers` or :mod:`mdiff_jax.model.mixer` with the
same parameters (names and shapes) and the same values up to float32 rounding, so a checkpoint written with the flag
on loads with it off and the other way round. What each one changes, and why it is faster on XLA:CPU:

* :class:`Dense` (via :func:`many_rows_dense`): a last-axis Linear over many rows (the channel mixers') sums its
  kernel gradient over row chunks that stay in cache, instead of writing the cotangent transposed first.
* :func:`leading_axis_dense`: the token mixers' Linear on the leading axis of activations laid out
  [tokens, ..., channels] (no transposes in the mixer stem), with the same chunked kernel gradient.
* :class:`LayerNorm` (via :func:`layer_norm_affine`): means as products with a 1/d vector (XLA:CPU splits each
  ``reduce`` into two kernels) and a written-out backward pass that keeps fewer full-size intermediates.
* :class:`Dropout` (via :func:`hashed_dropout`): the mask is a counter-based hash of each element's index, fused
  into its consumer (threefry's ``bernoulli`` costs ~20 passes over the activations), and hashed again in the
  backward pass instead of being stored. Another mask stream than ``nn.Dropout``'s, the same distribution.

The chunked gradients apply on the CPU backend only; elsewhere those Linears are autodiff's. The gain of each kernel
alone: ``python -m experiments.benchmark --what=kernels``; each kernel's equivalence to its plain layer:
``tests/test_cpu_kernels.py``.
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.model.layers import LAYER_NORM_EPS, PLAIN_LAYERS, LayerSet, gelu

xavier_uniform = nn.initializers.xavier_uniform()

# ----------------------------------------------------------------------------------------------------------------
# Linear layers with chunked kernel gradients
# ----------------------------------------------------------------------------------------------------------------

# Chunks of the long axis of a kernel gradient: 2 MB per operand at the paper's widths (64 tokens x 8,192 columns for
# the token mixers, 4,096 rows x 128 channels for the channel mixers), so that each chunk's transpose stays in cache.
WEIGHT_GRADIENT_CHUNK = 8192
ROW_CHUNK = 4096


def _chunk_count(length: int, chunk: int) -> int:
    """The divisor of ``length`` that makes chunks nearest ``chunk`` long (within 4x), else 1 (no chunking)."""
    if length < 2 * chunk:
        return 1
    divisors = [d for d in range(1, int(length**0.5) + 1) if length % d == 0]
    divisors += [length // d for d in divisors]
    best = min(divisors, key=lambda d: abs(np.log(length / d / chunk)))
    return best if chunk / 4 <= length / best <= 4 * chunk else 1


def _gradient_chunks(length: int, chunk: int) -> int:
    """How many chunks :func:`contract_in_chunks` cuts an axis of ``length`` into here (1 off CPU)."""
    return _chunk_count(length, chunk) if jax.default_backend() == "cpu" else 1


def contract_in_chunks(x: jax.Array, g: jax.Array, axis: int, chunk: int):
    """The kernel and bias gradients of a Linear whose contraction axis N is long, summed over chunks of N.

    For 2-D x and g sharing the long ``axis``: (x @ g.T, g.sum(1)) with axis 1 (x [I, N], g [J, N]: the leading-axis
    Linear), or (x.T @ g, g.sum(0)) with axis 0 (x [N, I], g [N, J]: the last-axis Linear over many rows). On CPU a
    ``fori_loop`` adds up the products of chunks about ``chunk`` long, each transposed inside the cache; the sum runs
    in another order than the single dot's, so the two differ by float32 rounding. Off CPU, or where N has no
    divisor near ``chunk``, it is the single contraction.
    """
    def product_and_sum(x_part, g_part):
        return jax.lax.dot_general(x_part, g_part, (((axis,), (axis,)), ((), ()))), jnp.sum(g_part, axis=axis)

    count = _gradient_chunks(x.shape[axis], chunk)
    if count == 1:
        return product_and_sum(x, g)
    width = x.shape[axis] // count

    def add_chunk(i, sums):
        product, total = product_and_sum(jax.lax.dynamic_slice_in_dim(x, i * width, width, axis=axis),
                                         jax.lax.dynamic_slice_in_dim(g, i * width, width, axis=axis))
        return sums[0] + product, sums[1] + total

    dtype = jnp.result_type(x, g)
    other = 1 - axis
    initial = (jnp.zeros((x.shape[other], g.shape[other]), dtype), jnp.zeros((g.shape[other],), dtype))
    return jax.lax.fori_loop(0, count, add_chunk, initial)


def _last_axis_affine(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    return x @ kernel + bias


def _leading_axis_affine(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    return jnp.tensordot(kernel, x, axes=([0], [0])) + bias.reshape((-1,) + (1,) * (x.ndim - 1))


@jax.custom_vjp
def leading_axis_dense(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """out[j, ...] = sum_i kernel[i, j] x[i, ...] + bias[j]: a Linear on the leading axis, with its own backward pass.

    The kernel gradient dK[i, j] = sum_n x[i, n] g[j, n] runs over the flattened trailing axes n, long in the token
    mixers (B x items x channels: 286,720 for the paper's lanes at batch 32) while i and j are the 64 tokens. XLA:CPU
    lowers autodiff's form by first writing one operand transposed, [n, 64], out of cache; this backward sums it
    over chunks of n (:func:`contract_in_chunks`) and takes the bias gradient in the same pass.
    """
    return _leading_axis_affine(x, kernel, bias)


def _leading_axis_dense_fwd(x, kernel, bias):
    return _leading_axis_affine(x, kernel, bias), (x, kernel)


def _leading_axis_dense_bwd(residuals, g):
    x, kernel = residuals
    dx = jnp.tensordot(kernel, g, axes=([1], [0]))
    kernel_grad, bias_grad = contract_in_chunks(x.reshape(x.shape[0], -1), g.reshape(g.shape[0], -1), axis=1,
                                                chunk=WEIGHT_GRADIENT_CHUNK)
    return dx, kernel_grad.astype(kernel.dtype), bias_grad.astype(kernel.dtype)


leading_axis_dense.defvjp(_leading_axis_dense_fwd, _leading_axis_dense_bwd)


@jax.custom_vjp
def many_rows_dense(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """x @ kernel + bias over many rows (the channel mixers'), with its own backward pass.

    The value and dx are autodiff's. The kernel gradient dK = sum_n x[n, :]^T g[n, :] runs over the rows n (B x
    items x tokens: 143,360 for the paper's lanes at batch 32); XLA:CPU lowers autodiff's form by writing g
    transposed, [128, n], out of cache first. This backward sums it over chunks of rows (:func:`contract_in_chunks`,
    axis 0) with the bias gradient in the same loop.
    """
    return _last_axis_affine(x, kernel, bias)


def _many_rows_dense_fwd(x, kernel, bias):
    return _last_axis_affine(x, kernel, bias), (x, kernel)


def _many_rows_dense_bwd(residuals, g):
    x, kernel = residuals
    kernel_grad, bias_grad = contract_in_chunks(x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1]), axis=0,
                                                chunk=ROW_CHUNK)
    return g @ kernel.T, kernel_grad.astype(kernel.dtype), bias_grad.astype(kernel.dtype)


many_rows_dense.defvjp(_many_rows_dense_fwd, _many_rows_dense_bwd)


class Dense(nn.Module):
    """``nn.Dense(features)`` (``torch.nn.Linear``) on the last axis, or with ``axis=0`` on the leading axis.

    Same parameters as ``nn.Dense``: ``kernel`` [in, features], ``bias`` [features]. The last-axis form takes
    :func:`many_rows_dense` where the rows fill at least two chunks, so small Linears (the DiT's, the heads GRPO
    trains) keep autodiff's gradient; the leading-axis form is :func:`leading_axis_dense`.
    """

    features: int
    axis: int = -1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        axis = self.axis % x.ndim
        if axis not in (0, x.ndim - 1):
            raise ValueError(f"Dense maps the first or the last axis, got axis {self.axis} of a {x.ndim}-d input")
        kernel = self.param("kernel", xavier_uniform, (x.shape[axis], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if axis == 0:
            return leading_axis_dense(x, kernel, bias)
        if _gradient_chunks(x.size // x.shape[-1], ROW_CHUNK) > 1:
            return many_rows_dense(x, kernel, bias)
        return _last_axis_affine(x, kernel, bias)


# ----------------------------------------------------------------------------------------------------------------
# LayerNorm with product means and a written-out backward pass
# ----------------------------------------------------------------------------------------------------------------


def _mean_over_last(x: jax.Array) -> jax.Array:
    """The mean over the last axis, kept as a length-1 axis, as a product with a 1/d vector: XLA:CPU splits every
    ``reduce`` into a reduce-window + reduce pair, so a LayerNorm on reductions costs ~7 kernels, on products ~4."""
    return x @ jnp.full((x.shape[-1], 1), 1.0 / x.shape[-1], x.dtype)


def _normalized(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(x_hat, 1 / sigma): x_hat = (x - mean) / sqrt(var + eps) over the last axis, two-pass as PyTorch."""
    centred = x - _mean_over_last(x)
    inverse_std = jax.lax.rsqrt(_mean_over_last(centred * centred) + LAYER_NORM_EPS)
    return centred * inverse_std, inverse_std


@jax.custom_vjp
def layer_norm_affine(x: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """y = x_hat * scale + bias over the last axis, with its own backward pass.

    The backward pass is the closed form dx = (g_hat - mean(g_hat) - x_hat * mean(g_hat * x_hat)) / sigma with
    g_hat = g * scale, d scale = sum(g * x_hat), d bias = sum(g) over all leading positions. Autodiff's reverse pass
    through the two means and the rsqrt writes several more full-size intermediates, which the mixers' LayerNorms on
    [64, B x items, 128] activations pay for at every step.
    """
    return _layer_norm_affine_fwd(x, scale, bias)[0]


def _layer_norm_affine_fwd(x, scale, bias):
    x_hat, inverse_std = _normalized(x)
    return x_hat * scale + bias, (x_hat, inverse_std, scale)


def _layer_norm_affine_bwd(residuals, g):
    x_hat, inverse_std, scale = residuals
    g_hat = g * scale
    dx = inverse_std * (g_hat - _mean_over_last(g_hat) - x_hat * _mean_over_last(g_hat * x_hat))
    rows_g, rows_x_hat = g.reshape(-1, g.shape[-1]), x_hat.reshape(-1, g.shape[-1])
    ones = jnp.ones((rows_g.shape[0],), g.dtype)  # column sums as products, for the reason of _mean_over_last
    return dx, (ones @ (rows_g * rows_x_hat)).astype(scale.dtype), (ones @ rows_g).astype(scale.dtype)


layer_norm_affine.defvjp(_layer_norm_affine_fwd, _layer_norm_affine_bwd)


class LayerNorm(nn.Module):
    """``torch.nn.LayerNorm(d)`` over the last axis (eps 1e-5, ``scale`` and ``bias``) as :func:`layer_norm_affine`."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (d,))
        bias = self.param("bias", nn.initializers.zeros, (d,))
        return layer_norm_affine(x, scale, bias)


# ----------------------------------------------------------------------------------------------------------------
# Dropout with hashed masks
# ----------------------------------------------------------------------------------------------------------------


def _murmur3_finalizer(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit avalanche (``fmix32``): every input bit flips each output bit with probability ~1/2."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _seed_words(key: jax.Array) -> jax.Array:
    return jax.random.bits(key, (2,), jnp.uint32)


def _index_hash(seed: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """fmix32(fmix32(i * phi + s0) ^ s1) for each element's linear index i, phi the 32-bit golden-ratio constant."""
    index = jnp.zeros(shape, jnp.uint32)
    stride = 1
    for axis in reversed(range(len(shape))):
        index = index + jax.lax.broadcasted_iota(jnp.uint32, shape, axis) * jnp.uint32(stride % 2**32)
        stride *= shape[axis]
    return _murmur3_finalizer(_murmur3_finalizer(index * jnp.uint32(0x9E3779B9) + seed[0]) ^ seed[1])


def hashed_bits(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Uniform uint32 bits of ``shape``: a hash of each element's linear index and two words drawn from ``key``.

    A counter-based generator (the idea of Philox / Threefry, with a cheaper round function). It is an elementwise
    function of an iota, so XLA fuses it into the consumer. Indices wrap modulo 2^32, so tensors above 4G elements
    would repeat the mask (far beyond any activation here).
    """
    return _index_hash(_seed_words(key), shape)


def _keep_mask(seed: jax.Array, keep_prob: float, shape: tuple[int, ...]) -> jax.Array:
    threshold = min(int(round(keep_prob * 2.0**32)), 2**32 - 1)
    return _index_hash(seed, shape) < jnp.uint32(threshold)


def bernoulli_mask(key: jax.Array, keep_prob: float, shape: tuple[int, ...]) -> jax.Array:
    """Boolean mask, True with probability ``keep_prob`` (to within 2^-32), from :func:`hashed_bits`."""
    return _keep_mask(_seed_words(key), keep_prob, shape)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def hashed_dropout(x: jax.Array, seed: jax.Array, keep_prob: float) -> jax.Array:
    """Inverted dropout of x with the mask of :func:`bernoulli_mask` for the seed words ``seed`` [2] uint32.

    The map is linear and diagonal in x, so its backward pass is the same map applied to the cotangent: only the two
    seed words are kept between the passes, where autodiff would store the whole boolean mask and read it back.
    Values and gradients are autodiff's bit for bit.
    """
    keep = _keep_mask(seed, keep_prob, x.shape)
    return jnp.where(keep, x / jnp.asarray(keep_prob, x.dtype), jnp.zeros((), x.dtype))


def _hashed_dropout_fwd(x, seed, keep_prob):
    return hashed_dropout(x, seed, keep_prob), seed


def _hashed_dropout_bwd(keep_prob, seed, g):
    return hashed_dropout(g, seed, keep_prob), None


hashed_dropout.defvjp(_hashed_dropout_fwd, _hashed_dropout_bwd)


class Dropout(nn.Module):
    """``nn.Dropout(rate)`` (rng collection ``'dropout'``, identity when deterministic) with :func:`hashed_dropout`."""

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        if deterministic or self.rate == 0.0:
            return x
        if self.rate >= 1.0:
            return jnp.zeros_like(x)
        return hashed_dropout(x, _seed_words(self.make_rng("dropout")), 1.0 - self.rate)


# The PRNG implementation of the dropout keys. With the default threefry every dropout site compiles a large kernel
# for its key derivation; unsafe_rbg compiles and runs faster on CPU. The caller's key (any implementation) is
# hashed into a key of this one, so a given key still gives the same masks.
DROPOUT_PRNG_IMPL = "unsafe_rbg"


def dropout_key(rng: jax.Array) -> jax.Array:
    """``rng`` as a :data:`DROPOUT_PRNG_IMPL` key (itself when it is one already)."""
    if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key) and jax.random.key_impl(rng) == DROPOUT_PRNG_IMPL:
        return rng
    key_data = jax.random.bits(rng, (4,), jnp.uint32)  # an unsafe_rbg key is 4 x uint32
    return jax.random.wrap_key_data(key_data, impl=DROPOUT_PRNG_IMPL)


KERNEL_LAYERS = LayerSet(Dense=Dense, LayerNorm=LayerNorm, Dropout=Dropout)


def layer_set(enabled: bool) -> LayerSet:
    """The layers a module builds: the kernels above when ``config.model.cpu_kernels`` is on, else the plain ones."""
    return KERNEL_LAYERS if enabled else PLAIN_LAYERS


# ----------------------------------------------------------------------------------------------------------------
# MLP-Mixer stem with the tokens on the leading axis
# ----------------------------------------------------------------------------------------------------------------


def mean_over_axis(x: jax.Array, axis: int) -> jax.Array:
    """``jnp.mean(x, axis)`` as a contraction with a constant 1/n vector: a matrix-vector product on XLA:CPU, where a
    reduce fused with its GELU / matmul producers ran ~30 % slower for the mixer pooling."""
    axis = axis % x.ndim
    n = x.shape[axis]
    return jnp.tensordot(x, jnp.full((n,), 1.0 / n, x.dtype), axes=([axis], [0]))


class TokensLeadingMlp(nn.Module):
    """:class:`mdiff_jax.model.layers.Mlp` (same parameters) with the kernel layers, on the last or leading axis.

    Attributes:
        hidden_features, out_features, dropout_rate: As the plain Mlp's.
        axis: The feature axis, -1 or 0 (:class:`Dense`).
    """

    hidden_features: int
    out_features: int
    dropout_rate: float = 0.0
    axis: int = -1

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False, mean_axis: Optional[int] = None) -> jax.Array:
        """Applies the Mlp; with ``mean_axis``, returns the mean of the output over that axis.

        The mean is taken before fc2 when no dropout follows it (fc2 is affine, so mean(fc2(h)) = fc2(mean(h)) up to
        float rounding), which skips fc2 for all but one row in the last Mixer block before the token pooling.
        """
        x = gelu(Dense(self.hidden_features, self.axis, name="fc1")(x), approximate=False)
        x = Dropout(self.dropout_rate)(x, deterministic=not train)
        fc2 = Dense(self.out_features, self.axis, name="fc2")
        if mean_axis is not None and not (train and self.dropout_rate > 0.0):
            return fc2(mean_over_axis(x, mean_axis))
        x = Dropout(self.dropout_rate)(fc2(x), deterministic=not train)
        return x if mean_axis is None else mean_over_axis(x, mean_axis)


class TokensLeadingMixerBlock(nn.Module):
    """:class:`mdiff_jax.model.mixer.MixerBlock` (same parameters) on x laid out [tokens, ..., channels].

    With the tokens on the leading axis both Mlps are plain matrix products with no transpose in between.
    """

    dropout_rate: float = 0.0

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False, pool: bool = False) -> jax.Array:
        """[T, ..., C] -> [T, ..., C], or with ``pool`` the token mean [..., C] of the block output."""
        tokens, channels = x.shape[0], x.shape[-1]
        y = LayerNorm(name="norm1")(x)
        x = x + TokensLeadingMlp(tokens, tokens, self.dropout_rate, axis=0, name="tokens_mlp")(y, train)
        y = LayerNorm(name="norm2")(x)
        channels_mlp = TokensLeadingMlp(channels, channels, self.dropout_rate, name="channels_mlp")
        if pool:
            return mean_over_axis(x, 0) + channels_mlp(y, train, mean_axis=0)
        return x + channels_mlp(y, train)


def tokens_leading_mix_and_pool(x: jax.Array, mixer_tokens: int, mixer_channels: int, block_names: Sequence[str],
                                dropout_rate: float, train: bool) -> jax.Array:
    """:func:`mdiff_jax.model.mixer.mix_and_pool` (same parameters, built in the calling module) in the
    tokens-leading layout: only the small input is transposed, and the last block pools itself so that its channel
    fc2 runs on the mean instead of on every token."""
    x = TokensLeadingMlp(mixer_channels, mixer_channels, name="channel_pre_project")(jnp.moveaxis(x, -2, 0))
    x = TokensLeadingMlp(mixer_tokens, mixer_tokens, axis=0, name="token_pre_project")(x)
    if not block_names:
        return mean_over_axis(x, 0)
    blocks = [TokensLeadingMixerBlock(dropout_rate, name=name) for name in block_names]
    for block in blocks[:-1]:
        x = block(x, train)
    return blocks[-1](x, train, pool=True)

