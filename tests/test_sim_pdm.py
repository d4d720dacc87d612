"""The route's centre line and the rule-based planner (mdiff_jax.sim.route, mdiff_jax.sim.pdm) on roads built by
hand."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mdiff_jax.config import data_config
from mdiff_jax.sim import geometry, metrics, pdm, rollout, route, scenario

import road_scenes

STEPS = 100


def _turn():
    t = np.arange(road_scenes.LOG_STEPS) * 0.1
    path = road_scenes.arc_path([(60.0, 0.0), (12 * np.pi / 2, 1 / 12), (120.0, 0.0)])
    return road_scenes.road_scenario(path, 9.0 - 4.0 * np.exp(-((t - 8.5) / 2.5) ** 2), lane_length=10.0,
                                     connectors=[(58.0, 80.0)],
                                     junction=[(56.0, -4.0), (76.0, -4.0), (76.0, 16.0), (56.0, 16.0)])


def _stopped_car():
    """12 m/s on a straight road towards a car standing 70 m ahead (the log passes through it: the planner must not)."""
    path = road_scenes.arc_path([(400.0, 0.0)])
    speeds = np.full(road_scenes.LOG_STEPS, 12.0)
    standing = road_scenes.car_following(path, speeds, 70.0, np.zeros(road_scenes.LOG_STEPS))
    return road_scenes.road_scenario(path, speeds, agents=[standing])


def _curve():
    return road_scenes.road_scenario(road_scenes.arc_path([(250.0, 1 / 60)]), np.full(road_scenes.LOG_STEPS, 12.0))


def test_route_path_follows_the_lanes_through_a_turn():
    scn = _turn()
    path = np.asarray(jax.jit(route.route_path)(scn, jnp.asarray(scn["ego_state"][road_scenes.CURRENT, :3])))
    logged = scn["ego_state"][road_scenes.CURRENT:, :2]
    # The log drives the lanes' centre lines; the path samples them every metre, so every logged pose is within half
    # a metre of a path point, and the path heads the way the lanes do.
    assert np.linalg.norm(logged[:, None] - path[None, :, :2], axis=-1).min(1).max() < 0.5
    np.testing.assert_allclose(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1), route.SPACING, atol=0.05)
    assert abs(np.unwrap(path[:, 2])[-1] - path[0, 2] - np.pi / 2) < 0.05  # a left turn of 90 degrees


def test_route_path_changes_lanes_where_the_route_lane_ends():
    # Two parallel lanes: the ego's ends after 60 m; the route goes on in the other. The path blends across the
    # lane's last stretch instead of stopping at its end.
    scn = _curve_free_lane_drop()
    path = np.asarray(jax.jit(route.route_path)(scn, jnp.zeros(3)))
    lateral = path[:, 1]
    assert abs(lateral[0]) < 0.1 and abs(lateral[150] - 3.5) < 0.1
    assert np.abs(np.diff(lateral)).max() < 0.4  # a blend (smoothstep over a 20 m lane: 0.33 m/m), not a step


def _curve_free_lane_drop():
    straight = road_scenes.road_scenario(road_scenes.arc_path([(300.0, 0.0)]), np.full(road_scenes.LOG_STEPS, 10.0),
                                         lane_length=20.0)
    lanes = int((straight["lane_valid"].any(-1)).sum())
    left = {k: straight[k].copy() for k in ("lane_centerline", "lane_left", "lane_right")}
    scn = dict(straight)
    # A second lane 3.5 m to the left, in the same roadblocks; the ego's lane ends at its fourth segment (60 m).
    for k in left:
        scn[k] = straight[k].copy()
        scn[k][lanes:2 * lanes] = straight[k][:lanes] + np.array([0.0, 3.5], np.float32)
    for k in ("lane_valid", "lane_speed_limit", "lane_has_speed_limit", "lane_is_connector", "traffic_light"):
        scn[k] = straight[k].copy()
        scn[k][lanes:2 * lanes] = straight[k][:lanes]
    scn["lane_roadblock"] = straight["lane_roadblock"].copy()
    scn["lane_roadblock"][lanes:2 * lanes] = np.arange(lanes)
    successors = straight["lane_successors"].copy()
    successors[lanes:2 * lanes] = np.where(straight["lane_successors"][:lanes] >= 0,
                                           straight["lane_successors"][:lanes] + lanes, -1)
    end = 2 + int(np.argmin(np.abs(straight["lane_centerline"][:lanes, 0, 0] - 60.0)))
    successors[end - 1, 0] = -1
    scn["lane_valid"][end:lanes] = False
    scn["lane_successors"] = successors
    scn["route_lanes"] = np.full(64, -1, np.int32)
    route_rows = [i for i in range(2 * lanes) if scn["lane_valid"][i].any()]
    scn["route_lanes"][:len(route_rows)] = route_rows
    return scn


def _episodes(scns):
    fn = rollout.make_rollout(pdm.pdm_closed_planner, data_config=data_config(), current=road_scenes.CURRENT,
                              num_steps=STEPS)
    return jax.device_get(fn(scenario.stack(scns), jnp.zeros(STEPS, jnp.int32), jax.random.key(0)))


@pytest.fixture(scope="module")
def episodes():
    return _episodes([_curve(), _turn(), _stopped_car()])


def test_rule_based_planner_drives_a_curve_and_a_turn(episodes):
    out = jax.device_get(metrics.score_batch({k: v[:2] for k, v in episodes.items()}))
    np.testing.assert_array_equal(out["drivable"], 1.0)
    np.testing.assert_array_equal(out["no_collision"], 1.0)
    assert np.all(out["progress"] > 0.8)
    # The turn is taken near its curve speed limit (3 m/s^2 on 12 m: 6 m/s; IDM brakes towards it with a lag), not
    # at the road's 25 m/s.
    yaw_step = np.abs(np.gradient(np.unwrap(episodes["ego_pose"][1][:, 2])))
    turning = episodes["ego_speed"][1][yaw_step > 0.03]
    assert turning.size > 10 and turning.max() < 9.0 and turning.mean() < 7.5


def test_rule_based_planner_stops_behind_a_standing_car(episodes):
    ep = {k: v[2] for k, v in episodes.items()}
    centre = geometry.ego_center(jnp.asarray(ep["ego_pose"]))
    car = ep["agent_state"][0, -1]
    bumper_gap = float(car[0] - 4.8 / 2 - (centre[-1, 0] + geometry.EGO_LENGTH / 2))
    assert ep["ego_speed"][-1] < 0.3
    assert pdm.IDM_MIN_GAP * 0.5 < bumper_gap < 4.0  # IDM's standstill gap (1 m), give or take the tracker
    out = jax.device_get(metrics.score_episode(ep))
    assert float(out["no_collision"]) == 1.0
