"""Constrained GRPO of one strategy head (paper §3.4, Appendix A.2 Algorithm 2).

One jitted step per batch of B scenes (``make_grpo_step(config, strategy)``):

1. Encode once (frozen: ``stop_gradient``; route encoding and cross-attention K/V once, shared by every rollout).
2. Sample G trajectories per scene ONCE with the frozen OLD head pi_old, with the package's one stochastic sampler
   (``diffusion.stochastic.sample``: DDIM-eta, per-step x_t, x_s, mean, sigma and log-prob), vmapped over the
   group: the trunk sees G x B scenes per step. Each group member's noise (x_T and the per-step z) comes from one
   key, so it can be replayed exactly (common random numbers).
3. Rewards (``rl.rewards``, the strategy's weighting) on the ego plan in metres; group-normalised advantages
   A_i = (r_i - mean) / (std + eps) (Eq. 8), clipped to +-adv_clip; a (near) constant group gets A = 0 exactly.
4. ``grpo.updates_per_batch`` = U gradient steps on those same groups and advantages (PPO's epochs over one batch),
   pi_old held fixed: the first update is on-policy (rho = 1), the later ones see rho != 1, and the clip acts.
   The training loop then synchronises pi_old (:func:`sync_old_policy`, every ``grpo.steps_per_epoch`` batches).
5. The likelihood ratio of each update, selected by ``config.grpo.ratio``:

   * ``'trajectory_gaussian'`` (the paper's, Eq. 11-12): p(tau | q) ~ N(tau; mu_MC, sigma_MC^2), fitted per
     coordinate of the ego future (``trajectory_basis``: 80 x 4 normalised waypoint values, waypoint 0 excluded,
     or the slowest DCT components of x, y) over S = ``mc_samples`` Monte Carlo samples. The S samples under the
     current head replay the first S group members' noises, so with head == old head both fits coincide and
     rho = 1; sigma_MC >= sigma_floor. The old samples tau_i are constants; the gradient reaches the head through
     mu_theta, sigma_theta, i.e. through the sampler steps, with the frozen trunk on the backward path
     (activations only). ``mc_resim_steps = k > 0`` re-simulates only the last k steps, restarted from the old
     chains' states (truncated backprop as in DRaFT-K; still rho = 1 on-policy, an approximation off-policy).
     Works with any ``eta`` (0: deterministic rollouts, the group differs in x_T only).
   * ``'per_step'`` (family A: DDPO / Flow-GRPO): rho_{i,k} = p_theta(x_s | x_t) / p_old(x_s | x_t), the exact
     Gaussian of every stochastic step of the stored rollout (ego future dims, sigma >= sigma_floor in the
     density); needs ``eta > 0``. Because the trunk is frozen, its features at the stored x_t are the same under
     every head: the rollout records the ego token's trunk output (the sampler's ``aux``) and the loss only
     re-applies heads to it (no trunk work in the loss at all).

6. Clipped objective L = -mean min(rho A, clip(rho, 1 - eps, 1 + eps) A) + beta KL(pi_theta || pi_ref)
   (Eq. 9-10), a function of the head that ``jax.grad`` differentiates w.r.t. the whole parameter tree: it reads only
   the head from it (encoder, trunk and the other heads run from the closed-over pre-trained parameters), so the
   gradient is zero off the head and no backbone parameter gradient is ever built. KL: the closed form between the
   fitted diagonal Gaussians (trajectory ratio) or ||mu_theta - mu_ref||^2 / (2 sigma^2) per step (per-step ratio);
   the same forms against pi_old are logged as ``kl_old``.
7. ``masking.head_optimizer`` update (``optax.masked`` clip + AdamW / SGD on the head, ``optax.masked``
   set_to_zero on the rest, no state for frozen leaves), applied to the head's leaves only; EMA of the head after
   every update.

State: ``{'params', 'ema_params', 'opt_state', 'old_head', 'ref_head', 'step', 'rng'}`` (a dict pytree; every leaf
outside the head is passed through unchanged, bitwise). ``step`` counts batches.

Cost of a step in G x B sampling passes (one pass = num_steps + 1 trunk + head evaluations), plus rewards:
per_step = 1 + head-only work on the ego token (per update: new forward and backward; once: old and reference);
trajectory_gaussian = 1 + (S/G) (k/K) (the reference fit, forward only) + U (S/G) (k/K) x (forward + backward,
about 3 forward passes), with k = K for the whole chain. :func:`benchmark` measures it.

Equation numbers follow the paper source (Eq. 8 advantage, 9-10 objective, 11 ratio, 12 Gaussian fit).
"""

from __future__ import annotations

import functools
import time
from typing import Any, Callable, Mapping, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax

from mdiff_jax.config import GRPO_BLOCKS, static_view
from mdiff_jax.data.normalization import denormalize_state
from mdiff_jax.data.scene import SCENE_KEYS
from mdiff_jax.diffusion import dpm_solver, stochastic
from mdiff_jax.diffusion.sde import VPSDE
from mdiff_jax.model import network
from mdiff_jax.planner import normalized_inputs
from mdiff_jax.rl import masking, rewards
from mdiff_jax.rl.config import validate_grpo_config

Array = jnp.ndarray
_LOG_2PI = 1.8378770664093453
MAX_LOG_RATIO = 20.0


# ----------------------------------------------------------------------------------------------------------------
# Pieces of the objective (pure, tested on their own)
# ----------------------------------------------------------------------------------------------------------------


def group_advantages(rewards_: Array, eps: float, clip: float, degenerate_std: float) -> tuple[Array, Array]:
    """Group-normalised advantages (Eq. 8) over axis 0 (the group).

    Args:
        rewards_: [G, ...] rewards, one group per trailing index.
        eps: the epsilon of (r - mean) / (std + eps).
        clip: advantages are clipped to [-clip, clip].
        degenerate_std: a group whose std <= degenerate_std * (1 + |mean|) is degenerate and gets A = 0 exactly
            (rounding in the mean of equal rewards would otherwise give tiny non-zero values, amplified by 1/eps).

    Returns:
        (A [G, ...], degenerate [...] bool). Never NaN for finite rewards.
    """
    chex.assert_rank(rewards_, {2, 3})
    chex.assert_type(rewards_, float)
    mean = jnp.mean(rewards_, axis=0)
    std = jnp.std(rewards_, axis=0)
    degenerate = std <= degenerate_std * (1.0 + jnp.abs(mean))
    adv = jnp.clip((rewards_ - mean) / (std + eps), -clip, clip)
    return jnp.where(degenerate, 0.0, adv), degenerate


def likelihood_ratio(log_p: Array, log_p_old: Array) -> Array:
    """rho = exp(log p - log p_old) (Eq. 11), the log-ratio clamped to +-MAX_LOG_RATIO so that exp cannot overflow
    (an inf ratio times A <= 0 would make the loss inf or NaN; the clamp has zero gradient only where it binds, far
    outside any clip range)."""
    return jnp.exp(jnp.clip(log_p - log_p_old, -MAX_LOG_RATIO, MAX_LOG_RATIO))


def clipped_surrogate(ratio: Array, adv: Array, eps: float) -> tuple[Array, Array]:
    """min(rho A, clip(rho, 1 - eps, 1 + eps) A) (Eq. 10) and where the clipped branch is active."""
    clipped = jnp.clip(ratio, 1.0 - eps, 1.0 + eps)
    objective = jnp.minimum(ratio * adv, clipped * adv)
    return objective, (ratio * adv) > (clipped * adv)


def _reduce(per_dim: Array, reduction: str) -> Array:
    return jnp.sum(per_dim, axis=-1) if reduction == "sum" else jnp.mean(per_dim, axis=-1)


def gaussian_fit(samples: Array, sigma_floor: float) -> tuple[Array, Array]:
    """Per-coordinate Monte Carlo fit (Eq. 12) over axis 0: (mean, max(std, sigma_floor)).

    The floor is applied to the variance before the square root, so identical samples (std 0) give a finite,
    zero gradient instead of 0 * inf = NaN.
    """
    mu = jnp.mean(samples, axis=0)
    var = jnp.mean((samples - mu) ** 2, axis=0)
    return mu, jnp.sqrt(jnp.maximum(var, sigma_floor**2))


def diag_gaussian_log_prob(x: Array, mu: Array, sigma: Array, reduction: str = "sum") -> Array:
    """log N(x; mu, diag sigma^2) over the last axis ('sum') or its per-dimension mean ('mean')."""
    z = (x - mu) / sigma
    return _reduce(-0.5 * z * z - jnp.log(sigma) - 0.5 * _LOG_2PI, reduction)


def diag_gaussian_kl(mu1: Array, sigma1: Array, mu0: Array, sigma0: Array, reduction: str = "sum") -> Array:
    """KL(N(mu1, sigma1^2) || N(mu0, sigma0^2)) for diagonal Gaussians, over the last axis."""
    per_dim = jnp.log(sigma0 / sigma1) + (sigma1**2 + (mu1 - mu0) ** 2) / (2.0 * sigma0**2) - 0.5
    return _reduce(per_dim, reduction)


def _masked_moments(values: Array, valid: Array) -> tuple[Array, Array]:
    count = jnp.maximum(jnp.sum(valid), 1)
    mean = jnp.sum(jnp.where(valid, values, 0.0)) / count
    var = jnp.sum(jnp.where(valid, (values - mean) ** 2, 0.0)) / count
    return mean, jnp.sqrt(var)


# ----------------------------------------------------------------------------------------------------------------
# Rollouts (``diffusion.stochastic.sample`` with the planner's network)
# ----------------------------------------------------------------------------------------------------------------


class Rollout(NamedTuple):
    """The group's rollouts for B scenes, with a leading [G] axis (K = num_steps + 1 sampler steps).

    Attributes:
        x0: [G, B, P, 1 + F, 4] final samples, normalised.
        traj: ``stochastic.StochasticTrajectory`` of the ego (per_step records only, else None): x_t, x_s, mu
            [G, K, B, 1, 1 + F, 4], sigma and log_prob [G, K, B], aux = the ego token's ``TrunkOutput`` at every
            step (features [G, K, B, 1, D], condition [G, K, B, D]).
        x_split: [G', B, P, 1 + F, 4] the state entering sampler step ``split`` of the first G' members (when asked).
    """

    x0: Array
    traj: Any = None
    x_split: Any = None


class _Sampler(NamedTuple):
    """What every rollout of one batch shares (built once per step)."""

    params: Any  # full tree under stop_gradient (trunk read from it)
    cond: network.DecoderCondition
    current_states: Array  # [B, P, 4]


def _denoiser(config, sampler: _Sampler, head, record: bool):
    """x0 predictor of ``head`` on the frozen trunk; with ``record`` it also returns the ego token's trunk output."""

    def denoise(x, t):
        trunk_out = network.trunk_forward(sampler.params, config, sampler.cond, x, t)
        x0_hat = network.apply_head(head, trunk_out)
        if not record:
            return x0_hat
        return x0_hat, trunk_out.agents(0, 1)

    return denoise


def make_rollout(config) -> Callable:
    """``rollout(sampler, head, key, record=False, x_start=None, start=0, stop=None) -> (x, traj)``.

    One member's rollout for B scenes with :func:`mdiff_jax.diffusion.stochastic.sample` (``config.grpo.eta``,
    ``config.diffusion`` steps and schedule). ``key`` gives x_T (``dpm_solver.initial_noise`` at the diffusion
    temperature) and the sampler's per-step noise, so two heads given the same key see the same noise. ``record``
    returns the ego's per-step record with its trunk output (else traj is None); ``x_start`` (the state entering
    step ``start``) with ``start`` and ``stop`` runs a sub-range of the steps.
    """
    d, g = config.diffusion, config.grpo
    sde = VPSDE.from_config(d)
    num_steps, t_eps, temperature = int(d.num_steps), float(d.t_eps), float(d.temperature)
    eta, future_len, remat = float(g.eta), int(config.data.future_len), bool(g.remat)

    def rollout(sampler: _Sampler, head, key: jax.Array, record: bool = False, x_start=None, start: int = 0,
                stop=None):
        key_x, key_z = jax.random.split(key)
        cs = sampler.current_states
        x = dpm_solver.initial_noise(key_x, cs, future_len, temperature) if x_start is None else x_start
        return stochastic.sample(_denoiser(config, sampler, head, record), key_z, x, cs, sde, num_steps, eta, 1.0,
                                 t_eps, record=record, record_agents=1, has_aux=record, start=start, stop=stop,
                                 remat=remat and not record)

    return rollout


def dct_basis(length: int, size: int) -> Array:
    """[length, size] orthonormal DCT-II basis: the ``size`` slowest cosines over ``length`` waypoints."""
    n = jnp.arange(length, dtype=jnp.float32)[:, None] + 0.5
    k = jnp.arange(size, dtype=jnp.float32)[None, :]
    basis = jnp.cos(jnp.pi * n * k / length) * jnp.sqrt(2.0 / length)
    return basis.at[:, 0].multiply(jnp.sqrt(0.5))


def trajectory_coordinates(config) -> Callable[[Array], Array]:
    """``coords(x0 [..., B, P, 1 + F, 4]) -> [..., B, D]``: the coordinates of the ego future the Gaussian of Eq. 12
    is fitted in (``config.grpo.trajectory_basis``).

    ``'waypoints'``: every normalised value of the future (D = F x 4), the literal reading. ``'dct'``: the
    ``trajectory_basis_size`` slowest DCT components of x(t) and y(t) (D = 2 x size). With a handful of Monte Carlo
    samples a per-waypoint fit is dominated by independent per-dimension noise, and its score (x - mu) / sigma^2,
    which the update follows, is as rough along time as that noise; in a smooth basis the score, and with plain
    gradient steps the change of the head's output, stays in the span of smooth trajectories (BUILD_NOTES, GRPO).
    """
    g = config.grpo
    future_len = int(config.data.future_len)
    if str(g.trajectory_basis) == "waypoints":
        def coords(x0):
            ego = x0[..., 0, 1:, :]
            return ego.reshape(ego.shape[:-2] + (-1,))
        return coords
    basis = dct_basis(future_len, int(g.trajectory_basis_size))

    def coords(x0):
        xy = x0[..., 0, 1:, :2]  # [..., B, F, 2]
        c = jnp.einsum("...fc,fk->...ck", xy, basis)
        return c.reshape(c.shape[:-2] + (-1,))

    return coords


def ego_plans(x0: Array) -> Array:
    """[..., P, 1 + F, 4] normalised samples -> [..., F, 4] ego plans in metres (x, y, cos h, sin h)."""
    return denormalize_state(x0[..., 0, 1:, :])


def _prepare(params, config, batch: Mapping[str, Array]) -> _Sampler:
    """Encode once and precompute the decoder condition (with the sampler's step times), all frozen."""
    d = config.diffusion
    t_steps, _ = stochastic.step_times(VPSDE.from_config(d), int(d.num_steps), 1.0, float(d.t_eps))
    frozen = jax.lax.stop_gradient(params)
    enc = network.encode(frozen, config, normalized_inputs(batch))
    cond = jax.lax.stop_gradient(network.precompute_condition(frozen, config, enc, times=t_steps))
    return _Sampler(frozen, cond, enc.current_states)


def _sample_members(rollout, sampler: _Sampler, head, keys: jax.Array, record: bool = False, x_start=None,
                    **kwargs):
    """One rollout per key (and per ``x_start`` row), vmapped: the trunk sees len(keys) x B trajectories per step."""
    if x_start is None:
        return jax.vmap(lambda k: rollout(sampler, head, k, record, **kwargs))(keys)
    return jax.vmap(lambda k, x: rollout(sampler, head, k, record, x_start=x, **kwargs))(keys, x_start)


def _mc_samples(rollout, sampler: _Sampler, head, keys: jax.Array, split, x_split) -> Array:
    """x0 of the Monte Carlo members ``keys``: the whole chain, or with ``split`` only the steps from ``split`` on,
    started from ``x_split``. The old group's first members (:func:`_sample_old_group`) and the current policy's
    replay both come from here, with the same batch shape, so they agree bitwise when the heads do."""
    if split is None:
        return _sample_members(rollout, sampler, head, keys)[0]
    return _sample_members(rollout, sampler, head, keys, x_start=x_split, start=split)[0]


def _sample_old_group(rollout, sampler: _Sampler, head, keys: jax.Array, mc_samples: int, split) -> Rollout:
    """The group for the trajectory-level ratio, its first ``mc_samples`` members the old policy's Monte Carlo
    samples.

    Those must be computed exactly as the current policy's replay of the same keys (:func:`_mc_samples`, same batch
    shape), or float rounding that depends on the batch size breaks rho == 1 on-policy (observed: 1.5e-5 with one
    vmap over G on CPU). The replay runs from the state entering step ``split`` (returned as ``x_split``), so with a
    split only the steps after it need their own vmap; the steps before it run as one vmap over the whole group.
    """
    parts = [slice(0, mc_samples)] + ([slice(mc_samples, None)] if mc_samples < keys.shape[0] else [])
    x_split = None if split is None else _sample_members(rollout, sampler, head, keys, stop=split)[0]
    x0 = [_mc_samples(rollout, sampler, head, keys[part], split, None if x_split is None else x_split[part])
          for part in parts]
    return Rollout(jnp.concatenate(x0), x_split=None if x_split is None else x_split[:mc_samples])


def make_group_sampler(config) -> Callable:
    """``sample_group(params, head, batch, rng, record=False) -> Rollout`` with a leading [G] axis.

    Encode once, then G rollouts vmapped over the group: the sampling part of a step, on its own (the benchmark's
    baseline, and evaluation's stochastic rewards). Not jitted: call it inside ``jax.jit`` with ``record`` static.
    """
    rollout = make_rollout(config)
    group_size = int(config.grpo.group_size)

    def sample_group(params, head, batch, rng, record: bool = False) -> Rollout:
        keys = jax.random.split(rng, group_size)
        return Rollout(*_sample_members(rollout, _prepare(params, config, batch), head, keys, record))

    return sample_group


# ----------------------------------------------------------------------------------------------------------------
# State, optimizer, old-policy sync
# ----------------------------------------------------------------------------------------------------------------


def make_grpo_optimizer(config, params, strategy: str) -> optax.GradientTransformation:
    """Clip + AdamW or SGD (``config.grpo.optimizer``) on head ``strategy`` only (:func:`masking.head_optimizer`)."""
    g = config.grpo
    if g.optimizer == "adamw":
        step = optax.adamw(float(g.learning_rate), weight_decay=float(g.weight_decay))
    else:
        step = optax.chain(optax.add_decayed_weights(float(g.weight_decay)), optax.sgd(float(g.learning_rate)))
    inner = optax.chain(optax.clip_by_global_norm(float(g.grad_clip_norm)), step)
    return masking.head_optimizer(inner, params, strategy)


def _copy(tree):
    return jax.tree.map(jnp.copy, tree)


def init_grpo_state(config, params, strategy: str, rng: jax.Array) -> dict:
    """The GRPO state before the first step: old and reference heads = the current (pre-trained) head.

    Args:
        config: base config with ``grpo`` (:func:`mdiff_jax.rl.config.with_grpo`).
        params: full parameter tree, e.g. after ``network.replicate_head`` (copied: the caller's arrays are not
            donated).
        strategy: the head to train.
        rng: PRNG key; step k uses ``fold_in(rng, k)`` unless the step is given a key.
    """
    # Copies: the state is donated to the step, and ``network.replicate_head`` makes every head the same arrays
    # (a buffer donated twice is an error).
    params = _copy(params)
    head = masking.get_head(params, strategy)
    return {
        "params": params,
        "ema_params": _copy(params),
        "opt_state": make_grpo_optimizer(config, params, strategy).init(params),
        "old_head": _copy(head),
        "ref_head": _copy(head),
        "step": jnp.zeros((), jnp.int32),
        "rng": jnp.copy(jax.random.key_data(rng)),  # key_data may alias the caller's key
    }


def sync_old_policy(state: dict, strategy: str) -> dict:
    """pi_old <- pi_theta (Algorithm 2, after each epoch): the old head becomes a copy of the current head."""
    return dict(state, old_head=_copy(masking.get_head(state["params"], strategy)))


# ----------------------------------------------------------------------------------------------------------------
# The step
# ----------------------------------------------------------------------------------------------------------------


def _reward_scenes(batch: Mapping[str, Array]) -> dict:
    return {k: jnp.asarray(batch[k]) for k in SCENE_KEYS if k in batch}


def group_rewards(reward_fn, x0: Array, batch: Mapping[str, Array]) -> tuple[Array, dict]:
    """``reward_fn`` on every member's ego plan of a group's rollouts x0 [G, B, ...]: (rewards [G, B], terms)."""
    return jax.vmap(jax.vmap(reward_fn), in_axes=(0, None))(ego_plans(x0), _reward_scenes(batch))


def _reward_metrics(terms: Mapping[str, rewards.MetricResult], total: Array) -> dict:
    out = {"reward_mean": jnp.mean(total), "reward_std": jnp.std(total)}
    for name, result in terms.items():
        mean, std = _masked_moments(result.value, result.valid)
        out[f"reward/{name}_mean"] = mean
        out[f"reward/{name}_std"] = std
        out[f"reward/{name}_valid"] = jnp.mean(result.valid.astype(jnp.float32))
    return out


def _ratio_metrics(ratio: Array, clipped: Array, weight: Array) -> dict:
    w = jnp.broadcast_to(weight, ratio.shape)
    count = jnp.maximum(jnp.sum(w), 1.0)
    big = jnp.finfo(ratio.dtype).max
    mean = jnp.sum(ratio * w) / count
    return {
        "ratio_mean": mean,
        "ratio_std": jnp.sqrt(jnp.sum((ratio - mean) ** 2 * w) / count),
        "ratio_min": jnp.min(jnp.where(w > 0, ratio, big)),
        "ratio_max": jnp.max(jnp.where(w > 0, ratio, -big)),
        "clip_fraction": jnp.sum(clipped * w) / count,
    }


def _resim_split(config):
    """Index of the first sampler step the current policy re-simulates (None: all of them, from x_T)."""
    steps = int(config.diffusion.num_steps) + 1
    k = int(config.grpo.mc_resim_steps)
    return None if k <= 0 or k >= steps else steps - k


def _trajectory_gaussian_loss(config, rollout, sampler, old: Rollout, keys, adv, ref_head):
    """Loss of a head under the paper's trajectory-level Gaussian ratio (Eq. 11-12); see the module docstring."""
    split = _resim_split(config)
    g = config.grpo
    s, floor, reduction = int(g.mc_samples), float(g.sigma_floor), str(g.log_prob_reduction)
    beta, eps = float(g.kl_beta), float(g.clip_eps)
    coords = trajectory_coordinates(config)
    tau_old = coords(old.x0)  # [G, B, D], constants
    mu_old, sigma_old = gaussian_fit(tau_old[:s], floor)
    logp_old = diag_gaussian_log_prob(tau_old, mu_old, sigma_old, reduction)

    def mc_fit(head):
        tau = _mc_samples(rollout, sampler, head, keys[:s], split, old.x_split)
        return gaussian_fit(coords(tau), floor)

    # The reference fit (S forward rollouts, or their last k steps from the old chains' states) once per batch.
    mu_ref, sigma_ref = jax.lax.stop_gradient(mc_fit(ref_head))

    def loss_fn(head):
        mu, sigma = mc_fit(head)
        ratio = likelihood_ratio(diag_gaussian_log_prob(tau_old, mu, sigma, reduction), logp_old)
        objective, clipped = clipped_surrogate(ratio, adv, eps)
        policy_loss = -jnp.mean(objective)
        kl_ref = jnp.mean(diag_gaussian_kl(mu, sigma, mu_ref, sigma_ref, reduction))
        aux = dict(_ratio_metrics(ratio, clipped, jnp.ones(())), policy_loss=policy_loss, kl_ref=kl_ref,
                   kl_old=jnp.mean(diag_gaussian_kl(mu, sigma, mu_old, sigma_old, reduction)),
                   sigma_mc_mean=jnp.mean(sigma))
        return policy_loss + beta * kl_ref, aux

    return loss_fn


def _step_sigma(config, traj) -> tuple[Array, Array]:
    """(stochastic [G, K, B] bool, the density's sigma: the sampler's, floored at ``sigma_floor``, 0 elsewhere)."""
    stochastic_step = traj.sigma > 0
    return stochastic_step, jnp.where(stochastic_step, jnp.maximum(traj.sigma, float(config.grpo.sigma_floor)), 0.0)


def per_step_means(config, traj, head) -> Array:
    """Step mean mu of every (member, step) of a recorded rollout under ``head``, from the recorded ego trunk
    features (``Rollout.traj``): [G, K, B, 1, 1 + F, 4]."""
    sde, eta = VPSDE.from_config(config.diffusion), float(config.grpo.eta)

    def one(x_t, trunk, t, s):
        x0_hat = network.apply_head(head, trunk).astype(x_t.dtype)
        return stochastic.reverse_step_mean_std(x_t, x0_hat, t, s, eta, sde)[0]

    per_step = jax.vmap(one, in_axes=(0, 0, 0, 0))
    return jax.vmap(per_step, in_axes=(0, 0, None, None))(traj.x_t, traj.aux, traj.t[0], traj.s[0])


def per_step_log_probs(config, traj, head=None, mu=None) -> Array:
    """log p(x_s | x_t) of every (member, step) of a recorded rollout: [G, K, B], over the ego future dims with the
    floored sigma (0 on deterministic steps); under ``head``, or from its ``per_step_means`` ``mu``."""
    mu = per_step_means(config, traj, head) if mu is None else mu
    log_prob = functools.partial(stochastic.step_log_prob, reduction=str(config.grpo.log_prob_reduction))
    return jax.vmap(jax.vmap(log_prob))(traj.x_s, mu, _step_sigma(config, traj)[1])


def _per_step_loss(config, old: Rollout, adv, old_head, ref_head):
    """Loss of a head under the per-step Gaussian ratio of the stochastic sampler (family A)."""
    g = config.grpo
    reduction, beta, eps = str(g.log_prob_reduction), float(g.kl_beta), float(g.clip_eps)
    traj = old.traj
    stochastic_step, sigma = _step_sigma(config, traj)
    mu_old = jax.lax.stop_gradient(per_step_means(config, traj, old_head))
    mu_ref = jax.lax.stop_gradient(per_step_means(config, traj, ref_head))
    logp_old = per_step_log_probs(config, traj, mu=mu_old)  # [G, K, B]
    weight = stochastic_step.astype(jnp.float32)
    count = jnp.maximum(jnp.sum(weight), 1.0)
    safe_sigma = jnp.where(stochastic_step, sigma, 1.0)[..., None, None]

    def kl_to(mu, mu_other):
        """Mean over stochastic steps of KL(N(mu, sigma^2) || N(mu_other, sigma^2)) on the ego future dims."""
        sq = ((mu - mu_other)[..., 0, 1:, :] / safe_sigma) ** 2  # [G, K, B, F, 4]
        per_step = _reduce(0.5 * sq.reshape(sq.shape[:3] + (-1,)), reduction)
        return jnp.sum(per_step * weight) / count

    def loss_fn(head):
        mu = per_step_means(config, traj, head)
        ratio = likelihood_ratio(per_step_log_probs(config, traj, mu=mu), logp_old)
        objective, clipped = clipped_surrogate(ratio, adv[:, None, :], eps)
        policy_loss = -jnp.sum(objective * weight) / count
        kl_ref = kl_to(mu, mu_ref)
        aux = dict(_ratio_metrics(ratio, clipped, weight), policy_loss=policy_loss, kl_ref=kl_ref,
                   kl_old=kl_to(mu, mu_old))
        return policy_loss + beta * kl_ref, aux

    return loss_fn


def _make_update(config, strategy: str) -> Callable:
    """``update((params, ema_params, opt_state), loss_fn) -> (carry, metrics)``: one optimiser step of the head on
    ``loss_fn(head)`` and the EMA of the head after it."""
    tx = make_grpo_optimizer(config, network.abstract_params(config), strategy)
    train_mask = masking.head_mask(network.abstract_params(config), strategy)
    ema_decay = float(config.grpo.ema_decay)

    def update(carry, loss_fn):
        params, ema_params, opt_state = carry
        # The losses read only the head from their argument (the trunk runs from the sampler's parameters), so
        # this is the head's gradient with zeros elsewhere: no backbone weight gradient is ever built.
        (loss, aux), grads = jax.value_and_grad(lambda p: loss_fn(masking.get_head(p, strategy)), has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = masking.apply_updates(params, updates, train_mask)
        ema_head = optax.incremental_update(masking.get_head(params, strategy),
                                            masking.get_head(ema_params, strategy), 1.0 - ema_decay)
        ema_params = masking.replace_head(ema_params, strategy, ema_head)
        metrics = dict(aux, loss=loss, head_grad_norm=optax.tree.norm(masking.get_head(grads, strategy)),
                       head_update_norm=optax.tree.norm(masking.get_head(updates, strategy)))
        return (params, ema_params, opt_state), metrics

    return update


def _epoch_metrics(per_update: dict) -> dict:
    """The step's view of its U updates' metrics ([U] each): every figure of the last update (after U - 1 updates
    on the same groups: the furthest from pi_old), the mean clip fraction over the updates, and the first update's
    largest |rho - 1| (0 up to rounding when pi_old was synchronised before the step)."""
    out = {name: value[-1] for name, value in per_update.items()}
    out["clip_fraction_mean"] = jnp.mean(per_update["clip_fraction"])
    out["ratio_dev_first"] = jnp.maximum(per_update["ratio_max"][0] - 1.0, 1.0 - per_update["ratio_min"][0])
    return out


def make_grpo_step(config, strategy: str) -> Callable:
    """``step(state, batch, rng=None) -> (state, metrics)``, jitted (state donated), for head ``strategy``.

    Samples the groups once with ``state['old_head']``, then takes ``grpo.updates_per_batch`` optimiser steps on
    them (module docstring); the caller synchronises pi_old (:func:`sync_old_policy`).

    Args:
        config: base config with ``grpo`` (:func:`mdiff_jax.rl.config.with_grpo`); validated here, and the
            strategy's reward weights are checked against the term registry here.
        strategy: the head to train (a name in ``config.model.strategies``).

    The batch is B raw scenes (``mdiff_jax.data.scene`` keys with a leading axis; ``neighbor_agents_future`` is
    needed by the rewards). ``rng`` defaults to ``fold_in(state['rng'], state['step'])``.

    Metrics (scalars): of the sampled groups, ``reward_mean/std``, ``reward/<term>_mean/_std/_valid`` (valid
    entries only), ``adv_mean/std/min/max/abs_mean``, ``degenerate_fraction``; of the last update (see
    :func:`_epoch_metrics`), ``ratio_mean/std/min/max``, ``clip_fraction``, ``kl_old`` (to pi_old), ``kl_ref`` (to
    the pre-GRPO head), ``loss``, ``policy_loss``, ``head_grad_norm``, ``head_update_norm`` (and ``sigma_mc_mean``
    for the trajectory ratio); ``clip_fraction_mean`` over the updates; ``ratio_dev_first``.
    """
    validate_grpo_config(config.grpo)
    network.strategy_index(config, strategy)
    rewards.strategy_weights(config.grpo.rewards, strategy)
    return functools.partial(grpo_step, config=static_view(config, *GRPO_BLOCKS), strategy=strategy)


@functools.partial(jax.jit, static_argnames=("config", "strategy"), donate_argnums=0)
def grpo_step(state, batch, rng=None, *, config, strategy: str):
    """One GRPO step of head ``strategy`` (:func:`make_grpo_step`, which validates ``config`` first); ``config`` is a
    hashable view (:func:`mdiff_jax.config.static_view`), so jit keeps one program per config contents."""
    g = config.grpo
    reward_fn = rewards.make_reward_fn(g.rewards, strategy)
    rollout = make_rollout(config)
    update = _make_update(config, strategy)
    per_step = str(g.ratio) == "per_step"
    num_updates = int(g.get("updates_per_batch", 1))  # configs written before the field: one update
    if rng is None:
        rng = jax.random.fold_in(jax.random.wrap_key_data(state["rng"]), state["step"])
    sampler = _prepare(state["params"], config, batch)
    keys = jax.random.split(rng, int(g.group_size))
    if per_step:
        old = Rollout(*_sample_members(rollout, sampler, state["old_head"], keys, True))
    else:
        old = _sample_old_group(rollout, sampler, state["old_head"], keys, int(g.mc_samples), _resim_split(config))
    total, terms = group_rewards(reward_fn, old.x0, batch)
    adv, degenerate = group_advantages(total, float(g.adv_eps), float(g.adv_clip), float(g.degenerate_std))
    if per_step:
        loss_fn = _per_step_loss(config, old, adv, state["old_head"], state["ref_head"])
    else:
        loss_fn = _trajectory_gaussian_loss(config, rollout, sampler, old, keys, adv, state["ref_head"])
    carry = (state["params"], state["ema_params"], state["opt_state"])
    (params, ema_params, opt_state), per_update = jax.lax.scan(
        lambda c, _: update(c, loss_fn), carry, None, length=num_updates)
    new_state = dict(state, params=params, ema_params=ema_params, opt_state=opt_state, step=state["step"] + 1)
    metrics = dict(
        _reward_metrics(terms, total), **_epoch_metrics(per_update),
        adv_mean=jnp.mean(adv), adv_std=jnp.std(adv), adv_min=jnp.min(adv), adv_max=jnp.max(adv),
        adv_abs_mean=jnp.mean(jnp.abs(adv)), degenerate_fraction=jnp.mean(degenerate.astype(jnp.float32)),
    )
    return new_state, metrics


def benchmark(config, strategy: str, params, batch: Mapping[str, Array], repeats: int = 5) -> dict:
    """Wall times (ms) of one GRPO step and of its G sampling passes alone, after compilation.

    ``grpo_step_ms``: :func:`make_grpo_step` on ``batch`` (B scenes: one sampling pass and
    ``grpo.updates_per_batch`` updates). ``sampling_ms``: the G x B rollouts under one head in one call
    (:func:`make_group_sampler`, encode included). ``sequential_sampling_ms``: G separate calls of one B-scene
    rollout each (G planner-like passes). ``rewards_ms``: the strategy's reward terms on the G x B sampled plans, the
    part of a step that is neither sampling nor update. The four are timed in interleaved rounds (so a busy machine
    slows all of them alike); each figure is the median over rounds, each ratio the median of the per-round ratios.
    """

    def timed(fn):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        return 1e3 * (time.perf_counter() - start)

    head = masking.get_head(params, strategy)
    rng = jax.random.key(0)
    sample_group = make_group_sampler(config)
    sample = jax.jit(lambda p, h, b, r: sample_group(p, h, b, r).x0)
    rollout = make_rollout(config)
    one = jax.jit(lambda p, h, b, r: rollout(_prepare(p, config, b), h, r)[0])
    keys = jax.random.split(rng, int(config.grpo.group_size))
    step = make_grpo_step(config, strategy)
    box = {"state": init_grpo_state(config, params, strategy, rng)}

    def run_step():
        box["state"], metrics = step(box["state"], batch)
        return metrics

    reward_fn = rewards.make_reward_fn(config.grpo.rewards, strategy)
    score = jax.jit(lambda x0, b: group_rewards(reward_fn, x0, b)[0])
    plans = sample(params, head, batch, rng)
    runs = {
        "sampling_ms": lambda: sample(params, head, batch, rng),
        "sequential_sampling_ms": lambda: [one(params, head, batch, k) for k in keys],
        "grpo_step_ms": run_step,
        "rewards_ms": lambda: score(plans, batch),
    }
    for fn in runs.values():  # compile
        timed(fn)
    rounds = [{name: timed(fn) for name, fn in runs.items()} for _ in range(repeats)]

    def median(values):
        return sorted(values)[len(values) // 2]

    out = {name: median([r[name] for r in rounds]) for name in runs}
    out["step_over_sampling"] = median([r["grpo_step_ms"] / r["sampling_ms"] for r in rounds])
    out["step_over_sequential_sampling"] = median([r["grpo_step_ms"] / r["sequential_sampling_ms"] for r in rounds])
    out["rewards_over_sampling"] = median([r["rewards_ms"] / r["sampling_ms"] for r in rounds])
    return out
