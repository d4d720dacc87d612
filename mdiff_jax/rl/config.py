"""Default GRPO and reward configs (paper §3.4, Appendix A.2 Algorithm 2).

``with_grpo(base)`` attaches ``grpo_config()`` as ``base.grpo``; :func:`mdiff_jax.rl.grpo.make_grpo_step` reads
``config.grpo`` next to ``config.data`` / ``config.model`` / ``config.diffusion``. The paper gives none of these
values (G, S, epsilon, beta, learning rate, reward weights); the defaults are this port's choices, with the reason
beside each field. Reward weights are explained in :mod:`mdiff_jax.rl.rewards`.

The likelihood ratio is selected by ONE field, ``grpo.ratio``:

* ``'trajectory_gaussian'`` (the paper's Eq. 11-12): rho_i = N(tau_i; mu_theta, sigma_theta^2) /
  N(tau_i; mu_old, sigma_old^2), Gaussians fitted over ``mc_samples`` Monte Carlo rollouts per scene. Reads
  ``mc_samples``, ``mc_resim_steps``, ``trajectory_basis(_size)``, ``sigma_floor``, ``log_prob_reduction``; any
  ``eta`` (0 = deterministic rollouts).
* ``'per_step'`` (DDPO / Flow-GRPO): rho_{i,k} = p_theta(x_s | x_t) / p_old(x_s | x_t), the exact Gaussian of every
  stochastic sampler step. Reads ``sigma_floor``, ``log_prob_reduction``; needs ``eta > 0`` (a deterministic step has
  no density), so a config with ``eta = 0`` (``grpo_tiny``) switches with ``--config.grpo.ratio=per_step
  --config.grpo.eta=1``.

Both share the rest (G, clip, advantages, KL weight, optimiser, ``updates_per_batch``, ``steps_per_epoch``).

Reward design (``grpo.rewards.design``): ``'explicit'`` and ``'implicit'`` are the appendix ablation's two designs
with this port's terms and weights, including terms the paper does not name: ``lateral_acceleration`` and the
penalty-form safety costs ``collision``, ``off_road``, ``speeding`` (the paper says only that safety constraints are
preserved). ``'paper'`` is the paper's own form: the four terms it names (velocity, acceleration, jerk, following
distance), each strategy's weights those of ``explicit`` on them, no other term (``--config.grpo.rewards.design=
paper``).
"""

from __future__ import annotations

import ml_collections

from mdiff_jax.rl.rewards import RewardSettings

RATIO_TYPES = ("trajectory_gaussian", "per_step")
OPTIMIZERS = ("adamw", "sgd")
TRAJECTORY_BASES = ("waypoints", "dct")

# Terms the paper does not name (this port's additions): the penalty-form safety costs, shared by every strategy of
# the explicit and implicit designs, and lateral acceleration.
_SAFETY = {"collision": -10.0, "off_road": -5.0, "speeding": -2.0}
SAFETY_TERMS = tuple(_SAFETY)  # the constraint terms (the trade-off sweep scales them)
UNNAMED_TERMS = (*SAFETY_TERMS, "lateral_acceleration")
# The terms the paper names (§3.4: "average velocity, average acceleration, average jerk, and average following
# distance").
PAPER_TERMS = ("velocity", "acceleration", "jerk", "following_distance")
# The implicit design's general objective: safety + smoothness + efficiency.
_GENERAL = {**_SAFETY, "jerk": -0.05, "acceleration": -0.1, "lateral_acceleration": -0.1, "velocity": 0.1}

EXPLICIT_WEIGHTS = {
    "base": _GENERAL,
    "aggressive": {**_SAFETY, "velocity": 1.0, "acceleration": 0.2, "following_distance": -0.05},
    "conservative": {**_SAFETY, "velocity": -1.0, "acceleration": -0.3, "following_distance": 0.1},
    "comfortable": {**_SAFETY, "acceleration": -1.0, "lateral_acceleration": -1.0, "jerk": -0.2},
}
IMPLICIT_WEIGHTS = {
    "base": _GENERAL,
    "aggressive": {**_GENERAL, "velocity": 1.0},
    "conservative": {**_GENERAL, "following_distance": 0.2},
    "comfortable": {**_GENERAL, "jerk": -0.5},
}
# The paper's form: the explicit weights restricted to the four named terms.
PAPER_WEIGHTS = {name: {t: w for t, w in weights.items() if t in PAPER_TERMS}
                 for name, weights in EXPLICIT_WEIGHTS.items()}


def _table(weights: dict) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict({name: dict(w) for name, w in weights.items()})


def reward_config() -> ml_collections.ConfigDict:
    """Reward design, per-strategy weights of both designs, and the metric constants (:class:`RewardSettings`)."""
    c = ml_collections.ConfigDict()
    c.design = "explicit"  # 'explicit' | 'implicit' (appendix reward-design ablation) | 'paper' (named terms only)
    c.explicit = _table(EXPLICIT_WEIGHTS)
    c.implicit = _table(IMPLICIT_WEIGHTS)
    c.paper = _table(PAPER_WEIGHTS)
    defaults = RewardSettings()
    c.dt = defaults.dt  # plan waypoint spacing (10 Hz)
    c.ego_width = defaults.ego_width
    c.ego_length = defaults.ego_length
    c.rear_axle_to_center = defaults.rear_axle_to_center
    c.lane_half_width = defaults.lane_half_width  # lead-vehicle lateral band (half a 3.5 m lane)
    c.max_following_distance = defaults.max_following_distance  # gap cap and lead-search range
    c.drivable_margin = defaults.drivable_margin
    return c


def grpo_config() -> ml_collections.ConfigDict:
    """GRPO hyper-parameters (``config.grpo``)."""
    c = ml_collections.ConfigDict()
    c.group_size = 16  # G trajectories per scene from pi_old (Tunix / Flow-GRPO use 16-32)
    c.mc_samples = 4  # S <= G: MC samples of the Gaussian fit (Eq. 12); the first S of the group's noises (CRN)
    # Sampler steps the current policy re-simulates for its MC fit: 0 = the whole chain from the S initial noises
    # (exact); k > 0 = only the last k steps, restarted from the old rollout's state with the same noise
    # (truncated backprop as DRaFT-K / AlignProp; exact at theta = theta_old, k x cheaper).
    c.mc_resim_steps = 0
    c.trajectory_basis = "waypoints"  # coordinates of the Gaussian fit: 'waypoints' (F x 4) | 'dct' (x, y components)
    c.trajectory_basis_size = 8  # DCT components per axis for trajectory_basis='dct'
    c.ratio = "trajectory_gaussian"  # 'trajectory_gaussian' (paper, Eq. 11-12) | 'per_step' (DDPO / Flow-GRPO)
    c.log_prob_reduction = "sum"  # 'sum' (true log-likelihood) | 'mean' over the ego future dims; size clip_eps to it
    c.clip_eps = 0.2  # PPO clip of the ratio (Eq. 10)
    c.kl_beta = 0.0  # KL(pi_theta || pi_ref) weight (Eq. 10); the KL is logged (kl_ref) whatever its weight
    c.sigma_floor = 0.01  # normalised units (0.2 m in x, y; 0.01 in cos, sin): floor of sigma_MC / per-step sigma
    c.adv_eps = 1e-4  # A = (r - mean) / (std + eps) (Eq. 8)
    c.adv_clip = 5.0  # |A| <= adv_clip (Flow-GRPO, DanceGRPO)
    c.degenerate_std = 1e-6  # a group with std <= degenerate_std * (1 + |mean|) gets A = 0 exactly
    c.optimizer = "adamw"  # 'adamw' | 'sgd' (both after the global-norm clip)
    c.learning_rate = 1e-5  # head-only step size (1e-5: the tier4 GRPO default for Adam)
    c.weight_decay = 0.0
    c.grad_clip_norm = 1.0  # global norm over the trained head only
    c.ema_decay = 0.999  # EMA of the head after every update (pre-training's value)
    c.eta = 1.0  # DDIM-eta of the rollout sampler (per_step needs eta > 0)
    c.remat = False  # jax.checkpoint each sampler step of the differentiated rollout (family B)
    # Policy epoch: the groups of a batch are sampled once with pi_old, then ``updates_per_batch`` optimiser steps are
    # taken on those same groups with pi_old fixed (PPO's epochs; 1 = on-policy, rho = 1 and the clip never acts).
    c.updates_per_batch = 2  # grpo_tiny measured 1, 2, 4 (BUILD_NOTES, GRPO)
    # pi_old <- pi_theta after every this many batches (Algorithm 2's last line; ``mdiff_jax.training.grpo_run``);
    # 0 = after each pass over the training scenes.
    c.steps_per_epoch = 1
    c.rewards = reward_config()
    return c


def with_grpo(base_config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A copy of ``base_config`` with ``grpo = grpo_config()`` added (kept if already present)."""
    c = ml_collections.ConfigDict(base_config.to_dict())
    if "grpo" not in c:
        c.grpo = grpo_config()
    return c


def validate_grpo_config(g: ml_collections.ConfigDict) -> None:
    """Checks ``config.grpo`` values, naming the offending field.

    Raises:
        ValueError: on an invalid field.
    """
    if int(g.group_size) < 2:
        raise ValueError(f"grpo.group_size must be >= 2 (group statistics), got {g.group_size}")
    if g.optimizer not in OPTIMIZERS:
        raise ValueError(f"grpo.optimizer must be one of {OPTIMIZERS}, got {g.optimizer!r}")
    if g.trajectory_basis not in TRAJECTORY_BASES:
        raise ValueError(f"grpo.trajectory_basis must be one of {TRAJECTORY_BASES}, got {g.trajectory_basis!r}")
    if g.trajectory_basis == "dct" and int(g.trajectory_basis_size) < 1:
        raise ValueError(f"grpo.trajectory_basis_size must be >= 1, got {g.trajectory_basis_size}")
    if g.ratio not in RATIO_TYPES:
        raise ValueError(f"grpo.ratio must be one of {RATIO_TYPES}, got {g.ratio!r}")
    if g.ratio == "trajectory_gaussian" and not 2 <= int(g.mc_samples) <= int(g.group_size):
        raise ValueError(f"grpo.mc_samples must be in [2, group_size={g.group_size}], got {g.mc_samples}")
    if g.ratio == "per_step" and float(g.eta) <= 0:
        raise ValueError("grpo.ratio='per_step' needs grpo.eta > 0 (eta = 0 steps have no density): set "
                         "grpo.eta, e.g. 1")
    if int(g.get("updates_per_batch", 1)) < 1:
        raise ValueError(f"grpo.updates_per_batch must be >= 1, got {g.updates_per_batch}")
    if int(g.get("steps_per_epoch", 0)) < 0:
        raise ValueError(f"grpo.steps_per_epoch must be >= 0 (0 = a pass over the data), got {g.steps_per_epoch}")
    if int(g.mc_resim_steps) < 0:
        raise ValueError(f"grpo.mc_resim_steps must be >= 0 (0 = whole chain), got {g.mc_resim_steps}")
    if g.log_prob_reduction not in ("sum", "mean"):
        raise ValueError(f"grpo.log_prob_reduction must be 'sum' or 'mean', got {g.log_prob_reduction!r}")
    for name in ("clip_eps", "sigma_floor", "adv_eps", "adv_clip"):
        if float(g[name]) <= 0:
            raise ValueError(f"grpo.{name} must be > 0, got {g[name]}")
    if float(g.kl_beta) < 0:
        raise ValueError(f"grpo.kl_beta must be >= 0, got {g.kl_beta}")
    if not 0.0 <= float(g.ema_decay) <= 1.0:
        raise ValueError(f"grpo.ema_decay must be in [0, 1], got {g.ema_decay}")
