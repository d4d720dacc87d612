"""Head transfer: every head of the K-head run plans exactly what the single pre-trained head planned."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import random_scene
from mdiff_jax.model import network
from mdiff_jax.planner import plan
from mdiff_jax.training.run_dir import load_params, read_config, transfer_heads, write_params_run

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.configs.micro import get_config  # noqa: E402


def test_transfer_copies_the_single_head_into_every_head(tmp_path):
    config = get_config()
    params = network.init_params(config, jax.random.key(0))
    # Perturb so that the (zero-initialised) head is not trivially equal to anything.
    params = jax.tree.map(lambda p: p + 0.05 * jnp.cos(jnp.arange(p.size, dtype=p.dtype).reshape(p.shape)), params)
    ema = jax.tree.map(lambda p: p * 0.5, params)
    write_params_run(tmp_path / "pre", config, params, ema)
    strategies = ["base", "aggressive", "conservative", "comfortable"]
    transfer_heads(tmp_path / "pre", tmp_path / "heads", strategies)

    heads_config, heads_params = load_params(tmp_path / "heads")
    assert tuple(heads_config.model.strategies) == tuple(strategies)
    assert tuple(read_config(tmp_path / "pre").model.strategies) == ("base",)
    scene = {k: v[None] for k, v in random_scene(np.random.default_rng(0), config.data).items()}
    rng = jax.random.key(3)
    single = jax.jit(functools.partial(plan, config=config))(ema, scene, jnp.int32(0), rng)
    planner = jax.jit(functools.partial(plan, config=heads_config))
    for strategy_id in range(len(strategies)):
        np.testing.assert_array_equal(planner(heads_params, scene, jnp.int32(strategy_id), rng), single)
    _, raw = load_params(tmp_path / "heads", ema=False)
    np.testing.assert_array_equal(raw["decoder"]["heads"]["comfortable"]["proj_4"]["kernel"],
                                  np.asarray(params["decoder"]["heads"]["base"]["proj_4"]["kernel"]))


def test_transfer_refuses_to_overwrite(tmp_path):
    config = get_config()
    write_params_run(tmp_path / "pre", config, network.init_params(config, jax.random.key(0)))
    transfer_heads(tmp_path / "pre", tmp_path / "heads", ["base", "aggressive"])
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        transfer_heads(tmp_path / "pre", tmp_path / "heads", ["base", "aggressive"])
