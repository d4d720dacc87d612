"""The package's stochastic DDIM-eta sampler with per-step Gaussian log-probabilities (GRPO's rollouts and the
stochastic-sampler rewards of evaluation, both through ``mdiff_jax.rl.grpo``).

The paper's Eq. 3 writes one discrete reverse step x_{t-dt} from the score of Eq. 2, s_theta = (alpha_t x0_hat -
x_t)/sigma_t^2. Its deterministic part is exactly the DDIM step alpha_s x0_hat + sigma_s eps_hat (s = t - dt,
eps_hat = (x_t - alpha_t x0_hat)/sigma_t = -sigma_t s_theta), but adding the full sigma_s z on top over-disperses the
marginal. We realise the step as DDIM-eta in x0 parametrisation (design/grpo_and_masking.md section 2), whose marginal
is correct for every eta:

    sigma_eta = eta (sigma_s/sigma_t) sqrt(1 - alpha_t^2/alpha_s^2),
    mu = alpha_s x0_hat + sqrt(sigma_s^2 - sigma_eta^2) eps_hat,
    x_s = mu + sigma_eta z,   log p(x_s | x_t) = sum_d log N(x_s,d; mu_d, sigma_eta^2).

eta = 1 is the DDPM posterior q(x_s | x_t, x0 = x0_hat); eta = 0 is deterministic DDIM. `reverse_step_mean_std` is the
single implementation of this step; the sampler and `trajectory_log_probs` both call it, so with unchanged parameters
the recomputed log-probabilities equal the rollout ones and the PPO ratio is exactly 1.

Time grid: the deterministic sampler's logSNR grid t_0 = 1 > ... > t_N (`dpm_solver.time_grid`) with N stochastic
steps t_k -> t_{k+1}, network evaluated at t_k, followed by a final denoise-to-zero step: the network is evaluated at
exactly t_eps on x_{t_N} (as the deterministic sampler's denoise_to_zero) and the step goes to s = 0, where alpha_s = 1
and sigma_s = 0, so sigma_eta = 0 and x = mu = x0_hat exactly. That step is deterministic and contributes 0 to the
log-probability. Total N + 1 = 11 network evaluations, as for DPM-Solver++. The current state (index 0 along axis 2)
is reset after every step; it has zero variance and is excluded from the log-probability.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from mdiff_jax.diffusion.dpm_solver import apply_current_state, time_grid
from mdiff_jax.diffusion.sde import VPSDE, expand_time

Array = jnp.ndarray
DenoiseFn = Callable[[Array, Array], Array]

_LOG_2PI = 1.8378770664093453


class StochasticTrajectory(NamedTuple):
    """Per-step record of a stochastic rollout; K = num_steps + 1 steps (the last is the deterministic denoise).

    With ``record_agents=n`` the agent axis P of ``x_t``, ``x_s`` and ``mu`` holds the first n agents only; a
    rollout of a sub-range of the steps (``start``, ``stop``) records those K' steps.

    Attributes:
        x_t: [K, B, P, 1 + T, D] network input of each step (index 0 = current state).
        x_s: [K, B, P, 1 + T, D] step result after the current-state reset (x_s[k] = x_t[k + 1]).
        mu: [K, B, P, 1 + T, D] Gaussian mean of each step.
        sigma: [K, B] Gaussian std sigma_eta of each step (0 for the last step, or every step when eta = 0).
        t: [K] times at which the network was evaluated.
        s: [K] target times of each step (last = 0).
        log_prob: [K, B] log N(x_s; mu, sigma^2) of each step over the recorded agents' future dims
            (`step_log_prob`, sum; 0 on deterministic steps).
        aux: what a ``has_aux`` denoiser returned beside x0_hat at each step, stacked on a leading [K] axis.
    """

    x_t: Array
    x_s: Array
    mu: Array
    sigma: Array
    t: Array
    s: Array
    log_prob: Optional[Array] = None
    aux: Any = None


def step_times(sde: VPSDE, num_steps: int, t_T: float = 1.0, t_0: float = 1e-3) -> tuple[Array, Array]:
    """(t [K], s [K]), K = num_steps + 1: the logSNR grid steps plus the denoise-to-zero step (t_0 -> 0)."""
    grid = time_grid(sde, num_steps, t_T, t_0)
    t = jnp.concatenate([grid[:-1], jnp.full((1,), t_0, jnp.float32)])
    s = jnp.concatenate([grid[1:], jnp.zeros((1,), jnp.float32)])
    return t, s


def reverse_step_mean_std(
    x_t: Array, x0_hat: Array, t: Array, s: Array, eta: float, sde: VPSDE = VPSDE()
) -> tuple[Array, Array]:
    """Mean and std of the DDIM-eta reverse step t -> s < t (paper Eq. 3, x0 parametrisation).

    Args:
        x_t: [B, ...] current sample.
        x0_hat: [B, ...] x0 prediction at (x_t, t).
        t: current time, scalar or [B].
        s: target time, scalar or [B]; s = 0 gives mu = x0_hat, sigma = 0.
        eta: noise scale (0 = DDIM, 1 = DDPM posterior); a Python float or a traced scalar.
        sde: noise schedule.

    Returns:
        (mu [B, ...], sigma_eta [B]).
    """
    batch = x_t.shape[0]
    t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), (batch,))
    s = jnp.broadcast_to(jnp.asarray(s, jnp.float32), (batch,))
    alpha_t, sigma_t = sde.alpha_sigma(t)
    alpha_s, sigma_s = sde.alpha_sigma(s)
    # 1 - alpha_t^2/alpha_s^2 via expm1 (no cancellation when t and s are close).
    one_minus_ratio = -jnp.expm1(2.0 * (sde.log_alpha(t) - sde.log_alpha(s)))
    sigma_eta = eta * (sigma_s / sigma_t) * jnp.sqrt(jnp.maximum(one_minus_ratio, 0.0))
    eps_hat = (x_t - expand_time(alpha_t, x_t) * x0_hat) / expand_time(sigma_t, x_t)
    dir_coeff = jnp.sqrt(jnp.maximum(sigma_s**2 - sigma_eta**2, 0.0))
    mu = expand_time(alpha_s, x_t) * x0_hat + expand_time(dir_coeff, x_t) * eps_hat
    return mu, sigma_eta


def _future_mask(mask: Optional[Array], x: Array) -> Array:
    """Validity mask broadcast to x [B, P, 1 + T, D] with index 0 along axis 2 always False."""
    if mask is None:
        valid = jnp.ones(x.shape, bool)
    else:
        mask = jnp.asarray(mask, bool)
        valid = jnp.broadcast_to(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x.shape)
    return valid.at[:, :, 0].set(False)


def step_log_prob(
    x_s: Array, mu: Array, sigma: Array, mask: Optional[Array] = None, reduction: str = "sum"
) -> Array:
    """log N(x_s; mu, sigma^2 I) of one reverse step, over the future dims (index 0 excluded).

    Steps with sigma = 0 (deterministic: eta = 0 or the final denoise) have no density and return 0; the computation is
    NaN-free in value and gradient for them.

    Args:
        x_s: [B, P, 1 + T, D] step result.
        mu: [B, P, 1 + T, D] step mean (from `reverse_step_mean_std`).
        sigma: [B] step std.
        mask: optional validity mask, True = include; shape [B, P], [B, P, 1 + T] or [B, P, 1 + T, D] (right-padded
            to x's rank), e.g. an ego-only or valid-agent mask. Index 0 is always excluded.
        reduction: 'sum' (the true log-likelihood) or 'mean' (per included dim; size PPO clipping accordingly).

    Returns:
        [B] log-probabilities.
    """
    valid = _future_mask(mask, x_s)
    stochastic = sigma > 0
    safe_sigma = jnp.where(stochastic, sigma, 1.0)
    sig = expand_time(safe_sigma, x_s)
    per_dim = -0.5 * ((x_s - mu) / sig) ** 2 - jnp.log(sig) - 0.5 * _LOG_2PI
    axes = tuple(range(1, x_s.ndim))
    total = jnp.sum(jnp.where(valid, per_dim, 0.0), axis=axes)
    if reduction == "mean":
        total = total / jnp.maximum(jnp.sum(valid, axis=axes), 1).astype(total.dtype)
    elif reduction != "sum":
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    return jnp.where(stochastic, total, 0.0)


def sample(
    denoise_fn: DenoiseFn,
    rng: jax.Array,
    x_T: Array,
    current_states: Array,
    sde: VPSDE = VPSDE(),
    num_steps: int = 10,
    eta: float = 1.0,
    t_T: float = 1.0,
    t_0: float = 1e-3,
    *,
    record: bool = True,
    record_agents: Optional[int] = None,
    has_aux: bool = False,
    start: int = 0,
    stop: Optional[int] = None,
    remat: bool = False,
) -> tuple[Array, Optional[StochasticTrajectory]]:
    """Stochastic DDIM-eta rollout in one `lax.scan` (num_steps + 1 network evaluations).

    The one stochastic sampler of the package: GRPO samples its groups with it and scores them with the same
    `reverse_step_mean_std`, and evaluation's stochastic rewards come from it. Pure and jittable; `denoise_fn`,
    `sde`, `num_steps`, `eta` (`config.diffusion.ddim_eta` / `config.grpo.eta`), `t_T`, `t_0` and the keyword
    options are meant to be static (eta may also be traced).

    The noise of step k is ``normal(split(rng, num_steps + 1)[k])`` whatever sub-range runs, so a rollout split
    into ``stop=r`` and ``start=r`` (from the first part's result) reproduces the whole one, and two denoisers
    given the same ``rng`` and ``x_T`` see the same noise (common random numbers).

    Args:
        denoise_fn: x0 predictor (x_t [B, P, 1 + T, D], t [B]) -> x0_hat, or -> (x0_hat, aux) with ``has_aux``.
        rng: PRNG key; one subkey per step.
        x_T: [B, P, 1 + T, D] initial sample (`dpm_solver.initial_noise`), or the state entering step ``start``.
        current_states: [B, P, D] normalized current states (hard constraint).
        sde: noise schedule.
        num_steps: N stochastic steps on the logSNR grid.
        eta: 0 = deterministic DDIM, 1 = DDPM posterior.
        t_T: start time.
        t_0: end time and denoise-to-zero evaluation time.
        record: return the per-step record (else None: nothing per step is kept).
        record_agents: keep only the first n agents in the record's x_t, x_s, mu and log_prob (1 = the ego).
        has_aux: ``denoise_fn`` also returns a pytree, recorded per step in ``StochasticTrajectory.aux``.
        start: first step to run (0 .. num_steps).
        stop: one past the last step to run (default num_steps + 1).
        remat: `jax.checkpoint` each step (memory of a differentiated rollout).

    Returns:
        (x [B, P, 1 + T, D] the state after step ``stop - 1``: the final sample for a whole rollout,
        `StochasticTrajectory` or None).
    """
    t_steps, s_steps = step_times(sde, num_steps, t_T, t_0)
    keys = jax.random.split(rng, num_steps + 1)
    window = slice(start, stop)
    batch = x_T.shape[0]

    def step(x, inputs):
        t, s, key = inputs
        out = denoise_fn(x, jnp.full((batch,), t, jnp.float32))
        x0_hat, aux = out if has_aux else (out, None)
        mu, sigma = reverse_step_mean_std(x, x0_hat.astype(x.dtype), t, s, eta, sde)
        z = jax.random.normal(key, x.shape, x.dtype)
        x_s = apply_current_state(mu + expand_time(sigma, x) * z, current_states)
        if not record:
            return x_s, None
        kept = (x, x_s, mu) if record_agents is None else tuple(a[:, :record_agents] for a in (x, x_s, mu))
        return x_s, (*kept, sigma, step_log_prob(kept[1], kept[2], sigma), aux)

    if remat:
        step = jax.checkpoint(step)
    inputs = (t_steps[window], s_steps[window], keys[window])
    x_init = apply_current_state(x_T.astype(jnp.float32), current_states)
    x, rec = jax.lax.scan(step, x_init, inputs)
    if not record:
        return x, None
    xs_t, xs_s, mus, sigmas, log_probs, aux = rec
    return x, StochasticTrajectory(xs_t, xs_s, mus, sigmas, inputs[0], inputs[1], log_probs, aux)


def trajectory_log_probs(
    denoise_fn: DenoiseFn,
    traj: StochasticTrajectory,
    eta: float = 1.0,
    sde: VPSDE = VPSDE(),
    mask: Optional[Array] = None,
    reduction: str = "sum",
) -> Array:
    """Recomputes every step's log p(x_s | x_t) under (possibly new) network parameters.

    Uses the same `reverse_step_mean_std` and stored times as `sample`; with unchanged parameters the result equals
    `step_log_prob(traj.x_s[k], traj.mu[k], traj.sigma[k], mask)`.

    Args:
        denoise_fn: x0 predictor under the parameters to score.
        traj: rollout record from `sample`.
        eta: the rollout's eta.
        sde: noise schedule.
        mask: see `step_log_prob`.
        reduction: see `step_log_prob`.

    Returns:
        [K, B] per-step log-probabilities (0 on deterministic steps).
    """
    batch = traj.x_t.shape[1]

    def one(inputs):
        x_t, x_s, t, s = inputs
        x0_hat = denoise_fn(x_t, jnp.full((batch,), t, jnp.float32)).astype(x_t.dtype)
        mu, sigma = reverse_step_mean_std(x_t, x0_hat, t, s, eta, sde)
        return step_log_prob(x_s, mu, sigma, mask, reduction)

    return jax.lax.map(one, (traj.x_t, traj.x_s, traj.t, traj.s))
