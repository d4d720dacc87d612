"""highway-env adapter (mdiff_jax.sim.highway) and experiments.highway.

Needs the optional extra (``pip install -e '.[highway]'``); without it every test but the import checks skips.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mdiff_jax.data.io import validate_scene
from mdiff_jax.data.scene import INPUT_KEYS

ROOT = Path(__file__).resolve().parents[1]
MICRO = ROOT / "tests" / "configs" / "micro.py"
SKIP_MESSAGE = "highway-env is not installed (optional extra): pip install -e '.[highway]' to run these tests"


@pytest.fixture(scope="module")
def hw():
    pytest.importorskip("highway_env", reason=SKIP_MESSAGE)
    pytest.importorskip("gymnasium", reason=SKIP_MESSAGE)
    return importlib.import_module("mdiff_jax.sim.highway")


@pytest.fixture(scope="module")
def micro_config():
    spec = importlib.util.spec_from_file_location("micro_config", MICRO)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config()


def test_missing_extra_raises_a_clear_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "highway_env", None)  # as if not installed
    monkeypatch.delitem(sys.modules, "mdiff_jax.sim.highway", raising=False)
    with pytest.raises(ImportError, match=r"pip install -e '\.\[highway\]'"):
        importlib.import_module("mdiff_jax.sim.highway")


def test_mdiff_jax_does_not_import_highway_env():
    code = ("import sys, mdiff_jax, mdiff_jax.planner, mdiff_jax.sim.rollout, mdiff_jax.sim.metrics; "
            "assert 'highway_env' not in sys.modules and 'gymnasium' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)


def test_scene_tensors_follow_the_spec_in_the_ego_frame(hw, micro_config):
    c = micro_config.data
    env = hw.make_env("highway-v0", {"vehicles_count": 8, "initial_lane_id": 1, "duration": 5})
    env.reset(seed=3)
    adapter = hw.HighwayAdapter(c)
    adapter.reset(env)
    for _ in range(3):
        env.step(adapter.action(0.0, 0.0))
        adapter.record()
    scene = adapter.observe()
    validate_scene(scene, c, keys=INPUT_KEYS)
    np.testing.assert_allclose(scene["ego_current_state"][:4], [0, 0, 1, 0])
    assert scene["ego_current_state"][4] == pytest.approx(adapter.ego.speed, abs=1e-4)

    # Neighbours: nearest first, the current frame is where the vehicle is (box centre) in the ego frame.
    pose = adapter.ego_pose()
    assert pose[2] == pytest.approx(0.0, abs=1e-9)
    past = scene["neighbor_agents_past"]
    present = np.abs(past).sum((1, 2)) > 0
    assert present.all()  # 8 vehicles on the road, 4 slots
    dist = np.linalg.norm(past[:, -1, :2], axis=-1)
    assert (np.diff(dist) >= -1e-4).all()
    others = [v for v in adapter.road.vehicles if v is not adapter.ego]
    nearest = min(others, key=lambda v: np.linalg.norm(hw.mirror_xy(v.position) - pose[:2]))
    np.testing.assert_allclose(past[0, -1, :2], hw.to_frame(hw.mirror_xy(nearest.position), pose), atol=1e-4)
    np.testing.assert_allclose(past[0, -1, 6:], [nearest.WIDTH, nearest.LENGTH, 1, 0, 0])
    # History at 0.1 s: consecutive positions differ by the velocity times 0.1 s (backfilled frames included).
    step = np.diff(past[0, :, 0])
    np.testing.assert_allclose(step, past[0, 1:, 4] * 0.1, atol=0.05)

    # Lanes: the ego's lane runs along x through the origin, highway-env's lane 0 (LANE_LEFT of lane 1) is on the left.
    lanes = scene["lanes"][np.abs(scene["lanes"]).sum((1, 2)) > 0]
    lateral = np.round(lanes[:, :, 1].mean(1), 3)
    assert set(lateral) <= {0.0, 4.0, -4.0, -8.0}
    assert {0.0, 4.0} <= set(lateral)
    assert np.all(lanes[:, 1:, 2][lanes[:, 1:, 2] != 0] > 0)  # dx > 0: along the heading
    np.testing.assert_allclose(lanes[:, :, 5], 2.0, atol=1e-5)  # left boundary 2 m to the left (4 m lanes)
    np.testing.assert_allclose(lanes[:, :, 7], -2.0, atol=1e-5)
    np.testing.assert_allclose(lanes[0, 0, 8:], [0, 0, 0, 1])  # no traffic lights: unknown
    route = scene["route_lanes"][np.abs(scene["route_lanes"]).sum((1, 2)) > 0]
    assert len(route) and np.allclose(route[:, :, 1], 0.0, atol=1e-4)
    assert scene["lanes_has_speed_limit"].all()
    np.testing.assert_allclose(scene["route_lanes_speed_limit"][scene["route_lanes_has_speed_limit"]], 30.0)
    env.close()


def test_lane_sampling_left_is_left_on_curved_lanes(hw):
    from highway_env.road.lane import CircularLane, SineLane

    for lane in (CircularLane([0.0, 0.0], 30.0, 0.0, math.pi / 2, clockwise=True, width=4.0),
                 CircularLane([0.0, 0.0], 30.0, 0.0, -math.pi / 2, clockwise=False, width=4.0),
                 SineLane([0.0, 0.0], [100.0, 0.0], amplitude=3.0, pulsation=0.1, phase=0.0, width=3.5)):
        length = float(lane.length)
        centre, left, right = hw.sample_lane(lane, 0.0, length, 9)
        direction = np.gradient(centre, axis=0)
        for side, sign in ((left, 1.0), (right, -1.0)):
            offset = side - centre
            cross = direction[:, 0] * offset[:, 1] - direction[:, 1] * offset[:, 0]
            assert (sign * cross > 0).all()
            np.testing.assert_allclose(np.linalg.norm(offset, axis=-1), lane.width_at(0.0) / 2, rtol=1e-6)
        pieces = hw.lane_pieces(("a", "b", 0), lane)
        assert pieces[0].s0 == 0.0 and pieces[-1].s1 == pytest.approx(length)


def test_pursuit_keeps_the_lane_with_a_constant_velocity_plan(hw, micro_config):
    env = hw.make_env("highway-v0", {"vehicles_count": 3, "initial_lane_id": 1, "duration": 3})
    adapter = hw.HighwayAdapter(micro_config.data)
    episode = hw.run_episode(env, adapter, hw.constant_velocity_plan_fn(micro_config.data.future_len), seed=1)
    assert episode.steps == 30 and not episode.collided and episode.offroad_steps == 0
    assert episode.progress_m == pytest.approx(75.0, abs=1.0)  # 3 s at 25 m/s
    assert adapter.ego.lane_index[2] == 1 and abs(adapter.ego.position[1] - 4.0) < 0.05
    assert episode.mean_abs_jerk < 0.5
    env.close()


def test_one_short_episode_with_the_micro_model(hw, micro_config):
    from mdiff_jax.model import network
    from mdiff_jax.planner import Planner

    env = hw.make_env("highway-v0", {"vehicles_count": 6, "duration": 1.5})
    adapter = hw.HighwayAdapter(micro_config.data)
    fn = hw.model_plan_fn(Planner(micro_config), network.random_params(micro_config, seed=0), 0)
    plans = []
    episode = hw.run_episode(env, adapter, fn, seed=0, on_plan=lambda scene, plan: plans.append((scene, plan)))
    assert len(plans) == (3 if episode.steps == 15 else math.ceil(episode.steps / 5))
    for scene, plan in plans:
        validate_scene(scene, micro_config.data, keys=INPUT_KEYS)
        np.testing.assert_allclose(scene["ego_current_state"][:4], [0, 0, 1, 0])
        assert plan.shape == (micro_config.data.future_len, 3) and np.isfinite(plan).all()
    summary = hw.summarize([episode])
    for key in hw.METRIC_KEYS:
        assert np.isfinite(summary[key]), key
    env.close()


def test_program_prints_one_json_line_per_strategy(hw, tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "experiments.highway", f"--random_init_config={MICRO}", "--heads=base,aggressive",
         "--strategy=all", "--episodes=1", "--duration=1.0", '--env_config={"vehicles_count": 5}', "--baseline",
         f"--out={tmp_path / 'hw.jsonl'}"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert [line["strategy"] for line in lines] == ["base", "aggressive", "constant_velocity"]
    for line in lines:
        assert line["env"] == "highway-v0" and line["episodes"] == 1 and line["seeds"] == [0]
        for key in hw.METRIC_KEYS:
            assert math.isfinite(line[key]), (line["strategy"], key)
    assert (tmp_path / "hw.jsonl").read_text().count("\n") == 3
