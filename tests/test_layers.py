"""The plain layers against the PyTorch formulas they reproduce, written out here in numpy (float64)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from mdiff_jax.model.layers import LAYER_NORM_EPS, Mlp, MultiHeadAttention, TorchLayerNorm, gelu


def _layer_norm_reference(x, scale, bias, eps):
    centred = x - x.mean(-1, keepdims=True)
    return centred / np.sqrt((centred**2).mean(-1, keepdims=True) + eps) * scale + bias


def test_layer_norm_is_torchs_with_eps_1e5():
    """eps 1e-5, not Flax's 1e-6: on rows of variance ~1e-5 the two give visibly different outputs."""
    rng = np.random.default_rng(0)
    x = np.concatenate([3.0 * rng.normal(size=(4, 48)) + 1.5, 3e-3 * rng.normal(size=(4, 48))]).astype(np.float32)
    scale, bias = (1.0 + rng.normal(size=48) / 4).astype(np.float32), rng.normal(size=48).astype(np.float32)
    out = TorchLayerNorm().apply({"params": {"scale": scale, "bias": bias}}, x)
    ours = _layer_norm_reference(x.astype(np.float64), scale, bias, LAYER_NORM_EPS)
    np.testing.assert_allclose(out, ours, rtol=1e-5, atol=1e-5)
    flax_default = _layer_norm_reference(x.astype(np.float64), scale, bias, 1e-6)
    assert np.abs(ours[4:] - flax_default[4:]).max() > 0.1


def test_exact_and_tanh_gelu():
    x = np.linspace(-6.0, 6.0, 1001).astype(np.float32)
    np.testing.assert_allclose(gelu(x, approximate=False), x * 0.5 * (1 + erf(x / np.sqrt(2.0))), atol=2e-6)
    tanh_form = 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x**3)))
    np.testing.assert_allclose(gelu(x, approximate=True), tanh_form, atol=2e-6)
    assert np.abs(np.asarray(gelu(x, approximate=True)) - np.asarray(gelu(x, approximate=False))).max() > 1e-4


def test_mlp_is_fc1_gelu_fc2_with_dropout_only_in_training():
    x = jax.random.normal(jax.random.key(0), (64, 12))
    mlp = Mlp(hidden_features=20, out_features=6, dropout_rate=0.5)
    variables = mlp.init(jax.random.key(1), x)
    p = variables["params"]
    assert {k: v["kernel"].shape for k, v in p.items()} == {"fc1": (12, 20), "fc2": (20, 6)}
    expected = gelu(x @ p["fc1"]["kernel"] + p["fc1"]["bias"], approximate=False) @ p["fc2"]["kernel"] + \
        p["fc2"]["bias"]
    np.testing.assert_allclose(mlp.apply(variables, x), expected, rtol=1e-6, atol=1e-6)
    trained = mlp.apply(variables, x, train=True, rngs={"dropout": jax.random.key(2)})
    assert np.abs(np.asarray(trained - expected)).max() > 1e-2
    with pytest.raises(Exception, match="dropout"):
        mlp.apply(variables, x, train=True)  # training without a dropout rng is an error, not a silent identity


def _attention_reference(query, context, params, num_heads, key_padding_mask):
    """torch.nn.MultiheadAttention with the packed projections split as in our parameters, in float64."""
    p = {k: np.asarray(v, np.float64) for k, v in params.items() if k != "out_proj"}
    d = query.shape[-1]
    hd = d // num_heads
    q = query @ p["q_kernel"] + p["q_bias"]
    kv = context @ p["kv_kernel"] + p["kv_bias"]
    k, v = kv[..., :d], kv[..., d:]
    split = lambda a: a.reshape(a.shape[0], a.shape[1], num_heads, hd).transpose(0, 2, 1, 3)  # noqa: E731
    scores = split(q) @ split(k).transpose(0, 1, 3, 2) / np.sqrt(hd)
    scores = np.where(key_padding_mask[:, None, None, :], -np.inf, scores)
    weights = np.exp(scores - scores.max(-1, keepdims=True))
    weights /= weights.sum(-1, keepdims=True)
    out = (weights @ split(v)).transpose(0, 2, 1, 3).reshape(query.shape)
    return out @ np.asarray(params["out_proj"]["kernel"]) + np.asarray(params["out_proj"]["bias"])


def test_attention_is_torchs_multihead_attention_with_a_key_padding_mask():
    rng = np.random.default_rng(0)
    query, context = rng.normal(size=(2, 5, 16)), rng.normal(size=(2, 7, 16))
    mask = np.zeros((2, 7), bool)
    mask[1, 3:] = True  # scene 1: keys 3..6 are padding
    attn = MultiHeadAttention(embed_dim=16, num_heads=4)
    variables = attn.init(jax.random.key(0), jnp.asarray(query, jnp.float32), jnp.asarray(context, jnp.float32))
    out = attn.apply(variables, jnp.asarray(query, jnp.float32), jnp.asarray(context, jnp.float32), mask)
    expected = _attention_reference(query, context, variables["params"], 4, mask)
    np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-5)
    moved = context.copy()
    moved[1, 3:] += 5.0  # padded keys carry no weight
    out_moved = attn.apply(variables, jnp.asarray(query, jnp.float32), jnp.asarray(moved, jnp.float32), mask)
    np.testing.assert_allclose(out_moved[1], out[1], atol=1e-6)
    assert np.abs(np.asarray(out_moved[0] - out[0])).max() == 0.0  # scene 0's context did not change
