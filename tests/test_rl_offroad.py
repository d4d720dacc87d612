"""The off-road reward on synthetic scenes (nuPlan-sized lane crop): the expert's logged future is on road, a
trajectory driven off the road is not, and outside intersections the reward agrees step by step with the closed-loop
drivable-area metric (which sees the full map and the junction polygon)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mdiff_jax.config import data_config
from mdiff_jax.data.synthetic import generate_scenes, roads
from mdiff_jax.sim import metrics
from mdiff_jax.eval.open_loop import expert_trajectory
from mdiff_jax.rl import rewards

NUM_SCENES = 50
SETTINGS = rewards.RewardSettings()
REWARD_KEYS = ("lanes", "ego_current_state")
SIM_KEYS = ("sim_lane_left", "sim_lane_right", "sim_lane_valid", "sim_lane_centerline", "sim_lane_successors",
            "sim_intersection_polygon", "sim_intersection_valid")


def _stack(scenes, keys):
    return {k: jnp.asarray(np.stack([s[k] for s in scenes])) for k in keys}


@pytest.fixture(scope="module")
def scenes():
    return generate_scenes(3, range(NUM_SCENES), data_config())


@jax.jit
def _off_road(plans, scene):
    """off_road value [B] of plans [B, F, 4] in scenes [B, ...]."""
    return jax.vmap(lambda p, s: rewards.off_road(p, s, SETTINGS).value)(plans, scene)


def _expert(scenes):
    return expert_trajectory({"ego_agent_future": np.stack([s["ego_agent_future"] for s in scenes])})


def _shifted(plans, metres):
    """Plans moved ``metres`` to their left (negative: right) at every step."""
    normal = jnp.stack([-plans[..., 3], plans[..., 2]], -1)
    return plans.at[..., :2].add(metres * normal)


def test_expert_is_on_road(scenes):
    values = np.asarray(_off_road(_expert(scenes), _stack(scenes, REWARD_KEYS)))
    flagged = [str(s["token"]) for s, v in zip(scenes, values) if v > 0]
    assert len(flagged) / NUM_SCENES < 0.02, f"expert off road in {flagged}"


def test_expert_shifted_sideways_is_off_road(scenes):
    expert, scene = _expert(scenes), _stack(scenes, REWARD_KEYS)
    left, right = (np.asarray(_off_road(_shifted(expert, d), scene)) for d in (6.0, -6.0))
    worst = np.maximum(left, right)
    # 6 m to one side stays on road only where there are lanes on both sides (the middle of a 3 + 3 lane road).
    assert np.mean(worst > 0) >= 0.9, worst
    assert np.mean(worst) > 0.6  # and then for most of the horizon
    far = np.minimum(*(np.asarray(_off_road(_shifted(expert, d), scene)) for d in (25.0, -25.0)))
    assert np.mean(far > 0) >= 0.9, far  # 25 m to either side: off road (or past the crop), whatever the road


def test_straight_through_a_curve_is_off_road():
    scenes = generate_scenes(5, range(16), data_config(), road_type=int(roads.RoadType.CURVE))
    turning = [s for s in scenes if np.abs(s["ego_agent_future"][:, 1]).max() > 15.0]
    assert len(turning) >= 6
    t = 0.1 * np.arange(1, 81, dtype=np.float32)
    speed = np.array([np.linalg.norm(s["ego_current_state"][4:6]) for s in turning], np.float32)
    straight = np.zeros((len(turning), 80, 4), np.float32)
    straight[..., 0], straight[..., 2] = speed[:, None] * t, 1.0
    values = np.asarray(_off_road(jnp.asarray(straight), _stack(turning, REWARD_KEYS)))
    # A curve to the right is driven straight into the oncoming lanes first (road, so not flagged) before leaving.
    assert np.mean(values > 0) >= 0.7, values
    assert np.all(np.asarray(_off_road(_expert(turning), _stack(turning, REWARD_KEYS))) == 0.0)


@jax.jit
def _per_step(plans, scene, sim):
    """Per step [B, F]: reward off road (each pose as a one-step plan), closed-loop far corner, inside 60 m."""
    one = jax.vmap(jax.vmap(lambda p, s: rewards.off_road(p[None], s, SETTINGS).value > 0, (0, None)))(plans, scene)

    def far(plan, m):
        pose = jnp.concatenate([plan[:, :2], jnp.arctan2(plan[:, 3], plan[:, 2])[:, None]], -1)
        ep = {"ego_pose": pose, "lane_left": m["sim_lane_left"], "lane_right": m["sim_lane_right"],
              "lane_valid": m["sim_lane_valid"], "lane_centerline": m["sim_lane_centerline"],
              "lane_successors": m["sim_lane_successors"], "intersection_polygon": m["sim_intersection_polygon"],
              "intersection_valid": m["sim_intersection_valid"]}
        return metrics.map_context(ep).far_corner

    near = jnp.linalg.norm(plans[..., :2], axis=-1) < 60.0  # well inside the 100 m crop
    return one, jax.vmap(far)(plans, sim), near


def test_agrees_with_closed_loop_drivable_area_outside_intersections(scenes):
    # The npz lanes carry no junction polygon (the closed-loop metric's drivable area includes it), so inside
    # intersections the reward is stricter between the connectors; elsewhere both measure the same thing.
    kept = [s for s in scenes if str(s["map_name"]) != "synthetic_intersection"][:8]
    scene, sim, expert = _stack(kept, REWARD_KEYS), _stack(kept, SIM_KEYS), _expert(kept)
    same = total = 0
    for d in (0.0, 3.0, -6.0):
        reward, far, near = (np.asarray(a) for a in _per_step(_shifted(expert, d), scene, sim))
        same += np.sum((reward == far) & near)
        total += np.sum(near)
        if d == 0.0:
            assert not reward.any() and not far.any()
    assert same / total > 0.99, same / total
