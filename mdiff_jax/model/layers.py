"""Building blocks shared by the encoder and the DiT decoder, in plain Flax linen with PyTorch / timm semantics.

Every layer reproduces the module the reference Diffusion Planner uses (``ZhengYinan-AIR/Diffusion-Planner`` @
5659e49), so that converted weights give the same outputs:

* ``nn.Dense`` is ``torch.nn.Linear`` (``kernel`` = weight.T, ``bias``);
* :data:`TorchLayerNorm` is ``torch.nn.LayerNorm`` (eps 1e-5, two-pass variance), not Flax's default (eps 1e-6);
* ``nn.Dropout`` is ``torch.nn.Dropout`` (inverted dropout, rng collection ``'dropout'``);
* :class:`Mlp` is ``timm.layers.Mlp`` (fc1 -> GELU -> dropout -> fc2 -> dropout);
* :class:`MultiHeadAttention` is ``torch.nn.MultiheadAttention(batch_first=True)`` with a boolean
  ``key_padding_mask`` (True = ignore that key);
* :class:`DropPath` is ``timm.layers.DropPath`` (per-sample residual-branch drop, survivors scaled by 1/(1-p));
* :class:`TokenDense` is the MLP-Mixer's token-mixing ``torch.nn.Linear`` (the reference transposes, applies a
  Linear and transposes back) on activations laid out tokens first, as one matrix product.

Dropout convention for the whole model: modules take ``train: bool``; with ``train=True`` and a rate > 0 they draw
from the ``'dropout'`` rng collection; with ``train=False`` they are the identity, so evaluation is deterministic and
needs no rng (``shared/design/reference_architecture.md`` section 4). The ``'dropout'`` keys are counter-hash keys
(:func:`mdiff_jax.model.dropout_prng.dropout_key`), which draw the masks several times faster than threefry on CPU.
"""

from __future__ import annotations

import functools
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

# PyTorch's nn.LayerNorm default; Flax's is 1e-6 (reference_architecture.md section 4).
LAYER_NORM_EPS = 1e-5
_INV_SQRT2 = float(np.float32(1.0 / np.sqrt(2.0)))

# Initialisers of the few parameters the modules create themselves. `mdiff_jax.model.network.init_params` fills
# every parameter by the reference's rules in one place, so these matter only for a bare `module.init`.
embedding_normal = nn.initializers.normal(stddev=0.02)
zeros = nn.initializers.zeros

# torch.nn.LayerNorm(d): mean, then the mean square of the centred input (use_fast_variance=False), as PyTorch.
TorchLayerNorm = functools.partial(nn.LayerNorm, epsilon=LAYER_NORM_EPS, use_fast_variance=False)


class TokenDense(nn.Module):
    """``nn.Dense(features)`` applied to the leading axis of x [tokens, ...]: out[j, ...] = sum_i kernel[i, j]
    x[i, ...] + bias[j].

    The MLP-Mixer's token-mixing Linear with the tokens laid out first, so that it is one 2-D matrix product
    kernel^T @ x[tokens, rest] with no transpose around it (on XLA:CPU the weight gradient of a 2-D product is much
    cheaper than that of a batched one). Parameters as ``nn.Dense``: ``kernel`` [tokens, features], ``bias``.
    """

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[0], self.features))
        bias = self.param("bias", zeros, (self.features,))
        out = kernel.T @ x.reshape(x.shape[0], -1) + bias[:, None]
        return out.reshape((self.features,) + x.shape[1:])


def gelu(x: jax.Array, *, approximate: bool) -> jax.Array:
    """``nn.GELU()`` (``approximate=False``, erf form) or ``nn.GELU(approximate='tanh')``.

    Callers always state which one they mean: the reference uses the exact form in every timm Mlp of the encoder,
    mixers, route encoder and ``preproj``, and the tanh form in the DiT ``mlp1``, ``mlp2`` and ``final_layer.proj``.
    The exact form is PyTorch's formula, x * 0.5 * (1 + erf(x / sqrt 2)); ``jax.nn.gelu`` writes it with erfc, whose
    XLA:CPU lowering is about twice as slow (the two differ by < 1.1e-6).
    """
    if approximate:
        return jax.nn.gelu(x, approximate=True)
    return x * 0.5 * (1.0 + jax.lax.erf(x * _INV_SQRT2))


class Mlp(nn.Module):
    """``timm.layers.Mlp``: fc1 -> GELU -> Dropout(p) -> fc2 -> Dropout(p) on the last axis, or on the leading
    axis with ``over_tokens`` (the Mixer's token Mlp, its Linears :class:`TokenDense`).

    Attributes:
        hidden_features: Width of fc1.
        out_features: Width of fc2.
        approximate_gelu: False for exact (erf) GELU, True for the tanh approximation.
        dropout_rate: timm's ``drop``, applied after the activation and again after fc2.
        over_tokens: Map the leading axis instead of the last one.
    """

    hidden_features: int
    out_features: int
    approximate_gelu: bool = False
    dropout_rate: float = 0.0
    over_tokens: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        dense = TokenDense if self.over_tokens else nn.Dense
        row_shape = None if self.over_tokens else x.shape[:-1]
        if row_shape is not None:
            # As rows [N, features]: XLA:CPU takes the weight gradient of a 2-D product ~1.5x faster than that of a
            # batched one (its contraction over all leading axes).
            x = x.reshape(-1, x.shape[-1])
        x = gelu(dense(self.hidden_features, name="fc1")(x), approximate=self.approximate_gelu)
        x = nn.Dropout(self.dropout_rate)(x, deterministic=not train)
        x = nn.Dropout(self.dropout_rate)(dense(self.out_features, name="fc2")(x), deterministic=not train)
        return x if row_shape is None else x.reshape(row_shape + (self.out_features,))


class DropPath(nn.Module):
    """``timm.layers.DropPath``: zero a whole residual branch per sample with probability ``rate``.

    Survivors are scaled by 1/(1 - rate). The mask has one entry per leading (batch) index and broadcasts over the
    remaining axes.
    """

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        if not train or self.rate == 0.0:
            return x
        keep_prob = 1.0 - self.rate
        mask_shape = (x.shape[0],) + (1,) * (x.ndim - 1)
        keep = jax.random.bernoulli(self.make_rng("dropout"), keep_prob, mask_shape)
        return x * (keep.astype(x.dtype) / keep_prob)


def packed_in_proj_init(embed_dim: int):
    """PyTorch's MHA init: one xavier-uniform draw over the packed [3D, D] ``in_proj_weight`` (bound sqrt(6 / 4D)),
    whichever part of it a kernel holds."""
    bound = (6.0 / (4 * embed_dim)) ** 0.5

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class MultiHeadAttention(nn.Module):
    """``torch.nn.MultiheadAttention(embed_dim, num_heads, dropout, batch_first=True)``.

    PyTorch packs the q, k and v projections into ``in_proj_weight`` [3D, D] (rows q; k; v) and ``in_proj_bias``.
    Here the query part and the key/value part are separate parameters, ``q_kernel`` [D, D] = rows [0:D] transposed
    and ``kv_kernel`` [D, 2D] = rows [D:3D] transposed (biases alike), because every caller projects queries and
    keys/values from different tensors or at different times: the fusion encoder's query is LN(x) while its keys and
    values are x, and the DiT cross-attention projects the encoder tokens once per plan. ``mdiff_jax.convert``
    splits / re-packs.

    Scores are scaled by 1/sqrt(D / num_heads); dropout acts on the softmax weights. Projections are head-major:
    queries and values [B, H, L, hd], keys [B, H, hd, L] (the layout of q @ k^T, so a precomputed context needs no
    transpose per call).

    Attributes:
        embed_dim: D.
        num_heads: Number of heads; D must be divisible by it.
        dropout_rate: Attention-weight dropout (training only).
    """

    embed_dim: int
    num_heads: int
    dropout_rate: float = 0.0

    def setup(self):
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        d = self.embed_dim
        self.q_kernel = self.param("q_kernel", packed_in_proj_init(d), (d, d))
        self.q_bias = self.param("q_bias", zeros, (d,))
        self.kv_kernel = self.param("kv_kernel", packed_in_proj_init(d), (d, 2 * d))
        self.kv_bias = self.param("kv_bias", zeros, (2 * d,))
        self.out_proj = nn.Dense(d)
        self.attention_dropout = nn.Dropout(self.dropout_rate)

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    def _heads(self, x: jax.Array) -> jax.Array:
        """[B, L, D] -> [B, H, L, hd]."""
        return jnp.swapaxes(x.reshape(x.shape[:-1] + (self.num_heads, self.head_dim)), -2, -3)

    def project_query(self, x: jax.Array) -> jax.Array:
        """Scaled queries [B, H, L, hd] of x [B, L, D] (PyTorch scales q by 1/sqrt(hd) before the product)."""
        return self._heads(x @ self.q_kernel + self.q_bias) * (self.head_dim**-0.5)

    def project_key_value(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(keys [B, H, hd, L], values [B, H, L, hd]) of a context x [B, L, D], with one [D, 2D] matmul."""
        kv = x @ self.kv_kernel + self.kv_bias
        d = self.embed_dim
        return jnp.swapaxes(self._heads(kv[..., :d]), -1, -2), self._heads(kv[..., d:])

    def attend(
        self,
        query: jax.Array,
        keys: jax.Array,
        values: jax.Array,
        key_padding_mask: Optional[jax.Array] = None,
        train: bool = False,
    ) -> jax.Array:
        """Softmax attention of projected heads, then ``out_proj``.

        Args:
            query: [B, H, Lq, hd] from :meth:`project_query`.
            keys: [B, H, hd, Lk] and values [B, H, Lk, hd] from :meth:`project_key_value`.
            key_padding_mask: Optional [B, Lk] bool, PyTorch polarity: True = this key is padding and gets zero
                weight; or [B, Lq, Lk], one row of masked keys per query (the block-diagonal mask of several
                plans folded into one token sequence). A query row whose keys are all masked gives NaN in
                PyTorch; here it gives uniform weights, and the callers keep the reference rules (fusion token 0,
                DiT ego token always valid) anyway.
            train: Apply attention dropout (rng 'dropout').

        Returns:
            [B, Lq, D].
        """
        scores = query @ keys
        if key_padding_mask is not None:
            # A finite minimum instead of -inf: exp() still underflows to exactly 0 for masked keys.
            per_query = key_padding_mask if key_padding_mask.ndim == 3 else key_padding_mask[:, None, :]
            scores = jnp.where(per_query[:, None], jnp.finfo(scores.dtype).min, scores)
        weights = self.attention_dropout(jax.nn.softmax(scores, axis=-1), deterministic=not train)
        out = jnp.swapaxes(weights @ values, -2, -3)  # [B, Lq, H, hd]
        return self.out_proj(out.reshape(out.shape[:-2] + (self.embed_dim,)))

    def __call__(
        self,
        query: jax.Array,
        key_value: Optional[jax.Array] = None,
        key_padding_mask: Optional[jax.Array] = None,
        train: bool = False,
    ) -> jax.Array:
        """``attn(query, key_value, key_value, key_padding_mask=...)[0]``; self-attention when ``key_value`` is None."""
        keys, values = self.project_key_value(query if key_value is None else key_value)
        return self.attend(self.project_query(query), keys, values, key_padding_mask, train)
