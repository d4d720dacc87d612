"""Classifier guidance (mdiff_jax.diffusion.guidance): the energies on hand-built geometry, the guided step's
direction, and the planner with guidance on."""

import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from mdiff_jax import planner
from mdiff_jax.config import get_base_config
from mdiff_jax.constants import EGO_WIDTH
from mdiff_jax.data.normalization import normalize_state
from mdiff_jax.diffusion import guidance
from mdiff_jax.model import network
from tests.conftest import random_scene, small_data_config


def _box(x, y, heading, width=2.0, length=4.0):
    cs = jnp.array([np.cos(heading), np.sin(heading)])
    return guidance.box_corners(jnp.array([x, y]), cs, jnp.float32(width), jnp.float32(length))


def test_signed_box_distance_is_the_gap_or_the_penetration():
    # Two 4 x 2 boxes side by side along x: centres 6 m apart leave a 2 m gap; 3 m apart overlap by 1 m.
    assert float(guidance.signed_box_distance(_box(0, 0, 0), _box(6, 0, 0))) == pytest.approx(2.0, abs=1e-5)
    assert float(guidance.signed_box_distance(_box(0, 0, 0), _box(3, 0, 0))) == pytest.approx(-1.0, abs=1e-5)
    # Rotating a box about its centre by 90 degrees swaps its extents: a 4 m gap between the centres' x of a
    # 4-long and a turned box (half extent 1 along x now) is 4 - 2 - 1 = 1 m.
    turned = guidance.signed_box_distance(_box(0, 0, 0), _box(4, 0, np.pi / 2))
    assert float(turned) == pytest.approx(1.0, abs=1e-5)


def _straight_lane_scene(batch=1, lanes=2, points=5, agents=2):
    """One straight lane along x (half width 1.75 m) and ``agents`` neighbour slots, all empty."""
    lane = np.zeros((batch, lanes, points, 12), np.float32)
    lane[:, 0, :, 0] = np.linspace(-10.0, 90.0, points)
    lane[:, 0, :, 5] = 1.75  # left boundary - centre
    lane[:, 0, :, 7] = -1.75  # right boundary - centre
    return {"lanes": jnp.asarray(lane), "neighbor_agents_past": jnp.zeros((batch, agents, 3, 11), jnp.float32)}


def _plan(y, steps=4, agents=3, neighbour=None):
    """[1, agents, steps, 4] metres: the ego drives along x at lateral offset y; neighbours far away or ``neighbour``."""
    p = np.zeros((1, agents, steps, 4), np.float32)
    p[0, :, :, 0] = np.arange(1, steps + 1) * 2.0
    p[0, 0, :, 1] = y
    p[..., 2] = 1.0
    p[0, 1:, :, 0] += 500.0
    if neighbour is not None:
        p[0, 1] = neighbour
    return jnp.asarray(p)


def test_drivable_energy_is_zero_on_the_lane_and_the_squared_excess_off_it():
    scene = _straight_lane_scene()
    assert float(guidance.drivable_energy(_plan(0.0), scene)[0]) == 0.0
    room = 1.75 - EGO_WIDTH / 2  # the ego centre may sit this far off the centre line
    off = guidance.drivable_energy(_plan(3.0), scene)[0]
    assert float(off) == pytest.approx(4 * (3.0 - room) ** 2, rel=1e-5)  # 4 waypoints each 3 - room off


def test_collision_energy_sees_only_valid_neighbours_and_falls_with_distance():
    scene = _straight_lane_scene()
    near = _plan(0.0)
    near = near.at[0, 1].set(near[0, 0].at[:, 0].add(3.0))  # neighbour 1 drives 3 m ahead of the ego's rear axle
    assert float(guidance.collision_energy(near, scene)[0]) == 0.0  # the slot is empty (all-zero current state)
    present = dict(scene)
    present["neighbor_agents_past"] = scene["neighbor_agents_past"].at[0, 0, -1].set(
        jnp.array([3.0, 0.0, 1.0, 0.0, 0, 0, 2.0, 4.5, 1.0, 0, 0]))
    close = float(guidance.collision_energy(near, present)[0])
    farther = float(guidance.collision_energy(near.at[0, 1, :, 0].add(4.0), present)[0])
    assert close > farther >= 0.0 and close > 0.0


def _guidance_config(energies, scale=0.5, t_max=0.1):
    d = get_base_config().diffusion
    d.guidance, d.guidance_scale, d.guidance_t_max = energies, scale, t_max
    return d


def test_guided_step_lowers_the_energy_inside_its_window_only():
    """A denoiser that returns the off-road plan whatever x_t is: inside the window the guided x0 is the plan moved
    down the energy's gradient (lower energy); outside it the plan is returned as it is; index 0 never moves."""
    scene = _straight_lane_scene()
    off_road = normalize_state(jnp.concatenate([jnp.zeros((1, 3, 1, 4)).at[..., 2].set(1.0), _plan(3.0)], 2))
    fn = guidance.guided_denoise(lambda x, t: off_road, scene, _guidance_config("drivable", scale=0.01))
    before = float(guidance.total_energy(off_road, scene, ("drivable",))[0])
    inside = fn(off_road, jnp.full((1,), 0.05))
    assert float(guidance.total_energy(inside, scene, ("drivable",))[0]) < before
    np.testing.assert_array_equal(np.asarray(inside[:, :, 0]), np.asarray(off_road[:, :, 0]))
    np.testing.assert_array_equal(np.asarray(fn(off_road, jnp.full((1,), 0.5))), np.asarray(off_road))


def test_guidance_off_is_the_denoiser_itself_and_unknown_energies_are_refused():
    def denoise(x, t):
        return x

    assert guidance.guided_denoise(denoise, {}, _guidance_config("")) is denoise
    with pytest.raises(ValueError, match="unknown energy 'speed'.*collision, drivable"):
        guidance.guided_denoise(denoise, {}, _guidance_config("collision+speed"))


@pytest.fixture(scope="module")
def small_model():
    cfg = get_base_config()
    cfg.data = small_data_config()
    cfg.model.hidden_dim, cfg.model.encoder_depth, cfg.model.decoder_depth, cfg.model.num_heads = 16, 1, 1, 2
    cfg.model.strategies = ("base", "aggressive")
    scene = random_scene(np.random.default_rng(0), cfg.data)
    scene = {k: jnp.asarray(v)[None].repeat(2, 0) for k, v in scene.items()}
    return cfg, network.random_params(cfg, seed=0), scene


def test_planner_with_guidance_differs_and_all_strategies_match_one_by_one(small_model):
    cfg, params, scene = small_model
    guided = ml_collections.ConfigDict(cfg.to_dict())
    # Window over the whole solve and a scale large enough that a random scene's energies move the plan.
    guided.diffusion.guidance, guided.diffusion.guidance_t_max, guided.diffusion.guidance_scale = (
        "collision+drivable", 1.1, 5.0)
    rng = jax.random.key(1)
    plain = jax.jit(functools.partial(planner.plan, config=cfg))(params, scene, jnp.int32(1), rng)
    one = jax.jit(functools.partial(planner.plan, config=guided))
    plans = [np.asarray(one(params, scene, jnp.int32(s), rng)) for s in range(2)]
    assert np.all(np.isfinite(plans[1])) and np.abs(plans[1] - np.asarray(plain)).max() > 1e-3
    together = jax.jit(functools.partial(planner.plan_all_strategies, config=guided))(params, scene, rng)
    np.testing.assert_allclose(np.asarray(together), np.stack(plans), atol=5e-4)  # as without guidance
