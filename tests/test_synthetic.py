"""Tests of the synthetic scene generator: format, determinism, physics, styles, road types, traffic lights."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mdiff_jax.config import data_config
from mdiff_jax.data.io import load_scene
from mdiff_jax.data.scene import SCENE_KEYS
from mdiff_jax.data.synthetic import clock, drivers, generator, geometry, roads, traffic
from mdiff_jax.data.synthetic.assembly import SIM_NUM_AGENTS, meta_key_spec, sim_key_spec
from mdiff_jax.data.synthetic.roads import Light, RoadType
from mdiff_jax.data.synthetic.traffic import AgentType

SEED = 0
NUM_SCENES = 24
DT = 0.1


@pytest.fixture(scope="module")
def config():
    return data_config()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, config):
    """A small dataset written by the library entry point, read back with load_scene."""
    out = tmp_path_factory.mktemp("synthetic")
    summary = generator.write_dataset(out, NUM_SCENES, SEED, config, num_workers=1, batch_size=12)
    scenes = [load_scene(generator.scene_path(out, i), config, extra_prefixes=("sim_", "meta_")) for i in range(NUM_SCENES)]
    return out, summary, scenes


@pytest.fixture(scope="module")
def intersections(config):
    """Simulated intersection worlds (with the internal records, for the traffic-light checks)."""
    return generator.accepted_worlds(SEED + 1, range(10), config, road_type=RoadType.INTERSECTION)


def _ego_speed(scene):
    return np.linalg.norm(scene["sim_ego_state"][:, 3:5], axis=-1)


def _ego_limit(scene):
    """(limit, published) of the sim lane under the ego at every log step."""
    lane = scene["sim_ego_lane"]
    on_lane = lane >= 0
    limit = np.where(on_lane, scene["sim_lane_speed_limit"][np.maximum(lane, 0)], 0.0)
    return limit, on_lane & scene["sim_lane_has_speed_limit"][np.maximum(lane, 0)] & (limit > 0)


# ----------------------------------------------------------------------------------------------------------------
# Format.


def test_every_file_loads_with_the_configured_format(dataset, config):
    out, summary, scenes = dataset
    assert summary["num_scenes"] == NUM_SCENES
    written = json.loads((out / "summary.json").read_text())
    assert sum(written["style_counts"].values()) == NUM_SCENES
    assert sum(written["road_type_counts"].values()) == NUM_SCENES
    for scene in scenes:  # load_scene already validated the Diffusion Planner keys
        assert set(SCENE_KEYS) <= set(scene)


def test_sim_and_meta_keys_have_fixed_shapes(dataset, config):
    _, _, scenes = dataset
    num_steps = config.time_len + clock.LOG_FUTURE_STEPS
    expected = {**sim_key_spec(num_steps), **meta_key_spec()}
    for scene in scenes:
        present = {k for k in scene if k.startswith(("sim_", "meta_"))}
        assert present == set(expected)
        for key, (shape, dtype) in expected.items():
            assert scene[key].shape == shape and scene[key].dtype == dtype, key
        assert int(scene["sim_current_index"]) == config.time_len - 1
        assert int(scene["sim_num_steps"]) == num_steps
        assert np.isclose(float(scene["sim_dt"]), DT)


def test_ego_frame_and_current_state(dataset):
    _, _, scenes = dataset
    for scene in scenes:
        state = scene["ego_current_state"]
        np.testing.assert_allclose(state[:4], [0, 0, 1, 0])
        now = int(scene["sim_current_index"])
        np.testing.assert_allclose(scene["sim_ego_state"][now, :3], 0.0, atol=1e-4)
        np.testing.assert_allclose(state[4:6], scene["sim_ego_state"][now, 3:5], atol=1e-4)
        np.testing.assert_allclose(scene["ego_agent_future"], scene["sim_ego_state"][now + 1 : now + 81, :3], atol=1e-4)
        speed = np.hypot(*state[4:6])
        assert abs(state[9]) <= 0.95 + 1e-6 and abs(state[8]) <= 2 * np.pi / 3 + 1e-6
        if speed < 0.2:
            assert state[8] == 0.0 and state[9] == 0.0


def test_neighbours_follow_the_reference_rules(dataset, config):
    _, _, scenes = dataset
    for scene in scenes:
        past, future = scene["neighbor_agents_past"], scene["neighbor_agents_future"]
        used = np.any(past != 0, axis=(1, 2))
        count = int(used.sum())
        assert np.all(used[:count]) and not np.any(past[count:]) and not np.any(future[count:])
        distance = np.linalg.norm(past[:count, -1, :2], axis=-1)
        assert np.all(np.diff(distance) >= -1e-4)  # nearest first
        one_hot = past[:count, -1, 8:11]
        assert np.all(one_hot.sum(-1) == 1)
        np.testing.assert_allclose(np.hypot(past[:count, :, 2], past[:count, :, 3]), 1.0, atol=1e-5)
        # sim rows 0..n-1 are the neighbour slots, with the same states.
        slots = scene["sim_agent_slot"]
        assert np.array_equal(slots[:count], np.arange(count)) and np.all(slots[count:] == -1)
        now = int(scene["sim_current_index"])
        # Slots go to agents present now; more than 10 pedestrians + bicycles only if no vehicle was left out.
        present = scene["sim_agent_valid"][:, now] & np.isin(scene["sim_agent_type"], (0, 1, 2))
        left_out = present & (slots == -1)
        assert count == config.agent_num or not left_out.any()
        if one_hot[:, 1:].sum() > 10:
            assert not np.any(left_out & (scene["sim_agent_type"] == AgentType.VEHICLE))
        np.testing.assert_allclose(scene["sim_agent_state"][:count, now, :2], past[:count, -1, :2], atol=1e-4)
        valid_future = scene["sim_agent_valid"][:count, now + 1 : now + 81]
        np.testing.assert_allclose(
            np.where(valid_future[..., None], scene["sim_agent_state"][:count, now + 1 : now + 81, :3], 0.0),
            future[:count], atol=1e-4,
        )


def test_lanes_follow_the_reference_rules(dataset):
    _, _, scenes = dataset
    for scene in scenes:
        for prefix in ("lanes", "route_lanes"):
            lanes = scene[prefix]
            used = np.any(lanes[..., :8] != 0, axis=(1, 2))
            count = int(used.sum())
            assert count > 0 and np.all(used[:count]) and not np.any(lanes[count:])
            distance = np.linalg.norm(lanes[:count, :, :2], axis=-1).min(axis=1)
            assert np.all(np.diff(distance) >= -0.5)  # sorted by minimum point distance (20-point approximation)
            np.testing.assert_allclose(lanes[:count, :-1, 2:4], np.diff(lanes[:count, :, :2], axis=1), atol=1e-4)
            assert not np.any(lanes[:count, -1, 2:4])
            spacing = np.linalg.norm(np.diff(lanes[:count, :, :2], axis=1), axis=-1)
            mean_spacing = spacing.mean(axis=1, keepdims=True)
            assert np.all(np.abs(spacing - mean_spacing) <= 0.02 * mean_spacing + 0.02)  # equal arc-length steps
            assert np.all(lanes[:count, :, 8:12].sum(-1) == 1)
            width = np.linalg.norm(lanes[:count, :, 4:6] - lanes[:count, :, 6:8], axis=-1)
            assert np.all((width > 2.9) & (width < 4.0))
            limit, known = scene[f"{prefix}_speed_limit"][:count, 0], scene[f"{prefix}_has_speed_limit"][:count, 0]
            assert np.all(limit[~known] == 0) and np.all((limit[known] > 8.0) & (limit[known] < 26.0))
        # Route lanes are lanes too (same polylines).
        lane_points = {tuple(np.round(p, 3)) for p in scene["lanes"][:, 0, :2]}
        route = scene["route_lanes"][np.any(scene["route_lanes"] != 0, axis=(1, 2))]
        assert all(tuple(np.round(p, 3)) in lane_points for p in route[:, 0, :2])


def test_sim_lane_topology_is_consistent(dataset):
    _, _, scenes = dataset
    for scene in scenes:
        valid = scene["sim_lane_valid"][:, 0]
        centre = scene["sim_lane_centerline"]
        successors = scene["sim_lane_successors"]
        rows, cols = np.nonzero(successors >= 0)
        assert np.all(valid[successors[rows, cols]])
        gap = np.linalg.norm(centre[rows, -1] - centre[successors[rows, cols], 0], axis=-1)
        assert np.all(gap < 0.5)  # a successor starts where its lane ends
        route = scene["sim_route_lanes"][scene["sim_route_lanes"] >= 0]
        assert len(route) > 0 and np.all(valid[route])
        ego_lane = scene["sim_ego_lane"]
        lanes_on_route = set(route.tolist())
        on = ego_lane[ego_lane >= 0]
        assert np.mean([lane in lanes_on_route for lane in on]) > 0.9  # the expert drives its route


# ----------------------------------------------------------------------------------------------------------------
# Determinism.


def test_same_seed_and_index_give_identical_arrays(dataset, config):
    out, _, scenes = dataset
    again = generator.generate_scenes(SEED, [7, 3], config, batch_size=2)  # another batch, another order
    for index, scene in zip((7, 3), again):
        for key, value in scenes[index].items():
            assert value.dtype == scene[key].dtype and np.array_equal(value, scene[key]), key
    with np.load(generator.scene_path(out, 3)) as npz:
        assert npz["neighbor_agents_past"].tobytes() == again[1]["neighbor_agents_past"].tobytes()
    other_seed = generator.generate_scenes(SEED + 100, [3], config)[0]
    assert not np.array_equal(other_seed["ego_agent_future"], scenes[3]["ego_agent_future"])


# ----------------------------------------------------------------------------------------------------------------
# Physics.


def test_velocity_and_heading_agree_with_positions(dataset):
    _, _, scenes = dataset
    for scene in scenes:
        ego = scene["sim_ego_state"]
        central = (ego[2:, :2] - ego[:-2, :2]) / (2 * DT)
        assert np.abs(central - ego[1:-1, 3:5]).max() < 0.05
        state, valid = scene["sim_agent_state"], scene["sim_agent_valid"]
        inner = valid[:, :-2] & valid[:, 1:-1] & valid[:, 2:]
        central = (state[:, 2:, :2] - state[:, :-2, :2]) / (2 * DT)
        assert np.linalg.norm(central - state[:, 1:-1, 3:5], axis=-1)[inner].max() < 0.25
        # The ego's rear axle moves along its heading; an agent's box centre, ahead of its rear axle, also moves
        # sideways in a turn, by the yaw rate times that distance (< 0.3 x length).
        moving = np.linalg.norm(ego[:, 3:5], axis=-1) > 0.5
        direction = np.arctan2(ego[:, 4], ego[:, 3])
        assert np.abs(geometry.wrap_angle(direction - ego[:, 2]))[moving].max() < 1e-3
        heading = np.unwrap(state[..., 2], axis=1)
        yaw_rate = (heading[:, 2:] - heading[:, :-2]) / (2 * DT)
        forward = np.stack([np.cos(state[:, 1:-1, 2]), np.sin(state[:, 1:-1, 2])], -1)
        sideways = np.abs(forward[..., 0] * state[:, 1:-1, 4] - forward[..., 1] * state[:, 1:-1, 3])
        bound = np.abs(yaw_rate) * 0.3 * scene["sim_agent_size"][:, 1:2] + 0.05
        assert np.all(sideways[inner] <= bound[inner])


def test_accelerations_and_jerk_are_bounded(dataset):
    _, _, scenes = dataset
    for scene in scenes:
        speed = _ego_speed(scene)
        accel = np.diff(speed) / DT
        jerk = np.diff(accel) / DT
        assert accel.max() < 3.1 and accel.min() > -traffic.EMERGENCY_DECEL - 0.1  # expert: IDM within style limits
        assert np.abs(jerk).max() <= traffic.EMERGENCY_JERK + 0.5
        heading = np.unwrap(scene["sim_ego_state"][:, 2])
        lateral = speed[1:-1] * np.abs(heading[2:] - heading[:-2]) / (2 * DT)
        assert lateral.max() < 4.0  # curve speeds respect the drivers' lateral-acceleration limits
        state, valid = scene["sim_agent_state"], scene["sim_agent_valid"]
        vehicles = np.isin(scene["sim_agent_type"], (AgentType.VEHICLE, AgentType.BICYCLE))
        # Speed along the heading (a box centre's speed also has a yaw-rate part, not an acceleration). Drivers
        # control their speed along the lane; mid lane change the actual speed is up to ~15 % higher.
        longitudinal = state[..., 3] * np.cos(state[..., 2]) + state[..., 4] * np.sin(state[..., 2])
        both = valid[:, 1:] & valid[:, :-1] & vehicles[:, None]
        assert np.abs(np.diff(longitudinal, axis=1) / DT)[both].max() <= 1.15 * traffic.EMERGENCY_DECEL + 0.2


def test_expert_never_collides(dataset):
    _, _, scenes = dataset
    for scene in scenes:
        ego = scene["sim_ego_state"]
        width, length = scene["sim_ego_size"]
        centre = ego[:, :2] + scene["sim_ego_rear_axle_to_center"] * np.stack([np.cos(ego[:, 2]), np.sin(ego[:, 2])], -1)
        ego_box = geometry.box_corners(centre, ego[:, 2], width, length)  # [T, 4, 2]
        state, valid, size = scene["sim_agent_state"], scene["sim_agent_valid"], scene["sim_agent_size"]
        boxes = geometry.box_corners(state[..., :2], state[..., 2], size[:, None, 0], size[:, None, 1])
        assert not np.any(geometry.boxes_overlap(ego_box[None], boxes) & valid)
        # The npz view too: ego future against neighbour futures and static objects.
        future = scene["ego_agent_future"]
        centre = future[:, :2] + scene["sim_ego_rear_axle_to_center"] * np.stack([np.cos(future[:, 2]), np.sin(future[:, 2])], -1)
        ego_box = geometry.box_corners(centre, future[:, 2], width, length)
        past, neighbours = scene["neighbor_agents_past"], scene["neighbor_agents_future"]
        present = np.any(neighbours != 0, axis=-1)
        boxes = geometry.box_corners(neighbours[..., :2], neighbours[..., 2], past[:, -1:, 6], past[:, -1:, 7])
        assert not np.any(geometry.boxes_overlap(ego_box[None], boxes) & present)
        statics = scene["static_objects"][np.any(scene["static_objects"] != 0, axis=-1)]
        heading = np.arctan2(statics[:, 3], statics[:, 2])
        boxes = geometry.box_corners(statics[:, :2], heading, statics[:, 4], statics[:, 5])
        assert not np.any(geometry.boxes_overlap(ego_box[:, None], boxes[None]))


def test_speed_follows_the_limit(dataset):
    _, _, scenes = dataset
    for scene in scenes:
        limit, known = _ego_limit(scene)
        speed = _ego_speed(scene)
        # Never above the driver's own desired ratio (+ its small speed wander) on a lane with a published limit.
        ratio = float(scene["meta_desired_speed_ratio"]) * (1 + 4 * float(scene["meta_speed_wander"])) + 0.02
        assert np.all(speed[known] <= ratio * limit[known] + 0.3)


# ----------------------------------------------------------------------------------------------------------------
# Driver styles.


def test_style_mixture_proportions():
    styles, _ = drivers.sample_styles(np.random.default_rng(0), 20000)
    np.testing.assert_allclose(np.bincount(styles, minlength=4) / 20000, drivers.STYLE_PROBABILITIES, atol=0.01)
    # Per scene (the ego's style is drawn with the scene): ~200 scenes, without simulating them.
    counts = np.zeros(4, int)
    for index in range(200):
        rng = generator.scene_rng(5, index, 0)
        network = roads.build_network(rng)
        counts[traffic.populate(rng, network, traffic.SceneGeometry(network)).styles[0]] += 1
    expected = drivers.STYLE_PROBABILITIES * 200
    assert np.all(np.abs(counts - expected) <= 3.5 * np.sqrt(expected * (1 - drivers.STYLE_PROBABILITIES)))
    assert counts[drivers.Style.ORDINARY] > 2 * counts[1:].max()  # imitation sees mostly ordinary drivers


def test_style_parameters_separate_the_tails():
    _, params = drivers.sample_styles(np.random.default_rng(1), 400, drivers.Style.HURRIED)
    _, cautious = drivers.sample_styles(np.random.default_rng(2), 400, drivers.Style.CAUTIOUS)
    _, smooth = drivers.sample_styles(np.random.default_rng(3), 400, drivers.Style.SMOOTH)
    _, ordinary = drivers.sample_styles(np.random.default_rng(4), 400, drivers.Style.ORDINARY)
    assert params["desired_speed_ratio"].min() > ordinary["desired_speed_ratio"].mean() > cautious["desired_speed_ratio"].max()
    assert params["time_headway"].max() < ordinary["time_headway"].mean() < cautious["time_headway"].min()
    assert smooth["max_jerk"].max() < ordinary["max_jerk"].min()
    assert smooth["accel_time_constant"].min() > ordinary["accel_time_constant"].max()


def test_hurried_experts_drive_faster_than_cautious_ones(config):
    results = {}
    for style in (drivers.Style.HURRIED, drivers.Style.CAUTIOUS):
        scenes = generator.generate_scenes(SEED + 2, range(8), config, road_type=RoadType.STRAIGHT, style=style)
        ratios = []
        for scene in scenes:
            assert int(scene["meta_style"]) == style
            limit, known = _ego_limit(scene)
            speed = _ego_speed(scene)
            ratios.append(np.percentile(speed[known] / limit[known], 90))
        results[style] = np.mean(ratios)
    assert results[drivers.Style.HURRIED] > results[drivers.Style.CAUTIOUS] + 0.15


# ----------------------------------------------------------------------------------------------------------------
# Road types and traffic lights.


def test_every_road_type_and_intersection_movement_is_produced(config):
    kinds, movements = set(), set()
    for index in range(60):
        network = roads.build_network(generator.scene_rng(9, index, 0))
        kinds.add(network.road_type)
        if network.road_type == RoadType.INTERSECTION:
            movements.add(network.ego.maneuver)
    assert kinds == set(RoadType)
    assert movements == {roads.Maneuver.TURN_LEFT, roads.Maneuver.GO_STRAIGHT, roads.Maneuver.TURN_RIGHT}
    for road_type in RoadType:  # and each simulates into a valid scene
        scene = generator.generate_scenes(SEED + 3, [road_type], config, road_type=road_type)[0]
        assert int(scene["meta_road_type"]) == road_type
        assert str(scene["map_name"]) == f"synthetic_{road_type.name.lower()}"


def test_lights_are_encoded_on_connectors(intersections, config):
    seen = set()
    for world in intersections:
        scene = generator.to_scene(world, config)
        connector = scene["sim_lane_is_connector"] & scene["sim_lane_valid"][:, 0]
        lights = scene["sim_traffic_light"]
        assert np.all(lights[~connector] == Light.UNKNOWN)
        assert np.all(lights[connector] < Light.UNKNOWN)
        seen |= set(np.unique(lights[connector]).tolist())
        # The npz one-hot of a signalised lane is its light now (lanes matched by their first point).
        now = int(scene["sim_current_index"])
        first = {tuple(np.round(p, 3)): row for row, p in enumerate(scene["sim_lane_centerline"][:, 0])}
        for lane in scene["lanes"][np.any(scene["lanes"] != 0, axis=(1, 2))]:
            row = first.get(tuple(np.round(lane[0, :2], 3)))
            if row is not None and connector[row]:
                assert np.argmax(lane[0, 8:12]) == lights[row, now]
    assert seen == {Light.GREEN, Light.YELLOW, Light.RED}


def test_vehicles_never_cross_a_stop_line_on_red_and_do_queue(intersections):
    crossings = waiting = 0
    for world in intersections:
        records, packed = world.records, world.packed
        front = records["p"] + packed["front"][None]
        active = records["active"]
        for n in range(packed["stop_p"].shape[-1]):
            stop = packed["stop_p"][None, :, n]
            light = packed["lights"][packed["stop_light"][:, n]].T[: len(front)]
            crossed = active[:-1] & active[1:] & (front[:-1] < stop) & (front[1:] >= stop)
            assert not np.any(crossed & (light[:-1] == Light.RED))
            crossings += crossed.sum()
            waiting += np.sum(active & (records["v"] < 0.1) & (light == Light.RED) & (stop - front > 0) & (stop - front < 10))
    assert crossings > 10 and waiting > 100  # lights were met: some traffic went through, some waited


def test_parked_vehicles_and_static_objects_stand_still(dataset):
    _, _, scenes = dataset
    found_static = False
    for scene in scenes:
        kind, valid, state = scene["sim_agent_type"], scene["sim_agent_valid"], scene["sim_agent_state"]
        static = kind == AgentType.STATIC
        found_static |= bool(static.any())
        assert np.all(valid[static]) and not np.any(state[static][..., 3:5])
        assert np.all(scene["sim_agent_static_type"][static] >= 0) and np.all(scene["sim_agent_static_type"][~static] == -1)
        rows = scene["sim_agent_static_slot"]
        objects = scene["static_objects"]
        now = int(scene["sim_current_index"])
        for row in np.flatnonzero(rows >= 0):
            np.testing.assert_allclose(objects[rows[row], :2], state[row, now, :2], atol=1e-4)
            assert np.argmax(objects[rows[row], 6:]) == scene["sim_agent_static_type"][row]
        assert int((kind >= 0).sum()) <= SIM_NUM_AGENTS
    assert found_static


def test_training_windows_follow_the_same_drive(tmp_path, config):
    """Window k of a world is the scene at a later current step of the same log: its ego future is the log's from
    there, in that step's frame; only the world's own scene carries the closed loop's sim_ records."""
    world = generator.accepted_worlds(SEED, [3], config)[0]
    scenes = generator.to_scenes(world, config, windows=3)
    steps = generator.window_steps(config, 3)
    assert steps == [config.time_len - 1, 55, 170 - config.future_len]
    assert "sim_ego_state" in scenes[0] and not any(k.startswith("sim_") for k in scenes[1])
    log = scenes[0]["sim_ego_state"]  # the log in the frame of the world's own current step
    for scene, now in zip(scenes, steps):
        origin, heading = log[now, :2], log[now, 2]
        rotation = np.array([[np.cos(heading), np.sin(heading)], [-np.sin(heading), np.cos(heading)]])
        expected = (log[now + 1:now + 1 + config.future_len, :2] - origin) @ rotation.T
        np.testing.assert_allclose(scene["ego_agent_future"][:, :2], expected, atol=2e-3)
        assert scene["meta_window"] == steps.index(now)
    summary = generator.write_dataset(tmp_path, 2, SEED, config, num_workers=1, windows=3)
    assert summary["windows"] == 3
    assert sorted(p.name for p in tmp_path.glob("*.npz")) == [
        "scene_000000.npz", "scene_000000_w1.npz", "scene_000000_w2.npz",
        "scene_000001.npz", "scene_000001_w1.npz", "scene_000001_w2.npz"]
