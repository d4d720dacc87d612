"""Linear VP-SDE noise schedule of the Diffusion Planner.

The forward process is the variance-preserving SDE dx = -beta(t)/2 x dt + sqrt(beta(t)) dW with the linear rate
beta(t) = beta_min + t (beta_max - beta_min), t in [0, 1]. Its marginal is q_t(x_t | x_0) = N(alpha_t x_0, sigma_t^2 I)
(the q_t of the paper's Eq. 1), with

    log alpha_t = -t^2 (beta_max - beta_min) / 4 - t beta_min / 2,
    sigma_t = sqrt(1 - alpha_t^2),
    lambda_t = log alpha_t - log sigma_t   (half log-SNR).

Reproduces the reference `diffusion_planner/model/diffusion_utils/sde.py:VPSDE_linear.marginal_prob` and
`dpm_solver_pytorch.py:NoiseScheduleVP('linear')` (`marginal_log_mean_coeff`, `marginal_std`, `marginal_lambda`,
`inverse_lambda`) including their float32 formulas: sigma is computed as sqrt(1 - exp(2 log alpha)) rather than with
`expm1`, so the time grid and every solver coefficient match the reference to float32 rounding.

This module is the only place where alpha_t, sigma_t and lambda_t are computed.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

Array = jnp.ndarray


@dataclasses.dataclass(frozen=True)
class VPSDE:
    """Linear VP-SDE schedule (reference `VPSDE_linear`, `NoiseScheduleVP('linear')`).

    Frozen and hashable, so an instance can be passed as a static argument to `jax.jit`.

    Attributes:
        beta_min: beta(0) (reference beta_0 = 0.1).
        beta_max: beta(1) (reference beta_1 = 20).
    """

    beta_min: float = 0.1
    beta_max: float = 20.0

    @classmethod
    def from_config(cls, diffusion_config: Any) -> "VPSDE":
        """Builds the schedule from `config.diffusion` (fields `beta_min`, `beta_max`)."""
        return cls(beta_min=float(diffusion_config.beta_min), beta_max=float(diffusion_config.beta_max))

    def beta(self, t: Array) -> Array:
        """beta(t) = beta_min + t (beta_max - beta_min)."""
        return self.beta_min + t * (self.beta_max - self.beta_min)

    def log_alpha(self, t: Array) -> Array:
        """log alpha_t = -t^2 (beta_max - beta_min)/4 - t beta_min/2 (`marginal_log_mean_coeff`)."""
        t = jnp.asarray(t, jnp.float32)
        return -0.25 * t**2 * (self.beta_max - self.beta_min) - 0.5 * t * self.beta_min

    def alpha_sigma(self, t: Array) -> tuple[Array, Array]:
        """Returns (alpha_t, sigma_t); sigma_t = sqrt(1 - exp(2 log alpha_t)) as in `marginal_std`.

        At t = 0 this gives exactly (1, 0).
        """
        log_alpha = self.log_alpha(t)
        return jnp.exp(log_alpha), jnp.sqrt(1.0 - jnp.exp(2.0 * log_alpha))

    def alpha(self, t: Array) -> Array:
        """Signal scale alpha_t of the marginal q_t(x_t | x_0)."""
        return self.alpha_sigma(t)[0]

    def sigma(self, t: Array) -> Array:
        """Noise scale sigma_t = sqrt(1 - alpha_t^2) of the marginal q_t(x_t | x_0)."""
        return self.alpha_sigma(t)[1]

    def marginal_lambda(self, t: Array) -> Array:
        """lambda_t = log alpha_t - log sigma_t (`marginal_lambda`); +inf at t = 0."""
        log_alpha = self.log_alpha(t)
        log_sigma = 0.5 * jnp.log(1.0 - jnp.exp(2.0 * log_alpha))
        return log_alpha - log_sigma

    def inverse_lambda(self, lam: Array) -> Array:
        """Closed-form inverse of lambda_t (`NoiseScheduleVP.inverse_lambda`, 'linear').

        With L = -2 log alpha_t = log(1 + exp(-2 lambda)), t solves (beta_max - beta_min)/2 t^2 + beta_min t = L:
        t = 2 (b1 - b0) L / ((sqrt(b0^2 + 2 (b1 - b0) L) + b0) (b1 - b0)), the cancellation-free root.
        """
        lam = jnp.asarray(lam, jnp.float32)
        tmp = 2.0 * (self.beta_max - self.beta_min) * jnp.logaddexp(-2.0 * lam, 0.0)
        delta = self.beta_min**2 + tmp
        return tmp / (jnp.sqrt(delta) + self.beta_min) / (self.beta_max - self.beta_min)


def expand_time(t: Array, x: Array) -> Array:
    """Reshapes a per-sample time/coefficient [B] (or a scalar) to broadcast against x [B, ...]."""
    t = jnp.asarray(t)
    if t.ndim == 0:
        return t
    return t.reshape(t.shape + (1,) * (x.ndim - t.ndim))


def q_sample(sde: VPSDE, x0: Array, t: Array, z: Array) -> Array:
    """Marginal noising x_t ~ q_t(x_t | x_0) with the current state kept clean (paper Eq. 1).

    x_t[:, :, 1:] = alpha_t x0[:, :, 1:] + sigma_t z and x_t[:, :, 0] = x0[:, :, 0] (inpainting-style conditioning on
    the current state), as in the reference `loss.py:diffusion_loss_func`.

    Args:
        sde: the noise schedule.
        x0: clean trajectories [B, P, 1 + T, D]; index 0 along axis 2 is the current state.
        t: diffusion times [B] (or a scalar) in (0, 1].
        z: standard-normal noise for the future, [B, P, T, D] (= x0[:, :, 1:].shape).

    Returns:
        x_t with the same shape as x0.
    """
    if z.shape != x0[:, :, 1:].shape:
        raise ValueError(f"z must have the future shape {x0[:, :, 1:].shape}, got {z.shape}")
    alpha, sigma = sde.alpha_sigma(t)
    future = expand_time(alpha, z) * x0[:, :, 1:] + expand_time(sigma, z) * z
    return jnp.concatenate([x0[:, :, :1], future.astype(x0.dtype)], axis=2)
