"""The encoder / DiT port: parity with the reference PyTorch model, masking semantics, heads,
init, dropout.

All tests share one small config (the parity fixture's: hidden 64, depths 2, 4 attention heads, 4 strategy heads)
and a handful of jitted functions, so the file compiles each computation once.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from conftest import requires_shared
from mdiff_jax import planner
from mdiff_jax.config import get_base_config
from mdiff_jax.convert import load_reference_params
from mdiff_jax.model import layers, network
from mdiff_jax.model.encoder import FusionEncoder
from mdiff_jax.model.layers import DropPath, TokenDense
from mdiff_jax.model.mixer import mix_and_pool

PARITY_TOL = 1e-4


def fixture_config():
    c = get_base_config()
    c.model.hidden_dim, c.model.encoder_depth, c.model.decoder_depth, c.model.num_heads = 64, 2, 2, 4
    return c


CFG = fixture_config()
P = 1 + CFG.data.predicted_neighbor_num
F = CFG.data.future_len + 1
K = len(CFG.model.strategies)

# One jitted function per computation, shared by all tests (the config is closed over).
encode_jit = jax.jit(lambda p, s: network.encode(p, CFG, s, return_intermediates=True))
condition_jit = jax.jit(lambda p, e: network.precompute_condition(p, CFG, e))
trunk_jit = jax.jit(lambda p, c, x, t: network.trunk_forward(p, CFG, c, x, t, return_intermediates=True))
TRACES = {"denoise": 0}


def _denoise(p, c, x, t, sid):
    TRACES["denoise"] += 1  # Python side effect: runs once per trace, i.e. per compilation
    return network.denoise(p, CFG, c, x, t, sid)


denoise_jit = jax.jit(_denoise)
all_heads_jit = jax.jit(lambda p, c, x, t: network.denoise_all_heads(p, CFG, c, x, t))
apply_head_jit = jax.jit(network.apply_head)



def padded_scenes(seed: int = 0) -> dict[str, np.ndarray]:
    """Two normalised scenes: scene 0 fully occupied, scene 1 padded like a typical scene (zeros = padding)."""
    d = CFG.data
    rng = np.random.default_rng(seed)
    b = 2

    def one_hot(shape, n):
        return np.eye(n, dtype=np.float32)[rng.integers(0, n, size=shape)]

    agents = np.concatenate([rng.normal(size=(b, d.agent_num, d.time_len, 8)),
                             np.repeat(one_hot((b, d.agent_num, 1), 3), d.time_len, axis=2)], -1)
    static = np.concatenate([rng.normal(size=(b, d.static_objects_num, 6)),
                             one_hot((b, d.static_objects_num), 4)], -1)
    lanes = np.concatenate([rng.normal(size=(b, d.lane_num, d.lane_len, 8)),
                            np.repeat(one_hot((b, d.lane_num, 1), 4), d.lane_len, axis=2)], -1)
    route = rng.normal(size=(b, d.route_num, d.route_len, d.route_state_dim))
    scene = {
        "ego_current_state": np.concatenate([[[-0.5, 0.0, 1.0, 0.0]] * b, rng.normal(size=(b, 6))], -1),
        "neighbor_agents_past": agents,
        "static_objects": static,
        "lanes": lanes,
        "lanes_speed_limit": rng.uniform(0.3, 1.5, size=(b, d.lane_num, 1)),
        "lanes_has_speed_limit": rng.random((b, d.lane_num, 1)) < 0.7,
        "route_lanes": route,
    }
    scene["neighbor_agents_past"][1, 7:] = 0.0  # agents 0..6 valid (neighbours 7..9 of the 10 predicted are empty)
    scene["static_objects"][1, 2:] = 0.0
    scene["lanes"][1, 40:55] = 0.0  # a hole of invalid lanes
    scene["route_lanes"][1, 6:] = 0.0
    scene["route_lanes"][1, 5, 12:] = 0.0  # padded points inside a route lane
    scene["lanes_speed_limit"][1, 40:55] = 0.0
    scene["lanes_has_speed_limit"][1, 40:55] = False
    return {k: (v.astype(np.float32) if v.dtype != bool else v) for k, v in scene.items()}


INVALID_AGENTS, INVALID_LANES = slice(7, None), slice(40, 55)


@pytest.fixture(scope="module")
def params():
    return network.random_params(CFG, seed=1)


@pytest.fixture(scope="module")
def scenes():
    return padded_scenes()


@pytest.fixture(scope="module")
def encoded(params, scenes):
    enc, _ = encode_jit(params, scenes)
    return enc


def noisy_trajectories(seed: int = 2, batch: int = 2) -> jnp.ndarray:
    return jnp.asarray(np.random.default_rng(seed).normal(size=(batch, P, F, 4)).astype(np.float32))


# ------------------------------------------------------------------------------------------------------------
# Reference parity (../shared/reference_parity/A)
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reference():
    root = requires_shared("reference_parity", "A")
    load = lambda name: dict(np.load(root / name))
    return {
        "params": load_reference_params(str(root / "params.npz"), CFG),
        "inputs": load("inputs_normalized.npz"),
        "encoder": load("encoder_out.npz"),
        "denoiser": load("denoiser_io.npz"),
    }


def assert_close(name, ours, ref, tol=PARITY_TOL):
    ours = np.asarray(ours)
    assert ours.shape == ref.shape, f"{name}: shape {ours.shape} != reference {ref.shape}"
    if ref.dtype == bool:
        np.testing.assert_array_equal(ours, ref, err_msg=name)
        return
    err = float(np.max(np.abs(ours.astype(np.float64) - ref)))
    assert err <= tol, f"{name}: max abs error {err:.3g} > {tol}"


def test_encoder_matches_reference(reference):
    enc, inter = encode_jit(reference["params"], reference["inputs"])
    ref = reference["encoder"]
    assert_close("encoding", enc.encoding, ref["encoding"])
    for key in ("neighbor_features", "static_features", "lane_features", "neighbor_pos", "static_pos", "lane_pos",
                "fusion_input", "fusion_block_outputs"):
        assert_close(key, inter[key], ref[key])
    assert_close("encoding_mask", enc.token_invalid, ref["encoding_mask"])
    assert_close("neighbor_mask", enc.token_invalid[:, : CFG.data.agent_num], ref["neighbor_mask"])
    assert_close("neighbor_current_mask", enc.neighbor_current_mask, ref["neighbor_current_mask"])
    assert_close("current_states", enc.current_states, ref["current_states"])


def test_denoiser_matches_reference(reference):
    io = reference["denoiser"]
    batch = io["x_t"].shape[0]
    enc = network.EncoderOutput(
        encoding=jnp.asarray(io["cross_c"]),
        token_invalid=jnp.zeros(io["cross_c"].shape[:2], bool),  # unused by the decoder
        current_states=jnp.asarray(io["x_t"].reshape(batch, P, F, 4)[:, :, 0]),
        neighbor_current_mask=jnp.asarray(io["neighbor_current_mask"]),
        route_lanes=jnp.asarray(io["route_lanes"]),
        ego_state=jnp.zeros((batch, CFG.data.ego_state_dim), jnp.float32),  # the reference reads no ego state
    )
    params = reference["params"]
    cond = condition_jit(params, enc)
    x_t = jnp.asarray(io["x_t"].reshape(batch, P, F, 4))
    trunk_out, inter = trunk_jit(params, cond, x_t, jnp.asarray(io["t"]))
    out = apply_head_jit(params["decoder"]["heads"]["base"], trunk_out)
    assert out.shape == (batch, P, F, 4) and out.dtype == jnp.float32
    assert_close("output", out.reshape(batch, P, -1), io["output"])
    assert_close("route_encoding", cond.route_encoding, io["route_encoding"])
    assert_close("self_attn_key_padding_mask", cond.self_attn_mask, io["self_attn_key_padding_mask"])
    assert_close("t_embedding", inter["t_embedding"], io["t_embedding"])
    assert_close("preproj_out", inter["preproj_out"], io["preproj_out"])
    assert_close("block_outputs", inter["block_outputs"], io["block_outputs"])
    assert_close("y", trunk_out.condition, io["y"])
    # Every head holds the reference final_layer, so every strategy id reproduces the reference output.
    for sid in range(K):
        assert_close(f"denoise(strategy {sid})", denoise_jit(params, cond, x_t, jnp.asarray(io["t"]), jnp.int32(sid))
                     .reshape(batch, P, -1), io["output"])


# ------------------------------------------------------------------------------------------------------------
# Sizes and initialisation
# ------------------------------------------------------------------------------------------------------------


def test_parameter_count_of_paper_config():
    c = get_base_config()
    c.model.strategies = ("base",)
    one_head = network.abstract_params(c)
    assert network.count_params(one_head) == 6_042_628  # reference_architecture.md section 6
    assert network.count_params(one_head["encoder"]) == 1_799_040
    assert network.count_params(one_head["decoder"]["heads"]["base"]) == 473_796
    c.model.strategies = ("base", "aggressive", "conservative", "comfortable")
    four_heads = network.abstract_params(c)
    assert network.count_params(four_heads) == 6_042_628 + 3 * 473_796
    assert set(four_heads["decoder"]["heads"]) == set(c.model.strategies)


def test_init_follows_reference_scheme(scenes):
    params = network.init_params(CFG, jax.random.key(0))
    flat = traverse_util.flatten_dict(params, sep="/")
    d = CFG.model.hidden_dim
    for name, value in flat.items():
        value = np.asarray(value)
        if name.endswith("bias"):
            assert not value.any(), name
        elif name.endswith("scale"):
            np.testing.assert_array_equal(value, 1.0, err_msg=name)
        elif "adaLN_modulation" in name or name.endswith("proj_4/kernel"):
            assert not value.any(), f"{name} must start at zero (adaLN-Zero)"
    for name in ("encoder/pos_emb/kernel", "encoder/neighbor_encoder/type_emb/kernel",
                 "decoder/trunk/t_embedder/mlp_0/kernel", "decoder/trunk/agent_embedding/embedding"):
        assert 0.012 < np.std(np.asarray(flat[name])) < 0.028, name
    bound = np.sqrt(6 / (4 * d))  # xavier over PyTorch's packed [3D, D] matrix, of which q / kv are parts
    for part in ("q_kernel", "kv_kernel"):
        in_proj = np.abs(np.asarray(flat[f"encoder/fusion/blocks_0/attn/{part}"]))
        assert 0.95 * bound < in_proj.max() <= bound, part
    fc1 = np.asarray(flat["encoder/fusion/blocks_0/mlp/fc1/kernel"])
    assert np.abs(fc1).max() <= np.sqrt(6 / (d + 4 * d))
    heads = params["decoder"]["heads"]
    assert not np.array_equal(heads["base"]["proj_1"]["kernel"], heads["aggressive"]["proj_1"]["kernel"])
    # A head's draw depends only on its strategy index, not on the number of heads.
    one = CFG.copy_and_resolve_references()
    one.model.strategies = ("base",)
    np.testing.assert_array_equal(network.init_params(one, jax.random.key(0))["decoder"]["heads"]["base"]["proj_1"]
                                  ["kernel"], heads["base"]["proj_1"]["kernel"])
    # adaLN-Zero: a fresh model predicts x0 = 0 for every head.
    enc, _ = encode_jit(params, scenes)
    out = all_heads_jit(params, condition_jit(params, enc), noisy_trajectories(), jnp.array([0.3, 0.9]))
    assert out.shape == (K, 2, P, F, 4)
    np.testing.assert_array_equal(np.asarray(out), 0.0)


# ------------------------------------------------------------------------------------------------------------
# Padding semantics (what the reference masks, and what it lets through)
# ------------------------------------------------------------------------------------------------------------


def test_encoder_outputs_and_masks(encoded, scenes):
    t = CFG.data.agent_num + CFG.data.static_objects_num + CFG.data.lane_num
    assert encoded.encoding.shape == (2, t, CFG.model.hidden_dim) and encoded.encoding.dtype == jnp.float32
    assert encoded.current_states.shape == (2, P, 4)
    invalid = np.asarray(encoded.token_invalid)
    assert not invalid[0].any()
    a, s = CFG.data.agent_num, CFG.data.static_objects_num
    np.testing.assert_array_equal(np.flatnonzero(invalid[1, :a]), np.arange(7, a))
    np.testing.assert_array_equal(np.flatnonzero(invalid[1, a:a + s]), np.arange(2, s))
    np.testing.assert_array_equal(np.flatnonzero(invalid[1, a + s:]), np.arange(40, 55))
    np.testing.assert_array_equal(np.asarray(encoded.neighbor_current_mask[1]), np.arange(P - 1) >= 7)
    # Invalid tokens are masked only as keys: after the fusion they are NOT zero (LayerNorm bias, attention to the
    # valid tokens), and the decoder attends to them.
    assert np.abs(np.asarray(encoded.encoding)[1, invalid[1]]).max(axis=-1).min() > 0.1


def test_masked_channels_of_padded_items_do_not_change_the_encoding(params, scenes, encoded):
    """Padded agents / lanes are zero in the channels that define validity; whatever else they carry (type or
    traffic-light one-hots, speed limits) is dropped, so the whole encoding is unchanged."""
    changed = {k: v.copy() for k, v in scenes.items()}
    changed["neighbor_agents_past"][1, INVALID_AGENTS, :, 8:] = 1.0  # type one-hot is not a validity channel
    changed["lanes"][1, INVALID_LANES, :, 8:] = 1.0  # nor is the traffic light
    changed["lanes_speed_limit"][1, INVALID_LANES] = 3.0
    changed["lanes_has_speed_limit"][1, INVALID_LANES] = True
    enc, inter = encode_jit(params, changed)
    np.testing.assert_array_equal(np.asarray(enc.token_invalid), np.asarray(encoded.token_invalid))
    np.testing.assert_array_equal(np.asarray(enc.encoding), np.asarray(encoded.encoding))
    # Control: the same change on a valid lane does change the encoding (of every token).
    changed["lanes"][1, 0, :, 8:] = 1.0
    enc, _ = encode_jit(params, changed)
    assert np.abs(np.asarray(enc.encoding - encoded.encoding)[1]).max(axis=-1).min() > 0


def test_fusion_masks_invalid_tokens_as_keys_only():
    fusion = FusionEncoder(hidden_dim=32, num_heads=4, mlp_ratio=4, depth=2, dropout_rate=0.1)
    x = jax.random.normal(jax.random.key(0), (1, 9, 32))
    invalid = jnp.array([[False, False, True, False, True, True, False, False, True]])
    variables = jax.jit(fusion.init)(jax.random.key(1), x, invalid)
    apply = jax.jit(fusion.apply)
    out = apply(variables, x, invalid)
    noise = jax.random.normal(jax.random.key(2), x.shape)
    other = apply(variables, jnp.where(invalid[..., None], x + noise, x), invalid)
    valid = ~np.asarray(invalid[0])
    np.testing.assert_allclose(np.asarray(other)[0, valid], np.asarray(out)[0, valid], atol=1e-6)
    assert np.abs(np.asarray(other - out)[0, ~valid]).max(axis=-1).min() > 1e-3  # as queries they still change
    # Token 0 is forced to be a valid key: a scene without any valid token still gives finite outputs.
    assert np.isfinite(np.asarray(apply(variables, x, jnp.ones_like(invalid)))).all()


def test_decoder_cross_attends_to_padded_tokens(params, encoded):
    """The DiT cross-attention has no key mask: the (non-zero) encodings of padded tokens change its output."""
    x_t, t = noisy_trajectories(), jnp.array([0.4, 0.4])
    base = denoise_jit(params, condition_jit(params, encoded), x_t, t, jnp.int32(0))
    invalid = np.asarray(encoded.token_invalid)
    perturbed = encoded.replace(encoding=jnp.where(invalid[..., None], encoded.encoding + 1.0, encoded.encoding))
    out = denoise_jit(params, condition_jit(params, perturbed), x_t, t, jnp.int32(0))
    np.testing.assert_allclose(np.asarray(out[0]), np.asarray(base[0]), atol=1e-6)  # scene 0 has no padded token
    assert np.abs(np.asarray(out[1] - base[1])).max() > 1e-3


def test_empty_neighbours_are_masked_in_self_attention(params, encoded):
    cond = condition_jit(params, encoded)
    x_t, t = noisy_trajectories(), jnp.array([0.5, 0.5])
    base = np.asarray(denoise_jit(params, cond, x_t, t, jnp.int32(0)))
    empty = 1 + np.flatnonzero(np.asarray(encoded.neighbor_current_mask[1]))  # token indices of empty neighbours
    out = np.asarray(denoise_jit(params, cond, x_t.at[1, empty].add(3.0), t, jnp.int32(0)))
    others = np.setdiff1d(np.arange(P), empty)
    np.testing.assert_allclose(out[1, others], base[1, others], atol=1e-5)
    assert np.abs(out[1, empty] - base[1, empty]).max() > 1e-3  # their own (ignored) predictions do change


def test_route_encoder_padding(params, scenes, encoded):
    cond = condition_jit(params, encoded)
    assert np.abs(np.asarray(cond.route_encoding)).min(axis=-1).max() > 0
    no_route = encoded.replace(route_lanes=encoded.route_lanes.at[1].set(0.0))
    np.testing.assert_array_equal(np.asarray(condition_jit(params, no_route).route_encoding[1]), 0.0)
    np.testing.assert_allclose(np.asarray(condition_jit(params, no_route).route_encoding[0]),
                               np.asarray(cond.route_encoding[0]), atol=1e-6)


def test_precomputed_solver_times_are_exact_and_optional(params, encoded):
    times = jnp.array([1.0, 0.6, 0.2, 1e-3], jnp.float32)
    cond = condition_jit(params, encoded)
    cond_times = jax.jit(lambda p, e, ts: network.precompute_condition(p, CFG, e, times=ts))(params, encoded, times)
    assert cond_times.step_modulations[0].shape == (2, 4, 6 * CFG.model.hidden_dim)
    x_t = noisy_trajectories()
    for t in (times[1:2], jnp.float32(0.35)):  # a precomputed time (looked up) and another one (computed)
        t = jnp.broadcast_to(t, (2,))
        np.testing.assert_allclose(np.asarray(denoise_jit(params, cond_times, x_t, t, jnp.int32(2))),
                                   np.asarray(denoise_jit(params, cond, x_t, t, jnp.int32(2))), atol=1e-5)
    # Every condition array has the batch axis first, so conditions tile along it (one solver per head).
    tiled = jax.tree.map(lambda a: jnp.concatenate([a, a]), cond_times)
    out = all_heads_jit(params, tiled, jnp.concatenate([x_t, x_t]), jnp.full((4,), 0.6))
    np.testing.assert_allclose(np.asarray(out[:, 2:]), np.asarray(out[:, :2]), atol=1e-5)


# ------------------------------------------------------------------------------------------------------------
# Strategy heads
# ------------------------------------------------------------------------------------------------------------


def test_heads_share_the_trunk_and_one_compilation_serves_every_id(params, encoded):
    cond = condition_jit(params, encoded)
    x_t, t = noisy_trajectories(), jnp.array([0.2, 0.8])
    outs = [np.asarray(denoise_jit(params, cond, x_t, t, jnp.int32(0)))]
    traces, cache_size = TRACES["denoise"], denoise_jit._cache_size()
    outs += [np.asarray(denoise_jit(params, cond, x_t, t, jnp.int32(sid))) for sid in range(1, K)]
    assert TRACES["denoise"] == traces and denoise_jit._cache_size() == cache_size, "strategy id recompiled"
    trunk_out, _ = trunk_jit(params, cond, x_t, t)
    for sid, name in enumerate(CFG.model.strategies):
        np.testing.assert_allclose(outs[sid], apply_head_jit(params["decoder"]["heads"][name], trunk_out), atol=1e-5)
        for other in range(sid):
            assert np.abs(outs[sid] - outs[other]).max() > 1e-2, (sid, other)
    all_heads = np.asarray(all_heads_jit(params, cond, x_t, t))
    np.testing.assert_allclose(all_heads, np.stack(outs), atol=1e-5)
    # Per-sample ids pick per sample.
    per_sample = np.asarray(denoise_jit(params, cond, x_t, t, jnp.array([3, 1], jnp.int32)))
    np.testing.assert_allclose(per_sample[0], outs[3][0], atol=1e-5)
    np.testing.assert_allclose(per_sample[1], outs[1][1], atol=1e-5)


def test_gradient_reaches_one_head_only(params, encoded):
    cond = condition_jit(params, encoded)
    x_t, t = noisy_trajectories(), jnp.array([0.5, 0.5])
    head = params["decoder"]["heads"]["conservative"]

    def loss(head_params):
        return jnp.sum(network.denoise_with_head(params, CFG, cond, x_t, t, head_params) ** 2)

    grads = jax.jit(jax.grad(loss))(head)
    assert jax.tree.structure(grads) == jax.tree.structure(head)
    assert all(np.abs(np.asarray(g)).max() > 0 for g in jax.tree.leaves(grads))


def test_replicate_head_copies_one_head_everywhere(params):
    copied = network.replicate_head(params, CFG, "aggressive")
    for name in CFG.model.strategies:
        same = jax.tree.map(np.array_equal, copied["decoder"]["heads"][name], params["decoder"]["heads"]["aggressive"])
        assert all(jax.tree.leaves(same))
    assert copied["encoder"] is params["encoder"]


def test_plan_all_strategies_is_each_heads_own_plan(params, scenes):
    """K plans folded into one token sequence per scene (block-diagonal self-attention) give the K plans that
    ``plan`` gives one by one with the same key, padded neighbours included; the Planner's XLA options (Eigen dots
    on CPU) change only the rounding."""
    rng = jax.random.key(4)
    separate = jax.jit(functools.partial(planner.plan, config=CFG))
    one_by_one = np.stack([np.asarray(separate(params, scenes, jnp.int32(sid), rng)) for sid in range(K)])
    compiled = planner.Planner(CFG)
    all_plans = np.asarray(compiled.plan_all_strategies(params, scenes, rng))
    assert all_plans.shape == (K, 2, P, CFG.data.future_len, 4)
    np.testing.assert_allclose(all_plans, one_by_one, atol=5e-4)  # metres; the solver amplifies rounding
    assert min(np.abs(one_by_one[i] - one_by_one[j]).max() for i in range(K) for j in range(i)) > 0.1
    np.testing.assert_allclose(np.asarray(compiled.plan(params, scenes, jnp.int32(2), rng)), one_by_one[2],
                               atol=5e-4)
    if jax.default_backend() == "cpu":
        hlo = compiled.plan.lower(params, scenes, jnp.int32(2), rng).compile().as_text()
        assert "__ynn_fusion" not in hlo, "the planner's compiler options did not reach XLA"


# ------------------------------------------------------------------------------------------------------------
# The tokens-first Mixer layout
# ------------------------------------------------------------------------------------------------------------

# Float32 sums of the same few hundred terms in another order: a few ulp of the largest term.
LAYOUT_RTOL = 1e-5


def test_token_dense_is_nn_dense_on_the_transposed_layout():
    """TokenDense on [tokens, ...] is the reference's transpose -> nn.Dense -> transpose, values and gradients."""
    x = jax.random.normal(jax.random.key(0), (16, 3, 5, 8))
    params = {"kernel": jax.random.normal(jax.random.key(1), (16, 12)) / 4,
              "bias": jax.random.normal(jax.random.key(2), (12,))}
    weights = jax.random.normal(jax.random.key(3), (12, 3, 5, 8))
    assert jax.tree.map(jnp.shape, TokenDense(12).init(jax.random.key(0), x)["params"]) == \
        jax.tree.map(jnp.shape, params)

    def ours(x, p):
        return TokenDense(12).apply({"params": p}, x)

    def transposed(x, p):
        return jnp.moveaxis(nn.Dense(12).apply({"params": p}, jnp.moveaxis(x, 0, -1)), -1, 0)

    np.testing.assert_allclose(ours(x, params), transposed(x, params), rtol=LAYOUT_RTOL, atol=LAYOUT_RTOL)
    grads = [jax.grad(lambda x, p, f=f: jnp.vdot(f(x, p), weights), argnums=(0, 1))(x, params)
             for f in (ours, transposed)]
    for a, b in zip(*(jax.tree.leaves(g) for g in grads)):
        np.testing.assert_allclose(a, b, rtol=LAYOUT_RTOL, atol=LAYOUT_RTOL * float(jnp.abs(b).max()))


def test_mixer_stem_equals_the_reference_layout():
    """mix_and_pool (tokens first) against the reference's [items, tokens, channels] Mixer written out with
    nn.Dense and transposes, from the same parameters."""
    class Stem(nn.Module):
        @nn.compact
        def __call__(self, x):
            return mix_and_pool(x, mixer_tokens=6, mixer_channels=10, block_names=["blocks_0"], dropout_rate=0.0,
                                train=False)

    x = jax.random.normal(jax.random.key(0), (2, 3, 7, 5))
    params = Stem().init(jax.random.key(1), x)["params"]
    params = jax.tree.map(lambda p: p + 0.1 * jnp.cos(jnp.arange(p.size).reshape(p.shape)), params)

    def mlp(p, x):
        h = layers.gelu(x @ p["fc1"]["kernel"] + p["fc1"]["bias"], approximate=False)
        return h @ p["fc2"]["kernel"] + p["fc2"]["bias"]

    def norm(p, x):
        return layers.TorchLayerNorm().apply({"params": p}, x)

    def over_tokens(p, x):
        return jnp.swapaxes(mlp(p, jnp.swapaxes(x, -1, -2)), -1, -2)

    y = over_tokens(params["token_pre_project"], mlp(params["channel_pre_project"], x))  # [2, 3, 6, 10]
    block = params["blocks_0"]
    y = y + over_tokens(block["tokens_mlp"], norm(block["norm1"], y))
    y = y + mlp(block["channels_mlp"], norm(block["norm2"], y))
    np.testing.assert_allclose(Stem().apply({"params": params}, x), y.mean(axis=-2), rtol=LAYOUT_RTOL,
                               atol=LAYOUT_RTOL)


# ------------------------------------------------------------------------------------------------------------
# Training mode and the residual switch
# ------------------------------------------------------------------------------------------------------------


def test_drop_path_drops_whole_samples():
    x = jnp.ones((4000, 3, 2))
    out = np.asarray(DropPath(0.25).apply({}, x, train=True, rngs={"dropout": jax.random.key(0)}))
    per_sample = out.reshape(4000, -1)
    assert set(np.unique(per_sample)) <= {np.float32(0.0), np.float32(1.0) / np.float32(0.75)}
    assert (per_sample.min(axis=1) == per_sample.max(axis=1)).all()  # one decision per sample
    assert abs((per_sample[:, 0] == 0).mean() - 0.25) < 0.03
    np.testing.assert_array_equal(np.asarray(DropPath(0.25).apply({}, x, train=False)), np.asarray(x))


def test_dropout_only_in_training(params, scenes):
    @functools.partial(jax.jit, static_argnames="train")
    def loss(p, s, x_t, t, rng, train):
        enc_rng, dec_rng = jax.random.split(rng)
        enc = network.encode(p, CFG, s, train=train, rng=enc_rng if train else None)
        return network.denoise(p, CFG, enc, x_t, t, 0, train=train, rng=dec_rng if train else None)

    x_t, t = noisy_trajectories(), jnp.array([0.5, 0.5])
    a = loss(params, scenes, x_t, t, jax.random.key(0), train=True)
    b = loss(params, scenes, x_t, t, jax.random.key(0), train=True)
    c = loss(params, scenes, x_t, t, jax.random.key(1), train=True)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.abs(np.asarray(a - c)).max() > 1e-3
    enc, _ = encode_jit(params, scenes)
    precomputed = denoise_jit(params, condition_jit(params, enc), x_t, t, jnp.int32(0))
    per_call = loss(params, scenes, x_t, t, jax.random.key(0), train=False)  # condition computed inside the call
    np.testing.assert_allclose(np.asarray(per_call), np.asarray(precomputed), atol=1e-5)
    with pytest.raises(ValueError, match="rng"):
        network.encode(params, CFG, scenes, train=True)


def test_paper_residuals_switch(params, encoded):
    """With the last block's mlp2 zeroed, the reference block outputs exactly zero (no residual), the paper variant
    passes x through (x + FFN(x))."""
    last = f"blocks_{CFG.model.decoder_depth - 1}"
    trunk = params["decoder"]["trunk"]
    zeroed_mlp2 = jax.tree.map(jnp.zeros_like, trunk[last]["mlp2"])
    zeroed_trunk = {**trunk, last: {**trunk[last], "mlp2": zeroed_mlp2}}
    zeroed = {**params, "decoder": {**params["decoder"], "trunk": zeroed_trunk}}
    paper = CFG.copy_and_resolve_references()
    paper.model.paper_residuals = True
    x_t, t = noisy_trajectories(), jnp.array([0.5, 0.5])
    cond = condition_jit(params, encoded)
    reference_mode = jax.jit(lambda p: network.trunk_forward(p, CFG, cond, x_t, t).features)(zeroed)
    paper_mode = jax.jit(lambda p: network.trunk_forward(p, paper, cond, x_t, t).features)(zeroed)
    np.testing.assert_array_equal(np.asarray(reference_mode), 0.0)
    assert np.abs(np.asarray(paper_mode)).min() > 0


def test_ego_status_switch(params, scenes):
    """Off (the reference), no channel after the pose changes anything; 'velocity' changes the global condition and
    the plan, through parameters of the trunk only, and the acceleration, steering and yaw rate still do not;
    'kinematics' reads the steering and yaw rate too. An unknown setting is named."""
    def shifted(channels):
        moved = {**scenes, "ego_current_state": scenes["ego_current_state"].copy()}
        moved["ego_current_state"][:, channels] += 0.5
        return moved

    x_t, t = noisy_trajectories(), jnp.array([0.5, 0.5])
    with_status = CFG.copy_and_resolve_references()
    with_status.model.ego_status = "velocity"
    status_params = network.random_params(with_status, seed=1)
    added = set(traverse_util.flatten_dict(status_params)) - set(traverse_util.flatten_dict(params))
    assert added and all(p[:3] == ("decoder", "trunk", "ego_status_embedding") for p in added)

    def denoised(config, p, scene):
        enc = network.encode(p, config, scene)
        cond = network.precompute_condition(p, config, enc)
        return cond.route_encoding, network.denoise(p, config, cond, x_t, t, 0)

    kinematics = CFG.copy_and_resolve_references()
    kinematics.model.ego_status = "kinematics"
    kinematic_params = network.random_params(kinematics, seed=1)
    cases = ((CFG, params, slice(4, 10), False), (with_status, status_params, slice(4, 6), True),
             (with_status, status_params, slice(6, 10), False), (kinematics, kinematic_params, slice(8, 10), True))
    for config, p, channels, changes in cases:
        run = jax.jit(functools.partial(denoised, config))
        (route_a, out_a), (route_b, out_b) = run(p, scenes), run(p, shifted(channels))
        route_diff = float(jnp.abs(route_a - route_b).max())
        out_diff = float(jnp.abs(out_a - out_b).max())
        if changes:
            assert route_diff > 1e-3 and out_diff > 1e-3
        else:
            assert route_diff == 0.0 and out_diff == 0.0
    with pytest.raises(ValueError, match="ego_status must be '' or one of .*'kinematics'.*got 'speed'"):
        network.ego_status_channels("speed")
    assert network.ego_status_channels(True) == "velocity" and network.ego_status_channels(False) == ""
