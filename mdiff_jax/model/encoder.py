"""Scene encoder: ``model/module/encoder.py:Encoder`` of the reference Diffusion Planner.

Neighbour agents, static objects and lanes are encoded to one token each (32 + 5 + 70 = 107 by default), a position
embedding is added to the valid tokens, and a transformer ("fusion") mixes all tokens.

The reference drops invalid items by boolean indexing and zero-fills their outputs. Here every slot is computed and
invalid ones are zeroed with ``jnp.where``, which gives the same values with static shapes (jit-friendly, and the cost
is the all-valid cost). Validity is tested on the normalised inputs ("valid" = some listed channel != 0):

==================  ===============================================  ===============================
item                channels tested                                  granularity
==================  ===============================================  ===============================
neighbour step      0..7 (type one-hot excluded)                     agent valid if any step valid
static object       0..9                                             per object
lane point          0..7 (traffic-light one-hot excluded)            lane valid if any point valid
==================  ===============================================  ===============================

All encoders record their outputs with ``self.sow('intermediates', ...)`` under the key names of the parity
fixture (``neighbor_features``, ``fusion_input``, ...); sowing costs nothing unless the caller asks for the
collection (``mdiff_jax.model.network.encode(..., return_intermediates=True)``).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from mdiff_jax.model.layers import DropPath, Mlp, MultiHeadAttention, TorchLayerNorm, embedding_normal
from mdiff_jax.model.mixer import mix_and_pool

# Mixer sizes of the agent and lane encoders; fixed in the reference (they do not follow hidden_dim).
ITEM_MIXER_TOKENS = 64
ITEM_MIXER_CHANNELS = 128


def _position_feature(xy_cos_sin: jax.Array, token_type: int) -> jax.Array:
    """The 7-d input of ``pos_emb``: [x, y, cos, sin] followed by a one-hot of the token type (agent 0, static 1,
    lane 2)."""
    one_hot = jnp.zeros(xy_cos_sin.shape[:-1] + (3,), xy_cos_sin.dtype).at[..., token_type].set(1.0)
    return jnp.concatenate([xy_cos_sin, one_hot], axis=-1)


class AgentFusionEncoder(nn.Module):
    """``encoder.py:AgentFusionEncoder``: neighbour histories [B, N, T, 11] -> tokens [B, N, D].

    Channels: x, y, cos, sin, vx, vy, width, length, one-hot(vehicle, pedestrian, bicycle). The type comes from the
    current (last) frame; channels 0..7 of every frame plus a per-frame validity flag (9 inputs) go through the mixer
    stem; ``type_emb`` is added after pooling.

    Returns:
        (features [B, N, D] with zero rows for invalid agents, invalid mask [B, N] (True = padding),
        position feature [B, N, 7] = current [x, y, cos, sin, 1, 0, 0]).
    """

    hidden_dim: int
    depth: int
    dropout_rate: float
    mixer_tokens: int = ITEM_MIXER_TOKENS
    mixer_channels: int = ITEM_MIXER_CHANNELS

    @nn.compact
    def __call__(self, agents: jax.Array, train: bool = False):
        agent_type = agents[:, :, -1, 8:]
        states = agents[..., :8]
        step_valid = jnp.any(states != 0, axis=-1)
        agent_valid = jnp.any(step_valid, axis=-1)
        x = jnp.concatenate([states, step_valid[..., None].astype(states.dtype)], axis=-1)
        x = mix_and_pool(x, mixer_tokens=self.mixer_tokens, mixer_channels=self.mixer_channels,
                         block_names=[f"blocks_{i}" for i in range(self.depth)], dropout_rate=self.dropout_rate,
                         train=train)
        x = x + nn.Dense(self.mixer_channels, name="type_emb")(agent_type)
        x = TorchLayerNorm(name="norm")(x)
        x = Mlp(self.hidden_dim, self.hidden_dim, dropout_rate=self.dropout_rate, name="emb_project")(x, train)
        x = jnp.where(agent_valid[..., None], x, 0.0)
        return x, ~agent_valid, _position_feature(agents[:, :, -1, :4], 0)


class StaticFusionEncoder(nn.Module):
    """``encoder.py:StaticFusionEncoder``: static objects [B, S, 10] -> tokens [B, S, D] via ``projection``.

    Returns:
        (features [B, S, D], invalid mask [B, S], position feature [B, S, 7] = [x, y, cos, sin, 0, 1, 0]).
    """

    hidden_dim: int
    dropout_rate: float

    @nn.compact
    def __call__(self, static: jax.Array, train: bool = False):
        valid = jnp.any(static != 0, axis=-1)
        x = Mlp(self.hidden_dim, self.hidden_dim, dropout_rate=self.dropout_rate, name="projection")(static, train)
        x = jnp.where(valid[..., None], x, 0.0)
        return x, ~valid, _position_feature(static[..., :4], 1)


class LaneFusionEncoder(nn.Module):
    """``encoder.py:LaneFusionEncoder``: lanes [B, L, V, 12] + speed limits -> tokens [B, L, D].

    Channels: x, y, dx, dy, left-x, left-y, right-x, right-y, traffic light one-hot(4). The light comes from point 0;
    channels 0..7 (no validity flag) go through the mixer stem. After pooling the lane gets ``speed_limit_emb`` of its
    normalised speed limit where it has one, else the learned ``unknown_speed_emb`` vector, plus ``traffic_emb``.

    Returns:
        (features [B, L, D], invalid mask [B, L], position feature [B, L, 7] from point V // 2:
        [x, y, cos psi, sin psi, 0, 0, 1] with psi = atan2(dy, dx)).
    """

    hidden_dim: int
    depth: int
    dropout_rate: float
    mixer_tokens: int = ITEM_MIXER_TOKENS
    mixer_channels: int = ITEM_MIXER_CHANNELS

    @nn.compact
    def __call__(self, lanes: jax.Array, speed_limit: jax.Array, has_speed_limit: jax.Array, train: bool = False):
        traffic_light = lanes[:, :, 0, 8:]
        points = lanes[..., :8]
        lane_valid = jnp.any(points != 0, axis=(-1, -2))
        middle = points[:, :, points.shape[2] // 2]
        heading = jnp.arctan2(middle[..., 3], middle[..., 2])
        xy_cos_sin = jnp.stack([middle[..., 0], middle[..., 1], jnp.cos(heading), jnp.sin(heading)], axis=-1)

        x = mix_and_pool(points, mixer_tokens=self.mixer_tokens, mixer_channels=self.mixer_channels,
                         block_names=[f"blocks_{i}" for i in range(self.depth)], dropout_rate=self.dropout_rate,
                         train=train)
        known_speed = nn.Dense(self.mixer_channels, name="speed_limit_emb")(speed_limit)
        unknown_speed = nn.Embed(1, self.mixer_channels, embedding_init=embedding_normal, name="unknown_speed_emb")(
            jnp.zeros((1,), jnp.int32)
        )[0]
        speed = jnp.where(has_speed_limit.astype(bool), known_speed, unknown_speed)
        x = x + speed + nn.Dense(self.mixer_channels, name="traffic_emb")(traffic_light)
        x = TorchLayerNorm(name="norm")(x)
        x = Mlp(self.hidden_dim, self.hidden_dim, dropout_rate=self.dropout_rate, name="emb_project")(x, train)
        x = jnp.where(lane_valid[..., None], x, 0.0)
        return x, ~lane_valid, _position_feature(xy_cos_sin, 2)


class SelfAttentionBlock(nn.Module):
    """``encoder.py:SelfAttentionBlock`` (pre-norm transformer block with DropPath).

    x <- x + DropPath(MHA(query=LN1(x), key=x, value=x; key mask)) -- only the query is layer-normed;
    x <- x + DropPath(Mlp(LN2(x))), exact GELU, dropout p. Attention dropout, Mlp dropout and DropPath all use p.
    """

    hidden_dim: int
    num_heads: int
    mlp_ratio: float
    dropout_rate: float

    @nn.compact
    def __call__(self, x: jax.Array, key_padding_mask: jax.Array, train: bool = False) -> jax.Array:
        drop_path = DropPath(self.dropout_rate, name="drop_path")
        attn = MultiHeadAttention(self.hidden_dim, self.num_heads, self.dropout_rate, name="attn")
        x = x + drop_path(attn(TorchLayerNorm(name="norm1")(x), x, key_padding_mask, train), train)
        mlp = Mlp(int(self.hidden_dim * self.mlp_ratio), self.hidden_dim, dropout_rate=self.dropout_rate, name="mlp")
        return x + drop_path(mlp(TorchLayerNorm(name="norm2")(x), train), train)


class FusionEncoder(nn.Module):
    """``encoder.py:FusionEncoder``: ``depth`` SelfAttentionBlocks over all scene tokens, then a LayerNorm.

    Invalid tokens are masked as keys only; as queries they still attend to the valid tokens, so their rows of the
    output are not zero (and the decoder cross-attends to them). Token 0 is forced to be a valid key so that a scene
    without any valid token yields no fully masked attention row.
    """

    hidden_dim: int
    num_heads: int
    mlp_ratio: float
    depth: int
    dropout_rate: float

    @nn.compact
    def __call__(self, x: jax.Array, invalid: jax.Array, train: bool = False) -> jax.Array:
        key_padding_mask = invalid.at[:, 0].set(False)
        for i in range(self.depth):
            x = SelfAttentionBlock(
                self.hidden_dim, self.num_heads, self.mlp_ratio, self.dropout_rate, name=f"blocks_{i}"
            )(x, key_padding_mask, train)
            self.sow("intermediates", "fusion_block_outputs", x)
        return TorchLayerNorm(name="norm")(x)


class Encoder(nn.Module):
    """``encoder.py:Encoder``: the whole scene encoder.

    Attributes:
        hidden_dim: D.
        depth: ``encoder_depth``, used for both the mixer stacks and the fusion transformer (as in the reference).
        num_heads: Fusion attention heads.
        mlp_ratio: Fusion Mlp expansion.
        dropout_rate: ``encoder_drop_path_rate`` (dropout, attention dropout and DropPath).
        mixer_tokens, mixer_channels: token and channel widths of the agent and lane MLP-Mixers (the reference
            hard-codes 64 and 128; smaller values make CPU-sized models).
    """

    hidden_dim: int
    depth: int
    num_heads: int
    mlp_ratio: float
    dropout_rate: float
    mixer_tokens: int = ITEM_MIXER_TOKENS
    mixer_channels: int = ITEM_MIXER_CHANNELS

    @nn.compact
    def __call__(
        self,
        neighbor_agents_past: jax.Array,
        static_objects: jax.Array,
        lanes: jax.Array,
        lanes_speed_limit: jax.Array,
        lanes_has_speed_limit: jax.Array,
        train: bool = False,
    ) -> tuple[jax.Array, jax.Array]:
        """Encodes one batch of normalised scenes.

        Args:
            neighbor_agents_past: [B, N, T, 11].
            static_objects: [B, S, 10].
            lanes: [B, L, V, 12].
            lanes_speed_limit: [B, L, 1], normalised (m/s / 20).
            lanes_has_speed_limit: [B, L, 1] bool.
            train: Dropout / DropPath on (rng 'dropout').

        Returns:
            (encoding [B, N + S + L, D], token invalid mask [B, N + S + L], True = padding, before the token-0 rule).
        """
        agents, agent_invalid, agent_pos = AgentFusionEncoder(
            self.hidden_dim, self.depth, self.dropout_rate, self.mixer_tokens, self.mixer_channels,
            name="neighbor_encoder",
        )(neighbor_agents_past, train)
        static, static_invalid, static_pos = StaticFusionEncoder(
            self.hidden_dim, self.dropout_rate, name="static_encoder"
        )(static_objects, train)
        lane, lane_invalid, lane_pos = LaneFusionEncoder(
            self.hidden_dim, self.depth, self.dropout_rate, self.mixer_tokens, self.mixer_channels,
            name="lane_encoder",
        )(lanes, lanes_speed_limit, lanes_has_speed_limit, train)
        for key, value in [
            ("neighbor_features", agents), ("neighbor_pos", agent_pos),
            ("static_features", static), ("static_pos", static_pos),
            ("lane_features", lane), ("lane_pos", lane_pos),
        ]:
            self.sow("intermediates", key, value)

        tokens = jnp.concatenate([agents, static, lane], axis=1)
        invalid = jnp.concatenate([agent_invalid, static_invalid, lane_invalid], axis=1)
        position = jnp.concatenate([agent_pos, static_pos, lane_pos], axis=1)
        # pos_emb only on valid tokens: invalid tokens enter the fusion as exact zeros, not as pos_emb's bias.
        position = nn.Dense(self.hidden_dim, name="pos_emb")(position)
        tokens = tokens + jnp.where(invalid[..., None], 0.0, position)
        self.sow("intermediates", "fusion_input", tokens)

        encoding = FusionEncoder(
            self.hidden_dim, self.num_heads, self.mlp_ratio, self.depth, self.dropout_rate, name="fusion",
        )(tokens, invalid, train)
        return encoding, invalid
