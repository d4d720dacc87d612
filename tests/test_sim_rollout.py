"""Closed-loop simulator (closed_loop_metrics.md §2 - §7) on synthetic scenes: baselines' sanity scores, the
strategy schedule without recompilation, planner intervals, reactive agents, the observation builder, benchmark."""

import os
import subprocess
import sys
from pathlib import Path

import ml_collections
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mdiff_jax.config import data_config as make_data_config
from mdiff_jax.data.synthetic import generate_scenes
from mdiff_jax.sim import metrics as cl
from mdiff_jax.eval import closed_loop_eval
from mdiff_jax.sim import rollout, scenario

import road_scenes

ROOT = Path(__file__).resolve().parents[1]

STEPS = 60
INDICES = (0, 1, 5, 9)  # left turn, ramp merge, curve with a lane change, left turn


@pytest.fixture(scope="module")
def data_config():
    return make_data_config()


@pytest.fixture(scope="module")
def scenes(data_config):
    return generate_scenes(0, INDICES, data_config)


@pytest.fixture(scope="module")
def scn(scenes):
    return scenario.stack([scenario.from_scene(s) for s in scenes])


def run(planner, scn, data_config, schedule=None, **kw):
    fn = rollout.make_rollout(planner, data_config=data_config, current=int(scn["current_index"][0]),
                              num_steps=STEPS, **kw)
    schedule = jnp.zeros(STEPS, jnp.int32) if schedule is None else schedule
    return fn, jax.device_get(cl.score_batch(fn(scn, schedule, jax.random.key(0))))


def swerve_planner(obs, strategy_id, rng):
    """Leaves the road: 2 m/s^2 of lateral drift (10 m left after about 3 s)."""
    del strategy_id, rng
    v = jnp.maximum(obs["ego_current_state"][:, 4], 5.0)
    t = jnp.arange(1, 81) * 0.1
    x, y = v[:, None] * t, jnp.broadcast_to(1.0 * t ** 2, (v.shape[0], 80))
    h = jnp.arctan2(2.0 * t, v[:, None])
    return jnp.stack([x, y, jnp.cos(h), jnp.sin(h)], -1)[:, None]


def speed_by_strategy_planner(obs, strategy_id, rng):
    """Straight ahead at 2 m/s under strategy 0 and 8 m/s under any other (to exercise the schedule)."""
    del rng
    v = jnp.where(strategy_id == 0, 2.0, 8.0)
    t = jnp.arange(1, 81) * 0.1
    x = jnp.broadcast_to(v * t, (obs["ego_current_state"].shape[0], 80))
    z = jnp.zeros_like(x)
    return jnp.stack([x, z, z + 1, z], -1)[:, None]


def test_scenario_validate_rejects_missing_keys(scenes):
    bad = {k: v for k, v in scenes[0].items() if k != "sim_lane_valid"}
    with pytest.raises(scenario.ScenarioError, match="sim_lane_valid"):
        scenario.validate(bad)


def _built_roads():
    """A 15 s curve at speed, a straight road with a stop, and a junction turn, each driven exactly by its log."""
    curve = road_scenes.road_scenario(road_scenes.arc_path([(280.0, 1 / 80)]), np.full(road_scenes.LOG_STEPS, 15.0))
    t = np.arange(road_scenes.LOG_STEPS) * 0.1
    stop = road_scenes.road_scenario(road_scenes.arc_path([(400.0, 0.0)]),
                                     np.clip(12.0 - 2.0 * np.maximum(t - 8.0, 0.0), 0.0, None))
    turn_path = road_scenes.arc_path([(60.0, 0.0), (12 * np.pi / 2, 1 / 12), (120.0, 0.0)])
    turn = road_scenes.road_scenario(turn_path, 9.0 - 4.0 * np.exp(-((t - 8.5) / 2.5) ** 2), lane_length=10.0,
                                     connectors=[(58.0, 80.0)],
                                     junction=[(56.0, -4.0), (76.0, -4.0), (76.0, 16.0), (56.0, 16.0)])
    return scenario.stack([curve, stop, turn])


@pytest.mark.parametrize("reactive", [False, True])
def test_log_replay_scores_as_a_perfect_driver_on_a_curve_a_stop_and_a_turn(data_config, reactive):
    # 1/80 m at 15 m/s (2.8 m/s^2 lateral) for the whole horizon, 12 m/s braking at 2 m/s^2 to a stop, a left turn
    # of radius 12 m at 5 m/s on 3.5 m lanes: the log never leaves its lane, so its replay must not either. Starting
    # with straight wheels on the curve or with nuPlan's lateral weight, the replay left the road on the curve and
    # the turn (score 0).
    fn = rollout.make_rollout(rollout.log_replay_planner, data_config=data_config, current=road_scenes.CURRENT,
                              num_steps=rollout.NUM_STEPS, reactive=reactive)
    out = jax.device_get(cl.score_batch(fn(_built_roads(), jnp.zeros(rollout.NUM_STEPS, jnp.int32),
                                            jax.random.key(0))))
    assert np.all(out["score"] >= 0.9), out["score"]
    np.testing.assert_array_equal(out["drivable"], 1.0)


def test_constant_velocity_leaves_the_curve_and_the_turn(data_config):
    fn = rollout.make_rollout(rollout.constant_velocity_planner, data_config=data_config,
                              current=road_scenes.CURRENT, num_steps=rollout.NUM_STEPS)
    out = jax.device_get(cl.score_batch(fn(_built_roads(), jnp.zeros(rollout.NUM_STEPS, jnp.int32),
                                            jax.random.key(0))))
    np.testing.assert_array_equal(out["drivable"], [0.0, 1.0, 0.0])  # straight ahead off the curve and the turn


def _log_observation(poses, step=0, horizon=80):
    """What the log-replay planners read when the ego is at the logged pose of step ``step``: ``poses`` [B, L, 3] are
    the logged poses from the first simulated step on, in the ego frame; ``log_future`` holds step's own and the next
    ``horizon``."""
    poses = jnp.asarray(poses, jnp.float32)
    return {"log_poses": poses, "log_future": poses[:, step:step + 1 + horizon]}


def test_log_replay_at_one_is_the_log_and_scales_the_pace_along_its_path():
    j = np.arange(300) * 0.1
    heading = 0.3 * np.minimum(j, 8.0)  # a left curve at 10 m/s, starting at the ego
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(heading), np.sin(heading)], -1)[:-1], 0)])
    curve = np.concatenate([xy, heading[:, None]], -1)[None]
    straight = np.stack([10.0 * j, np.zeros_like(j), np.zeros_like(j)], -1)[None]
    logs = np.concatenate([curve, straight])
    obs = _log_observation(logs)
    np.testing.assert_allclose(rollout.log_replay_at(1.0)(obs, 0, None), rollout.log_replay_planner(obs, 0, None),
                               atol=1e-4)
    k = np.arange(81) * 0.1  # waypoint 0 is the plan's pose now: the ego's place on the logged path
    # On the straight log at 10 m/s, at half and 1.2x the pace, and with the ego at the log's step 7, 1.3 m to the
    # side: the plan starts from the ego's own place on the path.
    for fraction, step in ((0.5, 0), (1.2, 0), (0.5, 7), (1.0, 7)):
        in_ego_frame = logs.copy()
        in_ego_frame[1, :, :2] -= [10.0 * 0.1 * step, 1.3 if step else 0.0]
        plan = np.asarray(rollout.log_replay_at(fraction)(_log_observation(in_ego_frame, step), 0, None))[1, 0]
        np.testing.assert_allclose(plan[:, 0], fraction * 10.0 * k, atol=1e-3)
        np.testing.assert_allclose(plan[:, 1:], np.broadcast_to([-1.3 if step else 0.0, 1.0, 0.0], (81, 3)),
                                   atol=1e-5)
    # On the curve the plan stays on the logged path, at 0.7 of the logged speed, heading along it.
    plan = np.asarray(rollout.log_replay_at(0.7)(obs, 0, None))[0, 0]
    dense = np.stack([np.interp(np.linspace(0, 299, 29901), np.arange(300), xy[:, i]) for i in (0, 1)], -1)
    assert np.min(np.linalg.norm(plan[:, None, :2] - dense[None], axis=-1), axis=1).max() < 0.01
    speed = np.linalg.norm(np.diff(plan[:, :2], axis=0), axis=-1) / 0.1
    np.testing.assert_allclose(speed, 7.0, rtol=2e-2)
    np.testing.assert_allclose(np.hypot(plan[:, 2], plan[:, 3]), 1.0, atol=1e-5)
    # An expert that waited 2 s where the ego is, then drove at 10 m/s: the plan waits as long, then goes at half.
    waiting = np.stack([np.maximum(j - 2.0, 0.0) * 10.0, np.zeros_like(j), np.zeros_like(j)], -1)[None]
    plan = np.asarray(rollout.log_replay_at(0.5)(_log_observation(waiting), 0, None))[0, 0]
    np.testing.assert_allclose(plan[:, 0], 0.5 * np.maximum(k - 2.0, 0.0) * 10.0, atol=1e-4)
    with pytest.raises(ValueError, match="must be positive, got 0.0"):
        rollout.log_replay_at(0.0)


def test_log_replay_at_a_lower_pace_drives_slower_on_the_logged_path(scn, data_config):
    _, log = run(rollout.log_replay_planner, scn, data_config)
    _, slow = run(rollout.log_replay_at(0.7), scn, data_config)
    _, same = run(rollout.log_replay_at(1.0), scn, data_config)
    # At 1 it plans from the ego's own place on the log rather than from the log's time, so an ego that lags the log
    # keeps its lag while log replay catches up (the tracker's along-track term): the same scores to 0.5 point.
    np.testing.assert_allclose(same["score"], log["score"], atol=5e-3)
    assert np.all(slow["mean_speed"] < 0.9 * log["mean_speed"])  # it brakes from the logged speed first
    assert np.all(slow["progress"] < log["progress"])
    # It follows the expert's own path, so it stays on the road and hits no one where the log does not.
    np.testing.assert_array_equal(slow["drivable"], log["drivable"])
    np.testing.assert_array_equal(slow["no_collision"], log["no_collision"])


def test_closed_loop_evaluation_adds_the_log_at_each_fraction(scenes, data_config):
    scenarios = [scenario.from_scene(s) for s in scenes]
    config = ml_collections.ConfigDict({"data": data_config.to_dict()})
    result = closed_loop_eval.evaluate_closed_loop(config, None, scenarios, num_steps=STEPS, strategies=(),
                                                   baselines=False, log_replay_fractions=(1.0, 0.7))
    assert result["strategies"] == {} and "log_replay" not in result
    assert list(result["log_replay_at"]) == ["1.000", "0.700"]
    assert list(result["per_scenario_score"]) == ["log_replay_at_1.000", "log_replay_at_0.700"]
    _, log = run(rollout.log_replay_planner, scn=scenario.stack(scenarios), data_config=data_config)
    assert result["log_replay_at"]["1.000"]["score"] == pytest.approx(cl.summarize(log)["score"], abs=0.5)
    assert result["log_replay_at"]["0.700"]["mean_speed"] < result["log_replay_at"]["1.000"]["mean_speed"]
    assert "| log replay at 0.700x | " in closed_loop_eval.markdown_table(result)


def test_evaluate_refuses_a_fraction_that_is_not_positive(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "experiments.evaluate", "--mode=closed_loop", "--random_init_config=x.py",
         f"--data={tmp_path}", f"--out={tmp_path / 'o.json'}", "--log_replay_fractions=0.9,-1"],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert result.returncode != 0
    assert "--log_replay_fractions must be positive, got 0.9,-1" in result.stderr


def test_off_road_planner_gets_zero_drivable(scn, data_config):
    _, out = run(swerve_planner, scn, data_config)
    np.testing.assert_array_equal(out["drivable"], 0.0)
    np.testing.assert_array_equal(out["score"], 0.0)


def test_strategy_schedule_changes_without_recompiling(scn, data_config):
    fn, slow = run(speed_by_strategy_planner, scn, data_config)
    switch = jnp.where(jnp.arange(STEPS) < STEPS // 3, 0, 1).astype(jnp.int32)
    mixed = jax.device_get(cl.score_batch(fn(scn, switch, jax.random.key(0))))
    assert fn._cache_size() == 1
    assert np.all(mixed["mean_speed"] > slow["mean_speed"] + 1.0)


def test_plan_interval_half_second(scn, data_config):
    _, out = run(rollout.log_replay_planner, scn, data_config, plan_interval=5)
    assert cl.summarize(out)["score"] >= 90.0


def _braking_planner(obs, strategy_id, rng):
    """Brakes at 4 m/s^2 to a stop where it is."""
    del strategy_id, rng
    v = obs["ego_current_state"][:, 4:5]
    t = jnp.arange(1, 81) * 0.1
    x = jnp.where(t < v / 4.0, v * t - 2.0 * t ** 2, v ** 2 / 8.0)
    z = jnp.zeros_like(x)
    return jnp.stack([x, z, z + 1, z], -1)[:, None]


def _follower_scene():
    """12 m/s on a straight road with a car logged 14 m behind the ego at the same speed (box centres)."""
    path = road_scenes.arc_path([(400.0, 0.0)])
    speeds = np.full(road_scenes.LOG_STEPS, 12.0)
    follower = road_scenes.car_following(path, speeds, -14.0 + 1.461, speeds)
    return scenario.stack([road_scenes.road_scenario(path, speeds, agents=[follower])])


def _overlaps_ego(ep):
    corners = cl.geo.ego_corners(ep["ego_pose"][0])
    st, size = ep["agent_state"][0, 0], ep["agent_size"][0, 0]
    boxes = cl.geo.box_corners(st[:, 0], st[:, 1], st[:, 2], jnp.full(st.shape[0], size[0]),
                               jnp.full(st.shape[0], size[1]))
    return np.asarray(cl.geo.convex_overlap(corners, boxes))


def test_reactive_agents_brake_behind_a_braking_ego_and_replay_their_log_otherwise(data_config):
    scn = _follower_scene()
    kw = dict(data_config=data_config, current=road_scenes.CURRENT, num_steps=80)
    schedule, key = jnp.zeros(80, jnp.int32), jax.random.key(0)
    run_with = lambda planner, reactive: jax.device_get(  # noqa: E731
        rollout.make_rollout(planner, reactive=reactive, **kw)(scn, schedule, key))
    # Non-reactive: the follower keeps its logged 12 m/s and drives into the stopped ego.
    assert _overlaps_ego(run_with(_braking_planner, False)).any()
    # Reactive: it brakes, stays clear of the ego and comes to rest behind it.
    reactive = run_with(_braking_planner, True)
    assert not _overlaps_ego(reactive).any()
    speed = np.linalg.norm(reactive["agent_state"][0, 0, :, 3:5], axis=-1)
    assert speed[-1] < 0.5 and np.all(np.diff(speed) <= 1e-4)
    # Behind an ego that drives its log, the reactive follower replays its own log.
    log = run_with(rollout.log_replay_planner, True)
    logged = scn["agent_state"][0, 0, road_scenes.CURRENT:road_scenes.CURRENT + 80, :2]
    np.testing.assert_allclose(log["agent_state"][0, 0, :, :2], logged, atol=0.05)


def test_observation_matches_scene_tensors(scenes, scn, data_config):
    """At the first step the observation equals the npz planner inputs (§7 observe; assembly's layout)."""
    from mdiff_jax.sim import observation

    import functools

    c = data_config
    current = int(scn["current_index"][0])
    observe = jax.jit(functools.partial(observation.observe, data_config=c))
    for b, scene in enumerate(scenes):
        s = jax.tree.map(lambda a: a[b], scn)
        ego = s["ego_state"][current]
        pose = jnp.asarray(ego[:3])
        cur = observation.ego_current_state(jnp.float32(np.hypot(*ego[3:5])), 0.0, 0.0, 0.0)
        hist = s["agent_state"][:, current - c.time_len + 1:current + 1]
        hv = s["agent_valid"][:, current - c.time_len + 1:current + 1]
        obs = jax.device_get(observe(s, hist, hv, pose, cur, current))
        np.testing.assert_allclose(obs["ego_current_state"][4], scene["ego_current_state"][4], atol=1e-3)
        # Neighbours: same current positions (the npz slots are the nearest agents too).
        ref = scene["neighbor_agents_past"][:, -1]
        got = obs["neighbor_agents_past"][:, -1]
        n = int((np.abs(ref).sum(-1) > 0).sum())
        np.testing.assert_allclose(np.sort(got[:n, 0]), np.sort(ref[:n, 0]), atol=1e-3)
        # Lanes: same count and the nearest lane's centre within 1 m.
        count = lambda x: int((np.abs(x).sum((-1, -2)) > 0).sum())
        assert abs(count(obs["lanes"]) - count(scene["lanes"])) <= 2
        assert count(obs["route_lanes"]) > 0
        np.testing.assert_allclose(obs["lanes"][0, :, :2].mean(0), scene["lanes"][0, :, :2].mean(0), atol=1.0)


def test_benchmark_function(scn, data_config):
    small = jax.tree.map(lambda a: a[:2], scn)
    out = rollout.sim_seconds_per_wall_second(rollout.constant_velocity_planner, small, data_config=data_config,
                                              current=int(scn["current_index"][0]), num_steps=10)
    assert out["batch"] == 2 and out["sim_seconds_per_wall_second"] > 0
    assert out["scenario_seconds_per_wall_second"] == pytest.approx(2 * out["sim_seconds_per_wall_second"])


def test_diffusion_planner_in_the_loop_switches_heads_mid_episode(scn, data_config):
    """The real planner (random tiny parameters, every head different, 2 solver steps) inside the scan: switching the
    head at step 5 leaves the episode as it was up to the switch and changes it after, with one compilation."""
    from experiments.configs import tiny
    from mdiff_jax.model import network

    from conftest import small_data_config

    config = tiny.get_config()
    config.data = small_data_config()
    config.data.future_len = 20  # the LQR needs more than 10 plan steps
    config.model.strategies = ("base", "aggressive")
    config.model.hidden_dim = 32
    config.model.encoder_depth = config.model.decoder_depth = 1
    config.diffusion.num_steps = 2
    params = network.random_params(config, seed=0)
    small = jax.tree.map(lambda a: a[:2], scn)
    steps = 10
    fn = rollout.make_rollout(rollout.model_planner(params, config), data_config=config.data,
                              current=int(scn["current_index"][0]), num_steps=steps, plan_interval=5)
    run = lambda schedule: jax.device_get(fn(small, jnp.asarray(schedule, jnp.int32), jax.random.key(1)))  # noqa
    base, switched = run([0] * steps), run([0] * 5 + [1] * 5)
    assert np.isfinite(switched["ego_pose"]).all()
    # Poses are recorded before each step's update: steps 0-5 are driven by the first plan in both episodes (the
    # second plan, at step 5, moves the car from step 6 on).
    np.testing.assert_array_equal(switched["ego_pose"][:, :6], base["ego_pose"][:, :6])
    assert np.abs(switched["ego_pose"][:, 7:] - base["ego_pose"][:, 7:]).max() > 1e-3
    assert fn._cache_size() == 1
