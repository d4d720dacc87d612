"""Deterministic DPM-Solver++ 2M sampler of the Diffusion Planner (paper Appendix Alg. 1).

Reproduces the reference `diffusion_planner/model/diffusion_utils/sampling.py:dpm_sampler` with the vendored
`dpm_solver_pytorch.py` settings used by the planner: `NoiseScheduleVP('linear')`, `model_type='x_start'`,
`algorithm_type='dpmsolver++'`, multistep, order 2, `solver_type='dpmsolver'`, `skip_type='logSNR'`, t: 1 -> 1e-3,
`denoise_to_zero=True`, and `correcting_xt_fn` resetting the current state (index 0 along axis 2) after every step and
after the final denoise. With 10 steps that is 11 network evaluations:

    D_k = x0_hat(x_k, t_k), h_k = lambda_{k+1} - lambda_k, phi_k = expm1(-h_k),
    step 0 (first order / DDIM):   x_1 = (sigma_1/sigma_0) x_0 - alpha_1 phi_0 D_0,
    steps k >= 1 (2M multistep):   x_{k+1} = (sigma_{k+1}/sigma_k) x_k - alpha_{k+1} phi_k D_k
                                             - 0.5 alpha_{k+1} phi_k (h_k/h_{k-1}) (D_k - D_{k-1}),
    denoise to zero:               x = x0_hat(x_N, t_0),
    each followed by x[:, :, 0] = current_states.

Everything runs in ONE `lax.scan` of num_steps + 1 iterations, one network evaluation each. The coefficients
(a_k, b_k, c_k) of x_{k+1} = a_k x_k + b_k D_k + 0.5 b_k c_k (D_k - D_{k-1}) depend only on the static time grid and
are precomputed; the denoise-to-zero evaluation is the last scan iteration with (a, b, c) = (0, 1, 0), which is the
first-order DPM-Solver++ step to sigma = 0 (lambda = inf, phi = -1, alpha = 1) and returns D exactly (0 x + 1 D + 0).

x0 predictions are used directly. The reference wrapper turns the network's x0 into noise and back,
eps = (x - alpha D)/sigma, x0 = (x - sigma eps)/alpha, which is the identity algebraically; in float32 it only adds
rounding, amplified by 1/alpha_t (~150x at t = 1, alpha = 6.6e-3). Skipping it is therefore exact up to rounding and
is more accurate than the reference; parity with the reference is ~1e-5 (normalized units) instead of bitwise.
"""

from __future__ import annotations

from typing import Callable

import chex
import jax
import jax.numpy as jnp

from mdiff_jax.diffusion.sde import VPSDE

Array = jnp.ndarray
DenoiseFn = Callable[[Array, Array], Array]


def time_grid(sde: VPSDE, num_steps: int, t_T: float = 1.0, t_0: float = 1e-3) -> Array:
    """logSNR-uniform time grid t_0 = t_T > ... > t_N ~ t_0 (`DPM_Solver.get_time_steps`, skip_type='logSNR').

    lambda is spaced uniformly between lambda(t_T) and lambda(t_0) with torch.linspace's float32 formula (first half
    from the start, second half from the end), then mapped back with `VPSDE.inverse_lambda`. As in the reference, the
    last point is inverse_lambda(lambda(t_0)) (0.00100022 in float32, not exactly t_0); it enters only the last update's
    coefficients, while the denoise-to-zero evaluation uses exactly t_0.

    Args:
        sde: noise schedule.
        num_steps: N (static), `config.diffusion.num_steps`.
        t_T: start time (static).
        t_0: end time (static), `config.diffusion.t_eps`.

    Returns:
        [N + 1] float32 times, decreasing.
    """
    lam_T = sde.marginal_lambda(jnp.float32(t_T))
    lam_0 = sde.marginal_lambda(jnp.float32(t_0))
    idx = jnp.arange(num_steps + 1, dtype=jnp.float32)
    step = (lam_0 - lam_T) / jnp.float32(num_steps)
    halfway = (num_steps + 1) // 2
    lam = jnp.where(idx < halfway, lam_T + step * idx, lam_0 - step * (jnp.float32(num_steps) - idx))
    return sde.inverse_lambda(lam)


def _solver_coefficients(sde: VPSDE, grid: Array) -> tuple[Array, Array, Array]:
    """(a, b, c) [N + 1] of x_{k+1} = a_k x_k + b_k D_k + 0.5 b_k c_k (D_k - D_{k-1}); last entry = denoise to zero.

    a_k = sigma_{k+1}/sigma_k, b_k = -alpha_{k+1} expm1(-h_k), c_k = 1/r_k = 1/(h_{k-1}/h_k) (c_0 = 0: first order),
    mirroring `multistep_dpm_solver_second_update` / `dpm_solver_first_update` (dpmsolver++, solver_type 'dpmsolver').
    """
    alpha, sigma = sde.alpha_sigma(grid)
    lam = sde.marginal_lambda(grid)
    h = lam[1:] - lam[:-1]
    a = sigma[1:] / sigma[:-1]
    b = -(alpha[1:] * jnp.expm1(-h))
    c = jnp.concatenate([jnp.zeros((1,), jnp.float32), 1.0 / (h[:-1] / h[1:])])
    one, zero = jnp.ones((1,), jnp.float32), jnp.zeros((1,), jnp.float32)
    return jnp.concatenate([a, zero]), jnp.concatenate([b, one]), jnp.concatenate([c, zero])


def apply_current_state(x: Array, current_states: Array) -> Array:
    """Hard constraint of Appendix Alg. 1: x[:, :, 0, :] = current_states (bitwise), x [B, P, 1 + T, D]."""
    return x.at[:, :, 0, :].set(current_states.astype(x.dtype))


def initial_noise(rng: jax.Array, current_states: Array, future_len: int, temperature: float) -> Array:
    """x_T = [current state, temperature * N(0, I) future] (reference `Decoder.forward`, Appendix Alg. 1 line 2).

    Args:
        rng: PRNG key.
        current_states: [B, P, D] normalized current states.
        future_len: T (static), `config.data.future_len`.
        temperature: std of the future noise, `config.diffusion.temperature` (0.5).

    Returns:
        [B, P, 1 + T, D] float32.
    """
    b, p, d = current_states.shape
    noise = temperature * jax.random.normal(rng, (b, p, future_len, d), jnp.float32)
    return jnp.concatenate([current_states[:, :, None, :].astype(jnp.float32), noise], axis=2)


def sample(
    denoise_fn: DenoiseFn,
    x_T: Array,
    current_states: Array,
    sde: VPSDE = VPSDE(),
    num_steps: int = 10,
    t_T: float = 1.0,
    t_0: float = 1e-3,
    return_trajectory: bool = False,
):
    """DPM-Solver++ 2M + denoise-to-zero with the current-state hard constraint (Appendix Alg. 1).

    Pure and jittable; `denoise_fn`, `sde`, `num_steps`, `t_T`, `t_0`, `return_trajectory` are static. The network is
    evaluated num_steps + 1 times inside a single `lax.scan` (traced once).

    Args:
        denoise_fn: x0 predictor (x_t [B, P, 1 + T, D], t [B]) -> x0_hat [B, P, 1 + T, D] (normalized space).
        x_T: [B, P, 1 + T, D] initial sample (see `initial_noise`); the constraint is applied to it first (a no-op for
            `initial_noise` output, which already holds the current states).
        current_states: [B, P, D] normalized current states.
        sde: noise schedule.
        num_steps: solver steps N (`config.diffusion.num_steps`); N + 1 network evaluations.
        t_T: start time.
        t_0: end time and denoise-to-zero time (`config.diffusion.t_eps`).
        return_trajectory: also return the per-evaluation network inputs, outputs and times.

    Returns:
        x0 [B, P, 1 + T, D] (index 0 = current_states exactly); with return_trajectory, (x0, {'x_in': [N + 1, B, P,
        1 + T, D] network inputs, 'x0_pred': same shape network outputs, 't': [N + 1] evaluation times}).
    """
    chex.assert_rank(x_T, 4)
    chex.assert_shape(current_states, (*x_T.shape[:2], x_T.shape[3]))
    grid = time_grid(sde, num_steps, t_T, t_0)
    t_eval = jnp.concatenate([grid[:-1], jnp.full((1,), t_0, jnp.float32)])
    a, b, c = _solver_coefficients(sde, grid)
    batch = x_T.shape[0]

    def step(carry, coeffs):
        x, d_prev = carry
        t_k, a_k, b_k, c_k = coeffs
        d = denoise_fn(x, jnp.full((batch,), t_k, jnp.float32)).astype(x.dtype)
        x_next = a_k * x + b_k * d + (0.5 * b_k) * (c_k * (d - d_prev))
        x_next = apply_current_state(x_next, current_states)
        return (x_next, d), ((x, d) if return_trajectory else None)

    x_init = apply_current_state(x_T.astype(jnp.float32), current_states)
    (x0, _), traj = jax.lax.scan(step, (x_init, jnp.zeros_like(x_init)), (t_eval, a, b, c))
    if return_trajectory:
        return x0, {"x_in": traj[0], "x0_pred": traj[1], "t": t_eval}
    return x0
