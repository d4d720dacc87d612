"""Opt-in XLA:CPU speed kernels, switched on by ``config.model.cpu_kernels``; the model is complete without them.

Each kernel is a twin of a plain layer of :mod:`mdiff_jax.model.layers` with the same parameters (names and shapes)
and the same values up to float32 rounding, so a checkpoint written with the flag on loads with it off and the other
way round. A kernel stays here only while it alone makes the paper-size training step >= 10 % faster than the plain
layer it replaces. What each one changes, and why it is faster on XLA:CPU:

* :class:`Dropout` (via :func:`hashed_dropout`): ``nn.Dropout``'s own mask (the counter hash of
  :mod:`mdiff_jax.model.dropout_prng`, bit for bit), recomputed in the backward pass instead of being stored.

Each kernel's equivalence to its plain layer: ``tests/test_cpu_kernels.py``.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.model.dropout_prng import dropout_key, index_hash
from mdiff_jax.model.layers import PLAIN_LAYERS, LayerSet


def keep_mask(key_data: jax.Array, keep_prob: float, shape: tuple[int, ...]) -> jax.Array:
    """``jax.random.bernoulli(key, keep_prob, shape)`` of the dropout key with this data, bit for bit.

    bernoulli keeps an element where its float32 uniform, the top 23 bits m of its random word times 2^-23, is
    below float32(keep_prob), i.e. where m < ceil(float32(keep_prob) 2^23): one integer comparison of the word.
    """
    top_bits_bound = int(np.ceil(np.float64(np.float32(keep_prob)) * 2.0**23))
    if top_bits_bound >= 2**23:
        return jnp.ones(shape, bool)
    return index_hash(key_data, shape) < jnp.uint32(top_bits_bound << 9)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def hashed_dropout(x: jax.Array, key_data: jax.Array, keep_prob: float) -> jax.Array:
    """Inverted dropout of x with the mask of :func:`keep_mask` for ``key_data`` [2] uint32 (a dropout key's data).

    The map is linear and diagonal in x, so its backward pass is the same map applied to the cotangent: only the two
    key words are kept between the passes, where autodiff would store the whole boolean mask and read it back.
    Values and gradients are autodiff's bit for bit.
    """
    keep = keep_mask(key_data, keep_prob, x.shape)
    return jnp.where(keep, x / jnp.asarray(keep_prob, x.dtype), jnp.zeros((), x.dtype))


def _hashed_dropout_fwd(x, key_data, keep_prob):
    return hashed_dropout(x, key_data, keep_prob), key_data


def _hashed_dropout_bwd(keep_prob, key_data, g):
    return hashed_dropout(g, key_data, keep_prob), None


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
        key = dropout_key(self.make_rng("dropout"))
        return hashed_dropout(x, jax.random.key_data(key), 1.0 - self.rate)


KERNEL_LAYERS = PLAIN_LAYERS._replace(Dropout=Dropout)


def layer_set(enabled: bool) -> LayerSet:
    """The layers a module builds: the kernels above when ``config.model.cpu_kernels`` is on, else the plain ones."""
    return KERNEL_LAYERS if enabled else PLAIN_LAYERS
