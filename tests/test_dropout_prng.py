"""The counter-hash PRNG of the 'dropout' stream (``mdiff_jax.model.dropout_prng``): its masks' statistics, its key
derivations, and nn.Dropout driven by it."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mdiff_jax.model.dropout_prng import INDEX_HASH_PRNG, dropout_key


def _key(seed: int) -> jax.Array:
    return dropout_key(jax.random.key(seed))


def test_dropout_key_is_an_index_hash_key_derived_from_the_callers():
    key = jax.random.key(5)
    derived = dropout_key(key)
    assert jax.random.key_impl(derived) == INDEX_HASH_PRNG
    np.testing.assert_array_equal(jax.random.key_data(dropout_key(key)), jax.random.key_data(derived))
    assert dropout_key(derived) is derived
    assert not np.array_equal(jax.random.key_data(_key(6)), jax.random.key_data(derived))


def test_bernoulli_masks_have_the_rate_and_no_structure():
    """jax.random.bernoulli on these keys keeps elements with the requested probability, with no drift along any
    axis and no correlation between neighbours, repeats for a key and is independent across keys. Bounds are 4-6
    binomial standard deviations (a wrong generator, e.g. one ignoring an index or a key word, misses them by far)."""
    shape = (64, 50, 40)
    key = _key(3)
    mask = np.asarray(jax.random.bernoulli(key, 0.9, shape))
    n = mask.size
    assert abs(mask.mean() - 0.9) < 4 * np.sqrt(0.09 / n)
    for axis in range(3):
        per_slice = mask.mean(axis=tuple(a for a in range(3) if a != axis))
        assert np.abs(per_slice - 0.9).max() < 6 * np.sqrt(0.09 * shape[axis] / n)
    flat = mask.ravel().astype(np.float64) - mask.mean()
    for lag in (1, 40, 2000):  # neighbours along the last, middle and first axes
        assert abs((flat[:-lag] * flat[lag:]).mean() / flat.var()) < 0.02
    np.testing.assert_array_equal(mask, np.asarray(jax.random.bernoulli(key, 0.9, shape)))
    other = np.asarray(jax.random.bernoulli(_key(4), 0.9, shape))
    assert abs((mask == other).mean() - (0.9**2 + 0.1**2)) < 0.01  # independent masks agree at chance level
    bits = np.asarray(jax.random.bits(key, (200_000,), jnp.uint32))
    for bit in (0, 13, 31):
        assert abs(((bits >> bit) & 1).mean() - 0.5) < 0.01


def test_split_and_fold_in_give_distinct_independent_streams():
    """Flax derives every layer's key by fold_in and rngs by split: each derived key must draw its own bits."""
    key = _key(0)
    derived = [jax.random.fold_in(key, 0), jax.random.fold_in(key, 1), *jax.random.split(key, 3), key]
    draws = np.stack([np.asarray(jax.random.bits(k, (4096,), jnp.uint32)) for k in derived])
    for i in range(len(draws)):
        for j in range(i):
            assert (draws[i] == draws[j]).mean() < 0.01
            agreement = ((draws[i] & 1) == (draws[j] & 1)).mean()
            assert abs(agreement - 0.5) < 4 * np.sqrt(0.25 / 4096)


@pytest.mark.parametrize("dtype", [jnp.uint8, jnp.uint16, jnp.uint32])  # uint64 needs jax_enable_x64
def test_bits_of_every_width_are_uniform(dtype):
    bits = np.asarray(jax.random.bits(_key(1), (50_000,), dtype))
    width = np.dtype(dtype).itemsize * 8
    assert bits.dtype == np.dtype(dtype)
    assert abs(((bits >> (width - 1)) & 1).mean() - 0.5) < 0.01  # the top bit, which a truncation would lose


def test_nn_dropout_on_these_keys():
    """nn.Dropout zeroes elements at the rate, scales survivors by 1/(1 - rate), passes the gradient through its
    mask, and is the identity when deterministic."""
    x = jnp.full((300, 200), 2.0)
    rngs = {"dropout": _key(0)}
    out = np.asarray(nn.Dropout(0.2).apply({}, x, deterministic=False, rngs=rngs))
    assert set(np.unique(out)) <= {np.float32(0.0), np.float32(2.0) / np.float32(0.8)}
    assert abs((out == 0).mean() - 0.2) < 4 * np.sqrt(0.2 * 0.8 / out.size)
    grad = jax.grad(lambda x: jnp.sum(nn.Dropout(0.2).apply({}, x, deterministic=False, rngs=rngs)))(x)
    np.testing.assert_allclose(np.asarray(grad), out / 2.0, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(nn.Dropout(0.2).apply({}, x, deterministic=True)), np.asarray(x))
