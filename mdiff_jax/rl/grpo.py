"""Constrained GRPO of one strategy head (paper §3.4, Appendix A.2 Algorithm 2).

One jitted step per batch of B scenes (``make_grpo_step(config, strategy)``):

1. Encode once (frozen: ``stop_gradient``; route encoding and cross-attention K/V once, shared by every rollout).
2. Sample G trajectories per scene from the frozen OLD head with the DDIM-eta sampler
   (``diffusion.stochastic.reverse_step_mean_std``, the single implementation of a step), vmapped over the group:
   the trunk sees G x B scenes per step. Each group member's noise (x_T and the per-step z) comes from one key, so
   it can be replayed exactly (common random numbers).
3. Rewards (``rl.rewards``, the strategy's weighting) on the ego plan in metres; group-normalised advantages
   A_i = (r_i - mean) / (std + eps) (Eq. 8), clipped to +-adv_clip; a (near) constant group gets A = 0 exactly.
4. Ratio, one of (``config.grpo.ratio``):

   * ``'trajectory_gaussian'`` (the paper's, Eq. 11-12): p(tau | q) ~ N(tau; mu_MC, sigma_MC^2), fitted per
     coordinate of the ego future (80 x 4 normalised values, waypoint 0 excluded) over S Monte Carlo samples.
     The S samples under the current head replay the first S group members' noises, so with head == old head
     both fits coincide and rho = 1; sigma_MC >= sigma_floor. The old samples tau_i are constants; the gradient
     reaches the head through mu_theta, sigma_theta, i.e. through all sampler steps, with the frozen trunk on the
     backward path (activations only). ``mc_resim_steps = k > 0`` re-simulates only the last k steps, restarted
     from the old chains' states (truncated backprop as in DRaFT-K; still rho = 1 on-policy, an approximation
     off-policy). KL(pi_theta || pi_ref) is the closed form between the fitted diagonal Gaussians; it needs S
     rollouts under the reference head and is computed only when kl_beta > 0.
   * ``'per_step'`` (family A: DDPO / Flow-GRPO): rho_{i,k} = p_theta(x_s | x_t) / p_old(x_s | x_t) for every
     stochastic step of the stored rollout (ego future dims, sigma >= sigma_floor in the density). Because the
     trunk is frozen, its features at the stored x_t are the same under every head: the rollout keeps the ego
     token's trunk output and the loss only re-applies heads to it (no trunk work in the loss at all). KL to the
     reference is ||mu_theta - mu_ref||^2 / (2 sigma^2) per step.

5. Clipped objective L = -mean min(rho A, clip(rho, 1 - eps, 1 + eps) A) + beta KL (Eq. 9-10), a function of the
   head that ``jax.grad`` differentiates w.r.t. the whole parameter tree: it reads only the head from it (encoder,
   trunk and the other heads run from the closed-over pre-trained parameters), so the gradient is zero off the head
   and no backbone parameter gradient is ever built.
6. ``masking.head_optimizer`` update (``optax.masked`` clip + AdamW on the head, ``optax.masked`` set_to_zero on the
   rest, no state for frozen leaves), applied to the head's leaves only; EMA of the head after every step. The old head is synchronised by
   :func:`sync_old_policy`, which the training loop calls after each epoch (Algorithm 2's last line).

State: ``{'params', 'ema_params', 'opt_state', 'old_head', 'ref_head', 'step', 'rng'}`` (a dict pytree; every leaf
outside the head is passed through unchanged, bitwise).

Cost of a step in G x B sampling passes (one pass = num_steps + 1 trunk + head evaluations), plus rewards:
per_step = 1 + head-only work on the ego token (5 head applications per step and sample: new forward and backward,
old, reference); trajectory_gaussian = 1 + (S/G) (k/K) x (forward + backward, about 3 forward passes), + (S/G)
(k/K) when kl_beta > 0, with k = K for the whole chain. :func:`benchmark` measures it.

Equation numbers follow the paper source (Eq. 8 advantage, 9-10 objective, 11 ratio, 12 Gaussian fit).
"""

from __future__ import annotations

import functools
import time
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mdiff_jax.data.normalization import denormalize_state
from mdiff_jax.data.scene import SCENE_KEYS
from mdiff_jax.diffusion import dpm_solver, stochastic
from mdiff_jax.diffusion.sde import VPSDE, expand_time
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
# Rollouts
# ----------------------------------------------------------------------------------------------------------------


class Rollout(NamedTuple):
    """One group member's rollout for B scenes; K = num_steps + 1 (stacked on a leading G axis when vmapped).

    Attributes:
        x0: [B, P, 1 + F, 4] final sample, normalised.
        x_t: [K, B, 1, 1 + F, 4] ego input of every step (per_step records only, else None).
        x_s: [K, B, 1, 1 + F, 4] ego result of every step.
        sigma: [K, B] sampler std of every step.
        ego_trunk: ``TrunkOutput`` of the ego token at every step, features [K, B, 1, D], condition [K, B, D].
        x_split: [B, P, 1 + F, 4] the state entering step ``split`` (when asked for).
    """

    x0: Array
    x_t: Any = None
    x_s: Any = None
    sigma: Any = None
    ego_trunk: Any = None
    x_split: Any = None


class _Sampler(NamedTuple):
    """What every rollout of one batch shares (built once per step)."""

    params: Any  # full tree under stop_gradient (trunk read from it)
    cond: network.DecoderCondition
    current_states: Array  # [B, P, 4]


def _make_rollout(config) -> Callable:
    """``rollout(sampler, head, key, record=False, start=0, x_start=None, split=None) -> Rollout``.

    The DDIM-eta sampler with a given head and replayable noise. The step is ``stochastic.reverse_step_mean_std``
    + the current-state reset, as in ``stochastic.sample``; this loop differs in taking all its noise from one key
    (x_T, then one z per step: common random numbers across heads), in optionally recording the ego token's trunk
    output (``record``), and in running a sub-range of the K steps: ``split=r`` also returns the state entering
    step r (``Rollout.x_split``), and ``start=r, x_start=that state`` replays steps r..K-1 only.
    """
    d = config.diffusion
    g = config.grpo
    sde = VPSDE.from_config(d)
    num_steps, t_eps, temperature = int(d.num_steps), float(d.t_eps), float(d.temperature)
    eta, future_len = float(g.eta), int(config.data.future_len)

    def rollout(sampler: _Sampler, head, key: jax.Array, record: bool = False, start: int = 0, x_start=None,
                split=None) -> Rollout:
        t_steps, s_steps = stochastic.step_times(sde, num_steps, 1.0, t_eps)
        cs = sampler.current_states
        key_x, key_z = jax.random.split(key)
        x_T = dpm_solver.initial_noise(key_x, cs, future_len, temperature)
        noise = jax.random.normal(key_z, (num_steps + 1,) + x_T.shape, x_T.dtype)

        def step(x, inputs):
            t, s, z = inputs
            trunk_out = network.trunk_forward(sampler.params, config, sampler.cond, x, t)
            x0_hat = network.apply_head(head, trunk_out).astype(x.dtype)
            mu, sigma = stochastic.reverse_step_mean_std(x, x0_hat, t, s, eta, sde)
            x_next = dpm_solver.apply_current_state(mu + expand_time(sigma, x) * z, cs)
            if not record:
                return x_next, None
            ego = network.TrunkOutput(trunk_out.features[:, :1], trunk_out.condition)
            return x_next, (x[:, :1], x_next[:, :1], sigma, ego)

        if bool(g.remat) and not record:
            step = jax.checkpoint(step)
        inputs = (t_steps, s_steps, noise)
        x = dpm_solver.apply_current_state(x_T, cs) if x_start is None else x_start
        if split is None:
            x0, rec = jax.lax.scan(step, x, jax.tree.map(lambda a: a[start:], inputs))
            return Rollout(x0) if not record else Rollout(x0, *rec)
        x_split, _ = jax.lax.scan(step, x, jax.tree.map(lambda a: a[start:split], inputs))
        x0, _ = jax.lax.scan(step, x_split, jax.tree.map(lambda a: a[split:], inputs))
        return Rollout(x0, x_split=x_split)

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
                    **kwargs) -> Rollout:
    """One rollout per key (and per ``x_start`` row), vmapped: the trunk sees len(keys) x B trajectories per step."""
    if x_start is None:
        return jax.vmap(lambda k: rollout(sampler, head, k, record, **kwargs))(keys)
    return jax.vmap(lambda k, x: rollout(sampler, head, k, record, x_start=x, **kwargs))(keys, x_start)


def _sample_old_group(rollout, sampler: _Sampler, head, keys: jax.Array, mc_samples: int, split) -> Rollout:
    """The group for the trajectory-level ratio: the first ``mc_samples`` members as their own vmap.

    They are the old policy's Monte Carlo samples and must be computed exactly as the current policy's replay of
    the same keys (same batch shape), or float rounding that depends on the batch size breaks rho == 1 on-policy
    (observed: 1.5e-5 with one vmap over G on CPU). With ``split`` they also return the state entering that step.
    """
    first = _sample_members(rollout, sampler, head, keys[:mc_samples], split=split)
    if mc_samples == keys.shape[0]:
        return first
    rest = _sample_members(rollout, sampler, head, keys[mc_samples:])
    return Rollout(jnp.concatenate([first.x0, rest.x0]), x_split=first.x_split)


def make_group_sampler(config) -> Callable:
    """``sample_group(params, head, batch, rng, record=False) -> Rollout`` with a leading [G] axis.

    Encode once, then G rollouts vmapped over the group: the sampling part of a step, on its own (the benchmark's
    baseline). Not jitted: call it inside ``jax.jit`` with ``record`` static.
    """
    rollout = _make_rollout(config)
    group_size = int(config.grpo.group_size)

    def sample_group(params, head, batch, rng, record: bool = False) -> Rollout:
        keys = jax.random.split(rng, group_size)
        return _sample_members(rollout, _prepare(params, config, batch), head, keys, record)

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
    return {
        "ratio_mean": jnp.sum(ratio * w) / count,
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
        if split is None:  # the whole chain from the S initial noises
            tau = _sample_members(rollout, sampler, head, keys[:s]).x0
        else:  # the last K - split steps from the old chains' states, same noise
            tau = _sample_members(rollout, sampler, head, keys[:s], x_start=old.x_split, start=split).x0
        return gaussian_fit(coords(tau), floor)

    if beta > 0:
        mu_ref, sigma_ref = jax.lax.stop_gradient(mc_fit(ref_head))

    def loss_fn(head):
        mu, sigma = mc_fit(head)
        ratio = likelihood_ratio(diag_gaussian_log_prob(tau_old, mu, sigma, reduction), logp_old)
        objective, clipped = clipped_surrogate(ratio, adv, eps)
        loss = -jnp.mean(objective)
        aux = dict(_ratio_metrics(ratio, clipped, jnp.ones(())),
                   kl_old=jnp.mean(diag_gaussian_kl(mu, sigma, mu_old, sigma_old, reduction)),
                   sigma_mc_mean=jnp.mean(sigma), policy_loss=loss)
        if beta > 0:
            kl = jnp.mean(diag_gaussian_kl(mu, sigma, mu_ref, sigma_ref, reduction))
            loss = loss + beta * kl
            aux["kl"] = kl
        return loss, aux

    return loss_fn


def _per_step_loss(config, old: Rollout, adv, old_head, ref_head):
    """Loss of a head under the per-step Gaussian ratio of the stochastic sampler (family A)."""
    g = config.grpo
    sde = VPSDE.from_config(config.diffusion)
    eta, floor, reduction = float(g.eta), float(g.sigma_floor), str(g.log_prob_reduction)
    beta, eps = float(g.kl_beta), float(g.clip_eps)
    t_steps, s_steps = stochastic.step_times(sde, int(config.diffusion.num_steps), 1.0, float(config.diffusion.t_eps))
    stochastic_step = old.sigma > 0  # [G, K, B]
    sigma = jnp.where(stochastic_step, jnp.maximum(old.sigma, floor), 0.0)

    def step_means(head):
        """mu of every (member, step) for ``head`` on the recorded ego trunk features: [G, K, B, 1, 1 + F, 4]."""

        def one(x_t, trunk, t, s):
            x0_hat = network.apply_head(head, trunk).astype(x_t.dtype)
            return stochastic.reverse_step_mean_std(x_t, x0_hat, t, s, eta, sde)[0]

        per_step = jax.vmap(one, in_axes=(0, 0, 0, 0))
        return jax.vmap(per_step, in_axes=(0, 0, None, None))(old.x_t, old.ego_trunk, t_steps, s_steps)

    log_prob = jax.vmap(jax.vmap(functools.partial(stochastic.step_log_prob, reduction=reduction)))
    mu_old = jax.lax.stop_gradient(step_means(old_head))
    mu_ref = jax.lax.stop_gradient(step_means(ref_head))
    logp_old = log_prob(old.x_s, mu_old, sigma)  # [G, K, B]
    weight = stochastic_step.astype(jnp.float32)
    count = jnp.maximum(jnp.sum(weight), 1.0)
    safe_sigma = jnp.where(stochastic_step, sigma, 1.0)[..., None, None]

    def kl_to(mu, mu_other):
        """Mean over stochastic steps of KL(N(mu, sigma^2) || N(mu_other, sigma^2)) on the ego future dims."""
        sq = ((mu - mu_other)[..., 0, 1:, :] / safe_sigma) ** 2  # [G, K, B, F, 4]
        per_step = _reduce(0.5 * sq.reshape(sq.shape[:3] + (-1,)), reduction)
        return jnp.sum(per_step * weight) / count

    def loss_fn(head):
        mu = step_means(head)
        ratio = likelihood_ratio(log_prob(old.x_s, mu, sigma), logp_old)
        objective, clipped = clipped_surrogate(ratio, adv[:, None, :], eps)
        policy_loss = -jnp.sum(objective * weight) / count
        kl = kl_to(mu, mu_ref)
        aux = dict(_ratio_metrics(ratio, clipped, weight), kl=kl, kl_old=kl_to(mu, mu_old), policy_loss=policy_loss)
        return policy_loss + beta * kl, aux

    return loss_fn


def make_grpo_step(config, strategy: str) -> Callable:
    """``step(state, batch, rng=None) -> (state, metrics)``, jitted (state donated), for head ``strategy``.

    Args:
        config: base config with ``grpo`` (:func:`mdiff_jax.rl.config.with_grpo`); validated here, and the
            strategy's reward weights are checked against the term registry here.
        strategy: the head to train (a name in ``config.model.strategies``).

    The batch is B raw scenes (``mdiff_jax.data.scene`` keys with a leading axis; ``neighbor_agents_future`` is
    needed by the rewards). ``rng`` defaults to ``fold_in(state['rng'], state['step'])``.

    Metrics: ``reward_mean/std``, ``reward/<term>_mean/_std/_valid`` (valid entries only), ``adv_*``,
    ``degenerate_fraction``, ``ratio_mean/min/max``, ``clip_fraction``, ``kl`` (to the reference; for
    trajectory_gaussian only when kl_beta > 0), ``kl_old``, ``loss``, ``policy_loss``, ``head_grad_norm``,
    ``head_update_norm``.
    """
    g = config.grpo
    validate_grpo_config(g)
    network.strategy_index(config, strategy)
    reward_fn = rewards.make_reward_fn(g.rewards, strategy)
    tx = make_grpo_optimizer(config, network.abstract_params(config), strategy)
    train_mask = masking.head_mask(network.abstract_params(config), strategy)
    rollout = _make_rollout(config)
    per_step = str(g.ratio) == "per_step"
    ema_decay = float(g.ema_decay)

    def step(state, batch, rng=None):
        if rng is None:
            rng = jax.random.fold_in(jax.random.wrap_key_data(state["rng"]), state["step"])
        params = state["params"]
        sampler = _prepare(params, config, batch)
        keys = jax.random.split(rng, int(g.group_size))
        if per_step:
            old = _sample_members(rollout, sampler, state["old_head"], keys, True)
        else:
            old = _sample_old_group(rollout, sampler, state["old_head"], keys, int(g.mc_samples),
                                    _resim_split(config))

        plans = ego_plans(old.x0)  # [G, B, F, 4]
        scenes = _reward_scenes(batch)
        total, terms = jax.vmap(jax.vmap(reward_fn), in_axes=(0, None))(plans, scenes)
        adv, degenerate = group_advantages(total, float(g.adv_eps), float(g.adv_clip), float(g.degenerate_std))

        if per_step:
            loss_fn = _per_step_loss(config, old, adv, state["old_head"], state["ref_head"])
        else:
            loss_fn = _trajectory_gaussian_loss(config, rollout, sampler, old, keys, adv, state["ref_head"])
        # The losses read only the head from their argument (the trunk runs from the sampler's parameters), so
        # this is the head's gradient with zeros elsewhere: no backbone weight gradient is ever built.
        (loss, aux), grads = jax.value_and_grad(lambda p: loss_fn(masking.get_head(p, strategy)), has_aux=True)(params)
        head_grads = masking.get_head(grads, strategy)
        updates, opt_state = tx.update(grads, state["opt_state"], params)
        new_params = masking.apply_updates(params, updates, train_mask)
        new_head = masking.get_head(new_params, strategy)
        ema_head = optax.incremental_update(new_head, masking.get_head(state["ema_params"], strategy),
                                            1.0 - ema_decay)
        new_state = dict(
            state,
            params=new_params,
            ema_params=masking.replace_head(state["ema_params"], strategy, ema_head),
            opt_state=opt_state,
            step=state["step"] + 1,
        )
        metrics = dict(
            _reward_metrics(terms, total),
            **aux,
            loss=loss,
            adv_mean=jnp.mean(adv), adv_std=jnp.std(adv), adv_min=jnp.min(adv), adv_max=jnp.max(adv),
            adv_abs_mean=jnp.mean(jnp.abs(adv)),
            degenerate_fraction=jnp.mean(degenerate.astype(jnp.float32)),
            head_grad_norm=optax.tree.norm(head_grads),
            head_update_norm=optax.tree.norm(masking.get_head(updates, strategy)),
        )
        return new_state, metrics

    return jax.jit(step, donate_argnums=0)


def benchmark(config, strategy: str, params, batch: Mapping[str, Array], repeats: int = 5) -> dict:
    """Wall times (ms) of one GRPO step and of its G sampling passes alone, after compilation.

    ``grpo_step_ms``: :func:`make_grpo_step` on ``batch`` (B scenes). ``sampling_ms``: the G x B rollouts under one
    head in one call (:func:`make_group_sampler`, encode included). ``sequential_sampling_ms``: G separate calls
    of one B-scene rollout each (G planner-like passes). The three are timed in interleaved rounds (so a busy
    machine slows all of them alike); each figure is the median over rounds, each ratio the median of the
    per-round ratios.
    """

    def timed(fn):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        return 1e3 * (time.perf_counter() - start)

    head = masking.get_head(params, strategy)
    rng = jax.random.key(0)
    sample_group = make_group_sampler(config)
    sample = jax.jit(lambda p, h, b, r: sample_group(p, h, b, r).x0)
    rollout = _make_rollout(config)
    one = jax.jit(lambda p, h, b, r: rollout(_prepare(p, config, b), h, r).x0)
    keys = jax.random.split(rng, int(config.grpo.group_size))
    step = make_grpo_step(config, strategy)
    box = {"state": init_grpo_state(config, params, strategy, rng)}

    def run_step():
        box["state"], metrics = step(box["state"], batch)
        return metrics

    runs = {
        "sampling_ms": lambda: sample(params, head, batch, rng),
        "sequential_sampling_ms": lambda: [one(params, head, batch, k) for k in keys],
        "grpo_step_ms": run_step,
    }
    for fn in runs.values():  # compile
        timed(fn)
    rounds = [{name: timed(fn) for name, fn in runs.items()} for _ in range(repeats)]

    def median(values):
        return sorted(values)[len(values) // 2]

    out = {name: median([r[name] for r in rounds]) for name in runs}
    out["step_over_sampling"] = median([r["grpo_step_ms"] / r["sampling_ms"] for r in rounds])
    out["step_over_sequential_sampling"] = median([r["grpo_step_ms"] / r["sequential_sampling_ms"] for r in rounds])
    return out
