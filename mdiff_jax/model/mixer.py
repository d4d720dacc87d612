"""MLP-Mixer pieces of the reference encoders (``model/module/mixer.py`` and the shared stem of
``AgentFusionEncoder``, ``LaneFusionEncoder`` and the decoder's ``RouteEncoder``).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mdiff_jax.model import cpu_kernels as kernels
from mdiff_jax.model.layers import Mlp, TorchLayerNorm


def _over_tokens(mlp: nn.Module, x: jax.Array, train: bool) -> jax.Array:
    """An Mlp applied along the token axis of x [..., tokens, channels] (the reference's transpose, Mlp, transpose)."""
    return jnp.swapaxes(mlp(jnp.swapaxes(x, -1, -2), train), -1, -2)


class MixerBlock(nn.Module):
    """``mixer.py:MixerBlock(tokens, channels, p)`` on x laid out [..., tokens, channels].

    x <- x + TokenMLP(LN1(x)^T)^T, then x <- x + ChannelMLP(LN2(x)). Both Mlps keep their input width as the hidden
    width and use exact GELU with dropout p. The names follow the reference: ``norm1`` feeds ``tokens_mlp`` and
    ``norm2`` feeds ``channels_mlp`` (the state_dict happens to list ``channels_mlp`` between the two norms).

    Attributes:
        dropout_rate: The reference's ``drop_path_rate`` argument, which is plain Mlp dropout.
    """

    dropout_rate: float = 0.0

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        tokens, channels = x.shape[-2:]
        tokens_mlp = Mlp(tokens, tokens, dropout_rate=self.dropout_rate, name="tokens_mlp")
        x = x + _over_tokens(tokens_mlp, TorchLayerNorm(name="norm1")(x), train)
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
    cpu_kernels: bool = False,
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
        cpu_kernels: Use :func:`mdiff_jax.model.cpu_kernels.tokens_leading_mix_and_pool` (same parameters).

    Returns:
        [..., C], the token mean.
    """
    if cpu_kernels:
        return kernels.tokens_leading_mix_and_pool(x, mixer_tokens, mixer_channels, block_names, dropout_rate, train)
    x = Mlp(mixer_channels, mixer_channels, name="channel_pre_project")(x)
    x = _over_tokens(Mlp(mixer_tokens, mixer_tokens, name="token_pre_project"), x, train)
    for name in block_names:
        x = MixerBlock(dropout_rate, name=name)(x, train)
    return jnp.mean(x, axis=-2)
