"""Diffusion transformer decoder: ``model/module/dit.py`` and ``decoder.py:RouteEncoder`` of the reference.

The reference ``DiT`` is split into a shared **trunk** (:class:`DiTTrunk`: route encoder, time embedding, trajectory
pre-projection, agent embedding, DiT blocks) and the output **head** (:class:`FinalLayer`), because M-Diffusion
Planner gives every driving strategy its own head on a shared trunk.

The trunk also separates what does not depend on the diffusion time (:meth:`DiTTrunk.condition`: the route encoding,
plus the ego-status embedding where ``ego_status`` is on, and every block's cross-attention keys/values of the
encoder tokens), what depends on t only (:meth:`DiTTrunk.step_condition`: y and the adaLN modulations, which a
sampler with a known time grid can compute for all its steps at once) and the token path (:meth:`DiTTrunk.__call__`).
The reference recomputes everything inside every network evaluation; precomputing is exact in eval mode.

Tokens are whole agent trajectories: each of the P = 1 + M agents is one token of (1 + future_len) x 4 values.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from mdiff_jax.model.layers import Mlp, MultiHeadAttention, TorchLayerNorm, embedding_normal, gelu
from mdiff_jax.model.mixer import mix_and_pool

# Sizes fixed in the reference (they do not follow hidden_dim).
ROUTE_MIXER_TOKENS = 32
ROUTE_MIXER_CHANNELS = 64
PREPROJ_HIDDEN = 512
TIME_FREQUENCY_DIM = 256
TIME_MAX_PERIOD = 10000.0
FINAL_LAYER_EXPANSION = 4  # final_layer.proj hidden = 4 * hidden_dim, independent of mlp_ratio
# ``config.model.ego_status``: which channels of ``ego_current_state`` the ego-status embedding reads. 'velocity'
# leaves out the acceleration, steering and yaw rate: in closed loop those come back from the tracker that follows
# the last plan, and reading them gave the tiny base head a closed-loop score of 4.1 against 21.1 (BUILD_NOTES, Model).
EGO_STATUS_CHANNELS = {"velocity": slice(4, 6), "kinematics": slice(4, 10)}  # vx, vy (+ ax, ay, steering, yaw rate)


def modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
    """``dit.py:modulate``: x * (1 + scale) + shift, with [B, D] shift/scale broadcast over the tokens."""
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


def timestep_frequencies(t: jax.Array, dim: int = TIME_FREQUENCY_DIM) -> jax.Array:
    """``TimestepEmbedder.timestep_embedding``: [cos(t f), sin(t f)] (cos first), f_i = exp(-ln(1e4) i / (dim/2)).

    ``t`` is the raw continuous diffusion time in [t_eps, 1] (no x1000 scaling). The frequencies are computed in
    float32 in the reference's operation order.
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(TIME_MAX_PERIOD) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


class TimestepEmbedder(nn.Module):
    """``dit.py:TimestepEmbedder``: sinusoidal features of t -> Linear (``mlp.0``) -> SiLU -> Linear (``mlp.2``)."""

    hidden_dim: int

    @nn.compact
    def __call__(self, t: jax.Array) -> jax.Array:
        h = nn.Dense(self.hidden_dim, name="mlp_0")(timestep_frequencies(t))
        return nn.Dense(self.hidden_dim, name="mlp_2")(nn.silu(h))


class RouteEncoder(nn.Module):
    """``decoder.py:RouteEncoder``: route lanes [B, R, V, 12] -> one route vector [B, D].

    Uses channels 0..3 (x, y, dx, dy) of all R x V points as one sequence. Padded points inside a scene are NOT masked
    (they enter the mixer as zeros); only a scene with no non-zero route point at all gets an exactly-zero output.

    Attributes:
        hidden_dim: D.
        dropout_rate: The reference passes ``encoder_drop_path_rate`` here (Mixer and ``emb_project`` dropout).
    """

    hidden_dim: int
    dropout_rate: float
    mixer_tokens: int = ROUTE_MIXER_TOKENS
    mixer_channels: int = ROUTE_MIXER_CHANNELS

    @nn.compact
    def __call__(self, route_lanes: jax.Array, train: bool = False) -> jax.Array:
        points = route_lanes[..., :4].reshape(route_lanes.shape[0], -1, 4)
        has_route = jnp.any(points != 0, axis=(1, 2))
        x = mix_and_pool(points, mixer_tokens=self.mixer_tokens, mixer_channels=self.mixer_channels,
                         block_names=["Mixer"], dropout_rate=self.dropout_rate, train=train)
        x = TorchLayerNorm(name="norm")(x)
        x = Mlp(self.hidden_dim, self.hidden_dim, dropout_rate=self.dropout_rate, name="emb_project")(x, train)
        return jnp.where(has_route[:, None], x, 0.0)


class DiTBlock(nn.Module):
    """``dit.py:DiTBlock``: adaLN-Zero self-attention + MLP, then cross-attention to the scene and a second MLP.

    (shift1, scale1, gate1, shift2, scale2, gate2) = the six chunks of ``adaLN_modulation.1``(SiLU(y));

    * x <- x + gate1 * MHA(h, h, h; key mask), h = modulate(LN1(x), shift1, scale1);
    * x <- x + gate2 * MLP1(modulate(LN2(x), shift2, scale2));
    * x <- CrossMHA(LN3(x), encoding, encoding)  -- no key mask; no residual unless ``paper_residuals``;
    * x <- MLP2(LN4(x))                          -- no residual unless ``paper_residuals``.

    The released code (and its weights) have no residual on the last two steps; DP-paper Eq. 7 / MD-paper section 3.2
    write x + MHCA(x) and x + FFN(x), selected with ``paper_residuals=True``. MLPs use tanh-approximate GELU; only the
    attentions have dropout (on their weights).
    """

    hidden_dim: int
    num_heads: int
    mlp_ratio: float
    dropout_rate: float
    paper_residuals: bool = False

    def setup(self):
        d = self.hidden_dim
        mlp_hidden = int(d * self.mlp_ratio)
        self.norm1 = TorchLayerNorm()
        self.attn = MultiHeadAttention(d, self.num_heads, self.dropout_rate)
        self.norm2 = TorchLayerNorm()
        self.mlp1 = Mlp(mlp_hidden, d, approximate_gelu=True)
        self.adaLN_modulation_1 = nn.Dense(6 * d)
        self.norm3 = TorchLayerNorm()
        self.cross_attn = MultiHeadAttention(d, self.num_heads, self.dropout_rate)
        self.norm4 = TorchLayerNorm()
        self.mlp2 = Mlp(mlp_hidden, d, approximate_gelu=True)

    def cross_key_value(self, encoding: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Cross-attention (keys [B, H, hd, T], values [B, H, T, hd]) of the encoder tokens (time-independent)."""
        return self.cross_attn.project_key_value(encoding)

    def modulation(self, y: jax.Array) -> jax.Array:
        """``adaLN_modulation``(y) = Linear(SiLU(y)): [B, D] -> [B, 6D] (depends on t only through y)."""
        return self.adaLN_modulation_1(nn.silu(y))

    def __call__(
        self,
        x: jax.Array,
        cross_key_value: tuple[jax.Array, jax.Array],
        modulation: jax.Array,
        key_padding_mask: jax.Array,
        train: bool = False,
    ) -> jax.Array:
        """One block.

        Args:
            x: [B, P, D] agent tokens.
            cross_key_value: (keys, values) from :meth:`cross_key_value`.
            modulation: [B, 6D] from :meth:`modulation`.
            key_padding_mask: [B, P] bool, True = invalid agent (ignored as a self-attention key), or [B, P, P]
                per query (:meth:`DiTTrunk.__call__` with several plans per scene).
            train: Attention dropout on.
        """
        shift1, scale1, gate1, shift2, scale2, gate2 = jnp.split(modulation, 6, axis=-1)
        h = modulate(self.norm1(x), shift1, scale1)
        x = x + gate1[:, None, :] * self.attn(h, None, key_padding_mask, train)
        h = modulate(self.norm2(x), shift2, scale2)
        x = x + gate2[:, None, :] * self.mlp1(h)
        keys, values = cross_key_value
        h = self.cross_attn.attend(self.cross_attn.project_query(self.norm3(x)), keys, values, None, train)
        x = x + h if self.paper_residuals else h
        h = self.mlp2(self.norm4(x))
        return x + h if self.paper_residuals else h


class DiTTrunk(nn.Module):
    """``dit.py:DiT`` without its ``final_layer``: everything the strategy heads share.

    Attributes:
        hidden_dim: D.
        depth: ``decoder_depth``.
        num_heads: Attention heads.
        mlp_ratio: DiT block MLP expansion.
        attention_dropout_rate: ``decoder_drop_path_rate`` (attention-weight dropout of ``attn`` / ``cross_attn``).
        route_dropout_rate: ``encoder_drop_path_rate`` (the reference builds the RouteEncoder with it).
        paper_residuals: See :class:`DiTBlock`.
        route_mixer_tokens, route_mixer_channels, preproj_hidden: widths the reference hard-codes (32, 64, 512).
        ego_status: Not in the reference (``config.model.ego_status``): '' (off), 'velocity' or 'kinematics'
            (:data:`EGO_STATUS_CHANNELS`): an Mlp(D, D) embedding of those normalised channels is added to the
            route encoding, so it reaches every block's and every head's adaLN condition. The reference's planner
            sees only the ego's pose and must infer its motion from the scene.
    """

    hidden_dim: int
    depth: int
    num_heads: int
    mlp_ratio: float
    attention_dropout_rate: float
    route_dropout_rate: float
    paper_residuals: bool = False
    route_mixer_tokens: int = ROUTE_MIXER_TOKENS
    route_mixer_channels: int = ROUTE_MIXER_CHANNELS
    preproj_hidden: int = PREPROJ_HIDDEN
    ego_status: str = ""

    def setup(self):
        d = self.hidden_dim
        self.route_encoder = RouteEncoder(d, self.route_dropout_rate, self.route_mixer_tokens,
                                          self.route_mixer_channels)
        self.agent_embedding = nn.Embed(2, d, embedding_init=embedding_normal)
        self.preproj = Mlp(self.preproj_hidden, d)
        self.t_embedder = TimestepEmbedder(d)
        if self.ego_status:
            self.ego_status_embedding = Mlp(d, d, approximate_gelu=True)
        self.blocks = [
            DiTBlock(d, self.num_heads, self.mlp_ratio, self.attention_dropout_rate, self.paper_residuals)
            for _ in range(self.depth)
        ]

    def condition(self, route_lanes: jax.Array, encoding: jax.Array, ego_state: jax.Array, train: bool = False):
        """The time-independent part of a DiT call.

        Args:
            route_lanes: [B, R, V, 12] normalised route lanes.
            encoding: [B, T, D] encoder tokens (cross-attention context, attended unmasked).
            ego_state: [B, 10] normalised ``ego_current_state`` (read only with ``ego_status``).
            train: Route-encoder dropout on.

        Returns:
            (route_encoding [B, D], tuple over blocks of cross-attention (keys [B, H, hd, T], values [B, H, T, hd])).
            With ``ego_status`` the route encoding includes the ego-status embedding.
        """
        route_encoding = self.route_encoder(route_lanes, train)
        self.sow("intermediates", "route_encoding", route_encoding)
        if self.ego_status:
            channels = EGO_STATUS_CHANNELS[self.ego_status]
            route_encoding = route_encoding + self.ego_status_embedding(ego_state[:, channels])
        return route_encoding, tuple(block.cross_key_value(encoding) for block in self.blocks)

    def step_condition(self, t: jax.Array, route_encoding: jax.Array) -> tuple[jax.Array, tuple]:
        """The part of a call that depends on t but not on x_t: y and every block's adaLN modulation.

        Args:
            t: [B] continuous diffusion time.
            route_encoding: [B, D] from :meth:`condition`.

        Returns:
            (y [B, D] = route encoding + time embedding, tuple over blocks of [B, 6D] modulations).
        """
        t_embedding = self.t_embedder(t)
        self.sow("intermediates", "t_embedding", t_embedding)
        y = route_encoding + t_embedding
        return y, tuple(block.modulation(y) for block in self.blocks)

    def __call__(
        self,
        trajectories: jax.Array,
        modulations: tuple,
        cross_key_values,
        key_padding_mask: jax.Array,
        train: bool = False,
        plans_per_scene: int = 1,
    ) -> jax.Array:
        """The token path of ``DiT.forward`` up to (not including) the final layer.

        Args:
            trajectories: [B, P, (1 + future_len) * 4] flattened x_t (index 0 of each agent = current state).
            modulations: From :meth:`step_condition`.
            cross_key_values: From :meth:`condition`.
            key_padding_mask: [B, P] bool, True = invalid agent; the ego (token 0) must be False.
            train: Attention dropout on.
            plans_per_scene: N > 1 when ``trajectories`` holds N whole plans of one scene one after another,
                [B, N x P, ...] (one per strategy head in ``plan_all_strategies``). A block-diagonal self-attention
                mask keeps every plan's tokens to themselves (keys of other plans weigh exactly 0), while
                the N plans share one query matrix against the scene's cross-attention keys and values.

        Returns:
            [B, N x P, D] features after the last block.
        """
        x = self.preproj(trajectories)
        self.sow("intermediates", "preproj_out", x)
        agents = x.shape[1] // plans_per_scene
        # Row 0 of agent_embedding marks each plan's ego token, row 1 every neighbour token.
        x = x + self.agent_embedding(jnp.minimum(jnp.arange(x.shape[1]) % agents, 1))
        if plans_per_scene > 1:
            plan_of_token = jnp.arange(x.shape[1]) // agents
            other_plan = plan_of_token[:, None] != plan_of_token[None, :]
            key_padding_mask = other_plan[None] | jnp.tile(key_padding_mask, (1, plans_per_scene))[:, None, :]
        for block, modulation, key_value in zip(self.blocks, modulations, cross_key_values):
            x = block(x, key_value, modulation, key_padding_mask, train)
            self.sow("intermediates", "block_outputs", x)
        return x

    def init_all(self, trajectories, t, route_lanes, encoding, ego_state, key_padding_mask):
        """Touches every parameter once (used only to build the parameter tree)."""
        route_encoding, cross_key_values = self.condition(route_lanes, encoding, ego_state)
        _, modulations = self.step_condition(t, route_encoding)
        return self(trajectories, modulations, cross_key_values, key_padding_mask)


class FinalLayer(nn.Module):
    """``dit.py:FinalLayer``, one strategy head.

    (shift, scale) = chunks of ``adaLN_modulation.1``(SiLU(y)); h = modulate(``norm_final``(x), shift, scale);
    out = ``proj``: LN(D) -> Linear(D, 4D) -> tanh-GELU -> LN(4D) -> Linear(4D, output_dim). ``init_params`` starts
    ``adaLN_modulation.1`` and ``proj.4`` at zero (adaLN-Zero), so a fresh head predicts x0 = 0.

    Attributes:
        output_dim: (1 + future_len) * 4.
    """

    output_dim: int

    @nn.compact
    def __call__(self, x: jax.Array, y: jax.Array) -> jax.Array:
        d = x.shape[-1]
        shift, scale = jnp.split(nn.Dense(2 * d, name="adaLN_modulation_1")(nn.silu(y)), 2, axis=-1)
        x = modulate(TorchLayerNorm(name="norm_final")(x), shift, scale)
        x = TorchLayerNorm(name="proj_0")(x)
        x = gelu(nn.Dense(FINAL_LAYER_EXPANSION * d, name="proj_1")(x), approximate=True)
        x = TorchLayerNorm(name="proj_3")(x)
        return nn.Dense(self.output_dim, name="proj_4")(x)
