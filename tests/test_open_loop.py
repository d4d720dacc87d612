"""Open-loop statistics (paper Table 1 columns) on hand-built trajectories, and the evaluation over heads."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import random_scene
from mdiff_jax.data import io
from mdiff_jax.data.loader import SceneDataset
from mdiff_jax.eval import open_loop
from mdiff_jax.model import network
from mdiff_jax.rl import rewards

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.configs.micro import get_config  # noqa: E402


def _straight(speed: float, steps: int = 80) -> jnp.ndarray:
    x = speed * 0.1 * jnp.arange(1, steps + 1, dtype=jnp.float32)
    return jnp.stack([x, jnp.zeros_like(x), jnp.ones_like(x), jnp.zeros_like(x)], -1)


def test_constant_speed_statistics_are_exact(small_cfg):
    scene = {k: jnp.asarray(v) for k, v in random_scene(np.random.default_rng(0), small_cfg).items()}
    scene["ego_current_state"] = jnp.asarray([0, 0, 1, 0, 15.0, 0, 0, 0, 0, 0], jnp.float32)
    scene["static_objects"] = jnp.zeros_like(scene["static_objects"])
    scene["neighbor_agents_future"] = jnp.zeros_like(scene["neighbor_agents_future"])
    steps = small_cfg.future_len
    plan = _straight(15.0, steps)
    stats = open_loop.trajectory_statistics(plan, plan, scene)
    np.testing.assert_allclose(float(stats["velocity"]), 15.0, rtol=1e-5)
    assert float(stats["acceleration"]) < 1e-3 and float(stats["jerk"]) < 1e-2
    assert float(stats["mid_speed_pct"]) == 100.0 and float(stats["low_speed_pct"]) == 0.0
    assert float(stats["ade"]) == 0.0 and float(stats["fde"]) == 0.0
    assert float(stats["start_offset"]) < 1e-6
    slower = open_loop.trajectory_statistics(_straight(5.0, steps), plan, scene)
    np.testing.assert_allclose(float(slower["fde"]), 10.0 * 0.1 * steps, rtol=1e-5)  # 10 m/s slower
    assert float(slower["low_speed_pct"]) == 100.0
    np.testing.assert_allclose(float(slower["start_offset"]), 1.0, rtol=1e-5)  # 0.5 m instead of 1.5 m


def test_start_offset_is_the_junction_that_dominates_the_jerk(small_cfg):
    scene = {k: jnp.asarray(v) for k, v in random_scene(np.random.default_rng(0), small_cfg).items()}
    scene["ego_current_state"] = jnp.asarray([0, 0, 1, 0, 10.0, 0, 0, 0, 0, 0], jnp.float32)
    plan = _straight(10.0, small_cfg.future_len)
    shifted = plan.at[:, 1].add(0.3)  # the same smooth plan, 0.3 m to the left of where it should start
    smooth = open_loop.trajectory_statistics(plan, plan, scene)
    offset = open_loop.trajectory_statistics(shifted, plan, scene)
    np.testing.assert_allclose(float(offset["start_offset"]), 0.3, rtol=1e-5)
    # A first step of 1.044 m instead of 1 m: accelerations +4.4 and -4.4 m/s^2, jerks -88 and +44 m/s^3.
    assert float(offset["jerk"]) > 100 * max(float(smooth["jerk"]), 1e-3)
    assert float(offset["acceleration"]) > 0.05 > float(smooth["acceleration"])
    # The plan's own jerk does not see the junction: the shifted plan is as smooth as the aligned one.
    assert float(offset["plan_jerk"]) < 1e-2 and float(smooth["plan_jerk"]) < 1e-2


def test_plan_jerk_sees_a_wiggle_inside_the_plan_and_only_it(small_cfg):
    scene = {k: jnp.asarray(v) for k, v in random_scene(np.random.default_rng(0), small_cfg).items()}
    scene["ego_current_state"] = jnp.asarray([0, 0, 1, 0, 10.0, 0, 0, 0, 0, 0], jnp.float32)
    plan = _straight(10.0, small_cfg.future_len)
    k = 3  # the first waypoint whose jerks are all past the junction (small_cfg plans few steps)
    wiggled = plan.at[k, 0].add(0.01)  # waypoint p_{k+1} 1 cm ahead
    stats = open_loop.trajectory_statistics(wiggled, plan, scene)
    jerks = np.asarray(rewards.kinematics(wiggled, scene, rewards.RewardSettings())["jerk"])
    # p_{k+1} enters jerk[k-1 .. k+2], all past the junction values, as (1, -3, 3, -1) x 0.01 m / dt^3.
    np.testing.assert_allclose(jerks[k - 1:k + 3], [10.0, -30.0, 30.0, -10.0], atol=0.1)
    own = len(jerks) - open_loop.JUNCTION_JERKS
    np.testing.assert_allclose(float(stats["plan_jerk"]) * own, 80.0, atol=1.0)
    np.testing.assert_allclose(float(stats["jerk"]) * len(jerks), 80.0, atol=1.0)


def test_evaluate_open_loop_reports_every_head_and_the_expert(tmp_path):
    config = get_config()
    config.model.strategies = ("base", "aggressive")
    rng = np.random.default_rng(1)
    for i in range(5):
        io.save_scene(tmp_path / f"s{i}.npz", random_scene(rng, config.data), config.data)
    params = network.init_params(config, jax.random.key(0))
    result = open_loop.evaluate_open_loop(config, params, SceneDataset(tmp_path, config.data), batch_size=2)
    assert result["num_scenes"] == 5 and set(result["strategies"]) == {"base", "aggressive"}
    for row in list(result["strategies"].values()) + [result["expert"]]:
        assert set(row) == set(open_loop.TABLE1_COLUMNS)
        assert all(np.isfinite(v) for v in row.values())
    assert result["expert"]["ade"] == 0.0
    table = open_loop.table1_markdown(result)
    assert "| aggressive |" in table and "| expert |" in table


def test_paired_ade_summary_compares_scene_by_scene():
    model = np.array([1.0, 2.0, 3.0, 30.0])  # one heavy tail: the model's mean loses, its median and share win
    cv = np.array([2.0, 3.0, 4.0, 5.0])
    summary = open_loop.paired_ade_summary(model, cv)
    assert summary["model"] == 9.0 and summary["constant_velocity"] == 3.5
    assert summary["model_median"] == 2.5 and summary["constant_velocity_median"] == 3.5
    assert summary["model_better_pct"] == 75.0 and summary["num_scenes"] == 4
    difference = model - cv  # -1, -1, -1, 25
    assert np.isclose(summary["difference_stderr"], np.std(difference, ddof=1) / 2.0)
    with pytest.raises(ValueError, match=r"\(3,\) and \(4,\)"):
        open_loop.paired_ade_summary(model[:3], cv)
