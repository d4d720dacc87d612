"""Diffusion training targets and the x0-prediction loss (paper Eq. 1).

Reproduces the reference Diffusion Planner `train_epoch.py` target preparation (without StatePerturbation
augmentation) and `loss.py:diffusion_loss_func` for `diffusion_model_type='x_start'`:

    L = L_neighbor + alpha_planning_loss * L_ego,
    e[b, p, k] = sum_d (x0_hat[b, p, 1 + k, d] - x0[b, p, 1 + k, d])^2,
    L_ego = mean_{b, k} e[b, 0, k],   L_neighbor = mean of e[b, 1:, k] over valid neighbour future steps (0 if none).

The paper's Eq. 1 is the same objective per strategy head, E ||mu_theta,h(C2)(x_t, t, C1) - x_0||^2.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp

from mdiff_jax.data.normalization import normalize_state
from mdiff_jax.diffusion.sde import VPSDE, q_sample

Array = jnp.ndarray
DenoiseFn = Callable[[Array, Array], Array]

def _heading_to_cos_sin(future: Array) -> Array:
    """[..., 3] (x, y, heading) -> [..., 4] (x, y, cos, sin)."""
    heading = future[..., 2]
    return jnp.concatenate([future[..., :2], jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)], axis=-1)


class Targets(NamedTuple):
    """Prepared diffusion targets (shapes for predicted_neighbor_num = Pn, P = 1 + Pn, T future steps).

    Attributes:
        all_gt: [B, P, 1 + T, 4] normalized [current state, future]; invalid neighbour entries (current or future) 0.
        neighbor_future_mask: [B, Pn, T] bool, True = invalid (raw x, y, heading all 0).
        ego_future: [B, T, 4] raw-space (x, y, cos, sin) ego future.
        neighbors_future: [B, Pn, T, 4] raw-space (x, y, cos, sin) neighbour futures, zeroed where masked.
    """

    all_gt: Array
    neighbor_future_mask: Array
    ego_future: Array
    neighbors_future: Array


def prepare_targets(
    ego_agent_future: Array,
    neighbor_agents_future: Array,
    current_states: Array,
    predicted_neighbor_num: int = 10,
) -> Targets:
    """Builds the diffusion target as the reference `train_epoch.py` + `diffusion_loss_func` do.

    Steps: keep the first `predicted_neighbor_num` neighbours (the dataset loader's slice); heading -> (cos, sin);
    neighbour future mask = raw (x, y, heading) all zero, masked rows zeroed; all_gt = [current_states,
    StateNormalizer(futures)]; then every invalid neighbour entry (current state all-zero in normalized space, or masked
    future step) is set to 0 in normalized space.

    Args:
        ego_agent_future: [B, T, 3] raw GT ego future (x, y, heading), ego frame, metres.
        neighbor_agents_future: [B, N >= Pn, T, 3] raw GT neighbour futures.
        current_states: [B, 1 + Pn, 4] NORMALIZED current states: ego_current_state[:, :4] and
            neighbor_agents_past[:, :Pn, -1, :4] of the observation-normalized inputs.
        predicted_neighbor_num: Pn (static), `config.data.predicted_neighbor_num`.

    Returns:
        `Targets`.
    """
    neighbors_raw = neighbor_agents_future[:, :predicted_neighbor_num]
    ego_future = _heading_to_cos_sin(ego_agent_future)
    neighbor_future_mask = jnp.all(neighbors_raw[..., :3] == 0, axis=-1)
    neighbors_future = jnp.where(neighbor_future_mask[..., None], 0.0, _heading_to_cos_sin(neighbors_raw))

    gt_future = jnp.concatenate([ego_future[:, None], neighbors_future], axis=1)
    all_gt = jnp.concatenate([current_states[:, :, None, :], normalize_state(gt_future)], axis=2)

    neighbor_current_mask = jnp.all(current_states[:, 1:, :4] == 0, axis=-1)
    neighbor_mask = jnp.concatenate([neighbor_current_mask[:, :, None], neighbor_future_mask], axis=-1)
    ego_mask = jnp.zeros_like(neighbor_mask[:, :1])
    all_gt = jnp.where(jnp.concatenate([ego_mask, neighbor_mask], axis=1)[..., None], 0.0, all_gt)
    return Targets(all_gt, neighbor_future_mask, ego_future, neighbors_future)


TIME_SAMPLINGS = ("uniform", "log_snr")


def check_time_sampling(time_sampling: str) -> None:
    """Raises ValueError naming ``train.time_sampling`` unless it is one of `TIME_SAMPLINGS`."""
    if time_sampling not in TIME_SAMPLINGS:
        raise ValueError(f"train.time_sampling: {time_sampling!r} is not one of {TIME_SAMPLINGS}")


def sample_t_and_noise(
    rng: jax.Array,
    batch: int,
    shape: tuple[int, ...],
    t_eps: float,
    time_sampling: str = "uniform",
    sde: VPSDE = VPSDE(),
) -> tuple[Array, Array]:
    """Draws the training times t and the noise z ~ N(0, I) of shape [batch, *shape].

    Both samplings map the same u ~ U(0, 1) draw:

    - ``'uniform'`` (the reference): t = u (1 - t_eps) + t_eps, t ~ U(t_eps, 1).
    - ``'log_snr'``: lambda = lambda(t_eps) + u (lambda(1) - lambda(t_eps)), t = inverse_lambda(lambda), i.e. uniform
      in half log-SNR, the variable whose grid DPM-Solver++ walks in equal steps, so every solver step's stretch of
      time gets an equal share of the training draws. Half of them then have SNR > 1 (t < 0.25), where x_t still
      says much about x_0; with ``'uniform'`` a quarter do.

    Args:
        rng: PRNG key.
        batch: B (static).
        shape: per-sample noise shape (static), the future part [P, T, D].
        t_eps: smallest diffusion time, `config.diffusion.t_eps`.
        time_sampling: one of `TIME_SAMPLINGS` (`config.train.time_sampling`).
        sde: the noise schedule (read by ``'log_snr'`` only).

    Returns:
        (t [B] float32 in [t_eps, 1], z [B, *shape] float32).
    """
    check_time_sampling(time_sampling)
    rng_t, rng_z = jax.random.split(rng)
    u = jax.random.uniform(rng_t, (batch,), jnp.float32)
    if time_sampling == "uniform":
        t = u * (1.0 - t_eps) + t_eps
    else:
        lam_1, lam_eps = sde.marginal_lambda(jnp.float32(1.0)), sde.marginal_lambda(jnp.float32(t_eps))
        t = jnp.clip(sde.inverse_lambda(lam_eps + u * (lam_1 - lam_eps)), t_eps, 1.0)
    z = jax.random.normal(rng_z, (batch, *shape), jnp.float32)
    return t, z


def per_step_error(x0_hat: Array, all_gt: Array) -> Array:
    """e = sum over channels of (x0_hat - x0)^2 on the future steps: [B, P, 1 + T, D] -> [B, P, T] (`dpm_loss`)."""
    return jnp.sum((x0_hat[:, :, 1:] - all_gt[:, :, 1:]) ** 2, axis=-1)


def ego_step_weights(future_len: int, near_weight: float, near_seconds: float, dt: float = 0.1) -> Array:
    """[T] weights of the ego's future steps, mean 1: 1 + near_weight exp(-t_k / near_seconds), normalised.

    ``near_weight`` 0 is the reference's plain mean. Closed loop executes the first second of each plan, where an
    error of 0.4 m (a few hundredths in the normalised space the loss sees) turns the car off its lane.
    """
    t = dt * jnp.arange(1, future_len + 1, dtype=jnp.float32)
    w = 1.0 + near_weight * jnp.exp(-t / max(near_seconds, 1e-6))
    return w / jnp.mean(w)


def reduce_losses(dpm_loss: Array, neighbor_future_mask: Array, ego_weights: Array | None = None
                  ) -> tuple[Array, Array]:
    """(ego loss, neighbour loss) from the per-step error [B, P, T] and the mask [B, P - 1, T] (True = invalid).

    Ego: mean over all B x T ego steps, weighted by ``ego_weights`` [T] (:func:`ego_step_weights`) if given.
    Neighbours: mean over valid neighbour steps, 0 if there are none (gradient-safe: the denominator never reaches 0).
    """
    ego = dpm_loss[:, 0] if ego_weights is None else dpm_loss[:, 0] * ego_weights
    ego_loss = jnp.mean(ego)
    valid = jnp.logical_not(neighbor_future_mask)
    count = jnp.sum(valid)
    total = jnp.sum(jnp.where(valid, dpm_loss[:, 1:], 0.0))
    neighbor_loss = jnp.where(count > 0, total / jnp.maximum(count, 1).astype(total.dtype), 0.0)
    return ego_loss, neighbor_loss


def diffusion_loss(
    denoise_fn: DenoiseFn,
    all_gt: Array,
    neighbor_future_mask: Array,
    t: Array,
    z: Array,
    alpha_planning_loss: float = 1.0,
    sde: VPSDE = VPSDE(),
    ego_weights: Array | None = None,
) -> tuple[Array, dict[str, Array]]:
    """x0-prediction diffusion loss, paper Eq. 1 (reference `loss.py:diffusion_loss_func`, x_start).

    Args:
        denoise_fn: x0 predictor (x_t [B, P, 1 + T, D], t [B]) -> x0_hat [B, P, 1 + T, D].
        all_gt: [B, P, 1 + T, D] clean target from `prepare_targets`.
        neighbor_future_mask: [B, P - 1, T] bool, True = invalid neighbour future step.
        t: [B] diffusion times (see `sample_t_and_noise`).
        z: [B, P, T, D] standard-normal noise for the future.
        alpha_planning_loss: weight of the ego loss, `config.diffusion.alpha_planning_loss`.
        sde: noise schedule.
        ego_weights: [T] weights of the ego's steps (:func:`ego_step_weights`); None: the reference's plain mean.

    Returns:
        (loss, {'ego_loss', 'neighbor_loss'}) scalars.
    """
    chex.assert_shape(neighbor_future_mask, (all_gt.shape[0], all_gt.shape[1] - 1, all_gt.shape[2] - 1))
    chex.assert_shape(t, (all_gt.shape[0],))
    x_t = q_sample(sde, all_gt, t, z)
    x0_hat = denoise_fn(x_t, t)
    chex.assert_equal_shape([x0_hat, all_gt])
    ego_loss, neighbor_loss = reduce_losses(per_step_error(x0_hat, all_gt), neighbor_future_mask, ego_weights)
    loss = neighbor_loss + alpha_planning_loss * ego_loss
    return loss, {"ego_loss": ego_loss, "neighbor_loss": neighbor_loss}
