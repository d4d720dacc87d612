"""Reward metrics on hand-built plans and scenes: exact values, validity, vmapping, the term registry."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mdiff_jax.sim import metrics
from mdiff_jax.rl import config as rl_config
from mdiff_jax.rl import rewards
from mdiff_jax.sim import geometry

F = 20  # 2 s at 10 Hz
DT = 0.1
AGENTS, STATICS, LANES, LANE_POINTS = 3, 2, 3, 12
S = rewards.RewardSettings()
ALL_TERMS = tuple(rewards.TERMS)


@functools.partial(jax.jit, static_argnums=2)
def _terms(plan, scene, names=ALL_TERMS):
    return rewards.evaluate_terms(plan, scene, names, S)


def terms(plan, scene) -> dict:
    """Every registered metric as {name: (value, valid)} floats (one compilation for the whole file)."""
    out = _terms(jnp.asarray(plan, jnp.float32), {k: jnp.asarray(v) for k, v in scene.items()})
    return {k: (float(v.value), bool(v.valid)) for k, v in out.items()}


def straight_plan(speed: float, y: float = 0.0, accel: float = 0.0) -> np.ndarray:
    """x(t) = speed t + accel t^2 / 2 along the x axis, heading 0, t = 0.1 .. 2.0 s."""
    t = DT * np.arange(1, F + 1)
    plan = np.zeros((F, 4), np.float32)
    plan[:, 0] = speed * t + 0.5 * accel * t**2
    plan[:, 1] = y
    plan[:, 2] = 1.0
    return plan


def scene(ego_speed: float = 10.0) -> dict:
    """An empty scene (no agents, no statics) with three parallel 3.5 m lanes at y = 0, +3.5, -3.5 (x -20 .. 90 m),
    speed limits unknown."""
    s = {
        "ego_current_state": np.zeros(10, np.float32),
        "neighbor_agents_past": np.zeros((AGENTS, 2, 11), np.float32),
        "neighbor_agents_future": np.zeros((AGENTS, F, 3), np.float32),
        "static_objects": np.zeros((STATICS, 10), np.float32),
        "lanes": np.zeros((LANES, LANE_POINTS, 12), np.float32),
        "lanes_speed_limit": np.zeros((LANES, 1), np.float32),
        "lanes_has_speed_limit": np.zeros((LANES, 1), bool),
    }
    s["ego_current_state"][[2, 4]] = (1.0, ego_speed)
    xs = np.linspace(-20.0, 90.0, LANE_POINTS)
    for i, y in enumerate((0.0, 3.5, -3.5)):
        lane = s["lanes"][i]
        lane[:, 0], lane[:, 1], lane[:, 2] = xs, y, xs[1] - xs[0]
        lane[:, 5], lane[:, 7] = 1.75, -1.75  # left / right boundary offsets
        lane[:, 8] = 1.0
    return s


def add_agent(s: dict, slot: int, x0: float, y: float, speed: float, length: float = 4.0, width: float = 2.0):
    """A neighbour driving along x at constant speed (current frame at t = 0, future at t = 0.1 .. 2.0 s)."""
    s["neighbor_agents_past"][slot, -1, :8] = (x0, y, 1.0, 0.0, speed, 0.0, width, length)
    s["neighbor_agents_future"][slot, :, 0] = x0 + speed * DT * np.arange(1, F + 1)
    s["neighbor_agents_future"][slot, :, 1] = y


def test_constant_speed_is_exact_with_zero_acceleration_and_jerk():
    m = terms(straight_plan(10.0), scene(ego_speed=10.0))
    np.testing.assert_allclose(m["velocity"][0], 10.0, rtol=1e-5)
    assert m["acceleration"][0] < 1e-3 and m["jerk"][0] < 1e-2
    assert m["lateral_acceleration"][0] == 0.0
    assert m["collision"] == (0.0, True) and m["off_road"] == (0.0, True)


def test_constant_acceleration_finite_differences():
    # Speeds by differences are v0 + a (t_k - dt/2): the first acceleration is a/2, then a; one jerk of a/(2 dt).
    a = 2.0
    m = terms(straight_plan(5.0, accel=a), scene(ego_speed=5.0))
    np.testing.assert_allclose(m["velocity"][0], 5.0 + a * DT * (F / 2), rtol=1e-5)
    np.testing.assert_allclose(m["acceleration"][0], (a / 2 + (F - 1) * a) / F, rtol=1e-4)
    np.testing.assert_allclose(m["jerk"][0], a / (2 * DT) / (F - 1), rtol=1e-3)


def test_collision_with_agents_and_static_objects():
    s = scene()
    add_agent(s, 0, x0=20.0, y=0.0, speed=0.0)  # parked in the ego lane, hit at ~1.5 s
    assert terms(straight_plan(10.0), s)["collision"] == (1.0, True)

    s = scene()
    add_agent(s, 0, x0=20.0, y=3.5, speed=0.0)  # next lane: 3.5 m apart, boxes 2.297 / 2 + 2 / 2 wide
    add_agent(s, 1, x0=-8.0, y=0.0, speed=10.0)  # following behind at the ego's speed
    assert terms(straight_plan(10.0), s)["collision"] == (0.0, True)

    s = scene()
    s["static_objects"][0, :6] = (12.0, 0.5, 1.0, 0.0, 0.5, 0.5)  # a cone in the lane
    assert terms(straight_plan(10.0), s)["collision"] == (1.0, True)


def test_separating_axis_test_is_oriented():
    # Box 2 lies along the anti-diagonal: its axis-aligned bounding box overlaps box 1, the boxes do not.
    u1, h1 = jnp.array([1.0, 0.0]), jnp.array([1.0, 1.0])
    u2, h2 = jnp.array([-1.0, 1.0]) / jnp.sqrt(2.0), jnp.array([1.0, 0.1])
    assert not bool(rewards.boxes_overlap(jnp.zeros(2), u1, h1, jnp.array([1.6, 1.6]), u2, h2))
    assert bool(rewards.boxes_overlap(jnp.zeros(2), u1, h1, jnp.array([1.0, 1.0]), u2, h2))


def test_separating_axis_test_agrees_with_the_polygon_test():
    """The reward's closed-form box test against the simulator's general convex-polygon test (edge normals of the
    corner polygons) on 4,000 random box pairs, about a third overlapping: a swapped sin / cos term or a wrong
    width axis disagrees on some of them. Pairs within 1e-4 m of touching are left out: the two sum in other orders."""
    from mdiff_jax.sim import geometry

    rng = np.random.default_rng(0)
    n = 4000
    centres = rng.uniform(-6.0, 6.0, (2, n, 2)).astype(np.float32)
    headings = rng.uniform(-np.pi, np.pi, (2, n)).astype(np.float32)
    halves = rng.uniform(0.2, 3.0, (2, n, 2)).astype(np.float32)  # (half length, half width)
    units = np.stack([np.cos(headings), np.sin(headings)], -1)
    fast = np.asarray(rewards.boxes_overlap(centres[0], units[0], halves[0], centres[1], units[1], halves[1]))
    corners = [geometry.box_corners(centres[i, :, 0], centres[i, :, 1], headings[i], 2 * halves[i, :, 1],
                                    2 * halves[i, :, 0]) for i in range(2)]
    polygon = np.asarray(geometry.convex_overlap(corners[0], corners[1]))
    shrunk = [geometry.box_corners(centres[i, :, 0], centres[i, :, 1], headings[i], 2 * halves[i, :, 1] - 2e-4,
                                   2 * halves[i, :, 0] - 2e-4) for i in range(2)]
    grown = [geometry.box_corners(centres[i, :, 0], centres[i, :, 1], headings[i], 2 * halves[i, :, 1] + 2e-4,
                                  2 * halves[i, :, 0] + 2e-4) for i in range(2)]
    clear = np.asarray(geometry.convex_overlap(*shrunk)) == np.asarray(geometry.convex_overlap(*grown))
    assert 0.2 < polygon.mean() < 0.6 and clear.mean() > 0.99
    np.testing.assert_array_equal(fast[clear], polygon[clear])


def with_spare_lane_row(s: dict) -> dict:
    """The scene with one more, empty lane row: the lane set does not fill its slots, so it is the complete map within
    ``map_radius`` (a full set may be a crop that dropped farther lanes; see ``rewards`` *Map coverage*)."""
    s = dict(s)
    for key in ("lanes", "lanes_speed_limit", "lanes_has_speed_limit"):
        s[key] = np.concatenate([s[key], np.zeros_like(s[key][:1])])
    return s


def test_off_road_fraction():
    s = with_spare_lane_row(scene())
    assert terms(straight_plan(10.0, y=3.5), s)["off_road"] == (0.0, True)  # the left lane is road too
    plan = straight_plan(10.0)
    plan[F // 2:, 1] = 10.0  # second half 10 m to the left of every lane
    assert terms(plan, s)["off_road"] == (0.5, True)
    plan = straight_plan(10.0, y=2.0)  # straddling two lanes: every corner is within one of them
    assert terms(plan, s)["off_road"][0] == 0.0

    s["lanes"][1:] = 0.0  # only the centre lane left: the left corners at y = 2 + 1.15 are off it
    assert terms(plan, s)["off_road"][0] == 1.0
    s["lanes"][:] = 0.0
    assert terms(plan, s)["off_road"] == (0.0, False)


def test_off_road_tolerance_is_the_closed_loop_one():
    # A corner counts as off road from DRIVABLE_TOLERANCE (0.3 m) outside every lane, as in the closed-loop metric.
    assert S.drivable_margin == geometry.DRIVABLE_TOLERANCE == metrics.DRIVABLE_TOLERANCE
    s = with_spare_lane_row(scene())
    edge = 3.5 + 1.75 - 0.5 * S.ego_width  # box centre y at which the left corners touch the left lane's edge
    assert terms(straight_plan(10.0, y=edge + 0.25), s)["off_road"][0] == 0.0
    assert terms(straight_plan(10.0, y=edge + 0.35), s)["off_road"][0] == 1.0


def off_road(plan, s, settings=S) -> float:
    return float(rewards.off_road(jnp.asarray(plan), {k: jnp.asarray(v) for k, v in s.items()}, settings).value)


def test_off_road_judges_only_the_lane_crop():
    s = with_spare_lane_row(scene())
    # 55 m/s: the lanes end at x = 90 m; corners past x = 91.7 (end cap + tolerance) are off road up to the 100 m crop
    # radius and not judged beyond it. Front corners reach (91.7, 100) at steps 16, 17, rear ones at 17, 18.
    fast = straight_plan(55.0)
    assert off_road(fast, s) == pytest.approx(3 / F)
    assert off_road(fast, s, dataclasses.replace(S, map_radius=1e4)) == pytest.approx(5 / F)  # steps 16..20
    far_left = straight_plan(10.0, y=10.0)  # every corner off road, at least 8.85 m from the ego origin
    assert off_road(far_left, s) == 1.0
    assert off_road(far_left, s, dataclasses.replace(S, map_radius=8.0)) == 0.0
    # Every lane slot used: the set may be a nearest-first crop, complete only up to its farthest lane (3.5 m away).
    assert off_road(far_left, scene()) == 0.0
    assert off_road(straight_plan(10.0, y=2.6), scene()) == 0.0  # the left corners, 3.75 m out, are not judged
    full = scene()
    full["lanes"][2] = 0.0  # -> rows 0, 1 lanes, row 2 free: complete again
    assert off_road(straight_plan(10.0, y=-3.5), full) == 1.0


def test_speeding_uses_nearest_lane_with_a_known_limit():
    s = scene()
    assert terms(straight_plan(10.0), s)["speeding"] == (0.0, False)  # no known limit anywhere
    s["lanes_has_speed_limit"][:] = True
    s["lanes_speed_limit"][:, 0] = (5.0, 20.0, 20.0)
    speeding, valid = terms(straight_plan(10.0), s)["speeding"]
    assert valid
    np.testing.assert_allclose(speeding, 5.0, rtol=1e-5)
    s["lanes_has_speed_limit"][0] = False  # ego lane unknown: the nearest lane with a limit is a neighbour's (7)
    s["lanes_speed_limit"][:, 0] = (5.0, 7.0, 30.0)
    np.testing.assert_allclose(terms(straight_plan(10.0), s)["speeding"][0], 3.0, rtol=1e-5)


def test_following_distance_to_the_in_lane_lead():
    s = scene()
    add_agent(s, 0, x0=30.0, y=0.0, speed=10.0, length=4.0)  # lead at the ego's speed
    add_agent(s, 1, x0=10.0, y=3.5, speed=10.0)  # closer, but in the next lane
    add_agent(s, 2, x0=-20.0, y=0.0, speed=10.0)  # behind
    gap = 30.0 - S.rear_axle_to_center - S.ego_length / 2 - 4.0 / 2  # bumper to bumper = 23.951 m
    value, valid = terms(straight_plan(10.0), s)["following_distance"]
    assert valid
    np.testing.assert_allclose(value, gap, rtol=1e-5)

    s = scene()
    add_agent(s, 0, x0=80.0, y=0.0, speed=10.0)  # beyond the 50 m search range
    assert terms(straight_plan(10.0), s)["following_distance"] == (S.max_following_distance, False)


def test_weighted_reward_and_vmapping():
    weights = {"velocity": 2.0, "collision": -10.0, "following_distance": 0.1}
    s = scene()
    add_agent(s, 0, x0=20.0, y=0.0, speed=0.0)
    plans = np.stack([straight_plan(v) for v in (0.0, 4.0, 10.0)])
    fn = functools.partial(rewards.weighted_reward, weights=weights, settings=S)
    batched, batched_terms = jax.jit(jax.vmap(fn, in_axes=(0, None)))(plans, s)
    for i, plan in enumerate(plans):
        single, single_terms = fn(plan, s)
        np.testing.assert_allclose(batched[i], single, rtol=1e-6)
        expected = sum(w * float(single_terms[n].value) for n, w in weights.items())
        np.testing.assert_allclose(single, expected, rtol=1e-6)
    assert [float(c) for c in batched_terms["collision"].value] == [0.0, 0.0, 1.0]  # 4 m/s stops 6 m short

    # Over scenes as well (the GRPO layout [G, B]): plan [g, b] drives at 4 g m/s in scene b; scene 1 has no
    # lead, so the following-distance fill (50 m) enters its reward.
    scenes = jax.tree.map(lambda *a: np.stack(a), s, scene())
    grid_plans = np.stack([np.stack([plans[g]] * 2) for g in (0, 1)])
    grid, _ = jax.jit(jax.vmap(jax.vmap(fn), in_axes=(0, None)))(grid_plans, scenes)
    assert grid.shape == (2, 2)
    np.testing.assert_allclose(grid[1, 1], 2.0 * 4.0 + 0.1 * S.max_following_distance, rtol=1e-5)
    np.testing.assert_allclose(grid[1, 0], fn(plans[1], s)[0], rtol=1e-6)


def test_unknown_term_is_named():
    with pytest.raises(ValueError, match="velocty"):
        rewards.validate_weights({"velocty": 1.0, "jerk": -1.0})
    cfg = rl_config.reward_config()
    cfg.explicit.aggressive.speedd = 1.0
    with pytest.raises(ValueError, match="speedd"):
        rewards.make_reward_fn(cfg, "aggressive")


def test_default_weights_validate_for_every_strategy_and_design():
    cfg = rl_config.reward_config()
    for design in ("explicit", "implicit"):  # this port's designs: safety penalties everywhere
        cfg.design = design
        for strategy in ("base", "aggressive", "conservative", "comfortable"):
            weights = rewards.strategy_weights(cfg, strategy)
            assert weights["collision"] < 0 and weights["off_road"] < 0 and weights["speeding"] < 0
    assert rewards.strategy_weights(cfg, "aggressive")["velocity"] > 0
    # The paper's form: only the four terms it names, with the explicit design's weights on them.
    cfg.design = "paper"
    for strategy in ("base", "aggressive", "conservative", "comfortable"):
        weights = rewards.strategy_weights(cfg, strategy)
        assert set(weights) <= set(rl_config.PAPER_TERMS) and not set(weights) & set(rl_config.UNNAMED_TERMS)
        explicit = rl_config.EXPLICIT_WEIGHTS[strategy]
        assert weights == {t: w for t, w in explicit.items() if t in rl_config.PAPER_TERMS}
    assert rewards.strategy_weights(cfg, "comfortable") == {"acceleration": -1.0, "jerk": -0.2}
    assert set(rl_config.PAPER_TERMS) | set(rl_config.UNNAMED_TERMS) == set(rewards.TERMS)
    cfg.design = "explicit"
    cfg.design = "bogus"
    with pytest.raises(ValueError, match="design"):
        rewards.strategy_weights(cfg, "aggressive")
    cfg.design = "explicit"
    with pytest.raises(ValueError, match="sporty"):
        rewards.strategy_weights(cfg, "sporty")
