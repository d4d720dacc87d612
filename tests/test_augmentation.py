"""Tests of the state augmentation (reference ``diffusion_planner/utils/data_augmentation.py:StatePerturbation``)."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mdiff_jax.data.augmentation import (
    DEFAULT_HIGH,
    DEFAULT_LOW,
    NUM_REFINE,
    PACIFICA_WHEEL_BASE,
    apply_state_perturbation,
    draw_perturbation,
    perturb_current_state,
    perturb_ego_state,
)
from mdiff_jax.data.scene import BOOL_KEYS

FUTURE_LEN, AGENTS, PAST, LANES, ROUTES, LANE_LEN, STATICS = 30, 4, 6, 5, 3, 6, 3
# Current ego speeds: fast, fast, slow, fast (reversing: |vx| counts), almost stopped, fast.
SPEEDS = (8.0, 12.0, 1.5, -3.0, 0.1, 5.0)
FAST = np.abs(np.asarray(SPEEDS)) >= 2.0
PAD_LANE, PAD_ROUTE_POINTS, PAD_AGENT, PAD_STATIC = 4, slice(4, None), 3, 2


def _track(v0, acc, curvature, n, dt=0.1, x0=0.0, y0=0.0, h0=0.0):
    """x, y, heading of a constant-curvature, constant-acceleration drive at t = dt .. n dt."""
    t = dt * np.arange(1, n + 1)
    s = v0 * t + 0.5 * acc * t**2
    h = h0 + curvature * s
    if abs(curvature) < 1e-9:
        x, y = x0 + s * np.cos(h0), y0 + s * np.sin(h0)
    else:
        x = x0 + (np.sin(h) - np.sin(h0)) / curvature
        y = y0 - (np.cos(h) - np.cos(h0)) / curvature
    return np.stack([x, y, h], -1)


def _lane(rng, n):
    """A (n, 12) lane polyline with direction vectors, boundary offsets and a traffic-light one-hot."""
    start = rng.uniform(-40, 40, 2)
    heading = rng.uniform(-np.pi, np.pi)
    pts = _track(rng.uniform(20, 60), 0.0, rng.uniform(-0.05, 0.05), n, x0=start[0], y0=start[1], h0=heading)
    xy, h = pts[:, :2], pts[:, 2]
    d = np.zeros_like(xy)
    d[:-1] = xy[1:] - xy[:-1]
    normal = np.stack([-np.sin(h), np.cos(h)], -1)
    light = np.zeros((n, 4))
    light[:, rng.integers(4)] = 1.0
    return np.concatenate([xy, d, 1.8 * normal, -1.7 * normal, light], -1)


def make_batch(seed=0):
    """Physically plausible raw scenes (ego-centric) with padding rows, and two pass-through extras."""
    rng = np.random.default_rng(seed)
    B = len(SPEEDS)
    ego = np.zeros((B, 10))
    ego[:, 2] = 1.0
    ego[:, 4] = SPEEDS
    ego[:, 5] = rng.uniform(-0.3, 0.3, B)
    ego[:, 6:8] = rng.uniform(-1, 1, (B, 2))
    ego[:, 9] = rng.uniform(-0.3, 0.3, B)
    ego[:, 8] = np.arctan(ego[:, 9] * PACIFICA_WHEEL_BASE / np.maximum(np.abs(ego[:, 4]), 0.2))
    future = np.stack([_track(v, rng.uniform(-1, 1), rng.uniform(-0.03, 0.03), FUTURE_LEN) for v in SPEEDS])

    past = np.zeros((B, AGENTS, PAST, 11))
    nfuture = np.zeros((B, AGENTS, FUTURE_LEN, 3))
    for b, a in itertools.product(range(B), range(PAD_AGENT)):
        start = rng.uniform(-30, 30, 2)
        h0, v = rng.uniform(-np.pi, np.pi), rng.uniform(0, 10)
        track = _track(v, 0.0, 0.0, PAST + FUTURE_LEN, x0=start[0], y0=start[1], h0=h0)
        p = track[:PAST]
        past[b, a, :, :2], past[b, a, :, 2], past[b, a, :, 3] = p[:, :2], np.cos(p[:, 2]), np.sin(p[:, 2])
        past[b, a, :, 4:6] = v * np.stack([np.cos(h0), np.sin(h0)])
        past[b, a, :, 6:8] = (2.0, 4.5)
        past[b, a, :, 8 + a % 3] = 1.0
        nfuture[b, a] = track[PAST:]
        nfuture[b, a, FUTURE_LEN - 5:] = 0.0  # the agent leaves the log
    past[:, 0, :2] = 0.0  # first frames missing

    statics = np.zeros((B, STATICS, 10))
    statics[:, :PAD_STATIC, :2] = rng.uniform(-20, 20, (B, PAD_STATIC, 2))
    h = rng.uniform(-np.pi, np.pi, (B, PAD_STATIC))
    statics[:, :PAD_STATIC, 2], statics[:, :PAD_STATIC, 3] = np.cos(h), np.sin(h)
    statics[:, :PAD_STATIC, 4:6] = (0.5, 0.5)
    statics[:, :PAD_STATIC, 7] = 1.0

    lanes = np.stack([np.stack([_lane(rng, LANE_LEN) for _ in range(LANES)]) for _ in range(B)])
    lanes[:, PAD_LANE] = 0.0
    routes = np.stack([np.stack([_lane(rng, LANE_LEN) for _ in range(ROUTES)]) for _ in range(B)])
    routes[:, -1, PAD_ROUTE_POINTS] = 0.0
    # Real rows with some zero position channels must not be mistaken for padding.
    lanes[:, 0, :, 0] -= lanes[:, 0, :1, 0]
    statics[:, 0, 0] = 0.0
    nfuture[:, 1, 0, 0] = 0.0

    f32 = np.float32
    return {
        "ego_current_state": ego.astype(f32),
        "neighbor_agents_past": past.astype(f32),
        "static_objects": statics.astype(f32),
        "lanes": lanes.astype(f32),
        "lanes_speed_limit": rng.uniform(0, 20, (B, LANES, 1)).astype(f32),
        "lanes_has_speed_limit": rng.random((B, LANES, 1)) < 0.5,
        "route_lanes": routes.astype(f32),
        "route_lanes_speed_limit": rng.uniform(0, 20, (B, ROUTES, 1)).astype(f32),
        "route_lanes_has_speed_limit": rng.random((B, ROUTES, 1)) < 0.5,
        "ego_agent_future": future.astype(f32),
        "neighbor_agents_future": nfuture.astype(f32),
        "token": np.array([f"scene{i}" for i in range(B)]),
    }


# --- an independent per-scene NumPy port of the reference, in float64 ------------------------------------------


def _reference_scene(scene, noise, num_refine=NUM_REFINE, dt=0.1, wheel_base=PACIFICA_WHEEL_BASE):
    s = {k: np.asarray(v, np.float64).copy() for k, v in scene.items() if k != "token" and k not in BOOL_KEYS}
    st = np.zeros(9)
    st[3:] = s["ego_current_state"][4:10]
    st += noise
    st[3] = max(st[3], 0.0)
    st[8] = np.clip(st[8], -0.85, 0.85)
    ego = np.concatenate([st[:2], [np.cos(st[2]), np.sin(st[2])], st[3:7], [0.0, 0.0]])
    if abs(ego[4]) >= 0.2:
        ego[8], ego[9] = np.arctan(st[8] * wheel_base / abs(ego[4])), st[8]

    f, P = s["ego_agent_future"], num_refine
    T = (P + 1) * dt
    theta0 = math.atan2(f[P // 2, 1] - ego[1], f[P // 2, 0] - ego[0])
    v0, a0, w0 = np.hypot(*ego[4:6]), np.hypot(*ego[6:8]), ego[9]
    thT = f[P, 2]
    vT = np.hypot(*(f[P, :2] - f[P - 1, :2])) / dt
    aT = np.hypot(*(f[P, :2] - 2 * f[P - 1, :2] + f[P - 2, :2])) / dt**2
    wT = ((f[P, 2] - f[P - 1, 2] + np.pi) % (2 * np.pi) - np.pi) / dt
    rows = [np.polynomial.polynomial.polyvander(np.array([0.0]), 5)[0], [0, 1, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0],
            [T**k for k in range(6)], [k * T ** max(k - 1, 0) for k in range(6)],
            [k * (k - 1) * T ** max(k - 2, 0) for k in range(6)]]
    bx = [ego[0], v0 * np.cos(theta0), a0 * np.cos(theta0) - v0 * np.sin(theta0) * w0,
          f[P, 0], vT * np.cos(thT), aT * np.cos(thT) - vT * np.sin(thT) * wT]
    by = [ego[1], v0 * np.sin(theta0), a0 * np.sin(theta0) + v0 * np.cos(theta0) * w0,
          f[P, 1], vT * np.sin(thT), aT * np.sin(thT) + vT * np.cos(thT) * wT]
    t = dt * np.arange(1, P + 1)
    px = np.polynomial.polynomial.polyval(t, np.linalg.solve(np.array(rows, float), bx))
    py = np.polynomial.polynomial.polyval(t, np.linalg.solve(np.array(rows, float), by))
    hx = np.arctan2(np.diff(np.concatenate([[ego[1]], py])), np.diff(np.concatenate([[ego[0]], px])))
    f[:P] = np.stack([px, py, hx], -1)

    yaw, centre = st[2], ego[:2].copy()
    rot = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])

    def move(a, pos, dirs, head=None, pad=None):
        mask = None if pad is None else np.all(a[..., :pad] == 0, -1)
        for i in pos:
            a[..., i:i + 2] = (a[..., i:i + 2] - centre) @ rot.T
        for i in dirs:
            a[..., i:i + 2] = a[..., i:i + 2] @ rot.T
        if head is not None:
            a[..., head] = (a[..., head] - yaw + np.pi) % (2 * np.pi) - np.pi
        if mask is not None:
            a[mask] = 0.0

    move(ego, [0], [2, 4, 6])
    move(f, [0], [], 2)
    move(s["neighbor_agents_past"], [0], [2, 4], pad=6)
    move(s["neighbor_agents_future"], [0], [], 2, pad=2)
    move(s["lanes"], [0], [2, 4, 6], pad=8)
    move(s["route_lanes"], [0], [2, 4, 6], pad=8)
    move(s["static_objects"], [0], [2], pad=10)
    s["ego_current_state"] = ego
    return s


def _angle_diff(a, b):
    return np.abs((np.asarray(a, np.float64) - b + np.pi) % (2 * np.pi) - np.pi)


def _fixed_noise():
    noise = np.zeros((len(SPEEDS), 9), np.float32)
    noise[:, 1] = (0.7, -0.5, 0.3, 0.6, -0.2, -0.75)  # lateral offset
    noise[:, 2] = (0.3, -0.34, 0.1, 0.2, 0.05, -0.25)  # yaw
    noise[:, 3:7] = (0.5, -0.3, 0.15, -0.05)
    noise[:, 8] = 0.0
    return noise


@pytest.fixture(scope="module")
def batch():
    return make_batch()


@pytest.fixture(scope="module")
def fixed(batch):
    """The augmentation of every fast scene with the fixed noise, through the public two-stage API."""
    fire = FAST
    return apply_state_perturbation(batch, fire, _fixed_noise()), fire


@pytest.fixture(scope="module")
def fired(batch):
    """``perturb_current_state`` with prob=0 (fires wherever the speed allows)."""
    return perturb_current_state(jax.random.PRNGKey(3), batch, prob=0.0)


def test_matches_per_scene_reference_port(batch, fixed):
    out, fire = fixed
    noise = _fixed_noise().astype(np.float64)
    for b in np.flatnonzero(fire):
        want = _reference_scene({k: v[b] for k, v in batch.items()}, noise[b])
        for key, value in want.items():
            got = np.asarray(out[key][b], np.float64)
            if key in ("ego_agent_future", "neighbor_agents_future"):
                np.testing.assert_allclose(got[..., :2], value[..., :2], atol=2e-4, err_msg=key)
                assert _angle_diff(got[..., 2], value[..., 2]).max() < 2e-3, key  # float32 atan2 of short steps
            else:
                np.testing.assert_allclose(got, value, atol=2e-4, err_msg=key)


def test_shapes_dtypes_and_pass_through(batch, fired):
    assert fired.keys() == batch.keys()
    for key, value in batch.items():
        assert fired[key].shape == value.shape and fired[key].dtype == value.dtype, key
    for key in ("lanes_speed_limit", "lanes_has_speed_limit", "route_lanes_speed_limit",
                "route_lanes_has_speed_limit", "token"):
        assert fired[key] is batch[key], key


@pytest.mark.parametrize("prob", [1.0, 0.0])
def test_prob_extremes_and_slow_scenes(batch, prob):
    out = perturb_current_state(jax.random.PRNGKey(0), batch, prob=prob)
    changed = np.array([not np.array_equal(np.asarray(out["ego_agent_future"][b]), batch["ego_agent_future"][b])
                        for b in range(len(SPEEDS))])
    expected = np.zeros_like(FAST) if prob == 1.0 else FAST  # rand >= prob: 1.0 never fires, 0.0 always
    np.testing.assert_array_equal(changed, expected)
    for key, value in batch.items():
        got = np.asarray(out[key])
        for b in np.flatnonzero(~expected):  # un-fired scenes, the slow ones among them, are bit-identical
            assert np.array_equal(got[b], value[b]), (key, b)


def test_fire_rate_and_noise_ranges():
    fire_draw, noise = draw_perturbation(jax.random.PRNGKey(1), 4000)
    assert 0.45 < float(jnp.mean(fire_draw >= 0.5)) < 0.55
    noise = np.asarray(noise)
    low, high = np.asarray(DEFAULT_LOW), np.asarray(DEFAULT_HIGH)
    assert np.all(noise >= low) and np.all(noise <= high)
    wide = high > 0
    assert np.all(noise[:, wide].max(0) > 0.95 * high[wide]) and np.all(noise[:, wide].min(0) < 0.95 * low[wide])


def test_perturbed_state_limits():
    rng = np.random.default_rng(2)
    ego = np.zeros((64, 10), np.float32)
    ego[:, 2] = 1.0
    ego[:, 4] = rng.uniform(-1, 3, 64)
    ego[:, 9] = rng.uniform(-2, 2, 64)
    noise = np.asarray(draw_perturbation(jax.random.PRNGKey(4), 64, high=(0, .75, .35, 1, .5, .2, .1, 0, .3),
                                         low=(0, -.75, -.35, -1, -.5, -.2, -.1, 0, -.3))[1])
    st = np.asarray(perturb_ego_state(jnp.asarray(ego), noise))
    np.testing.assert_allclose(st[:, :2], noise[:, :2])
    np.testing.assert_allclose(np.arctan2(st[:, 3], st[:, 2]), noise[:, 2], atol=1e-6)
    assert np.all(st[:, 4] >= 0) and np.all(np.abs(st[:, 9]) <= 0.85 + 1e-7)
    moving = st[:, 4] >= 0.2
    assert moving.any() and (~moving).any()
    np.testing.assert_allclose(st[moving, 8], np.arctan(st[moving, 9] * PACIFICA_WHEEL_BASE / st[moving, 4]), atol=1e-6)
    assert np.all(st[~moving, 8:10] == 0)


def test_ego_at_origin_and_padding_stays_zero(batch, fired):
    ego = np.asarray(fired["ego_current_state"])
    np.testing.assert_array_equal(ego[:, :4], np.tile([0.0, 0.0, 1.0, 0.0], (len(SPEEDS), 1)))
    f = FAST
    assert np.all(np.asarray(fired["lanes"])[f, PAD_LANE] == 0)
    assert np.all(np.asarray(fired["route_lanes"])[f, -1, PAD_ROUTE_POINTS] == 0)
    assert np.all(np.asarray(fired["neighbor_agents_past"])[f, PAD_AGENT:] == 0)
    assert np.all(np.asarray(fired["neighbor_agents_past"])[f, 0, :2] == 0)
    assert np.all(np.asarray(fired["neighbor_agents_future"])[f, PAD_AGENT:] == 0)
    assert np.all(np.asarray(fired["neighbor_agents_future"])[f, :, FUTURE_LEN - 5:] == 0)
    assert np.all(np.asarray(fired["static_objects"])[f, PAD_STATIC:] == 0)
    # ... while the real rows moved and did not vanish.
    lanes = np.asarray(fired["lanes"])[f, :PAD_LANE]
    assert np.all(np.any(lanes[..., :2] != 0, -1))
    assert not np.allclose(lanes, batch["lanes"][f, :PAD_LANE], atol=1e-3)


def test_recentring_is_rigid(batch, fixed):
    out, fire = fixed
    for key in ("lanes", "route_lanes"):
        a, b = batch[key][fire].astype(np.float64), np.asarray(out[key])[fire].astype(np.float64)
        valid = np.any(a[..., :8] != 0, -1)
        for s in range(a.shape[0]):
            pa, pb = a[s][valid[s]], b[s][valid[s]]
            da = np.linalg.norm(pa[:, None, :2] - pa[None, :, :2], axis=-1)
            np.testing.assert_allclose(np.linalg.norm(pb[:, None, :2] - pb[None, :, :2], axis=-1), da, atol=1e-3)
            # Boundary points and direction vectors stay attached to their centre points.
            for i in (2, 4, 6):
                np.testing.assert_allclose(np.linalg.norm(pb[:, i:i + 2], axis=-1),
                                           np.linalg.norm(pa[:, i:i + 2], axis=-1), atol=1e-4)
            lane = b[s].reshape(-1, LANE_LEN, 12)
            ok = np.all(valid[s].reshape(-1, LANE_LEN), -1)
            np.testing.assert_allclose(lane[ok, :-1, 2:4], np.diff(lane[ok, :, :2], axis=1), atol=1e-3)
            np.testing.assert_array_equal(pb[:, 8:], pa[:, 8:])  # traffic lights untouched
    # Relative geometry across keys: a neighbour's pose relative to a lane point is unchanged.
    for s in np.flatnonzero(fire):
        for src in (batch, out):
            nb = np.asarray(src["neighbor_agents_past"][s, 1, -1], np.float64)
            ln = np.asarray(src["lanes"][s, 0, 3], np.float64)
            rel = np.array([nb[2] * (ln[0] - nb[0]) + nb[3] * (ln[1] - nb[1]),
                            -nb[3] * (ln[0] - nb[0]) + nb[2] * (ln[1] - nb[1])])
            if src is batch:
                want = rel
            else:
                np.testing.assert_allclose(rel, want, atol=1e-3)
        # cos/sin stay unit vectors; speeds keep their magnitude.
        nb = np.asarray(out["neighbor_agents_past"][s], np.float64)
        before = batch["neighbor_agents_past"][s].astype(np.float64)
        real = np.any(before != 0, -1)
        np.testing.assert_allclose(np.hypot(nb[real, 2], nb[real, 3]), 1.0, atol=1e-5)
        np.testing.assert_allclose(np.hypot(nb[real, 4], nb[real, 5]), np.hypot(before[real, 4], before[real, 5]),
                                   atol=1e-4)
        np.testing.assert_array_equal(nb[..., 6:], before[..., 6:])  # sizes and types untouched


def test_quintic_joins_perturbed_state_to_point_20(batch, fixed):
    out, fire = fixed
    noise = _fixed_noise().astype(np.float64)
    P, dt = NUM_REFINE, 0.1
    for s in np.flatnonzero(fire):
        y0, yaw = noise[s, 1], noise[s, 2]
        rot = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        gt = batch["ego_agent_future"][s].astype(np.float64)
        moved = (gt[:, :2] - (0.0, y0)) @ rot.T
        got = np.asarray(out["ego_agent_future"][s], np.float64)
        # Points 20.. are the ground truth under the rigid transform.
        np.testing.assert_allclose(got[P:, :2], moved[P:], atol=2e-4)
        assert _angle_diff(got[P:, 2], gt[P:, 2] - yaw).max() < 1e-5
        # The origin (perturbed pose, t = 0), the 20 new points and point 20 (t = 2.1 s) lie on one quintic.
        t = dt * np.arange(P + 2)
        fits = []
        for axis in (0, 1):
            path = np.concatenate([[0.0], got[:P + 1, axis]])
            coeffs = np.polynomial.polynomial.polyfit(t, path, 5)
            assert np.abs(np.polynomial.polynomial.polyval(t, coeffs) - path).max() < 1e-3
            fits.append(coeffs)
        cx, cy = fits
        der = np.polynomial.polynomial.polyder
        T = (P + 1) * dt
        # Start: the perturbed speed, heading towards GT point 10. End: GT point 20's velocity.
        st = np.asarray(perturb_ego_state(jnp.asarray(batch["ego_current_state"][s:s + 1]),
                                          jnp.asarray(noise[s:s + 1], jnp.float32)))[0]
        v_start = np.array([np.polynomial.polynomial.polyval(0.0, der(c)) for c in (cx, cy)])
        np.testing.assert_allclose(np.linalg.norm(v_start), np.hypot(st[4], st[5]), rtol=5e-3, atol=5e-3)
        to_mid = moved[P // 2]  # GT point 10 in the new frame
        assert _angle_diff(math.atan2(v_start[1], v_start[0]), math.atan2(to_mid[1], to_mid[0])) < 5e-3
        v_end = np.array([np.polynomial.polynomial.polyval(T, der(c)) for c in (cx, cy)])
        speed_T = np.linalg.norm(gt[P, :2] - gt[P - 1, :2]) / dt
        np.testing.assert_allclose(v_end, speed_T * np.array([np.cos(gt[P, 2] - yaw), np.sin(gt[P, 2] - yaw)]),
                                   atol=2e-2)
        # Headings of the new points follow the path.
        steps = np.diff(np.concatenate([[[0.0, 0.0]], got[:P, :2]]), axis=0)
        assert _angle_diff(got[:P, 2], np.arctan2(steps[:, 1], steps[:, 0])).max() < 1e-4


def test_determinism_and_jit(batch):
    key = jax.random.PRNGKey(7)
    a = perturb_current_state(key, batch, prob=0.3)
    b = perturb_current_state(key, batch, prob=0.3)
    for k in batch:
        assert np.array_equal(np.asarray(a[k]), np.asarray(b[k])), k
    c = perturb_current_state(jax.random.PRNGKey(8), batch, prob=0.0)
    d = perturb_current_state(jax.random.PRNGKey(9), batch, prob=0.0)
    assert not np.allclose(np.asarray(c["lanes"]), np.asarray(d["lanes"]))

    arrays = {k: v for k, v in batch.items() if k != "token"}

    @jax.jit
    def step(rng, scenes, prob):  # inside a jitted step, with a traced probability
        return perturb_current_state(rng, scenes, prob=prob)

    e = step(key, arrays, 0.3)
    for k in arrays:
        np.testing.assert_allclose(np.asarray(e[k]), np.asarray(a[k]), atol=1e-5, err_msg=k)
