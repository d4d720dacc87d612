"""Tests of the VP-SDE, the diffusion loss, DPM-Solver++ and the stochastic GRPO sampler.

Parity tests replay the reference fixture ../shared/reference_parity/A (loss_io.npz, sample_io.npz); the rest use a
Gaussian toy data distribution whose exact x0 predictor E[x0 | x_t] is analytic.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import requires_shared
from mdiff_jax.config import diffusion_config
from mdiff_jax.diffusion import dpm_solver, loss, sde as sde_lib, stochastic

SDE = sde_lib.VPSDE()


def _np_alpha_sigma(t):
    """Independent float64 schedule: log alpha = -t^2 (20 - 0.1)/4 - 0.1 t/2."""
    t = np.asarray(t, np.float64)
    alpha = np.exp(-0.25 * t**2 * 19.9 - 0.05 * t)
    return alpha, np.sqrt(1.0 - alpha**2)


# Gaussian toy data: future dims x0 ~ N(M, S^2) per channel (2 channels), so E[x0 | x_t] is closed form.
TOY_M = np.array([1.0, -0.5], np.float32)
TOY_S = np.array([0.3, 0.6], np.float32)


def toy_denoise(x_t, t):
    """Exact posterior mean E[x0 | x_t] = m + alpha s^2 / (alpha^2 s^2 + sigma^2) (x_t - alpha m)."""
    alpha, sigma = SDE.alpha_sigma(t)
    alpha, sigma = alpha[:, None, None, None], sigma[:, None, None, None]
    m, s = jnp.asarray(TOY_M), jnp.asarray(TOY_S)
    x0 = m + alpha * s**2 / (alpha**2 * s**2 + sigma**2) * (x_t - alpha * m)
    return x0.at[:, :, 0].set(x_t[:, :, 0])


def _toy_inputs(batch, future_len=2, seed=0):
    current = jnp.asarray(np.random.default_rng(seed).normal(size=(batch, 1, 2)).astype(np.float32))
    x_T = dpm_solver.initial_noise(jax.random.PRNGKey(seed), current, future_len, 1.0)
    return x_T, current


# ---------------------------------------------------------------- SDE


def test_schedule_values_and_inverse_lambda():
    t = jnp.linspace(1e-3, 1.0, 101)
    alpha, sigma = SDE.alpha_sigma(t)
    a64, s64 = _np_alpha_sigma(np.asarray(t))
    np.testing.assert_allclose(alpha, a64, rtol=2e-6)
    np.testing.assert_allclose(sigma, s64, rtol=5e-4)  # 1 - exp(2 log alpha) in float32, as the reference
    np.testing.assert_allclose(alpha**2 + sigma**2, 1.0, atol=1e-6)
    np.testing.assert_allclose(SDE.marginal_lambda(t), np.log(a64) - np.log(s64), atol=2e-3)
    np.testing.assert_allclose(SDE.inverse_lambda(SDE.marginal_lambda(t)), t, rtol=2e-3, atol=1e-6)
    a0, s0 = SDE.alpha_sigma(jnp.float32(0.0))
    assert float(a0) == 1.0 and float(s0) == 0.0
    # The linear schedule's closed form: log alpha(t) = -t^2 (beta_max - beta_min) / 4 - t beta_min / 2, so
    # alpha(1) = exp(-(19.9 / 4 + 0.05)) = 0.00657 and sigma(1e-3) = sqrt(1 - exp(2 log alpha(1e-3))) = 0.01049.
    np.testing.assert_allclose(SDE.alpha(1.0), np.exp(-(20.0 - 0.1) / 4 - 0.1 / 2), rtol=1e-5)
    np.testing.assert_allclose(SDE.sigma(1e-3), np.sqrt(-np.expm1(-2 * (1e-6 * 19.9 / 4 + 1e-3 * 0.05))), rtol=5e-4)
    assert sde_lib.VPSDE.from_config(diffusion_config()) == SDE


def test_q_sample_keeps_current_state_clean():
    rng = np.random.default_rng(0)
    x0 = jnp.asarray(rng.normal(size=(3, 2, 5, 4)).astype(np.float32))
    z = jnp.asarray(rng.normal(size=(3, 2, 4, 4)).astype(np.float32))
    t = jnp.array([0.01, 0.5, 1.0])
    x_t = sde_lib.q_sample(SDE, x0, t, z)
    np.testing.assert_array_equal(x_t[:, :, 0], x0[:, :, 0])
    a, s = _np_alpha_sigma(np.asarray(t))
    expected = a[:, None, None, None] * np.asarray(x0[:, :, 1:]) + s[:, None, None, None] * np.asarray(z)
    np.testing.assert_allclose(x_t[:, :, 1:], expected, atol=1e-6)
    with pytest.raises(ValueError):
        sde_lib.q_sample(SDE, x0, t, x0)


# ---------------------------------------------------------------- loss


def _loss_fixture():
    fixture = requires_shared("reference_parity", "A")
    ref = dict(np.load(fixture / "loss_io.npz"))
    obs = np.load(fixture / "inputs_normalized.npz")
    current = np.concatenate([obs["ego_current_state"][:, None, :4], obs["neighbor_agents_past"][:, :10, -1, :4]], 1)
    return ref, current


def test_prepare_targets_matches_reference():
    ref, current = _loss_fixture()
    tg = loss.prepare_targets(ref["ego_agent_future"], ref["neighbor_agents_future"], current, 10)
    np.testing.assert_array_equal(tg.neighbor_future_mask, ref["neighbor_future_mask"])
    np.testing.assert_allclose(tg.ego_future, ref["ego_future_prepared"], atol=1e-6)
    np.testing.assert_allclose(tg.neighbors_future, ref["neighbors_future_prepared"], atol=1e-6)
    # XLA's vectorised float32 division is 1 ulp off torch's in places (max 4.8e-7 at |x| ~ 4.5).
    np.testing.assert_allclose(tg.all_gt, ref["all_gt"], atol=1e-6)


def test_diffusion_loss_matches_reference():
    ref, current = _loss_fixture()
    tg = loss.prepare_targets(ref["ego_agent_future"], ref["neighbor_agents_future"], current, 10)
    seen = {}

    def recorded_network(x_t, t):
        seen["x_t"], seen["t"] = x_t, t
        return jnp.asarray(ref["score"])

    total, aux = loss.diffusion_loss(recorded_network, tg.all_gt, tg.neighbor_future_mask, ref["t"], ref["z"], 1.0)
    np.testing.assert_allclose(seen["x_t"], ref["sampled_trajectories"], atol=1e-5)
    np.testing.assert_array_equal(seen["t"], ref["t"])
    dpm = loss.per_step_error(jnp.asarray(ref["score"]), tg.all_gt)
    np.testing.assert_allclose(dpm, ref["dpm_loss"], rtol=1e-6, atol=1e-5)  # values up to 55: 1e-5 is ~2 ulp
    np.testing.assert_allclose(aux["ego_loss"], ref["ego_planning_loss"], atol=1e-5)
    np.testing.assert_allclose(aux["neighbor_loss"], ref["neighbor_prediction_loss"], atol=1e-5)
    np.testing.assert_allclose(total, ref["loss"], atol=1e-5)
    np.testing.assert_allclose(ref["t"], ref["t_uniform"] * (1 - 1e-3) + 1e-3, atol=1e-7)


def test_loss_reduction_masks_and_gradients():
    rng = np.random.default_rng(1)
    all_gt = jnp.asarray(rng.normal(size=(2, 3, 6, 4)).astype(np.float32))
    t, z = loss.sample_t_and_noise(jax.random.PRNGKey(0), 2, (3, 5, 4), 1e-3)
    assert t.shape == (2,) and z.shape == (2, 3, 5, 4)
    assert bool(jnp.all((t >= 1e-3) & (t <= 1.0)))

    def loss_of(w, mask):
        return loss.diffusion_loss(lambda x, tt: w * x, all_gt, mask, t, z, 2.0)

    mask = jnp.zeros((2, 2, 5), bool).at[0, 1, 2:].set(True)
    total, aux = loss_of(0.7, mask)
    e = np.asarray(loss.per_step_error(0.7 * sde_lib.q_sample(SDE, all_gt, t, z), all_gt))
    np.testing.assert_allclose(aux["ego_loss"], e[:, 0].mean(), rtol=1e-6)
    np.testing.assert_allclose(aux["neighbor_loss"], e[:, 1:][~np.asarray(mask)].mean(), rtol=1e-6)
    np.testing.assert_allclose(total, aux["neighbor_loss"] + 2.0 * aux["ego_loss"], rtol=1e-6)
    # No valid neighbour step: the neighbour loss is 0 and the gradient stays finite.
    all_masked = jnp.ones_like(mask)
    value, grad = jax.jit(jax.value_and_grad(lambda w: loss_of(w, all_masked)[0]))(0.7)
    assert float(loss_of(0.7, all_masked)[1]["neighbor_loss"]) == 0.0
    np.testing.assert_allclose(value, 2.0 * aux["ego_loss"], rtol=1e-6)
    assert np.isfinite(grad)


# ---------------------------------------------------------------- DPM-Solver++


def _sample_fixture():
    fixture = requires_shared("reference_parity", "A")
    return dict(np.load(fixture / "sample_io.npz"))


def _replay_network(ref, counter=None):
    """Returns the recorded DiT output of the evaluation whose time matches t (argmin |t - nfe_t|)."""
    nfe_t = jnp.asarray(ref["nfe_t"][:, 0])
    outputs = jnp.asarray(ref["nfe_dit_out"].reshape(11, 2, 11, 81, 4))

    def network(x_t, t):
        if counter is not None:
            counter["traced"] += 1
            jax.debug.callback(lambda: counter.__setitem__("calls", counter["calls"] + 1))
        return outputs[jnp.argmin(jnp.abs(t[0] - nfe_t))]

    return network


def test_log_snr_time_sampling_is_uniform_in_lambda_and_shares_the_uniform_draw():
    key, n, t_eps = jax.random.PRNGKey(3), 20_000, 1e-3
    t_uniform, z_uniform = loss.sample_t_and_noise(key, n, (2,), t_eps, "uniform", SDE)
    t_log, z_log = loss.sample_t_and_noise(key, n, (2,), t_eps, "log_snr", SDE)
    np.testing.assert_array_equal(z_log, z_uniform)
    assert float(t_log.min()) >= t_eps and float(t_log.max()) <= 1.0
    # One u drives both and both maps increase, so the orders agree.
    np.testing.assert_array_equal(np.argsort(np.asarray(t_log)), np.argsort(np.asarray(t_uniform)))
    lam = np.asarray(SDE.marginal_lambda(t_log))
    lo, hi = float(SDE.marginal_lambda(jnp.float32(1.0))), float(SDE.marginal_lambda(jnp.float32(t_eps)))
    u = (hi - lam) / (hi - lo)
    np.testing.assert_allclose(np.quantile(u, [0.1, 0.5, 0.9]), [0.1, 0.5, 0.9], atol=0.02)
    # The point of it: about half the draws have SNR > 1 (lambda > 0), against about a quarter for uniform t.
    snr_above_one = lambda t: float(np.mean(np.asarray(SDE.marginal_lambda(t)) > 0))
    assert 0.45 < snr_above_one(t_log) < 0.55
    assert 0.2 < snr_above_one(t_uniform) < 0.3


def test_unknown_time_sampling_is_named():
    with pytest.raises(ValueError, match=r"train.time_sampling: 'cosine' is not one of"):
        loss.sample_t_and_noise(jax.random.PRNGKey(0), 2, (3, 5, 4), 1e-3, "cosine")


def test_time_grid_matches_reference():
    ref = _sample_fixture()
    grid = dpm_solver.time_grid(SDE, 10, 1.0, 1e-3)
    np.testing.assert_allclose(grid, ref["timesteps"], atol=1e-6)
    assert float(grid[0]) == 1.0 and float(grid[-1]) != 1e-3  # 0.00100022, as the reference
    lam = np.asarray(SDE.marginal_lambda(grid), np.float64)
    np.testing.assert_allclose(np.diff(lam), (lam[-1] - lam[0]) / 10, rtol=2e-3)


def test_dpm_solver_replays_reference_sampler():
    ref = _sample_fixture()
    x_T = jnp.asarray(ref["x_T"].reshape(2, 11, 81, 4))
    current = jnp.asarray(ref["current_states"])
    np.testing.assert_array_equal(x_T[:, :, 0], current)
    run = jax.jit(lambda x, c: dpm_solver.sample(_replay_network(ref), x, c, SDE, 10, return_trajectory=True))
    x0, traj = run(x_T, current)
    np.testing.assert_allclose(traj["t"], ref["nfe_t"][:, 0], atol=1e-7)
    x_in = ref["nfe_x_in"].reshape(11, 2, 11, 81, 4)
    # The inputs reach |x| = 3.44, where a float32 ulp is 2.4e-7: 1e-5 is 40 ulp, room for the few ulp by which
    # XLA's and torch's roundings of each three-term update differ, accumulated over 10 updates (the worst input is
    # 3 ulp off). First-order steps (the 2M correction dropped) move them by 5e-2.
    for k in range(11):
        np.testing.assert_allclose(traj["x_in"][k], x_in[k], atol=1e-5, err_msg=f"NFE {k}")
    np.testing.assert_allclose(x0, ref["x0_final_normalized"].reshape(2, 11, 81, 4), atol=1e-5)
    prediction = np.asarray(x0[:, :, 1:]) * np.array([20, 20, 1, 1], np.float32) + np.array([10, 0, 0, 0], np.float32)
    np.testing.assert_allclose(prediction, ref["prediction"], atol=1e-4)


def _primitives(jaxpr):
    """(primitive name, params) of every equation, recursing into sub-jaxprs (jit, scan, cond, ...)."""
    for eqn in jaxpr.eqns:
        yield eqn.primitive.name, eqn.params
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from _primitives(inner)


def test_dpm_solver_is_one_scan_with_eleven_network_evaluations():
    ref = _sample_fixture()
    counter = {"traced": 0, "calls": 0}
    network = _replay_network(ref, counter)
    run = jax.jit(lambda x, c: dpm_solver.sample(network, x, c, SDE, 10))
    x_T = jnp.asarray(ref["x_T"].reshape(2, 11, 81, 4))
    current = jnp.asarray(ref["current_states"])
    jaxpr = jax.make_jaxpr(run)(x_T, current)
    scans = [params for name, params in _primitives(jaxpr.jaxpr) if name == "scan"]
    assert len(scans) == 1 and scans[0]["length"] == 11
    assert counter["traced"] == 1  # the network is traced once, inside the scan body
    jax.block_until_ready(run(x_T, current))
    jax.effects_barrier()
    assert counter["calls"] == 11


def test_hard_constraint_is_exact():
    rng = np.random.default_rng(3)
    current = jnp.asarray(rng.normal(size=(3, 2, 4)).astype(np.float32))
    x_T = dpm_solver.initial_noise(jax.random.PRNGKey(0), current, 6, 0.5)
    assert x_T.shape == (3, 2, 7, 4)
    np.testing.assert_array_equal(x_T[:, :, 0], current)

    def bad_network(x, t):  # moves the current state on purpose
        return 1.7 * x + 0.3 + t[:, None, None, None]

    x0, traj = jax.jit(lambda x, c: dpm_solver.sample(bad_network, x, c, SDE, 10, return_trajectory=True))(x_T, current)
    np.testing.assert_array_equal(x0[:, :, 0], current)
    np.testing.assert_array_equal(traj["x_in"][:, :, :, 0], jnp.broadcast_to(current, (11, 3, 2, 4)))
    # Denoise-to-zero returns the last network output exactly (future part).
    np.testing.assert_array_equal(x0[:, :, 1:], traj["x0_pred"][-1][:, :, 1:])
    x1, traj_s = jax.jit(lambda k, x, c: stochastic.sample(bad_network, k, x, c, SDE, 10, 1.0))(
        jax.random.PRNGKey(1), x_T, current)
    np.testing.assert_array_equal(x1[:, :, 0], current)
    np.testing.assert_array_equal(traj_s.x_s[:, :, :, 0], jnp.broadcast_to(current, (11, 3, 2, 4)))


def test_initial_noise_std():
    current = jnp.zeros((500, 2, 4))
    x_T = dpm_solver.initial_noise(jax.random.PRNGKey(0), current, 10, 0.5)
    np.testing.assert_allclose(np.std(np.asarray(x_T[:, :, 1:])), 0.5, rtol=0.03)


def test_dpm_solver_gaussian_toy_mean():
    x_T, current = _toy_inputs(4000)
    x0 = jax.jit(lambda x, c: dpm_solver.sample(toy_denoise, x, c, SDE, 10))(x_T, current)
    future = np.asarray(x0[:, :, 1:]).reshape(-1, 2)
    # Sampling: 8000 draws a channel give the mean a standard error of S / 89 (0.007 for S = 0.6) and the std a
    # relative one of 1 / sqrt(2 x 8000) = 0.8 %. Discretisation: 10 steps of h = 1.2 in log-SNR are too long for the
    # asymptotic rate; against the exact flow (next test) the worst sample is off by 0.12 S, and the std, a slope of
    # the sampler's affine map, by under a tenth.
    np.testing.assert_allclose(future.mean(0), TOY_M, atol=0.03)
    np.testing.assert_allclose(future.std(0), TOY_S, rtol=0.1)
    # Differentiable end to end (family-B GRPO backpropagates through the sampler); the toy is affine in the shift.
    def mean_of(shift):
        out = dpm_solver.sample(lambda x, t: toy_denoise(x, t) + shift, x_T[:64], current[:64], SDE, 10)
        return jnp.mean(out[:, :, 1:])

    finite_difference = (mean_of(0.1) - mean_of(-0.1)) / 0.2
    np.testing.assert_allclose(jax.jit(jax.grad(mean_of))(0.0), finite_difference, rtol=1e-3)


def _exact_flow(x_T, t_end, t_T=1.0):
    """The probability-flow ODE of the Gaussian toy, solved exactly from t_T, then denoised at t_end (float64).

    For x0 ~ N(m, s^2) the marginal at t is N(alpha m, alpha^2 s^2 + sigma^2) and the flow keeps each sample's
    standard score z = (x_t - alpha m) / sqrt(alpha^2 s^2 + sigma^2); the sampler's last step returns the posterior
    mean at t_end, m + alpha s^2 / (alpha^2 s^2 + sigma^2) (x - alpha m), i.e. m + alpha s^2 z / sqrt(...)."""
    m, s = TOY_M.astype(np.float64), TOY_S.astype(np.float64)
    a_T, s_T = _np_alpha_sigma([t_T])
    a_e, s_e = _np_alpha_sigma([t_end])
    z = (np.asarray(x_T, np.float64) - a_T * m) / np.sqrt(a_T**2 * s**2 + s_T**2)
    return m + a_e * s**2 / np.sqrt(a_e**2 * s**2 + s_e**2) * z


def test_dpm_solver_converges_to_the_exact_flow_at_second_order():
    """DPM-Solver++ 2M is a second-order method: halving the log-SNR step divides its global error by about 4 (a
    first-order one, DDIM or the 2M correction dropped, by 2: measured 1.9 at these step counts). Against the exact
    flow map of the toy on the same noise, so no sampling error enters; from 20 steps on the steps are short enough
    for the asymptotic rate (3.7 and 3.9 here), and a ratio above 3 rules out first order with room either side.
    Catches the correction term dropped or weighted other than 0.5 / r_k (any other weight leaves first order), or
    a final denoise at another time than t_0."""
    x_T, current = _toy_inputs(256)
    errors = []
    for n in (20, 40, 80):
        x0, trace = jax.jit(lambda x, c, n=n: dpm_solver.sample(toy_denoise, x, c, SDE, n, return_trajectory=True))(
            x_T, current)
        assert float(trace["t"][-1]) == pytest.approx(1e-3, rel=1e-6)  # the final denoise at t_0
        exact = _exact_flow(x_T[:, :, 1:], 1e-3)
        errors.append(float(np.abs(np.asarray(x0[:, :, 1:], np.float64) - exact).max()))
    assert errors[0] / errors[1] > 3.0 and errors[1] / errors[2] > 3.0, errors
    assert errors[2] < 5e-3, errors  # and converging to the exact flow, not to some other limit


# ---------------------------------------------------------------- stochastic sampler


def test_reverse_step_matches_numpy_and_log_prob_density():
    rng = np.random.default_rng(4)
    x_t = rng.normal(size=(3, 2, 5, 4)).astype(np.float32)
    x0_hat = rng.normal(size=x_t.shape).astype(np.float32)
    t, s, eta = np.float32(0.6), np.float32(0.3), 0.8
    mu, sigma = stochastic.reverse_step_mean_std(jnp.asarray(x_t), jnp.asarray(x0_hat), t, s, eta, SDE)
    (a_t,), (s_t,) = _np_alpha_sigma([t])
    (a_s,), (s_s,) = _np_alpha_sigma([s])
    sig = eta * s_s / s_t * math.sqrt(1 - a_t**2 / a_s**2)
    eps = (x_t - a_t * x0_hat) / s_t
    np.testing.assert_allclose(sigma, np.full(3, sig), rtol=1e-5)
    np.testing.assert_allclose(mu, a_s * x0_hat + math.sqrt(s_s**2 - sig**2) * eps, atol=1e-5)

    x_s = np.asarray(mu) + sig * rng.normal(size=x_t.shape).astype(np.float32)
    agent_mask = np.array([[True, False], [True, True], [False, False]])
    for mask in (None, agent_mask):
        jmask = None if mask is None else jnp.asarray(mask)
        valid = np.ones(x_t.shape, bool) if mask is None else np.broadcast_to(mask[:, :, None, None], x_t.shape).copy()
        valid[:, :, 0] = False
        density = np.exp(-((x_s - np.asarray(mu, np.float64)) ** 2) / (2 * sig**2)) / (math.sqrt(2 * math.pi) * sig)
        expected = np.where(valid, np.log(density), 0.0).sum(axis=(1, 2, 3))
        got = stochastic.step_log_prob(jnp.asarray(x_s), mu, sigma, jmask)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-3)
        mean = stochastic.step_log_prob(jnp.asarray(x_s), mu, sigma, jmask, "mean")
        np.testing.assert_allclose(mean, expected / np.maximum(valid.sum(axis=(1, 2, 3)), 1), rtol=1e-5, atol=1e-4)
    # Index 0 is excluded: changing it does not change the log-prob.
    moved = jnp.asarray(x_s).at[:, :, 0].add(5.0)
    np.testing.assert_array_equal(stochastic.step_log_prob(moved, mu, sigma), stochastic.step_log_prob(x_s, mu, sigma))


def test_eta_zero_is_deterministic_ddim():
    x_T, current = _toy_inputs(8)
    run = jax.jit(lambda k: stochastic.sample(toy_denoise, k, x_T, current, SDE, 10, 0.0))
    x0_a, traj = run(jax.random.PRNGKey(0))
    x0_b, _ = run(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(x0_a, x0_b)
    assert float(jnp.max(traj.sigma)) == 0.0
    # Independent float64 DDIM: x_s = alpha_s x0_hat + sigma_s eps_hat, then the final x0_hat at t_eps.
    t_steps, s_steps = (np.asarray(a, np.float64) for a in stochastic.step_times(SDE, 10))
    x = np.asarray(x_T, np.float64)
    denoise = jax.jit(toy_denoise)
    for t, s in zip(t_steps, s_steps):
        x0_hat = np.asarray(denoise(jnp.asarray(x, jnp.float32), jnp.full((8,), t, jnp.float32)), np.float64)
        (a_t,), (s_t,) = _np_alpha_sigma([t])
        (a_s,), (s_s,) = _np_alpha_sigma([s])
        x = a_s * x0_hat + s_s * (x - a_t * x0_hat) / s_t
        x[:, :, 0] = np.asarray(current)
    np.testing.assert_allclose(x0_a, x, atol=1e-4)
    # Deterministic steps have no density: log-prob 0, finite gradient.
    logp = stochastic.trajectory_log_probs(toy_denoise, traj, 0.0, SDE)
    np.testing.assert_array_equal(logp, 0.0)
    grad = jax.grad(lambda m: stochastic.step_log_prob(traj.x_s[3], m, traj.sigma[3]).sum())(traj.mu[3])
    assert bool(jnp.all(jnp.isfinite(grad)))


def test_on_policy_ratio_is_one():
    x_T, current = _toy_inputs(16)
    x0, traj = jax.jit(lambda k: stochastic.sample(toy_denoise, k, x_T, current, SDE, 10, 1.0))(jax.random.PRNGKey(2))
    assert traj.x_t.shape == (11, 16, 1, 3, 2) and traj.sigma.shape == (11, 16)
    np.testing.assert_array_equal(traj.x_t[1:], traj.x_s[:-1])
    np.testing.assert_array_equal(x0, traj.x_s[-1])
    assert float(jnp.min(traj.sigma[:-1])) > 0.0 and float(jnp.max(traj.sigma[-1])) == 0.0
    np.testing.assert_array_equal(traj.x_s[-1][:, :, 1:], traj.mu[-1][:, :, 1:])  # final step is x0_hat exactly
    stored = jax.vmap(stochastic.step_log_prob)(traj.x_s, traj.mu, traj.sigma)
    recomputed = jax.jit(lambda tr: stochastic.trajectory_log_probs(toy_denoise, tr, 1.0, SDE))(traj)
    assert recomputed.shape == (11, 16)
    np.testing.assert_allclose(jnp.exp(recomputed - stored), 1.0, atol=1e-5)
    # A different policy gives a different log-prob.
    shifted = stochastic.trajectory_log_probs(lambda x, t: toy_denoise(x, t) + 0.05, traj, 1.0, SDE)
    assert float(jnp.max(jnp.abs(shifted - stored))) > 1e-2


def _linear_gaussian_moments(num_steps, eta, m, s):
    """Exact mean/std of the DDIM-eta chain with the exact x0 predictor on N(m, s^2) data, from x_T ~ N(0, 1)."""
    t_steps, s_steps = (np.asarray(a, np.float64) for a in stochastic.step_times(SDE, num_steps))
    mean, var = 0.0, 1.0
    for t, s_ in zip(t_steps, s_steps):
        (a_t,), (sg_t,) = _np_alpha_sigma([t])
        (a_s,), (sg_s,) = _np_alpha_sigma([s_])
        gain = a_t * s**2 / (a_t**2 * s**2 + sg_t**2)  # x0_hat = m + gain (x_t - a_t m)
        sig = eta * sg_s / sg_t * math.sqrt(max(1 - a_t**2 / a_s**2, 0.0))
        d = math.sqrt(max(sg_s**2 - sig**2, 0.0))
        slope = a_s * gain + d / sg_t * (1 - a_t * gain)
        offset = (a_s - d * a_t / sg_t) * (m - gain * a_t * m)
        mean, var = slope * mean + offset, slope**2 * var + sig**2
    return mean, math.sqrt(var)


@pytest.mark.parametrize("num_steps, eta", [(10, 1.0), (10, 0.5), (100, 1.0)])
def test_stochastic_sampler_gaussian_toy(num_steps, eta):
    batch = 4000
    x_T, current = _toy_inputs(batch)
    x0, _ = jax.jit(lambda k: stochastic.sample(toy_denoise, k, x_T, current, SDE, num_steps, eta))(
        jax.random.PRNGKey(5))
    future = np.asarray(x0[:, :, 1:]).reshape(-1, 2)
    n = future.shape[0]
    for c in range(2):
        mean, std = _linear_gaussian_moments(num_steps, eta, float(TOY_M[c]), float(TOY_S[c]))
        np.testing.assert_allclose(future[:, c].mean(), mean, atol=5 * std / math.sqrt(n))
        np.testing.assert_allclose(future[:, c].std(), std, rtol=5 / math.sqrt(2 * n))
        # The data distribution itself (loose): the mean is right at any step count; the DDPM chain's variance
        # deficit is first order in the step size (-33 % at 10 steps, -5 % at 100 steps for s = 0.3).
        np.testing.assert_allclose(future[:, c].mean(), TOY_M[c], atol=0.03)
        if num_steps >= 100:
            np.testing.assert_allclose(future[:, c].std(), TOY_S[c], rtol=0.08)


def test_ego_step_weights_favour_the_near_future_and_keep_the_mean():
    from mdiff_jax.diffusion.loss import ego_step_weights, reduce_losses

    w = np.asarray(ego_step_weights(80, 4.0, 1.0))
    assert w.shape == (80,) and abs(w.mean() - 1.0) < 1e-6
    assert np.all(np.diff(w) < 0) and w[0] / w[-1] == pytest.approx((1 + 4 * np.exp(-0.1)) / (1 + 4 * np.exp(-8.0)),
                                                                    rel=1e-5)
    np.testing.assert_allclose(ego_step_weights(80, 0.0, 1.0), 1.0)
    # On an error that grows with the horizon, weighing the near future lowers the ego loss.
    error = jnp.broadcast_to(jnp.linspace(0.1, 8.0, 80), (2, 3, 80))
    mask = jnp.zeros((2, 2, 80), bool)
    plain, _ = reduce_losses(error, mask)
    near, _ = reduce_losses(error, mask, ego_step_weights(80, 4.0, 1.0))
    assert float(near) < float(plain)
