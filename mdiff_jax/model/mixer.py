"""MLP-Mixer pieces of the reference encoders (``model/module/mixer.py`` and the shared stem of
``AgentFusionEncoder``, ``LaneFusionEncoder`` and the decoder's ``RouteEncoder``).

The reference lays a Mixer's activations out [items, tokens, channels] and transposes around every token Mlp. Here
they are laid out tokens first, [tokens, items, channels]: the token Mlp is then a product over the leading axis
(:class:`mdiff_jax.model.layers.TokenDense`) and the channel Mlp one over the last, both plain 2-D matrix products,
and only the small stem input is transposed once. Same parameters, same values up to float32 rounding.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mdiff_jax.model.layers import Mlp, TorchLayerNorm


class MixerBlock(nn.Module):
    """``mixer.py:MixerBlock(tokens, channels, p)`` on x laid out [tokens, ..., channels].

    x <- x + TokenMLP(LN1(x)) over the tokens, then x <- x + ChannelMLP(LN2(x)). Both Mlps keep their input width
    as the hidden width and use exact GELU with dropout p. The names follow the reference: ``norm1`` feeds
    ``tokens_mlp`` and ``norm2`` feeds ``channels_mlp`` (the state_dict happens to list ``channels_mlp`` between the
    two norms).

    Attributes:
        dropout_rate: The reference's ``drop_path_rate`` argument, which is plain Mlp dropout.
    """

    dropout_rate: float = 0.0

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        tokens, channels = x.shape[0], x.shape[-1]
        tokens_mlp = Mlp(tokens, tokens, dropout_rate=self.dropout_rate, over_tokens=True, name="tokens_mlp")
        x = x + tokens_mlp(TorchLayerNorm(name="norm1")(x), train)
        channels_mlp = Mlp(channels, channels, dropout_rate=self.dropout_rate, name="channels_mlp")
        return x + channels_mlp(TorchLayerNorm(name="norm2")(x), train)


def mix_and_pool(
    x: jax.Array,
    *,
    mixer_tokens: int,
    mixer_channels: int,
    block_names: Sequence[str],
    dropout_rate: float,
    train: bool,
) -> jax.Array:
    """The per-item stem shared by the agent, lane and route encoders, built inside the calling module.

    ``channel_pre_project`` Mlp(features -> C -> C) maps every point's features, ``token_pre_project``
    Mlp(points -> T -> T) maps the point axis to ``mixer_tokens`` tokens, the Mixer blocks run, and the tokens are
    averaged (``torch.mean(x, dim=1)`` in the reference). The pre-projections have no dropout.

    Args:
        x: [..., points, features].
        mixer_tokens, mixer_channels: T and C.
        block_names: One MixerBlock per name (the reference's ``blocks.<i>`` or ``Mixer``).
        dropout_rate: The blocks' Mlp dropout.
        train: Dropout on.

    Returns:
        [..., C], the token mean.
    """
    x = jnp.moveaxis(x, -2, 0)  # [points, ..., features]
    x = Mlp(mixer_channels, mixer_channels, name="channel_pre_project")(x)
    x = Mlp(mixer_tokens, mixer_tokens, over_tokens=True, name="token_pre_project")(x)
    for name in block_names:
        x = MixerBlock(dropout_rate, name=name)(x, train)
    return jnp.mean(x, axis=0)
