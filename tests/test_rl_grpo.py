"""GRPO of one head on a toy setup (tiny model, small data layout, 2 scenes, G = 8).

Three compiled steps serve most of the file: the paper's trajectory-level Gaussian ratio (velocity-only reward, a
large learning rate so that a few steps show learning), the per-step ratio (the default explicit weights) and the
trajectory ratio under the ``grpo_tiny`` recipe (DCT-basis fit, DDIM rollouts, last-step gradient, SGD). Each step
takes two updates on its groups (``updates_per_batch``): the first on-policy, the second off-policy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from flax import traverse_util

from conftest import small_data_config
from mdiff_jax.config import get_base_config
from mdiff_jax.model import network
from mdiff_jax.rl import config as rl_config
from mdiff_jax.rl import grpo, masking

STRATEGY = "aggressive"
G, B = 8, 2
UPDATES = 2  # updates per sampled batch


# The grpo_tiny recipe (experiments/configs/grpo_tiny.py) on the trajectory ratio: DCT-basis fit, deterministic
# DDIM rollouts, gradient through the last sampler step, plain SGD.
DCT_RECIPE = "trajectory_dct"


def toy_config(ratio: str) -> ml_collections.ConfigDict:
    c = get_base_config()
    c.data = small_data_config()
    c.model.hidden_dim, c.model.encoder_depth, c.model.decoder_depth, c.model.num_heads = 32, 1, 1, 2
    c = rl_config.with_grpo(c)
    recipe = ratio == DCT_RECIPE
    ratio = "trajectory_gaussian" if recipe else ratio
    c.grpo.group_size, c.grpo.mc_samples, c.grpo.ratio, c.grpo.kl_beta = G, 4, ratio, 0.01
    c.grpo.updates_per_batch = UPDATES
    if recipe:
        c.grpo.trajectory_basis, c.grpo.trajectory_basis_size = "dct", 4
        c.grpo.eta, c.grpo.mc_resim_steps, c.grpo.optimizer = 0.0, 1, "sgd"
    if ratio == "trajectory_gaussian":
        # The random toy model's samples barely depend on the noise (sigma_MC sits at the floor), so the summed KL
        # between fitted Gaussians is huge once the head moves; a negligible beta still runs the reference rollouts.
        c.grpo.kl_beta = 1e-8
        c.grpo.learning_rate = 1e-2
        c.grpo.rewards.explicit[STRATEGY] = ml_collections.ConfigDict({"velocity": 1.0})
    return c


def random_params(config, seed: int = 0):
    """Random weights everywhere (a fresh adaLN-Zero head would output x0 = 0 for every noise: degenerate groups),
    then the pre-trained-head copy of M-Diffusion (``replicate_head``)."""
    return network.replicate_head(network.random_params(config, seed), config, "base")


def toy_scenes(config, batch: int = B, seed: int = 0) -> dict:
    """Raw scenes: three parallel lanes with known limits and neighbours driving along them."""
    d = config.data
    rng = np.random.default_rng(seed)
    f = d.future_len
    ego = np.zeros((batch, d.ego_state_dim), np.float32)
    ego[:, 2], ego[:, 4] = 1.0, 8.0
    past = np.zeros((batch, d.agent_num, d.time_len, d.agent_state_dim), np.float32)
    future = np.zeros((batch, d.agent_num, f, 3), np.float32)
    lanes = np.zeros((batch, d.lane_num, d.lane_len, d.lane_state_dim), np.float32)
    for b in range(batch):
        for n in range(d.agent_num - 1):
            x0, y, v = rng.uniform(5, 40), rng.choice([0.0, 3.5, -3.5]), rng.uniform(2, 10)
            t = 0.1 * np.arange(-d.time_len + 1, 1)
            past[b, n, :, 0], past[b, n, :, 1], past[b, n, :, 2], past[b, n, :, 4] = x0 + v * t, y, 1.0, v
            past[b, n, :, 6:9] = (2.0, 4.5, 1.0)
            future[b, n, :, 0], future[b, n, :, 1] = x0 + v * 0.1 * np.arange(1, f + 1), y
    xs = np.linspace(-10.0, 60.0, d.lane_len)
    for i, y in enumerate((0.0, 3.5, -3.5)):
        lanes[:, i, :, 0], lanes[:, i, :, 1], lanes[:, i, :, 2] = xs, y, xs[1] - xs[0]
        lanes[:, i, :, 5], lanes[:, i, :, 7], lanes[:, i, :, 8] = 1.75, -1.75, 1.0
    scene = {
        "ego_current_state": ego,
        "neighbor_agents_past": past,
        "neighbor_agents_future": future,
        "static_objects": np.zeros((batch, d.static_objects_num, d.static_objects_state_dim), np.float32),
        "lanes": lanes,
        "lanes_speed_limit": np.full((batch, d.lane_num, 1), 15.0, np.float32),
        "lanes_has_speed_limit": np.ones((batch, d.lane_num, 1), bool),
        "route_lanes": lanes[:, : d.route_num].copy(),
    }
    return {k: jnp.asarray(v) for k, v in scene.items()}


_SETUPS = {}


def setup_for(ratio: str):
    """(config, params, jitted step, batch), built once per ratio type for the whole file."""
    if ratio not in _SETUPS:
        config = toy_config(ratio)
        _SETUPS[ratio] = (config, random_params(config), grpo.make_grpo_step(config, STRATEGY), toy_scenes(config))
    return _SETUPS[ratio]


@pytest.fixture(params=["trajectory_gaussian", "per_step", DCT_RECIPE])
def setup(request):
    return setup_for(request.param)


def host(tree):
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)


# ----------------------------------------------------------------------------------------------------------------
# Pieces
# ----------------------------------------------------------------------------------------------------------------


def test_constant_reward_group_has_exactly_zero_advantage():
    rewards = jnp.stack([jnp.full((G,), 0.1), jnp.full((G,), -1e4), jnp.arange(G, dtype=jnp.float32)], axis=1)
    adv, degenerate = grpo.group_advantages(rewards, eps=1e-8, clip=5.0, degenerate_std=1e-6)
    assert np.all(np.asarray(adv[:, :2]) == 0.0) and np.all(np.isfinite(adv))
    assert degenerate.tolist() == [True, True, False]
    np.testing.assert_allclose(jnp.mean(adv[:, 2]), 0.0, atol=1e-6)
    np.testing.assert_allclose(jnp.std(adv[:, 2]), 1.0, rtol=1e-5)


def test_gaussian_fit_kl_and_surrogate():
    samples = jnp.ones((4, 3))  # identical samples: std 0, floored, with a finite (zero) gradient
    mu, sigma = grpo.gaussian_fit(samples, 0.1)
    np.testing.assert_allclose(sigma, 0.1, rtol=1e-6)
    grad = jax.grad(lambda x: jnp.sum(grpo.gaussian_fit(x, 0.1)[1]))(samples)
    assert np.all(np.isfinite(grad))
    kl = grpo.diag_gaussian_kl(jnp.array([1.0]), jnp.array([2.0]), jnp.array([0.0]), jnp.array([1.0]))
    np.testing.assert_allclose(kl, np.log(0.5) + (4.0 + 1.0) / 2.0 - 0.5, rtol=1e-6)
    np.testing.assert_allclose(grpo.diag_gaussian_kl(mu, sigma, mu, sigma), 0.0, atol=1e-7)
    objective, clipped = grpo.clipped_surrogate(jnp.array([1.5, 1.5, 0.5, 1.0]), jnp.array([1.0, -1.0, -1.0, 2.0]),
                                                0.2)
    np.testing.assert_allclose(objective, [1.2, -1.5, -0.8, 2.0], rtol=1e-6)
    assert clipped.tolist() == [True, False, True, False]
    assert float(grpo.likelihood_ratio(jnp.array(1e6), jnp.array(0.0))) < np.inf


def test_config_is_validated_at_factory_time():
    config = toy_config("per_step")
    config.grpo.rewards.explicit[STRATEGY].velocty = 1.0
    with pytest.raises(ValueError, match="velocty"):
        grpo.make_grpo_step(config, STRATEGY)
    config = toy_config("trajectory_gaussian")
    config.grpo.mc_samples = G + 1
    with pytest.raises(ValueError, match="mc_samples"):
        grpo.make_grpo_step(config, STRATEGY)
    with pytest.raises(ValueError, match="sporty"):
        grpo.make_grpo_step(toy_config("per_step"), "sporty")
    for field, value in (("optimizer", "adam"), ("trajectory_basis", "fourier"), ("trajectory_basis_size", 0),
                         ("updates_per_batch", 0), ("steps_per_epoch", -1)):
        config = toy_config(DCT_RECIPE)
        config.grpo[field] = value
        with pytest.raises(ValueError, match=f"grpo.{field}"):
            grpo.make_grpo_step(config, STRATEGY)


def test_dct_coordinates_are_an_orthonormal_projection_of_the_ego_xy():
    config = toy_config(DCT_RECIPE)
    f, k = config.data.future_len, config.grpo.trajectory_basis_size
    basis = np.asarray(grpo.dct_basis(f, k))
    np.testing.assert_allclose(basis.T @ basis, np.eye(k), atol=1e-5)
    x0 = np.random.default_rng(0).normal(size=(3, 2, 5, 1 + f, 4)).astype(np.float32)  # [G, B, P, 1 + F, 4]
    coords = np.asarray(grpo.trajectory_coordinates(config)(jnp.asarray(x0)))
    assert coords.shape == (3, 2, 2 * k)
    np.testing.assert_allclose(coords.reshape(3, 2, 2, k), np.einsum("gbfc,fk->gbck", x0[:, :, 0, 1:, :2], basis),
                               rtol=1e-4, atol=1e-5)
    # Only the ego's x, y future enter (not the current state, the heading or the neighbours); a constant offset of
    # the whole plan is the first component alone.
    moved = x0.copy()
    moved[:, :, 1:] += 1.0
    moved[:, :, :, 0] += 1.0
    moved[..., 2:] += 1.0
    np.testing.assert_allclose(np.asarray(grpo.trajectory_coordinates(config)(jnp.asarray(moved))), coords, atol=1e-5)
    shifted = x0.copy()
    shifted[:, :, 0, 1:, 0] += 2.0
    delta = np.asarray(grpo.trajectory_coordinates(config)(jnp.asarray(shifted))) - coords
    np.testing.assert_allclose(delta[..., 0], 2.0 * np.sqrt(f), rtol=1e-4)
    np.testing.assert_allclose(delta[..., 1:], 0.0, atol=1e-4)
    waypoints = config.copy_and_resolve_references()
    waypoints.grpo.trajectory_basis = "waypoints"
    assert grpo.trajectory_coordinates(waypoints)(jnp.asarray(x0)).shape == (3, 2, f * 4)


# ----------------------------------------------------------------------------------------------------------------
# Steps
# ----------------------------------------------------------------------------------------------------------------


def test_on_policy_ratio_is_one_and_the_second_update_is_off_policy(setup):
    config, params, step, batch = setup
    state = grpo.init_grpo_state(config, params, STRATEGY, jax.random.key(0))
    _, metrics = step(state, batch)
    assert float(metrics["ratio_dev_first"]) <= 1e-5  # the first update: head == pi_old
    # The second update sees the groups sampled before the first one: the ratio has left 1 (on the toy trajectory
    # setups, whose sigma_MC sits at the floor, far enough that the log-ratio clamp binds).
    assert max(float(metrics["ratio_max"]) - 1.0, 1.0 - float(metrics["ratio_min"])) > 1e-4
    assert float(metrics["kl_old"]) > 0.0
    # pi_ref == pi_old at the first batch, so the two KLs are the same computation.
    np.testing.assert_allclose(metrics["kl_ref"], metrics["kl_old"], rtol=1e-6, atol=1e-9)
    # The first update clips nothing (rho = 1 exactly), so the mean over the two is half the second's.
    np.testing.assert_allclose(metrics["clip_fraction_mean"], float(metrics["clip_fraction"]) / UPDATES, atol=1e-7)
    assert float(metrics["degenerate_fraction"]) < 1.0 and float(metrics["head_grad_norm"]) > 0
    assert all(np.isfinite(v) for v in jax.tree.leaves(metrics))
    if config.grpo.ratio == "per_step":  # default explicit weights: every term is reported
        for name in ("velocity", "collision", "off_road", "speeding", "following_distance"):
            assert f"reward/{name}_mean" in metrics


def test_only_the_head_changes_and_pi_old_stays_until_synced(setup):
    config, params, step, batch = setup
    state = grpo.init_grpo_state(config, params, STRATEGY, jax.random.key(1))
    before = host({"params": state["params"], "ema_params": state["ema_params"]})
    moments = 2 if config.grpo.optimizer == "adamw" else 0  # Adam's mu and nu; SGD keeps no state
    head_size = moments * network.count_params(state["params"]["decoder"]["heads"][STRATEGY])
    assert sum(a.size for a in masking.opt_state_arrays(state["opt_state"]) if a.ndim) == head_size
    for _ in range(3):  # within one epoch: pi_old stays the initial head
        state, metrics = step(state, batch)
    after = host({"params": state["params"], "ema_params": state["ema_params"]})
    for which in ("params", "ema_params"):
        old, new = traverse_util.flatten_dict(before[which]), traverse_util.flatten_dict(after[which])
        for path in old:
            if path[:3] == ("decoder", "heads", STRATEGY):
                assert not np.array_equal(old[path], new[path]), (which, path)
            else:
                assert np.array_equal(old[path].view(np.uint32), new[path].view(np.uint32)), (which, path)
    assert sum(a.size for a in masking.opt_state_arrays(state["opt_state"]) if a.ndim) == head_size
    assert int(state["step"]) == 3
    assert float(metrics["ratio_dev_first"]) > 1e-5  # the third batch's first update is off-policy: no sync yet
    state = grpo.sync_old_policy(state, STRATEGY)
    head = state["params"]["decoder"]["heads"][STRATEGY]
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), state["old_head"], head))


def test_an_update_moves_a_samples_per_step_likelihood_with_the_sign_of_its_advantage():
    """One optimiser step with a single non-zero advantage, on sample (i, b) of a per-step rollout: A = +1 raises
    that sample's log-likelihood of its own denoising steps (summed over the steps), A = -1 lowers it, by about as
    much: a small SGD step changes it by +-(first-order term) - (curvature term), and at lr 1e-3 the curvature of
    the Gaussian log-density made the two differ by 34 % (+3.79 / -5.74); at 1e-4 (used here) by 4 %
    (+0.467 / -0.487), the curvature term scaling as lr^2 against lr."""
    config, params, _, batch = setup_for("per_step")
    c = config.copy_and_resolve_references()
    c.grpo.optimizer, c.grpo.learning_rate, c.grpo.kl_beta = "sgd", 1e-4, 0.0
    head = masking.get_head(params, STRATEGY)
    rollout = grpo.make_rollout(c)
    sampler = grpo._prepare(params, c, batch)
    old = grpo.Rollout(*grpo._sample_members(rollout, sampler, head, jax.random.split(jax.random.key(3), G), True))
    update = grpo._make_update(c, STRATEGY)
    opt_state = grpo.make_grpo_optimizer(c, params, STRATEGY).init(params)

    @jax.jit
    def updated_log_likelihood(adv):
        loss_fn = grpo._per_step_loss(c, old, adv, head, head)
        (new_params, _, _), _ = update((params, params, opt_state), loss_fn)
        return grpo.per_step_log_probs(c, old.traj, masking.get_head(new_params, STRATEGY))  # [G, K, B]

    before = grpo.per_step_log_probs(c, old.traj, head)
    i, b = 3, 1
    delta = {}
    for sign in (1.0, -1.0):
        after = updated_log_likelihood(jnp.zeros((G, B)).at[i, b].set(sign))
        delta[sign] = float(jnp.sum(after[i, :, b] - before[i, :, b]))
    assert delta[1.0] > 0 > delta[-1.0], delta
    np.testing.assert_allclose(delta[1.0], -delta[-1.0], rtol=0.2)


def _rewarded_speeds(config, params, step, batch, steps: int = 6) -> list[float]:
    """Mean ego speed of each group sampled by pi_old over ``steps`` on-policy GRPO steps (pi_old synced each step)."""
    state = grpo.init_grpo_state(config, params, STRATEGY, jax.random.key(2))
    speeds = []
    for _ in range(steps):
        state, metrics = step(state, batch)
        state = grpo.sync_old_policy(state, STRATEGY)
        speeds.append(float(metrics["reward/velocity_mean"]))
    return speeds


def test_a_few_steps_increase_the_rewarded_speed():
    config, params, step, batch = setup_for("trajectory_gaussian")  # reward: velocity only
    speeds = _rewarded_speeds(config, params, step, batch)
    # Without an update (learning rate 0) the sampled groups' mean speed moves by under 1e-4 from step to step, its
    # noise alone; these six steps multiply it about 5x. 1.2x lies far from both.
    assert speeds[-1] > 1.2 * speeds[0], speeds


def test_the_update_follows_the_sign_of_the_reward():
    """With the speed reward negated, the same steps slow the head down: the update follows the advantages, not a
    drift that any perturbation of the head would cause (with large Adam steps the toy head's speed grows under
    either sign, hence the smaller learning rate here)."""
    config, params, _, batch = setup_for("trajectory_gaussian")
    speeds = {}
    for sign in (1.0, -1.0):
        c = config.copy_and_resolve_references()
        c.grpo.learning_rate = 1e-3
        c.grpo.rewards.explicit[STRATEGY] = ml_collections.ConfigDict({"velocity": sign})
        speeds[sign] = _rewarded_speeds(c, params, grpo.make_grpo_step(c, STRATEGY), batch, steps=8)
    faster, slower = speeds[1.0], speeds[-1.0]
    assert slower[0] == pytest.approx(faster[0], rel=1e-5)  # the same first group, before any update
    # Eight steps at 1e-3 move the speed by about x1.36 and x0.955, learning rate 0 by under 1e-4: the margins sit
    # between the two, on the side of each sign.
    assert faster[-1] > 1.05 * faster[0] and slower[-1] < 0.99 * slower[0], speeds
