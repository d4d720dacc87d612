"""The stochastic sampler's options that GRPO relies on: sub-range rollouts, the ego-only record with its per-step
log-probabilities, a denoiser's auxiliary output, and no record at all."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.diffusion import sde as sde_lib, stochastic

SDE = sde_lib.VPSDE()
K = 11  # 10 stochastic steps + the denoise-to-zero step


def denoise(x, t):
    return 0.6 * x + 0.2 * t[:, None, None, None]


def denoise_with_aux(x, t):
    return denoise(x, t), {"t": t, "first": x[:, 0, 1, 0]}


def inputs(batch: int = 3, agents: int = 4, future: int = 5):
    rng = np.random.default_rng(0)
    current = jnp.asarray(rng.normal(size=(batch, agents, 2)), jnp.float32)
    x_T = jnp.asarray(rng.normal(size=(batch, agents, 1 + future, 2)), jnp.float32)
    return x_T, current


def test_a_split_rollout_is_the_whole_rollout_and_records_the_ego_with_its_log_probs():
    x_T, current = inputs()
    key = jax.random.PRNGKey(7)
    run = jax.jit(lambda **kw: stochastic.sample(denoise, key, x_T, current, SDE, 10, 1.0, **kw),
                  static_argnames=("record_agents", "start", "stop", "record"))
    x0, full = run()
    x_mid, first = run(stop=4)
    x0_split, second = jax.jit(lambda x: stochastic.sample(denoise, key, x, current, SDE, 10, 1.0, start=4))(x_mid)
    np.testing.assert_array_equal(x0_split, x0)  # step k's noise does not depend on the range run
    np.testing.assert_array_equal(jnp.concatenate([first.x_s, second.x_s]), full.x_s)
    np.testing.assert_array_equal(jnp.concatenate([first.t, second.t]), full.t)
    assert first.x_t.shape[0] == 4 and second.x_t.shape[0] == K - 4

    x0_ego, ego = run(record_agents=1)
    np.testing.assert_array_equal(x0_ego, x0)
    assert ego.x_t.shape == (K, 3, 1, 6, 2) and ego.log_prob.shape == (K, 3)
    np.testing.assert_array_equal(ego.x_s, full.x_s[:, :, :1])
    # The recorded log-prob is the step density over the ego's future dims: the full record's with an ego mask.
    ego_mask = jnp.zeros((3, 4), bool).at[:, 0].set(True)
    masked = jax.vmap(lambda xs, mu, sig: stochastic.step_log_prob(xs, mu, sig, ego_mask))(full.x_s, full.mu,
                                                                                          full.sigma)
    np.testing.assert_allclose(ego.log_prob, masked, rtol=1e-6)
    assert float(jnp.max(jnp.abs(ego.log_prob[-1]))) == 0.0 and float(jnp.min(ego.log_prob[:-1])) != 0.0

    x0_none, none = run(record=False)
    np.testing.assert_array_equal(x0_none, x0)
    assert none is None


def test_a_denoisers_aux_output_is_recorded_per_step():
    x_T, current = inputs()
    x0, traj = jax.jit(lambda k: stochastic.sample(denoise_with_aux, k, x_T, current, SDE, 10, 0.5, has_aux=True))(
        jax.random.PRNGKey(1))
    np.testing.assert_array_equal(traj.aux["t"], jnp.broadcast_to(traj.t[:, None], (K, 3)))  # each step's time
    np.testing.assert_allclose(traj.t, stochastic.step_times(SDE, 10)[0], rtol=1e-6)
    np.testing.assert_array_equal(traj.aux["first"], traj.x_t[:, :, 0, 1, 0])  # the input of each step
    plain, _ = stochastic.sample(denoise, jax.random.PRNGKey(1), x_T, current, SDE, 10, 0.5)
    np.testing.assert_allclose(x0, plain, rtol=1e-6, atol=1e-6)
