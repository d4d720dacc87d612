"""Shared configuration defaults.

Every experiment config in ``experiments/configs/`` starts from :func:`get_base_config` and overrides what it needs.
The defaults are the reference Diffusion Planner's (``train_predictor.py:get_args``), so the paper-size model and the
nuPlan data layout need no overrides; a dataset with, say, another past length loads with ``data.time_len`` changed.
"""

from __future__ import annotations

import ml_collections

DEFAULT_STRATEGIES = ("base", "aggressive", "conservative", "comfortable")


def data_config() -> ml_collections.ConfigDict:
    """Tensor sizes of one scene (the Diffusion Planner npz layout)."""
    c = ml_collections.ConfigDict()
    c.agent_num = 32  # neighbour slots seen by the encoder
    c.time_len = 21  # past frames including the current one (2 s at 10 Hz)
    c.agent_state_dim = 11
    c.static_objects_num = 5
    c.static_objects_state_dim = 10
    c.lane_num = 70
    c.lane_len = 20
    c.lane_state_dim = 12
    c.route_num = 25
    c.route_len = 20
    c.route_state_dim = 12
    c.future_len = 80  # 8 s at 10 Hz
    c.predicted_neighbor_num = 10  # neighbours diffused jointly with the ego (P = 1 + this)
    c.ego_state_dim = 10
    return c


def model_config() -> ml_collections.ConfigDict:
    """Network sizes (paper / reference defaults)."""
    c = ml_collections.ConfigDict()
    c.hidden_dim = 192
    c.encoder_depth = 3
    c.decoder_depth = 3
    c.num_heads = 6
    c.mlp_ratio = 4
    c.encoder_drop_path_rate = 0.1
    c.decoder_drop_path_rate = 0.1
    # Widths the reference hard-codes; they dominate the encoder's cost, so CPU-sized configs shrink them.
    c.mixer_tokens = 64  # agent / lane MLP-Mixer tokens
    c.mixer_channels = 128  # agent / lane MLP-Mixer channels
    c.route_mixer_tokens = 32
    c.route_mixer_channels = 64
    c.preproj_hidden = 512  # DiT trajectory pre-projection hidden width
    # Strategy output heads, in strategy-id order. Pre-training uses a single head (the first name).
    c.strategies = DEFAULT_STRATEGIES
    # False: the released reference code (no residual after the DiT cross-attention and its second MLP).
    # True: the paper's Eq. 7 form, x = x + MHCA(x, Q_f); x = x + FFN(x).
    c.paper_residuals = False
    # '': the reference, whose planner never sees the ego's own motion (it infers the speed from the scene).
    # 'velocity': the decoder's global condition also embeds the ego's velocity (ego_current_state[4:6]);
    # 'kinematics': velocity, acceleration, steering and yaw rate ([4:10]; EGO_STATUS_CHANNELS in model/dit.py).
    # Reference weights load only with ''.
    c.ego_status = ""
    return c


def diffusion_config() -> ml_collections.ConfigDict:
    """Linear VP-SDE and DPM-Solver++ settings (reference defaults)."""
    c = ml_collections.ConfigDict()
    c.beta_min = 0.1
    c.beta_max = 20.0
    c.t_eps = 1e-3  # smallest diffusion time: training draws t in [t_eps, 1]; sampling ends there
    c.num_steps = 10  # DPM-Solver++ steps (11 network evaluations with denoise-to-zero)
    c.temperature = 0.5  # std of the initial future noise x_T
    c.alpha_planning_loss = 1.0  # L = L_neighbor + alpha * L_ego (Eq. 1)
    # The ego's near future weighed up in L_ego: 1 + near_weight exp(-t / near_seconds), mean 1
    # (loss.ego_step_weights). 0 is the reference's plain mean.
    c.ego_near_weight = 0.0
    c.ego_near_seconds = 1.0
    c.ddim_eta = 1.0  # stochastic sampler (GRPO rollouts): 0 = deterministic DDIM, 1 = DDPM posterior
    # Classifier guidance (diffusion.guidance): '' (off, the reference default), 'collision', 'drivable' or both
    # joined by '+'; x0 moves by -scale sigma_t^2 / alpha_t grad E for t_min < t < t_max.
    c.guidance = ""
    c.guidance_scale = 0.5
    c.guidance_t_min = 0.005
    c.guidance_t_max = 0.1
    return c


def get_base_config() -> ml_collections.ConfigDict:
    """The paper-size defaults: data layout, model, diffusion and a seed."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.data = data_config()
    c.model = model_config()
    c.diffusion = diffusion_config()
    return c


# The blocks a planner reads (the network, its data layout and the sampler), and with them what GRPO and a head's
# evaluation read: functions jitted with a static_view of these share programs across configs differing elsewhere.
MODEL_BLOCKS = ("data", "model", "diffusion")
GRPO_BLOCKS = MODEL_BLOCKS + ("grpo",)


def static_view(config, *blocks: str) -> ml_collections.FrozenConfigDict:
    """The top-level ``blocks`` of ``config`` as a hashable ``FrozenConfigDict``, for a ``jax.jit`` static argument.

    jit then keys its own cache on the contents: a function rebuilt from an equal config (a run resumed, a head
    evaluated before and after training) reuses its compiled program, and fields outside ``blocks`` (the training
    schedule, the evaluation sizes) never cause a recompilation.
    """
    return ml_collections.FrozenConfigDict({name: config[name] for name in blocks if name in config})
