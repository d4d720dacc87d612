"""The model as pure functions of an explicit parameter pytree: what the rest of the project calls.

Parameter layout (plain nested dicts)::

    {'encoder': {...},                          # model/module/encoder.py:Encoder
     'decoder': {'trunk': {...},                # dit.py:DiT without final_layer (route encoder, blocks, ...)
                 'heads': {'base': {...},       # one dit.py:FinalLayer per name in config.model.strategies,
                           'aggressive': {...}, # in strategy-id order
                           ...}}}

so an optimizer mask over one head is a tree of Python bools built from key paths.

Typical inference (one plan; ``mdiff_jax.planner.plan`` wraps it with the solver)::

    enc = encode(params, config, scene)                  # [B, 107, D] tokens + masks + current states
    cond = precompute_condition(params, config, enc, times=nfe_times)  # route encoding, cross-attention K/V and
                                                         # adaLN modulations at the 11 solver times, once per plan
    x0 = denoise(params, config, cond, x_t, t, strategy_id)   # 11 times, strategy_id traced

All functions are jittable; ``config`` is static (close over it, or pass an ``ml_collections.FrozenConfigDict`` as a
static argument). With ``train=True`` a ``rng`` must be given; it feeds the ``'dropout'`` collection. ``train=False``
is deterministic and exact w.r.t. the reference in eval mode. The network is an x_start (x0-prediction) model only.

Dropout keys become counter-hash keys (:func:`mdiff_jax.model.dropout_prng.dropout_key`); every layer is a plain
Flax one.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, Mapping, Optional, Union

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct, traverse_util

from mdiff_jax.data.scene import MODEL_INPUT_KEYS
from mdiff_jax.model import dit
from mdiff_jax.model.dit import DiTTrunk, FinalLayer
from mdiff_jax.model.dropout_prng import dropout_key
from mdiff_jax.model.encoder import Encoder

Params = Mapping[str, Any]

# Scene keys the model reads (normalised tensors in the npz layout, reference_architecture.md sections 8-9).
SCENE_KEYS = MODEL_INPUT_KEYS


@struct.dataclass
class EncoderOutput:
    """What the decoder needs from one batch of scenes (``Encoder.forward`` + ``Decoder.forward`` preamble).

    Attributes:
        encoding: [B, T, D] fusion-transformer output, T = agents + statics + lanes (107). Rows of invalid tokens
            are not zero, and the decoder attends to them.
        token_invalid: [B, T] bool, True = padded token (before the fusion's token-0 rule).
        current_states: [B, P, 4] normalised (x, y, cos, sin): ego, then the first P - 1 neighbours.
        neighbor_current_mask: [B, P - 1] bool, True = neighbour slot empty (current state all zero).
        route_lanes: [B, R, V, 12] normalised route lanes (the decoder's route encoder input).
        ego_state: [B, 10] normalised ``ego_current_state``; the decoder reads its velocity channels only with
            ``config.model.ego_status``.
    """

    encoding: jax.Array
    token_invalid: jax.Array
    current_states: jax.Array
    neighbor_current_mask: jax.Array
    route_lanes: jax.Array
    ego_state: jax.Array


@struct.dataclass
class DecoderCondition:
    """The x_t-independent part of denoiser calls, computed once per plan by :func:`precompute_condition`.

    Every array has the batch axis first (so a condition can be tiled along it, e.g. for one solver per head).

    Attributes:
        route_encoding: [B, D] RouteEncoder output (zero for scenes without a route), plus the ego-status
            embedding with ``config.model.ego_status``.
        cross_key_values: Per DiT block, the cross-attention keys [B, H, hd, T] and values [B, H, T, hd] of the
            encoder tokens.
        self_attn_mask: [B, P] bool, True = invalid agent (DiT self-attention key padding; the ego is never masked).
        current_states: [B, P, 4], as in :class:`EncoderOutput` (for the solver's current-state reset).
        step_times: Optional [B, S] diffusion times whose time-dependent part (time embedding, adaLN modulations)
            is precomputed; a call at exactly one of them looks it up instead of recomputing it.
        step_y: Optional [B, S, D] adaLN conditions y = route encoding + time embedding at ``step_times``.
        step_modulations: Optional tuple over blocks of [B, S, 6D] adaLN modulations at ``step_times``.
    """

    route_encoding: jax.Array
    cross_key_values: tuple
    self_attn_mask: jax.Array
    current_states: jax.Array
    step_times: Optional[jax.Array] = None
    step_y: Optional[jax.Array] = None
    step_modulations: Optional[tuple] = None


@struct.dataclass
class TrunkOutput:
    """Output of the shared DiT trunk, the input of every strategy head.

    Attributes:
        features: [B, P, D] agent tokens after the last DiT block.
        condition: [B, D] adaLN condition y = route encoding + time embedding.
    """

    features: jax.Array
    condition: jax.Array

    def agents(self, start: int, stop: int) -> "TrunkOutput":
        """The trunk output of agents ``start:stop`` only (the condition is per scene)."""
        return self.replace(features=self.features[:, start:stop])


# ----------------------------------------------------------------------------------------------------------------
# Modules and parameters
# ----------------------------------------------------------------------------------------------------------------


def strategy_names(config) -> tuple[str, ...]:
    """Head names in strategy-id order (``config.model.strategies``)."""
    names = tuple(config.model.strategies)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"config.model.strategies must be non-empty and unique, got {names}")
    return names


def strategy_index(config, name: str) -> int:
    """Strategy id of a head name."""
    names = strategy_names(config)
    if name not in names:
        raise ValueError(f"unknown strategy {name!r}; config.model.strategies = {names}")
    return names.index(name)


def trajectory_dim(config) -> int:
    """Values per agent token: (1 + future_len) x 4."""
    return (int(config.data.future_len) + 1) * 4


def build_encoder(config) -> Encoder:
    """The Linen encoder module for ``config.model``."""
    m = config.model
    return Encoder(
        hidden_dim=int(m.hidden_dim),
        depth=int(m.encoder_depth),
        num_heads=int(m.num_heads),
        mlp_ratio=float(m.mlp_ratio),
        dropout_rate=float(m.encoder_drop_path_rate),
        mixer_tokens=int(m.mixer_tokens),
        mixer_channels=int(m.mixer_channels),
    )


def ego_status_channels(value) -> str:
    """``config.model.ego_status`` as a :data:`mdiff_jax.model.dit.EGO_STATUS_CHANNELS` key, '' for off; a bool
    (older configs) means 'velocity' or off.

    Raises:
        ValueError: an unknown value, naming the known ones.
    """
    if isinstance(value, bool):
        return "velocity" if value else ""
    if value not in ("",) + tuple(dit.EGO_STATUS_CHANNELS):
        raise ValueError(f"config.model.ego_status must be '' or one of {tuple(dit.EGO_STATUS_CHANNELS)}, "
                         f"got {value!r}")
    return value


def build_trunk(config) -> DiTTrunk:
    """The Linen DiT trunk module for ``config.model``."""
    m = config.model
    return DiTTrunk(
        hidden_dim=int(m.hidden_dim),
        depth=int(m.decoder_depth),
        num_heads=int(m.num_heads),
        mlp_ratio=float(m.mlp_ratio),
        attention_dropout_rate=float(m.decoder_drop_path_rate),
        route_dropout_rate=float(m.encoder_drop_path_rate),
        paper_residuals=bool(m.paper_residuals),
        route_mixer_tokens=int(m.route_mixer_tokens),
        route_mixer_channels=int(m.route_mixer_channels),
        preproj_hidden=int(m.preproj_hidden),
        ego_status=ego_status_channels(m.get("ego_status", "")),
    )


def dummy_scene(config, batch_size: int = 1) -> dict[str, jax.Array]:
    """All-zero normalised scene tensors with the shapes of ``config.data`` (for init and shape checks)."""
    d = config.data
    f32 = jnp.float32
    return {
        "ego_current_state": jnp.zeros((batch_size, d.ego_state_dim), f32),
        "neighbor_agents_past": jnp.zeros((batch_size, d.agent_num, d.time_len, d.agent_state_dim), f32),
        "static_objects": jnp.zeros((batch_size, d.static_objects_num, d.static_objects_state_dim), f32),
        "lanes": jnp.zeros((batch_size, d.lane_num, d.lane_len, d.lane_state_dim), f32),
        "lanes_speed_limit": jnp.zeros((batch_size, d.lane_num, 1), f32),
        "lanes_has_speed_limit": jnp.zeros((batch_size, d.lane_num, 1), bool),
        "route_lanes": jnp.zeros((batch_size, d.route_num, d.route_len, d.route_state_dim), f32),
    }


def _module_param_shapes(config) -> dict:
    """Parameter shapes of the Linen modules (tracing only: nothing is computed or compiled)."""
    d = config.data
    tokens = d.agent_num + d.static_objects_num + d.lane_num
    agents = 1 + d.predicted_neighbor_num
    hidden = int(config.model.hidden_dim)
    f32 = jnp.float32

    def init_all():
        rng = jax.random.key(0)
        scene = dummy_scene(config)
        encoder = build_encoder(config).init(rng, *(scene[k] for k in SCENE_KEYS[1:6]))
        trunk = build_trunk(config).init(
            rng,
            jnp.zeros((1, agents, trajectory_dim(config)), f32),
            jnp.ones((1,), f32),
            scene["route_lanes"],
            jnp.zeros((1, tokens, hidden), f32),
            scene["ego_current_state"],
            jnp.zeros((1, agents), bool),
            method=DiTTrunk.init_all,
        )
        head = FinalLayer(trajectory_dim(config)).init(
            rng, jnp.zeros((1, agents, hidden), f32), jnp.zeros((1, hidden), f32)
        )
        return encoder["params"], trunk["params"], head["params"]

    encoder, trunk, head = jax.eval_shape(init_all)
    return {"encoder": encoder, "decoder": {"trunk": trunk, "heads": {n: head for n in strategy_names(config)}}}


def abstract_params(config) -> dict:
    """``jax.ShapeDtypeStruct`` tree of :func:`init_params` (no computation); e.g. a checkpoint restore target."""
    return _module_param_shapes(config)


# Linear layers the reference re-initialises with N(0, 0.02^2) weights (Diffusion_Planner_{Encoder,Decoder}
# .initialize_weights); the time MLP (t_embedder.mlp.0 / mlp.2) is matched by its parent module name.
_NORMAL_INIT_LINEARS = frozenset({"pos_emb", "type_emb", "speed_limit_emb", "traffic_emb"})
_INIT_STD = 0.02


def reference_init_rule(path: tuple[str, ...], shape: tuple[int, ...]) -> tuple[str, float]:
    """How the reference initialises one parameter: ``(kind, scale)`` with kind in zeros / ones / normal / uniform.

    ``diffusion_planner.py:initialize_weights``: every Linear (incl. MHA out_proj) xavier-uniform weight and zero
    bias; MHA ``in_proj_weight`` xavier-uniform over the packed [3D, D] matrix (PyTorch's own MHA init; our
    ``q_kernel`` / ``kv_kernel`` are parts of it, so they share its bound sqrt(6 / 4D)); LayerNorm
    weight 1, bias 0; Embedding N(0, 0.02^2); then ``pos_emb``, ``type_emb``, ``speed_limit_emb``, ``traffic_emb`` and
    ``t_embedder.mlp.{0,2}`` weights N(0, 0.02^2), and every ``adaLN_modulation`` last Linear and
    ``final_layer.proj.4`` zero (adaLN-Zero).

    Args:
        path: Parameter path in our tree, e.g. ``('decoder', 'heads', 'base', 'proj_4', 'kernel')``.
        shape: Its shape; a uniform draw gets bound sqrt(6 / (fan_in + fan_out)) with [fan_in, fan_out] = shape.
    """
    leaf, module = path[-1], path[-2]
    if leaf in ("bias", "q_bias", "kv_bias"):
        return "zeros", 0.0
    if leaf == "scale":
        return "ones", 1.0
    if leaf == "embedding":
        return "normal", _INIT_STD
    if module == "adaLN_modulation_1" or (path[1:2] == ("heads",) and module == "proj_4"):
        return "zeros", 0.0
    if module in _NORMAL_INIT_LINEARS or "t_embedder" in path:
        return "normal", _INIT_STD
    if leaf in ("q_kernel", "kv_kernel"):
        return "uniform", math.sqrt(6.0 / (4 * shape[0]))
    if leaf == "kernel" and len(shape) == 2:
        return "uniform", math.sqrt(6.0 / (shape[0] + shape[1]))
    raise ValueError(f"no initialisation rule for parameter {'/'.join(path)} {shape}")


def _fill_by_rule(shapes: dict, uniform_pool, normal_pool, xp) -> dict:
    """Fills a flat {path: shape} dict from two flat pools of U(-1, 1) and N(0, 1) draws, consumed in path order."""
    values, used_u, used_n = {}, 0, 0
    for path, shape in shapes.items():
        kind, scale = reference_init_rule(path, shape)
        size = math.prod(shape)
        if kind == "zeros":
            values[path] = xp.zeros(shape, xp.float32)
        elif kind == "ones":
            values[path] = xp.ones(shape, xp.float32)
        elif kind == "uniform":
            values[path] = (uniform_pool[used_u : used_u + size] * scale).reshape(shape).astype(xp.float32)
            used_u += size
        else:
            values[path] = (normal_pool[used_n : used_n + size] * scale).reshape(shape).astype(xp.float32)
            used_n += size
    return values


def _pool_sizes(shapes: dict) -> tuple[int, int]:
    sizes = {"uniform": 0, "normal": 0, "zeros": 0, "ones": 0}
    for path, shape in shapes.items():
        sizes[reference_init_rule(path, shape)[0]] += math.prod(shape)
    return sizes["uniform"], sizes["normal"]


def _draw_pools(rng, group_sizes, num_heads):
    """U(-1, 1) and N(0, 1) pools per group (encoder, trunk, heads); each head draws from fold_in(key, index)."""
    keys = jax.random.split(rng, 3)
    pools = []
    for key, (n_uniform, n_normal) in zip(keys[:2], group_sizes[:2]):
        ku, kn = jax.random.split(key)
        pools.append((jax.random.uniform(ku, (n_uniform,), minval=-1.0, maxval=1.0),
                      jax.random.normal(kn, (n_normal,))))
    head_keys = jax.vmap(lambda i: jax.random.fold_in(keys[2], i))(jnp.arange(num_heads))
    n_uniform, n_normal = group_sizes[2]
    head_u = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 0), (n_uniform,), minval=-1.0, maxval=1.0))(
        head_keys)
    head_n = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 1), (n_normal,)))(head_keys)
    pools.append((head_u, head_n))
    return pools


_draw_pools_jit = jax.jit(_draw_pools, static_argnums=(1, 2))


def init_params(config, rng: jax.Array) -> dict:
    """Fresh parameters with the reference initialisation (:func:`reference_init_rule`).

    A fresh model predicts x0 = 0 (adaLN-Zero). Each strategy head gets its own draw, from a key that depends only on
    its strategy index (so the ``base`` head is the same whatever the number of heads); M-Diffusion instead copies a
    pre-trained head into all of them (:func:`replicate_head`).

    The random numbers come from two draws per parameter group rather than one per parameter: XLA compiles every
    random call site separately (about 250 sites, several seconds on CPU); this compiles in a fraction of a second.
    Works eagerly (returns device arrays) and under ``jit`` / ``eval_shape``.

    Args:
        config: Base config (``config.data``, ``config.model``).
        rng: PRNG key.

    Returns:
        The parameter tree described in the module docstring.
    """
    abstract = _module_param_shapes(config)
    names = strategy_names(config)
    groups = [abstract["encoder"], abstract["decoder"]["trunk"], abstract["decoder"]["heads"][names[0]]]
    flat_shapes = [{p: tuple(s.shape) for p, s in traverse_util.flatten_dict(g).items()} for g in groups]
    # Rules look at the full path (``heads`` / ``t_embedder`` matter), so the groups are keyed from the root.
    prefixes = [("encoder",), ("decoder", "trunk"), ("decoder", "heads", names[0])]
    rooted = [{prefix + p: s for p, s in shapes.items()} for prefix, shapes in zip(prefixes, flat_shapes)]
    group_sizes = [_pool_sizes(shapes) for shapes in rooted]

    traced = isinstance(rng, jax.core.Tracer)
    pools = (_draw_pools if traced else _draw_pools_jit)(rng, tuple(group_sizes), len(names))
    # Outside a trace the slicing runs in numpy: eager jnp slicing would compile one kernel per parameter shape.
    xp = jnp if traced else np
    if not traced:
        pools = jax.tree.map(np.asarray, pools)

    def unroot(values, prefix):
        return traverse_util.unflatten_dict({p[len(prefix):]: v for p, v in values.items()})

    encoder = unroot(_fill_by_rule(rooted[0], *pools[0], xp), prefixes[0])
    trunk = unroot(_fill_by_rule(rooted[1], *pools[1], xp), prefixes[1])
    heads = {
        name: unroot(_fill_by_rule(rooted[2], pools[2][0][i], pools[2][1][i], xp), prefixes[2])
        for i, name in enumerate(names)
    }
    params = {"encoder": encoder, "decoder": {"trunk": trunk, "heads": heads}}
    return params if traced else jax.device_put(params)


def random_params(config, seed: int = 0) -> dict:
    """Weights with every layer non-zero and every head different (for tests and benchmarks).

    A fresh :func:`init_params` has zero adaLN modulations and output layers (adaLN-Zero), which hides bugs and makes
    every head predict x0 = 0. Like the reference fixtures: Linear kernels N(0, 1/fan_in), everything else
    0.1 N(0, 1), LayerNorm scales around 1. Built in numpy, so nothing compiles.
    """
    rng = np.random.default_rng(seed)
    flat = {}
    for path, leaf in traverse_util.flatten_dict(abstract_params(config)).items():
        shape = tuple(leaf.shape)
        if len(shape) == 2 and path[-1] != "embedding":
            value = rng.normal(size=shape) / np.sqrt(shape[0])
        else:
            value = 0.1 * rng.normal(size=shape) + (1.0 if path[-1] == "scale" else 0.0)
        flat[path] = value.astype(np.float32)
    return jax.device_put(traverse_util.unflatten_dict(flat))


def count_params(params) -> int:
    """Number of scalars in a parameter tree (works on abstract trees too)."""
    return sum(int(x.size) for x in jax.tree.leaves(params))


def replicate_head(params: Params, config, source: str) -> dict:
    """M-Diffusion's weight-sharing initialisation: every head becomes a copy of head ``source``."""
    heads = params["decoder"]["heads"]
    if source not in heads:
        raise ValueError(f"no head {source!r}; heads are {tuple(heads)}")
    new_heads = {name: heads[source] for name in strategy_names(config)}
    return {**params, "decoder": {**params["decoder"], "heads": new_heads}}


# ----------------------------------------------------------------------------------------------------------------
# Forward functions
# ----------------------------------------------------------------------------------------------------------------


def _dropout_rngs(config, train: bool, rng: Optional[jax.Array]) -> dict:
    """The ``rngs`` of a module call: none in eval mode, else ``rng`` as the ``'dropout'`` stream."""
    if not train:
        return {}
    if rng is None:
        raise ValueError("train=True needs an rng (dropout / DropPath)")
    return {"dropout": dropout_key(rng)}


def _flatten_intermediates(tree) -> dict[str, jax.Array]:
    """Sown values keyed by their sow name; repeated sows (one per block) are stacked on a new leading axis
    ([depth, B, ...], the layout of the parity fixture)."""
    flat = {}
    for path, value in jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: isinstance(x, tuple))[0]:
        name = path[-1].key
        flat[name] = value[0] if len(value) == 1 else jnp.stack(value)
    return flat


def encode(
    params: Params,
    config,
    scene: Mapping[str, jax.Array],
    *,
    train: bool = False,
    rng: Optional[jax.Array] = None,
    return_intermediates: bool = False,
):
    """Runs the scene encoder (``Diffusion_Planner_Encoder``) and collects the decoder inputs.

    Args:
        params: Full parameter tree (uses ``params['encoder']``).
        config: Base config.
        scene: Normalised scene tensors under the npz key names (:data:`SCENE_KEYS`), with a batch axis; read as
            ``scene[key]``, so dicts and dataclasses with ``__getitem__`` both work.
        train: Dropout / DropPath on.
        rng: Dropout key, required when ``train``.
        return_intermediates: Also return a dict of the sub-encoder features and fusion intermediates
            (``neighbor_features``, ``static_features``, ``lane_features``, ``*_pos``, ``fusion_input``,
            ``fusion_block_outputs`` [depth, B, T, D]).

    Returns:
        :class:`EncoderOutput`, or ``(EncoderOutput, intermediates)``.
    """
    inputs = [jnp.asarray(scene[k]) for k in SCENE_KEYS[1:6]]
    # The encoder's input contract, checked at trace time: agents [B, N, time, 11], statics [B, S, 10], lanes
    # [B, L, points, 12] and their speed limits [B, L, 1] twice, one batch size for all.
    chex.assert_rank(inputs, [4, 3, 4, 3, 3])
    chex.assert_equal_shape_prefix(inputs + [jnp.asarray(scene["ego_current_state"])], 1)
    module = build_encoder(config)
    variables = {"params": params["encoder"]}
    rngs = _dropout_rngs(config, train, rng)
    if return_intermediates:
        (encoding, invalid), state = module.apply(variables, *inputs, train=train, rngs=rngs, mutable=["intermediates"])
    else:
        encoding, invalid = module.apply(variables, *inputs, train=train, rngs=rngs)

    # Decoder.forward: ego and the first M neighbours' current (x, y, cos, sin); a neighbour is empty when all four
    # are zero.
    neighbors = inputs[0][:, : config.data.predicted_neighbor_num, -1, :4]
    ego = jnp.asarray(scene["ego_current_state"])[:, None, :4]
    out = EncoderOutput(
        encoding=encoding,
        token_invalid=invalid,
        current_states=jnp.concatenate([ego, neighbors], axis=1),
        neighbor_current_mask=~jnp.any(neighbors != 0, axis=-1),
        route_lanes=jnp.asarray(scene["route_lanes"]),
        ego_state=jnp.asarray(scene["ego_current_state"]),
    )
    if return_intermediates:
        return out, _flatten_intermediates(state["intermediates"])
    return out


def precompute_condition(
    params: Params,
    config,
    enc: EncoderOutput,
    *,
    times: Optional[jax.Array] = None,
    train: bool = False,
    rng: Optional[jax.Array] = None,
) -> DecoderCondition:
    """The part of DiT calls that does not depend on x_t, computed once per plan.

    Always: the route encoding and every block's cross-attention K/V of the encoder tokens. With ``times`` (the
    sampler's network-evaluation times, known in advance), also the time embedding and the adaLN modulations of
    every block at each of them, in one batched matmul per block instead of one matrix-vector product per call.
    All of it is exact in eval mode (in training the reference draws fresh route-encoder dropout per call, which a
    single training call reproduces).

    Args:
        params: Full parameter tree (uses ``params['decoder']['trunk']``).
        config: Base config.
        enc: :func:`encode` output.
        times: Optional [S] diffusion times, e.g. the DPM-Solver grid's first ``num_steps`` points plus ``t_eps``.
            A denoiser call at a time equal (bit for bit) to one of them uses the precomputed values; any other time
            is computed as usual, so passing times never changes a result.
        train: Route-encoder dropout on.
        rng: Dropout key, required when ``train``.
    """
    trunk = build_trunk(config)
    variables = {"params": params["decoder"]["trunk"]}
    route_encoding, cross_key_values = trunk.apply(
        variables, enc.route_lanes, enc.encoding, enc.ego_state, train, method=DiTTrunk.condition,
        rngs=_dropout_rngs(config, train, rng)
    )
    batch = route_encoding.shape[0]
    ego_valid = jnp.zeros((batch, 1), bool)
    cond = DecoderCondition(
        route_encoding=route_encoding,
        cross_key_values=cross_key_values,
        self_attn_mask=jnp.concatenate([ego_valid, enc.neighbor_current_mask], axis=1),
        current_states=enc.current_states,
    )
    if times is None:
        return cond
    times = jnp.asarray(times, jnp.float32).reshape(-1)
    steps = times.shape[0]
    y, modulations = trunk.apply(
        variables,
        jnp.tile(times, batch),
        jnp.repeat(route_encoding, steps, axis=0),
        method=DiTTrunk.step_condition,
    )
    return cond.replace(
        step_times=jnp.broadcast_to(times, (batch, steps)),
        step_y=y.reshape(batch, steps, -1),
        step_modulations=tuple(m.reshape(batch, steps, -1) for m in modulations),
    )


ConditionLike = Union[EncoderOutput, DecoderCondition]


def _as_condition(params, config, cond: ConditionLike, train: bool, rng: Optional[jax.Array]):
    """Returns (DecoderCondition, rng left for the per-step part)."""
    if isinstance(cond, DecoderCondition):
        return cond, rng
    if not isinstance(cond, EncoderOutput):
        raise TypeError(f"expected EncoderOutput or DecoderCondition, got {type(cond).__name__}")
    condition_rng = None
    if train:
        if rng is None:
            raise ValueError("train=True needs an rng (dropout)")
        condition_rng, rng = jax.random.split(rng)
    return precompute_condition(params, config, cond, train=train, rng=condition_rng), rng


def _step_condition(params, config, cond: DecoderCondition, t: jax.Array, lookup: bool):
    """(y, per-block modulations) at t: looked up in ``cond`` when t is one of its precomputed times, else computed."""

    def compute():
        return build_trunk(config).apply(
            {"params": params["decoder"]["trunk"]}, t, cond.route_encoding, method=DiTTrunk.step_condition
        )

    if cond.step_times is None or not lookup:
        return compute()
    index = jnp.argmin(jnp.abs(cond.step_times - t[:, None]), axis=1)[:, None]  # [B, 1]
    hit = jnp.all(jnp.take_along_axis(cond.step_times, index, axis=1)[:, 0] == t)

    def precomputed():
        pick = lambda a: jnp.take_along_axis(a, index[..., None], axis=1)[:, 0]  # noqa: E731
        return pick(cond.step_y), tuple(pick(m) for m in cond.step_modulations)

    return jax.lax.cond(hit, precomputed, compute)


def trunk_forward(
    params: Params,
    config,
    cond: ConditionLike,
    x_t: jax.Array,
    t: jax.Array,
    *,
    train: bool = False,
    rng: Optional[jax.Array] = None,
    return_intermediates: bool = False,
    plans_per_scene: int = 1,
):
    """The shared DiT trunk (``DiT.forward`` up to the final layer) for one noisy trajectory batch.

    Args:
        params: Full parameter tree.
        config: Base config.
        cond: :class:`DecoderCondition` (precomputed) or :class:`EncoderOutput` (computed here, as the reference
            does in every call).
        x_t: [B, P, 1 + future_len, 4] noisy trajectories, index 0 = current state.
        t: [B] (or scalar) continuous diffusion time.
        train: Attention dropout on.
        rng: Dropout key, required when ``train``.
        return_intermediates: Also return ``preproj_out``, ``t_embedding``, ``block_outputs`` [depth, B, P, D].
        plans_per_scene: N > 1 when ``x_t`` is [B, N x P, ...], N plans of each scene one after another that must
            not see each other (:meth:`DiTTrunk.__call__`); ``cond`` stays the one of B scenes.

    Returns:
        :class:`TrunkOutput`, or ``(TrunkOutput, intermediates)``.
    """
    cond, rng = _as_condition(params, config, cond, train, rng)
    chex.assert_shape(x_t, (None, None, int(config.data.future_len) + 1, 4))
    batch, agents = x_t.shape[:2]
    t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), (batch,))
    trunk = build_trunk(config)
    variables = {"params": params["decoder"]["trunk"]}
    rngs = _dropout_rngs(config, train, rng)
    if return_intermediates:
        (y, modulations), time_state = trunk.apply(
            variables, t, cond.route_encoding, method=DiTTrunk.step_condition, mutable=["intermediates"]
        )
    else:
        y, modulations = _step_condition(params, config, cond, t, lookup=True)
    args = (x_t.reshape(batch, agents, -1), modulations, cond.cross_key_values, cond.self_attn_mask, train,
            plans_per_scene)
    if return_intermediates:
        features, state = trunk.apply(variables, *args, rngs=rngs, mutable=["intermediates"])
        intermediates = {**_flatten_intermediates(time_state["intermediates"]),
                         **_flatten_intermediates(state["intermediates"])}
        return TrunkOutput(features, y), intermediates
    return TrunkOutput(trunk.apply(variables, *args, rngs=rngs), y)


def apply_head(head_params: Params, trunk_out: TrunkOutput) -> jax.Array:
    """One strategy head (``dit.py:FinalLayer``) on a trunk output.

    A pure function of ``head_params``, so ``jax.grad`` w.r.t. one head's parameters needs nothing else.

    Args:
        head_params: One subtree ``params['decoder']['heads'][name]``.
        trunk_out: :func:`trunk_forward` output.

    Returns:
        x0 prediction [B, P, 1 + future_len, 4].
    """
    output_dim = head_params["proj_4"]["kernel"].shape[-1]
    head = FinalLayer(output_dim)
    out = head.apply({"params": head_params}, trunk_out.features, trunk_out.condition)
    return out.reshape(out.shape[:2] + (-1, 4))


def heads_in_order(params: Params, config) -> list:
    """The strategy heads' parameter subtrees in strategy-id order (``config.model.strategies``)."""
    heads = params["decoder"]["heads"]
    return [heads[name] for name in strategy_names(config)]


def apply_all_heads(params: Params, config, trunk_out: TrunkOutput) -> jax.Array:
    """Every strategy head on one shared trunk output: [K, B, P, 1 + future_len, 4], strategy-id order.

    The trunk (the expensive part) runs once; each head costs one FinalLayer.
    """
    return jnp.stack([apply_head(h, trunk_out) for h in heads_in_order(params, config)])


def apply_selected_head(params: Params, config, trunk_out: TrunkOutput, strategy_id) -> jax.Array:
    """The head chosen by a (traced) strategy id.

    Args:
        params: Full parameter tree.
        config: Base config.
        trunk_out: :func:`trunk_forward` output.
        strategy_id: int32 scalar (one head for the whole batch) or [B] (per sample). Out-of-range ids are clamped
            (``lax.switch`` semantics).

    Returns:
        [B, P, 1 + future_len, 4].

    A scalar id uses ``lax.switch``: one compiled function serves every id and only the selected head runs (on CPU a
    conditional costs far less than running K heads, and unlike indexing stacked head parameters it copies no
    weights). A [B] id runs all heads and picks per sample; under ``vmap`` a batched scalar id becomes the same
    select.
    """
    heads = heads_in_order(params, config)
    strategy_id = jnp.asarray(strategy_id, jnp.int32)
    if len(heads) == 1:
        return apply_head(heads[0], trunk_out)
    if strategy_id.ndim == 0:
        return jax.lax.switch(strategy_id, [functools.partial(apply_head, h) for h in heads], trunk_out)
    all_heads = apply_all_heads(params, config, trunk_out)
    picked = jnp.clip(strategy_id, 0, len(heads) - 1)[None, :, None, None, None]
    return jnp.take_along_axis(all_heads, picked, axis=0)[0]


def _trunk_then(finish: Callable[[TrunkOutput], jax.Array], params: Params, config, cond: ConditionLike,
                x_t: jax.Array, t: jax.Array, train: bool, rng: Optional[jax.Array]) -> jax.Array:
    """``finish(trunk_forward(...))``: the trunk, then heads giving [..., B, P, 1 + F, 4]."""
    return finish(trunk_forward(params, config, cond, x_t, t, train=train, rng=rng))


def denoise(
    params: Params,
    config,
    cond: ConditionLike,
    x_t: jax.Array,
    t: jax.Array,
    strategy_id,
    *,
    train: bool = False,
    rng: Optional[jax.Array] = None,
) -> jax.Array:
    """The denoiser network (``DiT.forward``, x_start model) with strategy head ``strategy_id``.

    Args:
        params: Full parameter tree.
        config: Base config.
        cond: :class:`DecoderCondition` from :func:`precompute_condition` (fast path for the solver) or
            :class:`EncoderOutput`.
        x_t: [B, P, 1 + future_len, 4].
        t: [B] or scalar continuous time.
        strategy_id: Traced int32 scalar or [B]; see :func:`apply_selected_head`.
        train: Dropout on.
        rng: Dropout key, required when ``train``.

    Returns:
        x0 prediction [B, P, 1 + future_len, 4] (index 0 included, as the network outputs it).
    """
    return _trunk_then(lambda trunk_out: apply_selected_head(params, config, trunk_out, strategy_id),
                                      params, config, cond, x_t, t, train, rng)


def denoise_all_heads(
    params: Params,
    config,
    cond: ConditionLike,
    x_t: jax.Array,
    t: jax.Array,
    *,
    train: bool = False,
    rng: Optional[jax.Array] = None,
) -> jax.Array:
    """:func:`denoise` for every head at once from one trunk pass: [K, B, P, 1 + future_len, 4].

    Note each head's x0 is evaluated at the same x_t; a per-strategy solver still needs one trajectory per head.
    """
    return _trunk_then(functools.partial(apply_all_heads, params, config), params, config, cond, x_t,
                                      t, train, rng)


def denoise_with_head(
    params: Params,
    config,
    cond: ConditionLike,
    x_t: jax.Array,
    t: jax.Array,
    head_params: Params,
    *,
    train: bool = False,
    rng: Optional[jax.Array] = None,
) -> jax.Array:
    """:func:`denoise` with an explicit head subtree instead of an id (for gradients w.r.t. one head only).

    Differentiating w.r.t. ``head_params`` still propagates through x_t into the (frozen) trunk, as a sampler
    unrolled over several steps requires.
    """
    return _trunk_then(functools.partial(apply_head, head_params), params, config, cond, x_t, t,
                                      train, rng)


def make_denoise_fn(
    params: Params, config, cond: ConditionLike, strategy_id
) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """``denoise_fn(x_t [B, P, 1 + F, 4], t [B]) -> x0_hat`` in eval mode, the solver interface of
    ``mdiff_jax.diffusion``. Pass a :class:`DecoderCondition` (built with the solver's ``times``) so that the route
    encoding, the cross-attention K/V and the adaLN modulations are not recomputed at every step."""

    def denoise_fn(x_t: jax.Array, t: jax.Array) -> jax.Array:
        return denoise(params, config, cond, x_t, t, strategy_id)

    return denoise_fn
