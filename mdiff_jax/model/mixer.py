"""MLP-Mixer pieces of the reference encoders (``model/module/mixer.py`` and the shared stem of
``AgentFusionEncoder``, ``LaneFusionEncoder`` and the decoder's ``RouteEncoder``).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mdiff_jax.model.layers import Mlp, layer_norm, mean_over_axis


class MixerBlock(nn.Module):
    """``mixer.py:MixerBlock(tokens, channels, p)`` on x laid out [tokens, ..., channels].

    x <- x + TokenMLP(LN1(x)) with the token Mlp mapping the token axis, then x <- x + ChannelMLP(LN2(x)). Both
    Mlps keep their input width as the hidden width and use exact GELU with dropout p. The reference computes the
    token Mlp on LN1(x) transposed to [..., channels, tokens]; keeping the tokens on the leading axis instead makes
    both Mlps plain matrix products with no transpose in between (same values). The names follow the reference:
    ``norm1`` feeds ``tokens_mlp`` and ``norm2`` feeds ``channels_mlp`` (the state_dict happens to list
    ``channels_mlp`` between the two norms).

    Attributes:
        dropout_rate: The reference's ``drop_path_rate`` argument, which is plain Mlp dropout.
    """

    dropout_rate: float = 0.0

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False, pool: bool = False) -> jax.Array:
        """[T, ..., C] -> [T, ..., C], or with ``pool`` the token mean [..., C] of the block output."""
        tokens, channels = x.shape[0], x.shape[-1]
        y = layer_norm(name="norm1")(x)
        x = x + Mlp(tokens, tokens, dropout_rate=self.dropout_rate, axis=0, name="tokens_mlp")(y, train)
        y = layer_norm(name="norm2")(x)
        channels_mlp = Mlp(channels, channels, dropout_rate=self.dropout_rate, name="channels_mlp")
        if pool:
            return mean_over_axis(x, 0) + channels_mlp(y, train, mean_axis=0)
        return x + channels_mlp(y, train)


def mix_and_pool(
    x: jax.Array,
    channel_pre_project: nn.Module,
    token_pre_project: nn.Module,
    blocks: Sequence[nn.Module],
    train: bool,
) -> jax.Array:
    """The per-item stem shared by the agent, lane and route encoders.

    ``channel_pre_project`` maps every point's features, ``token_pre_project`` maps the point axis to a fixed token
    count, the Mixer blocks run, and the tokens are averaged (``torch.mean(x, dim=1)`` in the reference). Internally
    the point / token axis leads (see :class:`MixerBlock`); only the small input is transposed.

    Args:
        x: [..., points, features].
        channel_pre_project: Mlp(features -> C -> C).
        token_pre_project: Mlp(points -> T -> T) with ``axis=0``.
        blocks: MixerBlocks.
        train: Dropout switch for the blocks (the pre-projections have none).

    Returns:
        [..., C], the token mean.
    """
    x = token_pre_project(channel_pre_project(jnp.moveaxis(x, -2, 0)))
    if not blocks:
        return mean_over_axis(x, 0)
    for block in blocks[:-1]:
        x = block(x, train)
    # The last block pools itself, so that its channel fc2 runs on the mean instead of on every token.
    return blocks[-1](x, train, pool=True)
