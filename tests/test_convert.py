"""Reference state_dict <-> parameter tree conversion: exact round trips, checkpoint nesting, strict errors."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import requires_shared
from mdiff_jax import convert
from mdiff_jax.config import get_base_config
from mdiff_jax.model import network

REPO = Path(__file__).resolve().parents[1]


def fixture_config():
    c = get_base_config()
    c.model.hidden_dim, c.model.encoder_depth, c.model.decoder_depth, c.model.num_heads = 64, 2, 2, 4
    return c


CFG = fixture_config()


@pytest.fixture(scope="module")
def state_dict():
    """A reference-layout state_dict: the recorded fixture if present, else one exported from a fresh init."""
    try:
        path = requires_shared("reference_parity", "A", "params.npz")
    except pytest.skip.Exception:
        return convert.state_dict_from_params(network.init_params(CFG, jax.random.key(0)), CFG)
    return convert.load_state_dict(str(path))


def test_fixture_has_the_documented_key_set():
    path = requires_shared("reference_parity", "A", "params.npz")
    state = convert.load_state_dict(str(path))
    assert len(state) == 214  # small config; 276 at the paper config
    expected = [line.split()[0] for line in path.with_name("param_shapes.txt").read_text().splitlines() if line]
    assert sorted(state) == sorted(expected)


def test_round_trip_is_exact_and_every_head_gets_the_final_layer(state_dict):
    params = convert.params_from_state_dict(state_dict, CFG)
    assert network.count_params(params["encoder"]) + network.count_params(params["decoder"]["trunk"]) + \
        network.count_params(params["decoder"]["heads"]["base"]) == sum(v.size for v in state_dict.values())
    for head in CFG.model.strategies:
        back = convert.state_dict_from_params(params, CFG, head=head)
        assert sorted(back) == sorted(state_dict)
        for key, value in state_dict.items():
            np.testing.assert_array_equal(back[key], value, err_msg=key)
    # The MHA packing: in_proj rows [0:D] are q, [D:3D] are k then v; our kernels are their transposes.
    packed = state_dict["encoder.encoder.fusion.blocks.0.attn.in_proj_weight"]
    attn = params["encoder"]["fusion"]["blocks_0"]["attn"]
    d = CFG.model.hidden_dim
    np.testing.assert_array_equal(np.asarray(attn["q_kernel"]), packed[:d].T)
    np.testing.assert_array_equal(np.asarray(attn["kv_kernel"])[:, :d], packed[d:2 * d].T)
    np.testing.assert_array_equal(np.asarray(attn["kv_bias"])[d:],
                                  state_dict["encoder.encoder.fusion.blocks.0.attn.in_proj_bias"][2 * d:])


def test_paper_config_layout_has_276_reference_keys():
    c = get_base_config()
    params = jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), network.abstract_params(c))
    state = convert.state_dict_from_params(params, c)
    assert len(state) == 276
    assert state["decoder.decoder.dit.final_layer.proj.4.weight"].shape == (324, 768)
    assert state["encoder.encoder.fusion.blocks.2.attn.in_proj_weight"].shape == (576, 192)
    assert state["decoder.decoder.dit.route_encoder.Mixer.tokens_mlp.fc1.weight"].shape == (32, 32)
    assert state["decoder.decoder.dit.t_embedder.mlp.2.weight"].shape == (192, 192)


def test_the_name_table_is_one_to_one():
    config = get_base_config()
    table = convert.reference_name_table(config)
    targets = [(key, part) for key, _, part in table.values()]
    assert len(set(targets)) == len(targets) == len(table)
    assert len({key for key, _, _ in table.values()}) == 276
    assert table[("decoder", "heads", "proj_4", "kernel")] == ("decoder.decoder.dit.final_layer.proj.4.weight", True, 0)
    assert table[("encoder", "fusion", "blocks_0", "attn", "kv_kernel")] == (
        "encoder.encoder.fusion.blocks.0.attn.in_proj_weight", True, 1)
    assert table[("decoder", "trunk", "t_embedder", "mlp_2", "bias")] == ("decoder.decoder.dit.t_embedder.mlp.2.bias",
                                                                         False, 0)


@pytest.mark.parametrize("nesting", ["ema_state_dict", "model"])
def test_checkpoint_nesting_and_ddp_prefix(state_dict, nesting):
    checkpoint = {nesting: {"module." + k: v for k, v in state_dict.items()}, "epoch": 500}
    params = convert.params_from_state_dict(checkpoint, CFG)
    np.testing.assert_array_equal(params["encoder"]["pos_emb"]["kernel"],
                                  state_dict["encoder.encoder.pos_emb.weight"].T)


def test_ema_weights_are_preferred(state_dict):
    model = dict(state_dict)
    model["encoder.encoder.pos_emb.bias"] = model["encoder.encoder.pos_emb.bias"] + 1.0
    params = convert.params_from_state_dict({"model": model, "ema_state_dict": state_dict}, CFG)
    np.testing.assert_array_equal(params["encoder"]["pos_emb"]["bias"], state_dict["encoder.encoder.pos_emb.bias"])


def test_missing_key_is_named(state_dict):
    broken = {k: v for k, v in state_dict.items() if k != "decoder.decoder.dit.blocks.1.norm3.weight"}
    with pytest.raises(ValueError, match=r"missing keys: decoder\.decoder\.dit\.blocks\.1\.norm3\.weight"):
        convert.params_from_state_dict(broken, CFG)


def test_unexpected_key_is_named(state_dict):
    broken = {**state_dict, "decoder.decoder.dit.final_layer.extra.weight": np.zeros(3, np.float32)}
    with pytest.raises(ValueError, match=r"unexpected keys: decoder\.decoder\.dit\.final_layer\.extra\.weight"):
        convert.params_from_state_dict(broken, CFG)


def test_wrong_shape_names_key_and_both_shapes(state_dict):
    broken = {**state_dict, "encoder.encoder.pos_emb.weight": np.zeros((64, 8), np.float32)}
    message = r"encoder\.encoder\.pos_emb\.weight: expected shape \[64, 7\].*found \[64, 8\]"
    with pytest.raises(ValueError, match=message):
        convert.params_from_state_dict(broken, CFG)


def test_wrong_config_fails_loudly(state_dict):
    with pytest.raises(ValueError, match="missing keys|expected shape"):
        convert.params_from_state_dict(state_dict, get_base_config())


def test_ego_status_config_is_refused(state_dict):
    config = CFG.copy_and_resolve_references()
    config.model.ego_status = "velocity"
    with pytest.raises(ValueError, match="ego_status"):
        convert.params_from_state_dict(state_dict, config)


def test_load_state_dict_formats(tmp_path, state_dict):
    path = tmp_path / "weights.npz"
    np.savez(path, **state_dict)
    loaded = convert.load_state_dict(str(path))
    assert sorted(loaded) == sorted(state_dict)
    with pytest.raises(ValueError, match="unsupported weights file"):
        convert.load_state_dict(str(tmp_path / "weights.safetensors"))
    if importlib.util.find_spec("torch") is None:
        with pytest.raises(ImportError, match="needs PyTorch"):
            convert.load_state_dict(str(tmp_path / "weights.pth"))


def test_convert_reference_program(tmp_path, state_dict):
    checkpoint, workdir = tmp_path / "reference.npz", tmp_path / "run"
    np.savez(checkpoint, **state_dict)
    overrides = ["--config.model.hidden_dim=64", "--config.model.encoder_depth=2", "--config.model.decoder_depth=2",
                 "--config.model.num_heads=4", "--config.model.strategies=('base','aggressive')"]
    result = subprocess.run(
        [sys.executable, "-m", "experiments.convert_reference", f"--state_dict={checkpoint}", f"--workdir={workdir}",
         "--config=experiments/configs/paper.py", *overrides],
        cwd=REPO, capture_output=True, text=True, check=False,
        env={"PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"},
    )
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["heads"] == ["base", "aggressive"]
    from mdiff_jax.training.run_dir import load_params

    config, params = load_params(workdir)
    assert config.model.hidden_dim == 64 and tuple(config.model.strategies) == ("base", "aggressive")
    for head in ("base", "aggressive"):
        np.testing.assert_array_equal(params["decoder"]["heads"][head]["proj_4"]["kernel"],
                                      state_dict["decoder.decoder.dit.final_layer.proj.4.weight"].T)
