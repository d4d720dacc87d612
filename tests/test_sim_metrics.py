"""Closed-loop metrics (closed_loop_metrics.md §8, §9) on hand-built trajectories, and the geometry kernels (§7)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mdiff_jax.sim import metrics as cl
from mdiff_jax.sim import geometry as geo

T = 40
DT = 0.1
LANE_HALF_WIDTH = 1.75


def straight_map(num_lanes=2, limit=15.0):
    """One straight lane along +x from -50 to 250 m (y = 0), padded to ``num_lanes`` rows."""
    x = np.linspace(-50.0, 250.0, 21)
    centre = np.zeros((num_lanes, 21, 2), np.float32)
    centre[0, :, 0] = x
    left, right = centre.copy(), centre.copy()
    left[0, :, 1], right[0, :, 1] = LANE_HALF_WIDTH, -LANE_HALF_WIDTH
    valid = np.zeros((num_lanes, 21), bool)
    valid[0] = True
    return {
        "lane_centerline": centre, "lane_left": left, "lane_right": right, "lane_valid": valid,
        "lane_speed_limit": np.array([limit] + [0.0] * (num_lanes - 1), np.float32),
        "lane_has_speed_limit": np.array([True] + [False] * (num_lanes - 1)),
        "lane_successors": np.full((num_lanes, 4), -1, np.int32),
        "lane_is_connector": np.zeros(num_lanes, bool),
        "intersection_polygon": np.zeros((1, 8, 2), np.float32),
        "intersection_valid": np.zeros((1, 8), bool),
    }


def episode(speed=10.0, y=0.0, heading=0.0, direction=1.0, accel=None, agents=(), limit=15.0, expert_speed=None):
    """Ego driving along x at ``speed`` (``direction`` -1: backwards), optional agents [(x, y, h, vx, w, l, type)]."""
    t = np.arange(T) * DT
    x = direction * speed * t
    pose = np.stack([x, np.full(T, y), np.full(T, heading)], -1).astype(np.float32)
    expert_speed = speed if expert_speed is None else expert_speed
    te = np.arange(T + 1) * DT
    expert = np.stack([expert_speed * te, np.zeros(T + 1), np.zeros(T + 1)], -1).astype(np.float32)
    accel = np.zeros(T, np.float32) if accel is None else np.asarray(accel, np.float32)
    num_agents = max(len(agents), 1)
    state = np.zeros((num_agents, T, 5), np.float32)
    valid = np.zeros((num_agents, T), bool)
    size = np.ones((num_agents, 2), np.float32)
    kind = np.full(num_agents, -1, np.int32)
    for i, (ax, ay, ah, avx, w, l, k) in enumerate(agents):
        state[i, :, 0] = ax + avx * t
        state[i, :, 1] = ay
        state[i, :, 2] = ah
        state[i, :, 3] = avx
        valid[i], size[i], kind[i] = True, (w, l), k
    ep = {
        "ego_pose": pose, "ego_speed": np.full(T, speed, np.float32), "ego_accel_lon": accel,
        "ego_accel_lat": np.zeros(T, np.float32), "ego_accel_rear": np.abs(accel), "valid": np.ones(T, bool),
        "agent_state": state, "agent_valid": valid, "agent_size": size, "agent_type": kind, "expert_pose": expert,
    }
    ep.update(straight_map(limit=limit))
    return ep


@pytest.fixture(scope="module")
def score():
    return jax.jit(cl.score_episode)


def test_clean_drive_scores_one(score):
    out = jax.device_get(score(episode()))
    for name in cl.METRIC_NAMES:
        # The expert's progress covers one sample more than the ego's (§2: N vs T = N - 1).
        assert out[name] == pytest.approx((T - 1) / T if name == "progress" else 1.0, abs=1e-5), name
        assert out[name + "_valid"]
    assert out["score"] == pytest.approx(1.0 - 5 * (1 - (T - 1) / T) / 16, abs=1e-5)
    assert out["mean_speed"] == pytest.approx(10.0)


def test_front_collision_is_at_fault(score):
    # A stopped vehicle 20 m ahead: the ego (10 m/s, never braking) hits it.
    out = jax.device_get(score(episode(agents=[(22.0, 0.0, 0.0, 0.0, 2.0, 4.5, cl.VEHICLE)])))
    assert out["no_collision"] == 0.0
    assert out["ttc"] == 0.0
    assert out["score"] == 0.0


def test_rear_ended_while_stopped_is_not_at_fault(score):
    # The ego waits at x = 0; a vehicle from behind drives into it.
    out = jax.device_get(score(episode(speed=0.0, agents=[(-10.0, 0.0, 0.0, 5.0, 2.0, 4.5, cl.VEHICLE)])))
    assert out["no_collision"] == 1.0
    assert out["ttc"] == 1.0  # a stopped ego has infinite TTC


def test_lateral_collision_at_fault_only_off_common_lanes(score):
    # A vehicle alongside drifts into the ego's side (1 m/s): not at fault while the ego is wholly in its lane,
    # at fault when the ego straddles the lane edge (a corner outside every lane: not common-or-connected).
    def sideswipe(ego_y):
        ep = episode(y=ego_y, agents=[(geo.EGO_REAR_AXLE_TO_CENTER, 3.5, 0.0, 10.0, 2.0, 4.5, cl.VEHICLE)])
        t = np.arange(T) * DT
        ep["agent_state"][0, :, 1] = 3.5 + ego_y - 1.0 * t
        ep["agent_state"][0, :, 4] = -1.0
        return ep

    assert jax.device_get(score(sideswipe(0.0)))["no_collision"] == 1.0
    out = jax.device_get(score(sideswipe(0.7)))
    assert out["drivable"] == 1.0  # 0.1 m outside: tolerated
    assert out["no_collision"] == 0.0


def test_static_object_collision_halves(score):
    out = jax.device_get(score(episode(agents=[(22.0, 0.0, 0.0, 0.0, 0.5, 0.5, cl.STATIC)])))
    assert out["no_collision"] == 0.5


def test_off_road_corner(score):
    # Ego half width 1.149: at y = 0.8 the left corners are 0.2 m outside the lane (tolerated), at y = 1.2, 0.6 m.
    assert jax.device_get(score(episode(y=0.8)))["drivable"] == 1.0
    out = jax.device_get(score(episode(y=1.2)))
    assert out["drivable"] == 0.0
    assert out["score"] == 0.0


def test_driving_backwards_and_against_the_lane(score):
    backwards = jax.device_get(score(episode(direction=-1.0)))
    assert backwards["direction"] == 0.0
    against = jax.device_get(score(episode(direction=-1.0, heading=np.pi)))
    assert against["direction"] == 0.0
    slow_back = jax.device_get(score(episode(speed=3.0, direction=-1.0)))  # 3 m per 1 s window: between 2 and 6 m
    assert slow_back["direction"] == 0.5


def test_jerk_spike_fails_comfort(score):
    # Accel swinging +-2.2 m/s^2 with a 1.5 s period: within the accel bounds, smoothed jerk ~8 m/s^3 > 4.13.
    accel = 2.2 * np.sin(2 * np.pi * np.arange(T) * DT / 1.5)
    out = jax.device_get(score(episode(accel=accel)))
    assert out["comfort"] == 0.0
    _, parts = cl.comfort(episode(accel=accel))
    assert not bool(parts["lon_jerk"]) and bool(parts["lon_accel"])
    _, parts = cl.comfort(episode(accel=np.full(T, -4.5)))  # hard constant braking: accel bound only
    assert not bool(parts["lon_accel"]) and bool(parts["lon_jerk"])


def test_ttc_violation_without_collision(score):
    # Ego holds x = 0 in the log but reports 10 m/s; a stopped vehicle 4 m beyond its bumper: TTC about 0.4 s.
    ep = episode(agents=[(1.461 + 2.588 + 4.0 + 2.25, 0.0, 0.0, 0.0, 2.0, 4.5, cl.VEHICLE)])
    ep["ego_pose"][:, 0] = 0.0
    ep["expert_pose"][:, 0] = 0.0
    out = jax.device_get(score(ep))
    assert out["no_collision"] == 1.0
    assert out["ttc"] == 0.0


def test_speeding(score):
    assert jax.device_get(score(episode(speed=10.0, limit=10.0)))["speed_limit"] == 1.0
    out = jax.device_get(score(episode(speed=11.0, limit=10.0)))
    expected = 1.0 - 1.0 * T * DT / (cl.MAX_OVERSPEED * (T - 1) * DT)
    assert out["speed_limit"] == pytest.approx(expected, abs=1e-5)


def test_progress_ratio_and_making_progress(score):
    out = jax.device_get(score(episode(speed=3.0, expert_speed=10.0)))
    assert out["progress"] == pytest.approx(3.0 * (T - 1) / (10.0 * T), abs=1e-4)
    assert out["making_progress"] == 1.0
    out = jax.device_get(score(episode(speed=0.3, expert_speed=15.0)))
    assert out["making_progress"] == 0.0
    assert out["score"] == 0.0


def test_aggregate_formula():
    m = {"no_collision": 1.0, "drivable": 1.0, "making_progress": 1.0, "direction": 0.5, "progress": 0.8,
         "ttc": 1.0, "speed_limit": 0.5, "comfort": 0.0}
    assert float(cl.aggregate(m)) == pytest.approx(0.5 * (5 * 0.8 + 5 + 4 * 0.5) / 16)
    summary = cl.summarize({"score": np.array([1.0, 0.5]), "ttc": np.array([1.0, 0.0]),
                            "ttc_valid": np.array([True, False])})
    assert summary["score"] == pytest.approx(75.0)
    assert summary["ttc"] == pytest.approx(1.0)


def test_geometry_kernels():
    a = geo.box_corners(jnp.float32(0), jnp.float32(0), jnp.float32(0), jnp.float32(2), jnp.float32(4))
    np.testing.assert_allclose(a, [[2, 1], [-2, 1], [-2, -1], [2, -1]])  # FL, RL, RR, FR
    b = geo.box_corners(jnp.float32(3.0), jnp.float32(1.0), jnp.float32(np.pi / 4), jnp.float32(2), jnp.float32(2))
    c = geo.box_corners(jnp.float32(5.0), jnp.float32(3.0), jnp.float32(np.pi / 4), jnp.float32(1), jnp.float32(1))
    assert bool(geo.convex_overlap(a, b)) and not bool(geo.convex_overlap(a, c))
    segment = jnp.array([[3.0, -5.0], [3.0, 5.0]])
    assert not bool(geo.convex_overlap(segment, a)) and bool(geo.convex_overlap(segment + jnp.array([-1.5, 0]), a))
    # Non-convex L-shape with padding vertices.
    poly = jnp.array([[0, 0], [4, 0], [4, 1], [1, 1], [1, 4], [0, 4], [9, 9], [9, 9]], jnp.float32)
    valid = jnp.arange(8) < 6
    pts = jnp.array([[0.5, 3.0], [3.0, 3.0], [3.0, 0.5]])
    np.testing.assert_array_equal(geo.point_in_polygon(pts, poly, valid), [True, False, True])
    np.testing.assert_allclose(geo.point_polygon_distance(pts, poly, valid), [0.0, 2.0, 0.0], atol=1e-6)
    s, d, h = geo.project_polyline(jnp.array([2.5, 1.0]), jnp.array([[0.0, 0.0], [2.0, 0.0], [2.0, 4.0]]),
                                   jnp.ones(3, bool))
    assert float(s) == pytest.approx(3.0) and float(d) == pytest.approx(0.5) and float(h) == pytest.approx(np.pi / 2)
