"""GRPO of the tiny planner's heads on the CPU: the three non-base strategies one after another.

``python -m experiments.grpo --config=experiments/configs/grpo_tiny.py --init=runs/tiny_heads --workdir=runs/tiny_grpo``

The model, data layout and diffusion settings are read from ``--init`` (a ``tiny`` pre-training after
``experiments.transfer_heads``), so this file holds only the GRPO, loop and evaluation settings. The GRPO recipe
below is the one that moved the heads the way their rewards ask on a trained tiny init; the library defaults
(``rl.config.grpo_config``: per-waypoint fit, Adam, DDPM-eta rollouts) made every head faster and jerkier whatever
its reward. BUILD_NOTES "GRPO" has the runs behind each choice. The ratio is the paper's trajectory-level Gaussian;
``--config.grpo.ratio=per_step --config.grpo.eta=1`` switches to the per-step (DDPO / Flow-GRPO) ratio, and
``--config.grpo.rewards.design=paper`` to the paper's four named reward terms.
"""

from experiments.configs.common import grpo_experiment_config


def get_config():
    c = grpo_experiment_config()
    c.strategy = "all"
    g = c.grpo
    g.group_size = 8
    g.mc_samples = 4
    # Rollouts with deterministic DDIM steps: the group's diversity comes from the initial noise only, as in the
    # deterministic planner that is evaluated (eta = 1 adds per-step noise whose wiggles dominate jerk rewards).
    g.eta = 0.0
    # Eq. 12's Gaussian in the 8 slowest DCT components of x(t), y(t) instead of 320 per-waypoint values, and the
    # gradient through the last (denoise-to-zero) sampler step only: the update's effect on the plan stays smooth.
    g.trajectory_basis = "dct"
    g.trajectory_basis_size = 8
    g.mc_resim_steps = 1
    # Plain gradient steps (Adam's per-coordinate normalisation turns the weak, noisy coordinates of the head's
    # gradient into full-size steps).
    g.optimizer = "sgd"
    g.learning_rate = 1e-3  # 3e-3 shifted speed twice as far but cost 3-7 points of collision / off-road rate
    # Policy epoch: each batch's groups are sampled once with pi_old, then 2 updates on them, then pi_old <- pi_theta.
    # The second update clips ~60 % of the samples (kl_old ~1.5 nats); comfortable's held-out reward after 160 steps:
    # 1 update -15.58, 2 -14.68, 4 -14.43 (from -19.86); aggressive's 4.58 -> 5.72 with 1, 5.28 with 2 (the clip
    # holds its speed shift back: 10.05 against 9.51 m/s). Over 5 batches between syncs the clipped ratio saturated
    # (kl_old 5-35 nats).
    g.updates_per_batch = 2
    g.steps_per_epoch = 1
    g.ema_decay = 0.9  # a 10-step horizon (0.999 would leave the EMA head of a 160-step run near the init)
    t = c.train
    t.batch_size = 4
    # Per strategy. In 40 steps every head learns only the offset all scenes' plans share at the current state,
    # so comfortable and conservative end equally smooth; comfortable's scene-by-scene junction takes longer, and
    # by 120-160 steps it is the smoothest head while conservative overshoots (BUILD_NOTES, GRPO).
    t.num_steps = 160
    t.log_every = 5
    t.checkpoint_every = 40
    e = c.eval
    e.num_scenes = 100  # every held-out scene of tiny; one scene is 1 point of the collision / off-road rates
    e.batch_size = 16
    e.sde_samples = 4
    # The step count that helps a head differs between pre-trainings: comfortable's reward can peak at 40-100 steps
    # and fall below its start by 160 (BUILD_NOTES, GRPO). So the head that is kept is the EMA head with the
    # best own reward on 64 validation scenes (left out of training), scored every 20 steps and before the first.
    c.selection.every = 20
    c.selection.validation_scenes = 64
    return c
