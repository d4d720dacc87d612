"""The PRNG implementation of the model's ``'dropout'`` rng stream: a counter-based hash, registered with JAX.

``nn.Dropout`` draws one Bernoulli mask over every activation it sees, and the MLP-Mixers' activations are large
([tokens, items, channels], 18M elements for the paper's lanes at batch 32). JAX's threefry spends ~20 integer
rounds per random word, which made the masks the single largest cost of a CPU training step; XLA's RngBitGenerator
behind the ``rbg`` keys is no cheaper on CPU. Here each random word is two rounds of MurmurHash3's 32-bit finalizer
over the element's linear index and the key's two words (the idea of Philox / Threefry, with a cheaper round
function). It is an elementwise function of an iota, so XLA fuses it into the mask's consumers instead of writing
the random words out.

The layers stay ``nn.Dropout`` (and ``DropPath``): only the keys of their stream are of this implementation
(:func:`dropout_key`). Indices wrap modulo 2^32, so tensors above 4G elements would repeat their mask (far beyond
any activation here).
"""

from __future__ import annotations

import jax
import jax.extend.random
import jax.numpy as jnp

_GOLDEN_RATIO = 0x9E3779B9  # 2^32 / phi: consecutive indices land far apart before hashing
# Odd constants that make the fold-in and split derivations differ from each other and from plain draws.
_FOLD_CONSTANTS = (0x632BE5AB, 0x85157AF5)
_SPLIT_DATA = (1, 2)
_HIGH_WORD_DATA = 3


def fmix32(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit avalanche (``fmix32``): every input bit flips each output bit with probability ~1/2."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def index_hash(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Uniform uint32 words of ``shape``: fmix32(fmix32(i * phi + k0) ^ k1) for each element's linear index i, from
    a key's data [k0, k1] uint32."""
    index = jnp.zeros(shape, jnp.uint32)
    stride = 1
    for axis in reversed(range(len(shape))):
        index = index + jax.lax.broadcasted_iota(jnp.uint32, shape, axis) * jnp.uint32(stride % 2**32)
        stride *= shape[axis]
    return fmix32(fmix32(index * jnp.uint32(_GOLDEN_RATIO) + key[0]) ^ key[1])


def _seed(seed: jax.Array) -> jax.Array:
    seed = jnp.asarray(seed)
    low = seed.astype(jnp.uint32)
    high = (seed >> 32).astype(jnp.uint32) if seed.dtype.itemsize == 8 else jnp.zeros((), jnp.uint32)
    return _fold_in(jnp.stack([fmix32(low ^ jnp.uint32(_GOLDEN_RATIO)), fmix32(high)]), low)


def _fold_in(key: jax.Array, data) -> jax.Array:
    data = jnp.asarray(data).astype(jnp.uint32)
    return jnp.stack([fmix32(key[0] ^ fmix32(data + jnp.uint32(_FOLD_CONSTANTS[0]))),
                      fmix32(key[1] + fmix32(data ^ jnp.uint32(_FOLD_CONSTANTS[1])))])


def _split(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    return jnp.stack([index_hash(_fold_in(key, d), shape) for d in _SPLIT_DATA], axis=-1)


def _random_bits(key: jax.Array, bit_width: int, shape: tuple[int, ...]) -> jax.Array:
    bits = index_hash(key, shape)
    if bit_width == 32:
        return bits
    if bit_width in (8, 16):
        return bits.astype(jnp.dtype(f"uint{bit_width}"))
    if bit_width == 64:
        high = index_hash(_fold_in(key, _HIGH_WORD_DATA), shape)
        return (high.astype(jnp.uint64) << 32) | bits.astype(jnp.uint64)
    raise ValueError(f"bit_width must be 8, 16, 32 or 64, got {bit_width}")


INDEX_HASH_PRNG = jax.extend.random.define_prng_impl(
    key_shape=(2,), seed=_seed, split=_split, random_bits=_random_bits, fold_in=_fold_in, name="index_hash",
    tag="ih")


def dropout_key(rng: jax.Array) -> jax.Array:
    """``rng`` (a key of any implementation) as an :data:`INDEX_HASH_PRNG` key, itself when it is one already; a
    given ``rng`` always gives the same key, hence the same masks."""
    if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key) and jax.random.key_impl(rng) == INDEX_HASH_PRNG:
        return rng
    return jax.random.wrap_key_data(jax.random.bits(rng, (2,), jnp.uint32), impl=INDEX_HASH_PRNG)
