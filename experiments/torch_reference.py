r"""The reference Diffusion Planner in PyTorch, for the CPU speed baseline beside our JAX numbers.

    python -m experiments.torch_reference --what=plan [--repeats=30]
    python -m experiments.torch_reference --what=train [--repeats=10] [--batch=32]
    LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libjemalloc.so.2 python -m experiments.torch_reference --what=train

Each prints one JSON line of medians (``time_plan`` / ``time_train_step``), with the torch version, its thread count
and whether jemalloc is loaded (the design doc's baseline ran with it; glibc malloc makes the train step 1.4-2x slower).

A port of ``ZhengYinan-AIR/Diffusion-Planner`` @ 5659e49 written from ``shared/design/reference_architecture.md``
(sections 1-5, 10-12): same modules, same torch layers (``nn.Linear``, ``nn.LayerNorm``,
``nn.MultiheadAttention(batch_first=True)``, ``nn.Embedding``, ``nn.GELU``), same call patterns (so the DiT
self-attention takes PyTorch's MHA fast path in eval mode, the others the slow path with attention weights, as in
the reference), and the reference's boolean indexing of valid items, so that its speed is the reference's. Module
and parameter names are the reference ``state_dict()`` keys: the parity fixtures' ``params.npz`` loads with
``strict=True``. timm's ``Mlp``, ``DropPath`` and ``ModelEma`` are written out here (no timm).

torch is not a project dependency (``pip install -e '.[reference]'``): only this module and its test need it, and
``mdiff_jax.convert``, lazily, for reading ``.pt`` checkpoints. The normalisation statistics are
``mdiff_jax.data.normalization``'s.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from typing import Callable, Mapping, Optional

import numpy as np
import torch
from absl import app, flags
from torch import nn

from mdiff_jax.data.normalization import STATE_MEAN, STATE_STD, normalize_observation
from mdiff_jax.timing import interleaved_median_ms


def define_flags() -> None:
    """The program's flags. Defined only when the module runs as a program, so that its functions can be imported
    beside ``experiments.benchmark``, whose flags have the same names."""
    flags.DEFINE_enum("what", "plan", ["plan", "train"], "what to time")
    flags.DEFINE_integer("repeats", None, "timed calls, the median is reported (plan: 30, train: 10)")
    flags.DEFINE_integer("batch", None, "batch size (plan: 1, train: 32)")


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    """``train_predictor.py:get_args`` defaults (reference_architecture.md section 1)."""

    hidden_dim: int = 192
    encoder_depth: int = 3
    decoder_depth: int = 3
    num_heads: int = 6
    agent_num: int = 32
    time_len: int = 21
    agent_state_dim: int = 11
    static_objects_num: int = 5
    static_objects_state_dim: int = 10
    lane_num: int = 70
    lane_len: int = 20
    lane_state_dim: int = 12
    route_num: int = 25
    route_len: int = 20
    route_state_dim: int = 12
    future_len: int = 80
    predicted_neighbor_num: int = 10
    encoder_drop_path_rate: float = 0.1
    decoder_drop_path_rate: float = 0.1
    alpha_planning_loss: float = 1.0


def state_normalize(x: torch.Tensor) -> torch.Tensor:
    """``utils/normalizer.py:StateNormalizer.__call__`` on (x, y, cos, sin) futures; no padding rule."""
    return (x - torch.tensor(STATE_MEAN)) / torch.tensor(STATE_STD)


def state_inverse(x: torch.Tensor) -> torch.Tensor:
    """``StateNormalizer.inverse``: model space -> metres."""
    return x * torch.tensor(STATE_STD) + torch.tensor(STATE_MEAN)


def _all_zero(x: torch.Tensor) -> torch.Tensor:
    """The reference's padding test, ``torch.sum(torch.ne(x, 0), dim=-1) == 0``."""
    return torch.sum(torch.ne(x, 0), dim=-1) == 0


# ---------------------------------------------------------------------------------------------------------------
# Layers (timm semantics written out)
# ---------------------------------------------------------------------------------------------------------------


def tanh_gelu() -> nn.Module:
    """``nn.GELU(approximate="tanh")``, the DiT ``mlp1`` / ``mlp2`` / ``final_layer.proj`` activation."""
    return nn.GELU(approximate="tanh")


class Mlp(nn.Module):
    """``timm.layers.Mlp``: fc1 -> act -> Dropout(drop) -> fc2 -> Dropout(drop).

    timm's ``norm`` slot is an ``nn.Identity`` for every Mlp of the reference and is left out.
    """

    def __init__(self, in_features: int, hidden_features: int, out_features: Optional[int] = None,
                 act_layer: Callable[[], nn.Module] = nn.GELU, drop: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = act_layer()
        self.drop1 = nn.Dropout(drop)
        self.fc2 = nn.Linear(hidden_features, out_features or in_features)
        self.drop2 = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop2(self.fc2(self.drop1(self.act(self.fc1(x)))))


class DropPath(nn.Module):
    """``timm.layers.DropPath``: drops a whole residual branch per sample, survivors scaled by 1 / (1 - p)."""

    def __init__(self, drop_prob: float):
        super().__init__()
        self.drop_prob = drop_prob

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.drop_prob == 0.0 or not self.training:
            return x
        keep_prob = 1.0 - self.drop_prob
        keep = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep_prob)
        return x * keep.div_(keep_prob)


class MixerBlock(nn.Module):
    """``model/module/mixer.py:MixerBlock``: token-mixing then channel-mixing Mlp, both residual.

    ``norm1`` feeds ``tokens_mlp`` and ``norm2`` feeds ``channels_mlp``; they are declared in the reference's order
    (norm1, channels_mlp, norm2, tokens_mlp) so that ``state_dict()`` lists the keys as it does. The reference's
    ``drop_path_rate`` argument is plain Mlp dropout.
    """

    def __init__(self, tokens_mlp_dim: int, channels_mlp_dim: int, drop_path_rate: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(channels_mlp_dim)
        self.channels_mlp = Mlp(channels_mlp_dim, channels_mlp_dim, drop=drop_path_rate)
        self.norm2 = nn.LayerNorm(channels_mlp_dim)
        self.tokens_mlp = Mlp(tokens_mlp_dim, tokens_mlp_dim, drop=drop_path_rate)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.tokens_mlp(self.norm1(x).permute(0, 2, 1)).permute(0, 2, 1)
        x = x + y
        return x + self.channels_mlp(self.norm2(x))


def _mix_and_pool(x: torch.Tensor, channel_pre_project: nn.Module, token_pre_project: nn.Module,
                  blocks) -> torch.Tensor:
    """The item stem of the agent, lane and route encoders: [N, points, F] -> [N, C] (token mean)."""
    x = channel_pre_project(x)
    x = token_pre_project(x.permute(0, 2, 1)).permute(0, 2, 1)
    for block in blocks:
        x = block(x)
    return torch.mean(x, dim=1)


# ---------------------------------------------------------------------------------------------------------------
# Encoder (model/module/encoder.py)
# ---------------------------------------------------------------------------------------------------------------


class AgentFusionEncoder(nn.Module):
    """``encoder.py:AgentFusionEncoder``: neighbour histories [B, N, T, 11] -> tokens [B, N, D].

    Returns (features with zero rows for invalid agents, invalid mask [B, N], position feature [B, N, 7] =
    current [x, y, cos, sin, 1, 0, 0]). Only valid agents run through the Mlps (boolean indexing, as the reference).
    """

    def __init__(self, time_len: int, drop_path_rate: float, hidden_dim: int, depth: int,
                 tokens_mlp_dim: int = 64, channels_mlp_dim: int = 128):
        super().__init__()
        self.type_emb = nn.Linear(3, channels_mlp_dim)
        self.channel_pre_project = Mlp(8 + 1, channels_mlp_dim, channels_mlp_dim)
        self.token_pre_project = Mlp(time_len, tokens_mlp_dim, tokens_mlp_dim)
        self.blocks = nn.ModuleList([MixerBlock(tokens_mlp_dim, channels_mlp_dim, drop_path_rate)
                                     for _ in range(depth)])
        self.norm = nn.LayerNorm(channels_mlp_dim)
        self.emb_project = Mlp(channels_mlp_dim, hidden_dim, hidden_dim, drop=drop_path_rate)

    def forward(self, x: torch.Tensor):
        neighbor_type = x[:, :, -1, 8:]
        x = x[..., :8]
        pos = x[:, :, -1, :7].clone()
        pos[..., -3:] = 0.0
        pos[..., -3] = 1.0
        b, p, v, _ = x.shape
        mask_v = _all_zero(x)
        mask_p = torch.sum(~mask_v, dim=-1) == 0
        x = torch.cat([x, (~mask_v).float().unsqueeze(-1)], dim=-1).view(b * p, v, -1)
        valid = ~mask_p.view(-1)
        x = _mix_and_pool(x[valid], self.channel_pre_project, self.token_pre_project, self.blocks)
        x = x + self.type_emb(neighbor_type.reshape(b * p, -1)[valid])
        x = self.emb_project(self.norm(x))
        result = torch.zeros((b * p, x.shape[-1]), device=x.device)
        result[valid] = x
        return result.view(b, p, -1), mask_p.reshape(b, -1), pos.view(b, p, -1)


class StaticFusionEncoder(nn.Module):
    """``encoder.py:StaticFusionEncoder``: static objects [B, S, 10] -> tokens [B, S, D] via ``projection``.

    Returns (features, invalid mask, position feature [x, y, cos, sin, 0, 1, 0]).
    """

    def __init__(self, dim: int, drop_path_rate: float, hidden_dim: int):
        super().__init__()
        self._hidden_dim = hidden_dim
        self.projection = Mlp(dim, hidden_dim, hidden_dim, drop=drop_path_rate)

    def forward(self, x: torch.Tensor):
        b, p, _ = x.shape
        pos = x[:, :, :7].clone()
        pos[..., -3:] = 0.0
        pos[..., -2] = 1.0
        result = torch.zeros((b * p, self._hidden_dim), device=x.device)
        mask_p = _all_zero(x[..., :10])
        valid = ~mask_p.view(-1)
        if valid.sum() > 0:
            result[valid] = self.projection(x.view(b * p, -1)[valid])
        return result.view(b, p, -1), mask_p.view(b, p), pos.view(b, p, -1)


class LaneFusionEncoder(nn.Module):
    """``encoder.py:LaneFusionEncoder``: lanes [B, L, V, 12] + speed limits -> tokens [B, L, D].

    Traffic light from point 0; speed: ``speed_limit_emb`` of the normalised limit where the lane has one, else the
    learned ``unknown_speed_emb`` row. Returns (features, invalid mask, position feature from point V / 2:
    [x, y, cos psi, sin psi, 0, 0, 1], psi = atan2(dy, dx)).
    """

    def __init__(self, lane_len: int, drop_path_rate: float, hidden_dim: int, depth: int,
                 tokens_mlp_dim: int = 64, channels_mlp_dim: int = 128):
        super().__init__()
        self._lane_len = lane_len
        self._channel = channels_mlp_dim
        self.speed_limit_emb = nn.Linear(1, channels_mlp_dim)
        self.unknown_speed_emb = nn.Embedding(1, channels_mlp_dim)
        self.traffic_emb = nn.Linear(4, channels_mlp_dim)
        self.channel_pre_project = Mlp(8, channels_mlp_dim, channels_mlp_dim)
        self.token_pre_project = Mlp(lane_len, tokens_mlp_dim, tokens_mlp_dim)
        self.blocks = nn.ModuleList([MixerBlock(tokens_mlp_dim, channels_mlp_dim, drop_path_rate)
                                     for _ in range(depth)])
        self.norm = nn.LayerNorm(channels_mlp_dim)
        self.emb_project = Mlp(channels_mlp_dim, hidden_dim, hidden_dim, drop=drop_path_rate)

    def forward(self, x: torch.Tensor, speed_limit: torch.Tensor, has_speed_limit: torch.Tensor):
        traffic = x[:, :, 0, 8:]
        x = x[..., :8]
        pos = x[:, :, int(self._lane_len / 2), :7].clone()
        heading = torch.atan2(pos[..., 3], pos[..., 2])
        pos[..., 2] = torch.cos(heading)
        pos[..., 3] = torch.sin(heading)
        pos[..., -3:] = 0.0
        pos[..., -1] = 1.0
        b, p, v, _ = x.shape
        mask_v = _all_zero(x)
        mask_p = torch.sum(~mask_v, dim=-1) == 0
        valid = ~mask_p.view(-1)
        x = _mix_and_pool(x.view(b * p, v, -1)[valid], self.channel_pre_project, self.token_pre_project,
                          self.blocks)

        has_speed_limit = has_speed_limit.view(b * p, 1)[valid].squeeze(-1)
        speed_limit = speed_limit.view(b * p, 1)[valid].squeeze(-1)
        speed_embedding = torch.zeros((speed_limit.shape[0], self._channel), device=x.device)
        if has_speed_limit.sum() > 0:
            speed_embedding[has_speed_limit] = self.speed_limit_emb(speed_limit[has_speed_limit].unsqueeze(-1))
        if (~has_speed_limit).sum() > 0:
            speed_embedding[~has_speed_limit] = self.unknown_speed_emb.weight.expand(
                (~has_speed_limit).sum().item(), -1)
        traffic_embedding = self.traffic_emb(traffic.reshape(b * p, -1)[valid])
        x = x + speed_embedding + traffic_embedding
        x = self.emb_project(self.norm(x))
        result = torch.zeros((b * p, x.shape[-1]), device=x.device)
        result[valid] = x
        return result.view(b, p, -1), mask_p.reshape(b, -1), pos.view(b, p, -1)


class SelfAttentionBlock(nn.Module):
    """``encoder.py:SelfAttentionBlock``: x += DropPath(MHA(LN1(x), x, x)); x += DropPath(Mlp(LN2(x))).

    Only the query is layer-normed: key and value are the raw x.
    """

    def __init__(self, dim: int, heads: int, dropout: float, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, dropout, batch_first=True)
        self.drop_path = DropPath(dropout) if dropout > 0.0 else nn.Identity()
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), drop=dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x), x, x, key_padding_mask=mask)[0])
        return x + self.drop_path(self.mlp(self.norm2(x)))


class FusionEncoder(nn.Module):
    """``encoder.py:FusionEncoder``: SelfAttentionBlocks over all scene tokens, then a LayerNorm.

    Invalid tokens are masked as keys only; token 0 is forced valid so no attention row is fully masked.
    """

    def __init__(self, hidden_dim: int, num_heads: int, drop_path_rate: float, depth: int):
        super().__init__()
        self.blocks = nn.ModuleList([SelfAttentionBlock(hidden_dim, num_heads, drop_path_rate)
                                     for _ in range(depth)])
        self.norm = nn.LayerNorm(hidden_dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        mask[:, 0] = False
        for block in self.blocks:
            x = block(x, mask)
        return self.norm(x)


class Encoder(nn.Module):
    """``encoder.py:Encoder``: the three item encoders, ``pos_emb`` on valid tokens, the fusion transformer.

    ``encoder_depth`` sets both the mixer stacks and the fusion depth, as in the reference.
    """

    def __init__(self, config: ReferenceConfig):
        super().__init__()
        self.hidden_dim = config.hidden_dim
        self.token_num = config.agent_num + config.static_objects_num + config.lane_num
        rate = config.encoder_drop_path_rate
        self.neighbor_encoder = AgentFusionEncoder(config.time_len, rate, config.hidden_dim, config.encoder_depth)
        self.static_encoder = StaticFusionEncoder(config.static_objects_state_dim, rate, config.hidden_dim)
        self.lane_encoder = LaneFusionEncoder(config.lane_len, rate, config.hidden_dim, config.encoder_depth)
        self.fusion = FusionEncoder(config.hidden_dim, config.num_heads, rate, config.encoder_depth)
        self.pos_emb = nn.Linear(7, config.hidden_dim)

    def forward(self, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        b = inputs["neighbor_agents_past"].shape[0]
        neighbors, neighbors_mask, neighbor_pos = self.neighbor_encoder(inputs["neighbor_agents_past"])
        static, static_mask, static_pos = self.static_encoder(inputs["static_objects"])
        lanes, lanes_mask, lane_pos = self.lane_encoder(inputs["lanes"], inputs["lanes_speed_limit"],
                                                        inputs["lanes_has_speed_limit"])
        tokens = torch.cat([neighbors, static, lanes], dim=1)
        pos = torch.cat([neighbor_pos, static_pos, lane_pos], dim=1).view(b * self.token_num, -1)
        mask = torch.cat([neighbors_mask, static_mask, lanes_mask], dim=1).view(-1)
        # pos_emb only on valid tokens: invalid ones enter the fusion as exact zeros, not as pos_emb's bias.
        pos_result = torch.zeros((b * self.token_num, self.hidden_dim), device=tokens.device)
        pos_result[~mask] = self.pos_emb(pos[~mask])
        tokens = tokens + pos_result.view(b, self.token_num, -1)
        return {"encoding": self.fusion(tokens, mask.view(b, self.token_num))}


# ---------------------------------------------------------------------------------------------------------------
# Decoder (model/module/decoder.py, dit.py)
# ---------------------------------------------------------------------------------------------------------------


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``dit.py:modulate``."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class TimestepEmbedder(nn.Module):
    """``dit.py:TimestepEmbedder``: [cos, sin](t f_i) of the raw continuous t -> Linear -> SiLU -> Linear."""

    def __init__(self, hidden_size: int, frequency_embedding_size: int = 256):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(frequency_embedding_size, hidden_size), nn.SiLU(),
                                 nn.Linear(hidden_size, hidden_size))
        self.frequency_embedding_size = frequency_embedding_size

    @staticmethod
    def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000) -> torch.Tensor:
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(start=0, end=half, dtype=torch.float32) / half)
        args = t[:, None].float() * freqs[None].to(t.device)
        return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.timestep_embedding(t, self.frequency_embedding_size))


class RouteEncoder(nn.Module):
    """``decoder.py:RouteEncoder``: route lanes [B, R, V, 12] -> [B, D].

    All R x V points (channels 0..3) form one sequence with padded points NOT masked; only scenes without any route
    point skip the network and get zeros.
    """

    def __init__(self, route_num: int, lane_len: int, drop_path_rate: float, hidden_dim: int,
                 tokens_mlp_dim: int = 32, channels_mlp_dim: int = 64):
        super().__init__()
        self.channel_pre_project = Mlp(4, channels_mlp_dim, channels_mlp_dim)
        # The reference sizes this from lane_len, not route_len (both 20).
        self.token_pre_project = Mlp(route_num * lane_len, tokens_mlp_dim, tokens_mlp_dim)
        self.Mixer = MixerBlock(tokens_mlp_dim, channels_mlp_dim, drop_path_rate)
        self.norm = nn.LayerNorm(channels_mlp_dim)
        self.emb_project = Mlp(channels_mlp_dim, hidden_dim, hidden_dim, drop=drop_path_rate)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x[..., :4]
        b, p, v, _ = x.shape
        mask_v = _all_zero(x)
        mask_p = torch.sum(~mask_v, dim=-1) == 0
        mask_b = torch.sum(~mask_p, dim=-1) == 0
        valid = ~mask_b.view(-1)
        x = _mix_and_pool(x.reshape(b, p * v, -1)[valid], self.channel_pre_project, self.token_pre_project,
                          [self.Mixer])
        x = self.emb_project(self.norm(x))
        result = torch.zeros((b, x.shape[-1]), device=x.device)
        result[valid] = x
        return result.view(b, -1)


class DiTBlock(nn.Module):
    """``dit.py:DiTBlock``: adaLN-Zero gated self-attention and MLP, then cross-attention and a second MLP.

    The cross-attention (over all encoder tokens, no mask) and ``mlp2`` have NO residual, as in the released code
    (the papers write residuals there). Attention dropout on ``attn`` and ``cross_attn`` only.
    """

    def __init__(self, dim: int, heads: int, dropout: float, mlp_ratio: float = 4.0):
        super().__init__()
        mlp_hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp1 = Mlp(dim, mlp_hidden, act_layer=tanh_gelu)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        self.norm3 = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout, batch_first=True)
        self.norm4 = nn.LayerNorm(dim)
        self.mlp2 = Mlp(dim, mlp_hidden, act_layer=tanh_gelu)

    def forward(self, x: torch.Tensor, cross_c: torch.Tensor, y: torch.Tensor,
                attn_mask: torch.Tensor) -> torch.Tensor:
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = self.adaLN_modulation(y).chunk(6, dim=1)
        # One tensor as query, key and value: that is what lets PyTorch take the MHA fast path in eval mode.
        h = modulate(self.norm1(x), shift_msa, scale_msa)
        x = x + gate_msa.unsqueeze(1) * self.attn(h, h, h, key_padding_mask=attn_mask)[0]
        x = x + gate_mlp.unsqueeze(1) * self.mlp1(modulate(self.norm2(x), shift_mlp, scale_mlp))
        x = self.cross_attn(self.norm3(x), cross_c, cross_c)[0]
        return self.mlp2(self.norm4(x))


class FinalLayer(nn.Module):
    """``dit.py:FinalLayer``: adaLN-modulated ``norm_final``, then LN -> Linear(D, 4D) -> tanh-GELU -> LN -> Linear."""

    def __init__(self, hidden_size: int, output_size: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(hidden_size)
        self.proj = nn.Sequential(
            nn.LayerNorm(hidden_size),
            nn.Linear(hidden_size, hidden_size * 4),
            tanh_gelu(),
            nn.LayerNorm(hidden_size * 4),
            nn.Linear(hidden_size * 4, output_size),
        )
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_size, 2 * hidden_size))

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN_modulation(y).chunk(2, dim=1)
        return self.proj(modulate(self.norm_final(x), shift, scale))


class DiT(nn.Module):
    """``dit.py:DiT`` (``x_start`` model): trajectory tokens [B, P, (1 + T) x 4] -> x0 prediction, same shape.

    The condition y = RouteEncoder(route) + TimestepEmbedder(t) acts only through adaLN; the ego token is never
    masked in self-attention. The route encoder runs inside every call, as in the reference.
    """

    def __init__(self, route_encoder: RouteEncoder, depth: int, output_dim: int, hidden_dim: int, heads: int,
                 dropout: float, mlp_ratio: float = 4.0):
        super().__init__()
        self.route_encoder = route_encoder
        self.agent_embedding = nn.Embedding(2, hidden_dim)
        self.preproj = Mlp(output_dim, 512, hidden_dim)
        self.t_embedder = TimestepEmbedder(hidden_dim)
        self.blocks = nn.ModuleList([DiTBlock(hidden_dim, heads, dropout, mlp_ratio) for _ in range(depth)])
        self.final_layer = FinalLayer(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cross_c: torch.Tensor, route_lanes: torch.Tensor,
                neighbor_current_mask: torch.Tensor) -> torch.Tensor:
        b, p, _ = x.shape
        x = self.preproj(x)
        embedding = torch.cat([self.agent_embedding.weight[0][None, :],
                               self.agent_embedding.weight[1][None, :].expand(p - 1, -1)], dim=0)
        x = x + embedding[None, :, :].expand(b, -1, -1)
        y = self.route_encoder(route_lanes)
        y = y + self.t_embedder(t)
        attn_mask = torch.zeros((b, p), dtype=torch.bool, device=x.device)
        attn_mask[:, 1:] = neighbor_current_mask
        for block in self.blocks:
            x = block(x, cross_c, y, attn_mask)
        return self.final_layer(x, y)


def current_states_and_mask(inputs: Mapping[str, torch.Tensor], predicted_neighbor_num: int):
    """``Decoder.forward``'s preamble: current states [B, P, 4] (ego, first neighbours) and the neighbour mask."""
    ego_current = inputs["ego_current_state"][:, None, :4]
    neighbors_current = inputs["neighbor_agents_past"][:, :predicted_neighbor_num, -1, :4]
    return torch.cat([ego_current, neighbors_current], dim=1), _all_zero(neighbors_current[..., :4])


class Decoder(nn.Module):
    """``decoder.py:Decoder``: in training the x0 prediction of ``inputs['sampled_trajectories']`` at
    ``inputs['diffusion_time']`` (``{'score': [B, P, 1 + T, 4]}``); in eval a DPM-Solver++ plan from
    x_T = [current state, 0.5 N(0, I)] (``{'prediction': [B, P, T, 4]}``, metres).

    Args of ``forward``: ``noise`` replaces the [B, P, T, 4] ``torch.randn`` draw of x_T (to replay a recorded one).
    """

    def __init__(self, config: ReferenceConfig):
        super().__init__()
        self._predicted_neighbor_num = config.predicted_neighbor_num
        self._future_len = config.future_len
        self._sde = NoiseScheduleVP()
        self.dit = DiT(
            route_encoder=RouteEncoder(config.route_num, config.lane_len, config.encoder_drop_path_rate,
                                       config.hidden_dim),
            depth=config.decoder_depth,
            output_dim=(config.future_len + 1) * 4,
            hidden_dim=config.hidden_dim,
            heads=config.num_heads,
            dropout=config.decoder_drop_path_rate,
        )

    def forward(self, encoder_outputs: Mapping[str, torch.Tensor], inputs: Mapping[str, torch.Tensor],
                noise: Optional[torch.Tensor] = None) -> dict[str, torch.Tensor]:
        current_states, neighbor_current_mask = current_states_and_mask(inputs, self._predicted_neighbor_num)
        b, p, _ = current_states.shape
        encoding = encoder_outputs["encoding"]
        route_lanes = inputs["route_lanes"]
        if self.training:
            x = inputs["sampled_trajectories"].reshape(b, p, -1)
            score = self.dit(x, inputs["diffusion_time"], encoding, route_lanes, neighbor_current_mask)
            return {"score": score.reshape(b, p, -1, 4)}
        if noise is None:
            noise = torch.randn(b, p, self._future_len, 4)
        x_T = torch.cat([current_states[:, :, None], noise.to(current_states.device) * 0.5], dim=2).reshape(b, p, -1)

        def initial_state_constraint(xt, t, step):
            xt = xt.reshape(b, p, -1, 4)
            xt[:, :, 0, :] = current_states
            return xt.reshape(b, p, -1)

        x0 = dpm_sampler(self.dit, x_T, self._sde, initial_state_constraint,
                         {"cross_c": encoding, "route_lanes": route_lanes,
                          "neighbor_current_mask": neighbor_current_mask})
        return {"prediction": state_inverse(x0.reshape(b, p, -1, 4))[:, :, 1:]}


def _basic_init(module: nn.Module) -> None:
    """``initialize_weights._basic_init``: xavier-uniform Linear, zero bias, unit LayerNorm, N(0, 0.02) Embedding."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.constant_(module.bias, 0)
    elif isinstance(module, nn.LayerNorm):
        nn.init.constant_(module.bias, 0)
        nn.init.constant_(module.weight, 1.0)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)


class DiffusionPlannerEncoder(nn.Module):
    """``model/diffusion_planner.py:Diffusion_Planner_Encoder`` (the wrapper that owns the reference init)."""

    def __init__(self, config: ReferenceConfig):
        super().__init__()
        self.encoder = Encoder(config)
        self.apply(_basic_init)
        for linear in (self.encoder.pos_emb, self.encoder.neighbor_encoder.type_emb,
                       self.encoder.lane_encoder.speed_limit_emb, self.encoder.lane_encoder.traffic_emb):
            nn.init.normal_(linear.weight, std=0.02)

    def forward(self, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.encoder(inputs)


class DiffusionPlannerDecoder(nn.Module):
    """``model/diffusion_planner.py:Diffusion_Planner_Decoder``, with adaLN-Zero init (a fresh model predicts 0)."""

    def __init__(self, config: ReferenceConfig):
        super().__init__()
        self.decoder = Decoder(config)
        self.apply(_basic_init)
        dit = self.decoder.dit
        nn.init.normal_(dit.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(dit.t_embedder.mlp[2].weight, std=0.02)
        zero = [block.adaLN_modulation[-1] for block in dit.blocks]
        zero += [dit.final_layer.adaLN_modulation[-1], dit.final_layer.proj[-1]]
        for linear in zero:
            nn.init.constant_(linear.weight, 0)
            nn.init.constant_(linear.bias, 0)

    def forward(self, encoder_outputs, inputs, noise: Optional[torch.Tensor] = None):
        return self.decoder(encoder_outputs, inputs, noise)


class DiffusionPlanner(nn.Module):
    """``model/diffusion_planner.py:Diffusion_Planner``: ``forward(inputs)`` -> (encoder outputs, decoder outputs)."""

    def __init__(self, config: ReferenceConfig = ReferenceConfig()):
        super().__init__()
        self.config = config
        self.encoder = DiffusionPlannerEncoder(config)
        self.decoder = DiffusionPlannerDecoder(config)

    @property
    def sde(self) -> "NoiseScheduleVP":
        return self.decoder.decoder._sde

    def forward(self, inputs: Mapping[str, torch.Tensor], noise: Optional[torch.Tensor] = None):
        encoder_outputs = self.encoder(inputs)
        return encoder_outputs, self.decoder(encoder_outputs, inputs, noise)


# ---------------------------------------------------------------------------------------------------------------
# VP-SDE, loss and sampler (model/diffusion_utils/)
# ---------------------------------------------------------------------------------------------------------------


class NoiseScheduleVP:
    """Linear VP schedule, beta(t) = 0.1 + 19.9 t: ``dpm_solver_pytorch.NoiseScheduleVP('linear')``, whose formulas
    ``sde.py:VPSDE_linear.marginal_prob`` shares (section 10)."""

    def __init__(self, beta_0: float = 0.1, beta_1: float = 20.0, total_N: int = 1000):
        self.beta_0, self.beta_1 = beta_0, beta_1
        self.T = 1.0
        self.total_N = total_N

    def marginal_log_mean_coeff(self, t: torch.Tensor) -> torch.Tensor:
        return -0.25 * t**2 * (self.beta_1 - self.beta_0) - 0.5 * t * self.beta_0

    def marginal_alpha(self, t: torch.Tensor) -> torch.Tensor:
        return torch.exp(self.marginal_log_mean_coeff(t))

    def marginal_std(self, t: torch.Tensor) -> torch.Tensor:
        return torch.sqrt(1.0 - torch.exp(2.0 * self.marginal_log_mean_coeff(t)))

    def marginal_lambda(self, t: torch.Tensor) -> torch.Tensor:
        log_mean_coeff = self.marginal_log_mean_coeff(t)
        return log_mean_coeff - 0.5 * torch.log(1.0 - torch.exp(2.0 * log_mean_coeff))

    def inverse_lambda(self, lamb: torch.Tensor) -> torch.Tensor:
        tmp = 2.0 * (self.beta_1 - self.beta_0) * torch.logaddexp(-2.0 * lamb, torch.zeros((1,)).to(lamb))
        delta = self.beta_0**2 + tmp
        return tmp / (torch.sqrt(delta) + self.beta_0) / (self.beta_1 - self.beta_0)

    def marginal_prob(self, x: torch.Tensor, t: torch.Tensor):
        """``VPSDE_linear.marginal_prob``: (alpha_t x, sigma_t) with t [B]."""
        log_mean_coeff = self.marginal_log_mean_coeff(t)
        mean = torch.exp(log_mean_coeff).view(-1, *([1] * (x.dim() - 1))) * x
        return mean, torch.sqrt(1.0 - torch.exp(2.0 * log_mean_coeff))


def prepare_futures(ego_agent_future: torch.Tensor, neighbor_agents_future: torch.Tensor,
                    predicted_neighbor_num: int):
    """``train_epoch.py``'s target preparation (without StatePerturbation): the loader's first neighbours, heading
    -> (cos, sin), neighbour steps whose raw (x, y, heading) are all zero masked and zeroed.

    Returns (ego future [B, T, 4], neighbour futures [B, Pn, T, 4], neighbour future mask [B, Pn, T], True = invalid).
    """
    def cos_sin(future):
        return torch.cat([future[..., :2], torch.stack([future[..., 2].cos(), future[..., 2].sin()], dim=-1)], dim=-1)

    neighbors = neighbor_agents_future[:, :predicted_neighbor_num]
    mask = _all_zero(neighbors[..., :3])
    neighbors_future = cos_sin(neighbors)
    neighbors_future[mask] = 0.0
    return cos_sin(ego_agent_future), neighbors_future, mask


def diffusion_loss(model: DiffusionPlanner, inputs: Mapping[str, torch.Tensor], ego_future: torch.Tensor,
                   neighbors_future: torch.Tensor, neighbor_future_mask: torch.Tensor,
                   t: Optional[torch.Tensor] = None, z: Optional[torch.Tensor] = None,
                   eps: float = 1e-3) -> dict[str, torch.Tensor]:
    """``loss.py:diffusion_loss_func`` (``x_start``) plus ``train_epoch.py``'s total: L = L_neighbor + alpha L_ego.

    t ~ U(eps, 1) per sample and z ~ N(0, I) unless given; only the future is noised (index 0 stays clean);
    L_ego is the mean squared x0 error over the ego's steps, L_neighbor over valid neighbour steps (0 if none).
    The model runs with its own train / eval flags; the Decoder must be in training mode.

    Returns {'ego_planning_loss', 'neighbor_prediction_loss', 'loss'} scalars and 'score' (x0 prediction).
    """
    neighbors_future_valid = ~neighbor_future_mask
    b, pn, _, _ = neighbors_future.shape
    current_states, neighbor_current_mask = current_states_and_mask(inputs, pn)
    neighbor_mask = torch.concat((neighbor_current_mask.unsqueeze(-1), neighbor_future_mask), dim=-1)
    gt_future = torch.cat([ego_future[:, None, :, :], neighbors_future], dim=1)

    if t is None:
        t = torch.rand(b, device=gt_future.device) * (1 - eps) + eps
    if z is None:
        z = torch.randn_like(gt_future, device=gt_future.device)
    all_gt = torch.cat([current_states[:, :, None, :], state_normalize(gt_future)], dim=2)
    all_gt[:, 1:][neighbor_mask] = 0.0

    mean, std = model.sde.marginal_prob(all_gt[..., 1:, :], t)
    std = std.view(-1, *([1] * (all_gt[..., 1:, :].dim() - 1)))
    x_t = torch.cat([all_gt[:, :, :1, :], mean + std * z], dim=2)

    _, decoder_output = model({**inputs, "sampled_trajectories": x_t, "diffusion_time": t})
    score = decoder_output["score"][:, :, 1:, :]
    dpm_loss = torch.sum((score - all_gt[:, :, 1:, :]) ** 2, dim=-1)
    losses = {"ego_planning_loss": dpm_loss[:, 0, :].mean()}
    masked_prediction_loss = dpm_loss[:, 1:, :][neighbors_future_valid]
    if masked_prediction_loss.numel() > 0:
        losses["neighbor_prediction_loss"] = masked_prediction_loss.mean()
    else:
        losses["neighbor_prediction_loss"] = torch.tensor(0.0, device=masked_prediction_loss.device)
    losses["loss"] = (losses["neighbor_prediction_loss"]
                      + model.config.alpha_planning_loss * losses["ego_planning_loss"])
    losses["score"] = decoder_output["score"]
    return losses


def dpm_sampler(dit: DiT, x_T: torch.Tensor, schedule: NoiseScheduleVP,
                correcting_xt_fn: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor],
                model_kwargs: Mapping[str, torch.Tensor], steps: int = 10) -> torch.Tensor:
    """``sampling.py:dpm_sampler`` with the vendored DPM-Solver: ``model_wrapper(model_type='x_start')`` and
    ``DPM_Solver(algorithm_type='dpmsolver++').sample(steps=10, order=2, skip_type='logSNR', method='multistep',
    denoise_to_zero=True)``, t from 1 to 1 / total_N, ``correcting_xt_fn`` after every step and after the final
    denoise. 11 network evaluations; no gradients.

    The x0 prediction takes the reference's round trip x0 -> noise -> x0 (the wrapper's noise
    (x - alpha x0) / sigma, then ``data_prediction_fn``'s (x - sigma noise) / alpha), float32 rounding included.
    """
    def data_prediction(x, t):
        t_input = t.expand(x.shape[0])
        output = dit(x, t_input, **model_kwargs)
        shape = (-1,) + (1,) * (x.dim() - 1)
        noise = ((x - schedule.marginal_alpha(t_input).view(shape) * output)
                 / schedule.marginal_std(t_input).view(shape))
        return (x - schedule.marginal_std(t) * noise) / schedule.marginal_alpha(t)

    def update(x, model_prev_list, t_prev_list, t):
        """``multistep_dpm_solver_{first,second}_update`` (dpmsolver++, solver_type 'dpmsolver')."""
        lambda_prev_0, lambda_t = schedule.marginal_lambda(t_prev_list[-1]), schedule.marginal_lambda(t)
        sigma_prev_0, sigma_t = schedule.marginal_std(t_prev_list[-1]), schedule.marginal_std(t)
        alpha_t = torch.exp(schedule.marginal_log_mean_coeff(t))
        h = lambda_t - lambda_prev_0
        phi_1 = torch.expm1(-h)
        if len(model_prev_list) == 1:
            return sigma_t / sigma_prev_0 * x - alpha_t * phi_1 * model_prev_list[-1]
        r0 = (lambda_prev_0 - schedule.marginal_lambda(t_prev_list[-2])) / h
        d1_0 = (1.0 / r0) * (model_prev_list[-1] - model_prev_list[-2])
        return ((sigma_t / sigma_prev_0) * x - (alpha_t * phi_1) * model_prev_list[-1]
                - 0.5 * (alpha_t * phi_1) * d1_0)

    with torch.no_grad():
        t_0 = 1.0 / schedule.total_N
        lambda_T = schedule.marginal_lambda(torch.tensor(schedule.T))
        lambda_0 = schedule.marginal_lambda(torch.tensor(t_0))
        timesteps = schedule.inverse_lambda(torch.linspace(lambda_T.item(), lambda_0.item(), steps + 1))
        x = x_T
        t_prev_list = [timesteps[0]]
        model_prev_list = [data_prediction(x, timesteps[0])]
        x = correcting_xt_fn(x, timesteps[0], 0)
        for step in range(1, steps + 1):
            t = timesteps[step]
            x = update(x, model_prev_list, t_prev_list, t)
            x = correcting_xt_fn(x, t, step)
            t_prev_list = (t_prev_list + [t])[-2:]
            # The reference does not evaluate the model after the last step: denoise_to_zero does, at exactly t_0.
            if step < steps:
                model_prev_list = (model_prev_list + [data_prediction(x, t)])[-2:]
        t = torch.ones((1,)) * t_0
        return correcting_xt_fn(data_prediction(x, t), t, steps + 1)


def plan(model: DiffusionPlanner, inputs: Mapping[str, torch.Tensor],
         noise: Optional[torch.Tensor] = None) -> torch.Tensor:
    """One reference plan, as ``planner.py`` calls the model: eval mode, no gradients, the encoder once and the 11
    denoiser calls of the sampler. Returns [B, P, T, 4] (x, y, cos, sin) in metres, ego frame."""
    model.eval()
    with torch.no_grad():
        return model(inputs, noise)[1]["prediction"]


# ---------------------------------------------------------------------------------------------------------------
# Training iteration (train_epoch.py)
# ---------------------------------------------------------------------------------------------------------------


class ModelEma:
    """``timm.utils.ModelEma``: a deep copy in eval mode, ema = decay ema + (1 - decay) value for every
    ``state_dict()`` entry after each optimiser step."""

    def __init__(self, model: nn.Module, decay: float = 0.999):
        self.ema = copy.deepcopy(model)
        self.ema.eval()
        self.decay = decay
        for p in self.ema.parameters():
            p.requires_grad_(False)

    def update(self, model: nn.Module) -> None:
        with torch.no_grad():
            msd = model.state_dict()
            for k, ema_v in self.ema.state_dict().items():
                ema_v.copy_(ema_v * self.decay + (1.0 - self.decay) * msd[k].detach())


class ReferenceTrainer:
    """One ``train_epoch.py`` iteration per :meth:`step`: train mode (dropout, attention dropout and DropPath at
    p = 0.1), target preparation, forward + loss, backward, ``clip_grad_norm_(5)``, ``AdamW(lr 5e-4, weight decay
    0.01)``, EMA 0.999. The per-epoch lr warm-up and the StatePerturbation augmentation are not part of it."""

    def __init__(self, model: DiffusionPlanner, lr: float = 5e-4, weight_decay: float = 0.01,
                 ema_decay: float = 0.999, clip_norm: float = 5.0):
        self.model = model
        self.clip_norm = clip_norm
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
        self.model_ema = ModelEma(model, ema_decay)

    def step(self, inputs: Mapping[str, torch.Tensor], ego_agent_future: torch.Tensor,
             neighbor_agents_future: torch.Tensor) -> dict[str, float]:
        """Inputs normalised; futures raw [B, T, 3] / [B, N, T, 3] (x, y, heading). Returns the loss terms."""
        self.model.train()
        futures = prepare_futures(ego_agent_future, neighbor_agents_future, self.model.config.predicted_neighbor_num)
        self.optimizer.zero_grad()
        losses = diffusion_loss(self.model, inputs, *futures)
        losses["loss"].backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), self.clip_norm)
        self.optimizer.step()
        self.model_ema.update(self.model)
        return {k: losses[k].item() for k in ("loss", "ego_planning_loss", "neighbor_prediction_loss")}


# ---------------------------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------------------------


def dense_inputs(config: ReferenceConfig, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Normalised inputs with every agent, static, lane and route slot valid, plus raw GT futures.

    Drawn as ``experiments.benchmark.dense_scene`` draws (uniform 0.5..20, every speed limit known, ego at
    (0, 0, 1, 0)), not the same numbers, then normalised as the reference's ObservationNormalizer does before the
    model sees it.
    """
    rng = np.random.default_rng(seed)
    c = config
    shapes = {
        "ego_current_state": (10,),
        "neighbor_agents_past": (c.agent_num, c.time_len, c.agent_state_dim),
        "static_objects": (c.static_objects_num, c.static_objects_state_dim),
        "lanes": (c.lane_num, c.lane_len, c.lane_state_dim),
        "lanes_speed_limit": (c.lane_num, 1),
        "route_lanes": (c.route_num, c.route_len, c.route_state_dim),
        "ego_agent_future": (c.future_len, 3),
        "neighbor_agents_future": (c.agent_num, c.future_len, 3),
    }
    raw = {k: rng.uniform(0.5, 20.0, (batch,) + s).astype(np.float32) for k, s in shapes.items()}
    raw["ego_current_state"][:, :4] = (0.0, 0.0, 1.0, 0.0)
    scene = normalize_observation(raw)  # the futures are not observation keys and stay raw
    scene["lanes_has_speed_limit"] = np.ones((batch, c.lane_num, 1), bool)
    return {k: torch.from_numpy(v) for k, v in scene.items()}


def jemalloc_loaded() -> bool:
    """Whether libjemalloc is mapped into this process (e.g. through ``LD_PRELOAD``)."""
    with open("/proc/self/maps") as maps:
        return "libjemalloc" in maps.read()


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def _environment(config: ReferenceConfig, model: nn.Module) -> dict:
    return {"torch": torch.__version__, "num_threads": torch.get_num_threads(), "jemalloc": jemalloc_loaded(),
            "num_params": count_params(model), "hidden_dim": config.hidden_dim,
            "encoder_depth": config.encoder_depth, "decoder_depth": config.decoder_depth,
            "num_heads": config.num_heads}


def time_train_step(hidden_dim: int = 192, encoder_depth: int = 3, decoder_depth: int = 3, num_heads: int = 6,
                    batch: int = 32, repeats: int = 10, seed: int = 0) -> dict:
    """Median wall time of one reference training iteration (:class:`ReferenceTrainer`), dropout on, every slot
    valid, the reference initialisation, after one warm-up step."""
    config = ReferenceConfig(hidden_dim=hidden_dim, encoder_depth=encoder_depth, decoder_depth=decoder_depth,
                             num_heads=num_heads)
    torch.manual_seed(seed)
    model = DiffusionPlanner(config)
    trainer = ReferenceTrainer(model)
    data = dense_inputs(config, batch, seed)
    futures = (data.pop("ego_agent_future"), data.pop("neighbor_agents_future"))
    step_ms = interleaved_median_ms({"train_step_ms": lambda _: trainer.step(data, *futures)},
                                    repeats)["train_step_ms"]
    return {"what": "train", "batch": batch, "train_step_ms": step_ms, "examples_per_sec": batch / step_ms * 1000.0,
            "dropout": True, "repeats": repeats, **_environment(config, model)}


def time_plan(hidden_dim: int = 192, encoder_depth: int = 3, decoder_depth: int = 3, num_heads: int = 6,
              batch: int = 1, repeats: int = 30, seed: int = 0) -> dict:
    """Median wall times (ms) of a reference plan (encoder + 11 DiT calls), of the encoder alone and of one DiT call,
    in eval mode under ``torch.no_grad()``, every slot valid, the reference initialisation, timed in turn call by
    call after one warm-up call each (``mdiff_jax.timing.interleaved_median_ms``)."""
    config = ReferenceConfig(hidden_dim=hidden_dim, encoder_depth=encoder_depth, decoder_depth=decoder_depth,
                             num_heads=num_heads)
    torch.manual_seed(seed)
    model = DiffusionPlanner(config)
    model.eval()
    data = dense_inputs(config, batch, seed)
    dit = model.decoder.decoder.dit
    with torch.no_grad():
        encoding = model.encoder(data)["encoding"]
        current_states, neighbor_mask = current_states_and_mask(data, config.predicted_neighbor_num)
        x_t = torch.cat([current_states[:, :, None], 0.5 * torch.randn(batch, current_states.shape[1],
                                                                       config.future_len, 4)], dim=2)
        x_t = x_t.reshape(batch, current_states.shape[1], -1)
    t = torch.full((batch,), 0.5)

    @torch.no_grad()
    def encoder(_):
        model.encoder(data)

    @torch.no_grad()
    def denoiser(_):
        dit(x_t, t, encoding, data["route_lanes"], neighbor_mask)

    medians = interleaved_median_ms({"plan_ms": lambda _: plan(model, data), "encoder_ms": encoder,
                                     "denoiser_ms": denoiser}, repeats)
    return {"what": "plan", "batch": batch, **medians, "num_solver_steps": 10, "network_evaluations": 11,
            "repeats": repeats, **_environment(config, model)}


def main(argv):
    del argv
    what, repeats, batch = flags.FLAGS.what, flags.FLAGS.repeats, flags.FLAGS.batch
    if what == "plan":
        result = time_plan(batch=batch or 1, repeats=repeats or 30)
    else:
        result = time_train_step(batch=batch or 32, repeats=repeats or 10)
    print(json.dumps(result))


if __name__ == "__main__":
    define_flags()
    app.run(main)
