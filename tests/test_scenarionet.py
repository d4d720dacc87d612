"""ScenarioNet -> planner scenes (mdiff_jax.data.scenarionet): small scenes built here in both source variants, and
real nuScenes / Waymo scenes from ../shared/data/scenarionet (skipped where absent)."""

from __future__ import annotations

import copy
import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import requires_shared
from mdiff_jax.config import data_config
from mdiff_jax.data import io, scenarionet as sn
from mdiff_jax.sim import scenario

REPO = Path(__file__).resolve().parents[1]
SHIFT = np.array([1000.0, -500.0])  # world origin of the road frame
PSI = 0.6  # road direction in the world
REAR_TO_CENTRE = 1.461
STEPS = 121  # 12 s at 10 Hz: windows at steps 20, 30, 40
MPH = 25.0


def _world(s, d):
    """Road coordinates (along, left) -> world xy."""
    s, d = np.asarray(s, float), np.asarray(d, float)
    c, n = np.array([np.cos(PSI), np.sin(PSI)]), np.array([-np.sin(PSI), np.cos(PSI)])
    return SHIFT + s[..., None] * c + d[..., None] * n


def _track(kind, s, d, valid, width, length, variant, heading=PSI, velocity=None):
    """One track in the variant's dtypes and shapes (nuScenes-like velocities: forward differences, zero at the last
    valid step, as ScenarioNet's nuScenes converter writes them)."""
    xy = _world(s, d)
    f = np.float64 if variant == "nuscenes" else np.float32
    steps = len(xy)
    if variant == "nuscenes":
        vel = np.zeros((steps, 2))
        vel[:-1] = np.diff(xy, axis=0) / 0.1
        vel[~np.concatenate([valid[1:], [False]])] = 0.0
    else:  # measured: a little sensor noise, so they are not exactly the positions' differences
        vel = velocity + np.random.default_rng(len(xy)).normal(0.0, 0.01, velocity.shape)
    size = (lambda v: np.full((steps, 1), v, f)) if variant == "nuscenes" else (lambda v: np.full(steps, v, f))
    state = {
        "position": np.concatenate([xy, np.zeros((steps, 1))], -1).astype(f) * valid[:, None],
        "heading": np.full(steps, heading, f) * valid,
        "velocity": vel.astype(f) * valid[:, None],
        "valid": valid.astype(np.float64) if variant == "nuscenes" else valid.astype(bool),
        "width": size(width), "length": size(length), "height": size(1.5),
    }
    return {"type": kind, "state": state, "metadata": {}}


def _lane_points(d, s0, s1):
    return _world(np.arange(s0, s1 + 0.1, 2.0), np.full(int((s1 - s0) / 2) + 1, d))


def make_scene(variant: str, steps: int = STEPS, dt: float = 0.1, current_time_index=None) -> dict:
    """A two-lane straight road with the ego in lane a (right), a lane b to its left, both cut at s = 80.

    ``variant``: "nuscenes" (float64, (T, 1) sizes, float valid, ego logged at its rear axle, lane polygons, no
    topology, derived velocities) or "waymo" (float32, (T,) sizes, bool valid, ego logged at its box centre, lanes
    with listed boundary road lines, exit / neighbour topology, speed limits, a traffic light on lane b0).
    """
    t = np.arange(steps) * dt
    ones = np.ones(steps, bool)
    along = np.array([np.cos(PSI), np.sin(PSI)])

    def moving(s0, speed, d=0.0, **kw):
        return dict(s=s0 + speed * t, d=np.full(steps, d), velocity=np.broadcast_to(speed * along, (steps, 2)), **kw)

    ego_rear = -20.0 + 10.0 * t
    ego_s = ego_rear if variant == "nuscenes" else ego_rear + REAR_TO_CENTRE
    ego_w, ego_l = (4.08, 1.73) if variant == "nuscenes" else (2.332, 5.286)  # nuScenes' converter swaps them
    late = t >= 1.5 - 1e-9
    specs = {
        "ego": ("VEHICLE", dict(s=ego_s, d=np.zeros(steps), velocity=np.broadcast_to(10 * along, (steps, 2))),
                ones, ego_w, ego_l),
        "car_ahead": ("VEHICLE", moving(5.0, 8.0), ones, 1.9, 4.6),
        "car_left": ("VEHICLE", moving(-10.0, 11.0, 3.5), ones, 1.9, 4.4),
        "late_car": ("VEHICLE", moving(28.0, 8.0), late, 2.0, 4.8),
        "bike": ("CYCLIST", moving(-30.0, 5.0, -1.2), ones, 0.7, 1.8),
        "ped": ("PEDESTRIAN", dict(s=np.full(steps, 8.0), d=-6.0 + 1.0 * t,
                                   velocity=np.broadcast_to(1.0 * np.array([-np.sin(PSI), np.cos(PSI)]), (steps, 2))),
                ones, 0.6, 0.6),
        "cone": ("TRAFFIC_CONE", dict(s=np.full(steps, 30.0), d=np.full(steps, -2.2), velocity=np.zeros((steps, 2))),
                 ones, 0.4, 0.4),
        "thing": ("UNSET", dict(s=np.full(steps, 3.0), d=np.full(steps, 1.0), velocity=np.zeros((steps, 2))),
                  ones, 1.0, 1.0),
    }
    tracks = {}
    for tid, (kind, m, valid, w, length) in specs.items():
        heading = PSI + (np.pi / 2 if tid == "ped" else 0.0)
        tracks[tid] = _track(kind, m["s"], m["d"], valid, w, length, variant, heading, m["velocity"])

    f = np.float64 if variant == "nuscenes" else np.float32
    lanes = {"a0": (0.0, -100, 80), "a1": (0.0, 80, 300), "b0": (3.5, -100, 80), "b1": (3.5, 80, 300)}
    features = {}
    for lid, (d, s0, s1) in lanes.items():
        centre = _lane_points(d, s0, s1)
        feature = {"type": "LANE_SURFACE_STREET", "polyline": np.concatenate([centre, np.zeros((len(centre), 1))],
                                                                            -1).astype(f)}
        if variant == "nuscenes":
            left, right = _lane_points(d + 1.75, s0, s1), _lane_points(d - 1.75, s0, s1)
            feature["polygon"] = np.concatenate([left, right[::-1], left[:1]]).astype(f)
        else:
            feature.update({
                "speed_limit_mph": MPH, "speed_limit_kmh": MPH * 1.609344, "interpolating": False,
                "entry_lanes": np.array([{"a1": 1, "b1": 3}[lid]] if lid in ("a1", "b1") else [], np.int64),
                "exit_lanes": np.array([{"a0": 2, "b0": 4}[lid]] if lid in ("a0", "b0") else [], np.int64),
                "left_boundaries": [{"lane_start_index": "0", "lane_end_index": str(len(centre) - 1),
                                     "boundary_type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
                                     "boundary_feature_id": "line_mid" if d == 0 else "line_left"}],
                "right_boundaries": [{"lane_start_index": "0", "lane_end_index": str(len(centre) - 1),
                                      "boundary_type": "ROAD_LINE_SOLID_SINGLE_WHITE",
                                      "boundary_feature_id": "line_right" if d == 0 else "line_mid"}],
                "left_neighbor": [{"feature_id": {"a0": "3", "a1": "4"}[lid]}] if d == 0 else [],
                "right_neighbor": [{"feature_id": {"b0": "1", "b1": "2"}[lid]}] if d != 0 else [],
            })
        features[lid] = feature
    if variant == "waymo":  # Waymo-style integer ids, referenced by topology fields and lights
        features = {str(n + 1): features[k] for n, k in enumerate(("a0", "a1", "b0", "b1"))}
    for lid, d in (("line_right", -1.75), ("line_mid", 1.75), ("line_left", 5.25)):
        points = _lane_points(d, -100, 300)
        features[lid] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": points.astype(f)}
    dynamic = {}
    if variant == "waymo":
        states = ["LANE_STATE_GO" if k < int(round(4.0 / dt)) else "LANE_STATE_STOP" for k in range(steps)]
        dynamic["tl"] = {"type": "TRAFFIC_LIGHT", "lane": 3, "state": {"object_state": states},
                         "stop_point": np.zeros(3, f)}
    metadata = {"sdc_id": "ego", "dataset": variant, "scenario_id": f"test_{variant}",
                "ts": (np.arange(steps) * dt).astype(f)}
    if variant == "nuscenes":
        metadata.update({"map": "test-map", "sample_rate": dt})
    if current_time_index is not None:
        metadata["current_time_index"] = current_time_index
    return {"id": f"test_{variant}", "metadata": metadata, "tracks": tracks, "map_features": features,
            "dynamic_map_states": dynamic}


@pytest.fixture(scope="module")
def cfg():
    return data_config()


def _convert(raw, cfg, **kw):
    src = sn.read_scenario(raw, "test.pkl")
    written, skipped = sn.convert_scenario(src, cfg, **kw)
    return src, dict(written), skipped


def _valid_rows(block, channels=8):
    return np.abs(block[..., :channels]).reshape(block.shape[0], -1).sum(-1) > 0


@pytest.fixture(scope="module")
def converted(cfg):
    return {v: _convert(make_scene(v), cfg) for v in ("nuscenes", "waymo")}


@pytest.mark.parametrize("variant", ["nuscenes", "waymo"])
def test_variants_convert_in_the_ego_frame(converted, cfg, variant):
    src, scenes, skipped = converted[variant]
    assert sorted(scenes) == [20, 30, 40] and skipped == []
    assert src.velocity_derived == (variant == "nuscenes")
    for current, scene in scenes.items():
        io.validate_scene(scene, cfg)
        scenario.validate(scene)
        np.testing.assert_allclose(scene["sim_ego_state"][cfg.time_len - 1, :3], 0.0, atol=2e-3)
        np.testing.assert_array_equal(scene["ego_current_state"][:4], [0, 0, 1, 0])
        np.testing.assert_allclose(scene["ego_current_state"][4:8], [10, 0, 0, 0], atol=0.05)
        k = np.arange(1, cfg.future_len + 1)
        np.testing.assert_allclose(scene["ego_agent_future"][:, 0], 1.0 * k, atol=5e-3)
        np.testing.assert_allclose(scene["ego_agent_future"][:, 1:], 0.0, atol=5e-3)
        assert str(scene["token"]).endswith(f"_{current:04d}")


def test_both_variants_give_the_same_scene(converted):
    """float64 / (T,1) / float valid / rear-axle ego vs float32 / (T,) / bool valid / box-centre ego."""
    a, b = converted["nuscenes"][1][30], converted["waymo"][1][30]
    for key in ("ego_agent_future", "neighbor_agents_past", "neighbor_agents_future", "static_objects"):
        np.testing.assert_allclose(a[key], b[key], atol=0.05, err_msg=key)  # float32, velocity noise
    np.testing.assert_allclose(a["lanes"][..., :8], b["lanes"][..., :8], atol=0.02)


@pytest.mark.parametrize("variant", ["nuscenes", "waymo"])
def test_neighbours_ordered_as_the_reference(converted, cfg, variant):
    scene = converted[variant][1][20]
    past = scene["neighbor_agents_past"]
    valid = _valid_rows(past[:, -1])
    assert valid.sum() == 5  # ped, car_left, bike, car_ahead, late_car; the cone is static, UNSET is not converted
    distance = np.linalg.norm(past[valid, -1, :2], axis=-1)
    assert np.all(np.diff(distance) >= 0)
    np.testing.assert_array_equal(past[0, -1, 8:], [0, 1, 0])  # the pedestrian is nearest
    kinds = past[valid, -1, 8:].argmax(-1)
    assert sorted(kinds.tolist()) == [0, 0, 0, 1, 2]
    late = np.flatnonzero(np.isclose(past[:, -1, 7], 4.8))[0]  # late_car (length 4.8), first logged at step 15
    np.testing.assert_array_equal(past[late, :15], np.broadcast_to(past[late, 15], past[late, :15].shape))
    np.testing.assert_allclose(past[late, -1, 4:6], [8.0, 0.0], atol=0.05)  # absolute velocity, ego-frame axes
    statics = scene["static_objects"]
    np.testing.assert_array_equal(statics[0, 6:], [0, 0, 1, 0])  # traffic cone
    assert _valid_rows(statics, 10).sum() == 1
    # sim rows 0..n-1 are the neighbour slots
    n = int(valid.sum())
    np.testing.assert_array_equal(scene["sim_agent_slot"][:n], np.arange(n))
    now = cfg.time_len - 1
    np.testing.assert_allclose(scene["sim_agent_state"][:n, now, :2], past[:n, -1, :2], atol=1e-4)


@pytest.mark.parametrize("variant", ["nuscenes", "waymo"])
def test_kinematics_consistent(converted, cfg, variant):
    scene = converted[variant][1][30]
    past = scene["neighbor_agents_past"]
    valid = _valid_rows(past[:, -1])
    moved = (past[valid, 2:, :2] - past[valid, :-2, :2]) / 0.2
    np.testing.assert_allclose(moved[:, 5:], past[valid, 6:-1, 4:6], atol=0.05)  # after the late car's padding
    future = scene["ego_agent_future"]
    np.testing.assert_allclose(np.diff(future[:, :2], axis=0) / 0.1, np.broadcast_to([10, 0], (79, 2)), atol=0.05)


@pytest.mark.parametrize("variant", ["nuscenes", "waymo"])
def test_lanes_boundaries_route_limits_lights(converted, cfg, variant):
    src, scenes, _ = converted[variant]
    scene = scenes[20]
    lanes = scene["lanes"]
    assert lanes.shape == (cfg.lane_num, cfg.lane_len, 12)
    valid = _valid_rows(lanes)
    assert valid.sum() == 4
    step = np.linalg.norm(np.diff(lanes[valid, :, :2], axis=1), axis=-1)
    np.testing.assert_allclose(step, np.broadcast_to(step[:, :1], step.shape), rtol=1e-3)  # equal arc lengths
    np.testing.assert_allclose(lanes[valid, :, 4:6], np.broadcast_to([0, 1.75], (4, cfg.lane_len, 2)), atol=0.02)
    np.testing.assert_allclose(lanes[valid, :, 6:8], np.broadcast_to([0, -1.75], (4, cfg.lane_len, 2)), atol=0.02)
    route = scene["route_lanes"]
    route_valid = _valid_rows(route)
    if variant == "nuscenes":  # the lanes the ego drove along (no topology, no neighbours)
        assert route_valid.sum() == 2
        np.testing.assert_allclose(route[route_valid, :, 1], 0.0, atol=0.02)
        assert not scene["lanes_has_speed_limit"].any()
        np.testing.assert_array_equal(lanes[valid, 0, 8:], np.broadcast_to([0, 0, 0, 1], (4, 4)))
    else:  # plus the left neighbours (the roadblock)
        assert route_valid.sum() == 4
        limit = scene["lanes_speed_limit"][valid, 0]
        np.testing.assert_allclose(limit, MPH * 0.44704, rtol=1e-5)
        assert scene["lanes_has_speed_limit"][valid].all()
        b0 = np.flatnonzero(valid & (np.abs(lanes[:, 0, 1] - 3.5) < 0.1) & (lanes[:, 0, 0] < 0))[0]
        np.testing.assert_array_equal(lanes[b0, 0, 8:], [1, 0, 0, 0])  # green at 2 s
        np.testing.assert_array_equal(scenes[40]["lanes"][b0, 0, 8:], [0, 0, 1, 0])  # red from 4 s
        assert (scene["sim_traffic_light"] == sn.RED).any() and (scene["sim_traffic_light"] == sn.GREEN).any()
    # topology in the sim records: a0 -> a1 (inferred for nuScenes)
    first = src.lanes.ids.index("a0" if variant == "nuscenes" else "1")
    second = src.lanes.ids.index("a1" if variant == "nuscenes" else "2")
    assert src.lanes.successors[first] == [second]
    centre = scene["sim_lane_centerline"]
    route_rows = scene["sim_route_lanes"][scene["sim_route_lanes"] >= 0]
    assert len(route_rows) == (2 if variant == "nuscenes" else 4)
    a0 = [r for r in range(centre.shape[0]) if scene["sim_lane_valid"][r].any() and abs(centre[r, 0, 1]) < 0.1
          and centre[r, 0, 0] < 0]
    assert len(a0) == 1
    assert scene["sim_lane_successors"][a0[0], 0] >= 0
    assert (scene["sim_ego_lane"] == a0[0]).any()


def test_missing_optional_fields(cfg):
    raw = make_scene("waymo")
    del raw["dynamic_map_states"]
    del raw["metadata"]["ts"]  # Waymo has no sample_rate either: 10 Hz assumed
    del raw["tracks"]["car_ahead"]["state"]["velocity"]
    del raw["tracks"]["ped"]["state"]["width"]
    for track in raw["tracks"].values():
        del track["state"]["height"]
    for feature in raw["map_features"].values():
        feature.pop("left_boundaries", None)  # boundaries then come from the road lines nearby
    src, scenes, skipped = _convert(raw, cfg)
    assert sorted(scenes) == [20, 30, 40] and not skipped
    scene = scenes[20]
    past = scene["neighbor_agents_past"]
    car = np.flatnonzero(np.isclose(past[:, -1, 7], 4.6))[0]
    np.testing.assert_allclose(past[car, -1, 4:6], [8.0, 0.0], atol=0.05)  # from the positions
    ped = np.flatnonzero(past[:, -1, 9] == 1)[0]
    np.testing.assert_allclose(past[ped, -1, 6], sn._DEFAULT_SIZE[sn.PEDESTRIAN][0])
    valid = _valid_rows(scene["lanes"])
    np.testing.assert_allclose(scene["lanes"][valid, :, 5], 1.75, atol=0.02)
    np.testing.assert_array_equal(scene["lanes"][valid, 0, 8:], np.broadcast_to([0, 0, 0, 1], (4, 4)))


def test_ego_invalid_and_too_short_windows_are_skipped_with_reasons(cfg):
    raw = make_scene("nuscenes")
    state = raw["tracks"]["ego"]["state"]
    state["valid"][105] = 0.0
    state["position"][105] = 0.0
    _, scenes, skipped = _convert(raw, cfg)
    assert sorted(scenes) == [20]
    assert [(s.step, s.reason) for s in skipped] == [(30, "ego_invalid"), (40, "ego_invalid")]
    assert "source step 105" in skipped[0].detail
    _, scenes, skipped = _convert(make_scene("waymo", steps=60), cfg)
    assert not scenes and [(s.step, s.reason) for s in skipped] == [(None, "too_short")]


def test_short_past_is_padded_as_invalid_by_default(cfg):
    raw = make_scene("waymo", steps=91, current_time_index=10)  # Waymo Open Motion: 1.1 s past + 8 s future
    _, scenes, skipped = _convert(raw, cfg, min_past_steps=cfg.time_len)  # the full 2 s asked for: none
    assert not scenes and skipped[0].reason == "too_short"
    _, scenes, skipped = _convert(raw, cfg)
    assert sorted(scenes) == [10] and not skipped
    scene = scenes[10]
    assert int(scene["meta_logged_past_steps"]) == 11
    np.testing.assert_allclose(scene["sim_ego_state"][cfg.time_len - 1, :3], 0.0, atol=2e-3)
    n = int(_valid_rows(scene["neighbor_agents_past"][:, -1]).sum())  # the late car is not there yet
    assert n == 4 and not scene["sim_agent_valid"][:, :10].any() and scene["sim_agent_valid"][:n, 10:].all()
    past = scene["neighbor_agents_past"]
    assert not past[:, :10].any()  # the 10 frames before the log: invalid, all zero as the format marks them
    assert _valid_rows(past[:n, 10:].reshape(-1, 1, past.shape[-1])).all()  # the 11 logged ones: all observed
    step = np.diff(past[:n, 10:, :2], axis=1) / 0.1  # the logged frames move as the logged velocities say
    np.testing.assert_allclose(step, past[:n, 11:, 4:6], atol=0.05)
    _, scenes, _ = _convert(raw, cfg, min_past_steps=5, stride=5)  # an explicit minimum admits more windows
    assert sorted(scenes) == [5, 10] and int(scenes[5]["meta_logged_past_steps"]) == 6


def test_other_rates_are_resampled(converted, cfg):
    _, scenes, _ = _convert(make_scene("waymo", steps=241, dt=0.05), cfg)
    assert sorted(scenes) == [20, 30, 40]
    reference = converted["waymo"][1][30]
    for key in ("ego_agent_future", "neighbor_agents_past", "lanes"):
        np.testing.assert_allclose(scenes[30][key], reference[key], atol=0.03, err_msg=key)


def test_files_summary_and_program(tmp_path, cfg):
    src_dir = tmp_path / "src"
    src_dir.mkdir()
    for variant in ("nuscenes", "waymo"):
        with open(src_dir / f"{variant}.pkl", "wb") as f:
            pickle.dump(make_scene(variant), f)
    short = make_scene("waymo", steps=60)
    short["metadata"]["scenario_id"] = "short"
    with open(src_dir / "short.pkl", "wb") as f:
        pickle.dump(short, f)
    (src_dir / "broken.pkl").write_bytes(b"not a pickle")
    no_ego = copy.deepcopy(short)
    no_ego["metadata"]["sdc_id"] = "nobody"
    with open(src_dir / "no_ego.pkl", "wb") as f:
        pickle.dump(no_ego, f)
    out = tmp_path / "out"
    reports = [sn.convert_file(p, out, cfg) for p in sn.source_files([src_dir])]
    summary = sn.summarize(reports)
    assert summary["files"] == 5 and summary["windows_written"] == 6
    assert summary["skipped_by_reason"]["too_short"] == 1
    assert summary["failed_by_reason"] == {"unreadable": 1, "bad_format": 1}
    files = sorted(out.glob("*.npz"))
    assert [f.name for f in files][:1] == ["test-map_test_nuscenes_0020.npz"]
    scene = io.load_scene(files[0], cfg, extra_prefixes=("sim_", "meta_"))
    assert scene["sim_ego_state"].shape == (cfg.time_len + cfg.future_len, 7)

    out2 = tmp_path / "out2"
    result = subprocess.run([sys.executable, "-m", "experiments.convert_scenarionet", f"--src={src_dir / 'waymo.pkl'}",
                             f"--out={out2}", "--stride=20"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    line = json.loads(result.stdout.strip().splitlines()[-1])
    assert line["files"] == 1 and line["windows_written"] == 2 and line["windows_skipped"] == 0
    assert json.loads((out2 / "conversion_summary.json").read_text())["summary"]["windows_written"] == 2


# ----------------------------------------------------------------------------------------------------------------
# Real scenes.


@pytest.fixture(scope="module")
def real(cfg):
    folder = requires_shared("data", "scenarionet")
    out = {}
    for name in ("nuscenes_scene-0103", "waymo_eb4b91b10ca94ff2"):
        src = sn.read_scenario(sn.load_source(folder / f"{name}.pkl"), name)
        written, skipped = sn.convert_scenario(src, cfg, stride=30)
        out[name] = (src, written, skipped)
    return out


@pytest.mark.parametrize("name", ["nuscenes_scene-0103", "waymo_eb4b91b10ca94ff2"])
def test_real_scenes(real, cfg, name):
    src, written, skipped = real[name]
    assert len(written) >= 3 and not skipped
    now = cfg.time_len - 1
    errors = []
    for current, scene in written:
        io.validate_scene(scene, cfg)
        scenario.validate(scene)
        # Frame: the ego at the origin heading along +x at the current step.
        np.testing.assert_allclose(scene["sim_ego_state"][now, :3], 0.0, atol=1e-3)
        ego_world = src.xy[src.ego, current]
        assert np.linalg.norm(ego_world) > 1.0  # the frame really moved
        # Neighbours nearest first, and the nearest agents of the source are the ones chosen.
        past = scene["neighbor_agents_past"]
        valid = _valid_rows(past[:, -1])
        distance = np.linalg.norm(past[valid, -1, :2], axis=-1)
        assert np.all(np.diff(distance) >= -1e-4)
        others = np.arange(len(src.ids)) != src.ego
        present = int((src.valid[:, current] & others & np.isin(src.kind, (0, 1, 2))).sum())
        assert valid.sum() == min(cfg.agent_num, present)
        # Kinematics: velocities agree with the positions.
        xy, v = past[..., :2], past[..., 4:6]
        ok = valid[:, None] & (np.linalg.norm(xy[:, 2:] - xy[:, :-2], axis=-1) > 0)
        errors.append(np.linalg.norm((xy[:, 2:] - xy[:, :-2]) / 0.2 - v[:, 1:-1], axis=-1)[ok])
        first_step = scene["ego_agent_future"][0, :2] / 0.1
        np.testing.assert_allclose(first_step, scene["ego_current_state"][4:6], atol=1.0)
        # Lanes: 20 points equally spaced by arc length, boundaries on either side.
        lanes = scene["lanes"]
        lane_ok = _valid_rows(lanes)
        assert lane_ok.sum() >= 20
        step = np.linalg.norm(np.diff(lanes[lane_ok, :, :2], axis=1), axis=-1)
        np.testing.assert_allclose(step, np.broadcast_to(step.mean(1, keepdims=True), step.shape), rtol=0.03, atol=1e-3)
        left, right = lanes[lane_ok, :, 4:6], lanes[lane_ok, :, 6:8]
        tangent = lanes[lane_ok, :-1, 2:4]
        cross_left = tangent[..., 0] * left[:, :-1, 1] - tangent[..., 1] * left[:, :-1, 0]
        cross_right = tangent[..., 0] * right[:, :-1, 1] - tangent[..., 1] * right[:, :-1, 0]
        assert np.mean(cross_left > 0) > 0.99 and np.mean(cross_right < 0) > 0.99
        assert _valid_rows(scene["route_lanes"]).sum() >= 1
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.2 and np.quantile(errors, 0.9) < 0.5, (np.median(errors), np.quantile(errors, 0.9))
    if name.startswith("waymo"):
        assert src.lanes.topology_from_source and not src.velocity_derived
        assert any(scene["lanes_has_speed_limit"].any() for _, scene in written)
    else:
        assert src.velocity_derived and not src.lanes.topology_from_source
        assert not any(scene["lanes_has_speed_limit"].any() for _, scene in written)
        assert any(_valid_rows(scene["static_objects"], 10).any() for _, scene in written)


def test_real_waymo_traffic_lights(cfg):
    folder = requires_shared("data", "scenarionet")
    src = sn.read_scenario(sn.load_source(folder / "waymo_2a1e44d405a6833f.pkl"), "waymo_2a1e")
    written, skipped = sn.convert_scenario(src, cfg, min_past_steps=cfg.time_len)
    assert not written and skipped[0].reason == "too_short"  # 1.1 s of past
    written, skipped = sn.convert_scenario(src, cfg)  # by default the past before the log is padded
    assert [c for c, _ in written] == [10] and not skipped
    scene = written[0][1]
    controlled = [src.lanes.ids.index(lane) for lane in ("272", "316", "317", "321")]  # LANE_STATE_STOP from step 6
    assert (src.lights[controlled, 6:] == sn.RED).all() and (src.lights[controlled, :6] == sn.UNKNOWN).all()
    assert (scene["sim_traffic_light"] == sn.RED).any()  # those lanes are > 100 m away, so only in the sim crop


def _broken(edit):
    raw = copy.deepcopy(make_scene("waymo"))
    edit(raw)
    return raw


def _ego(raw):
    return raw["tracks"][raw["metadata"]["sdc_id"]]


@pytest.mark.parametrize("edit, message", [
    (lambda raw: raw.clear(), r"no 'metadata'"),
    (lambda raw: raw.pop("tracks"), r"no 'tracks'"),
    (lambda raw: raw["metadata"].update(sdc_id="nobody"), r"metadata.sdc_id 'nobody' names no track"),
    (lambda raw: _ego(raw)["state"].pop("position"), r"track .*: no state.position"),
    (lambda raw: _ego(raw)["state"].update(position=np.zeros(5)), r"position: shape \(5,\), expected \(T, 2\|3\)"),
    (lambda raw: _ego(raw)["state"].update(position=[["a", "b"]] * 3), r"position: not numeric"),
    (lambda raw: _ego(raw)["state"].update(valid=np.ones(7)), r"valid: 7 steps, the track has 121"),
    (lambda raw: raw["metadata"].update(ts=np.zeros(STEPS)), r"metadata.ts is not increasing"),
])
def test_format_errors_name_the_field(edit, message):
    with pytest.raises(sn.ScenarioFormatError, match=message):
        sn.read_scenario(_broken(edit), "broken.pkl")
    with pytest.raises(sn.ScenarioFormatError, match="expected a dict, got list"):
        sn.read_scenario([], "broken.pkl")


def test_other_tracks_must_match_the_scene_length():
    def shorten(raw):
        other = next(k for k in raw["tracks"] if k != raw["metadata"]["sdc_id"])
        raw["tracks"][other]["state"]["position"] = raw["tracks"][other]["state"]["position"][:50]
    with pytest.raises(sn.ScenarioFormatError, match=r"track .*: 50 steps, the scene has 121"):
        sn.read_scenario(_broken(shorten), "broken.pkl")
