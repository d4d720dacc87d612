"""GRPO of the tiny planner's heads on the CPU: the three non-base strategies one after another.

``python -m experiments.grpo --config=experiments/configs/grpo_tiny.py --init=runs/tiny_heads --workdir=runs/tiny_grpo``

The model, data layout and diffusion settings are read from ``--init`` (a ``tiny`` pre-training after
``experiments.transfer_heads``), so this file holds only the GRPO, loop and evaluation settings.
"""

from experiments.configs.common import grpo_experiment_config


def get_config():
    c = grpo_experiment_config()
    c.strategy = "all"
    g = c.grpo
    g.group_size = 8
    g.mc_samples = 4
    # learning_rate: the default 1e-5. On a half-trained tiny init, 1e-4 made every head faster and jerkier whatever
    # its reward (BUILD_NOTES, GRPO experiment), i.e. the update was dominated by reward-independent drift.
    g.ema_decay = 0.9  # a 10-step horizon for a 40-step run (0.999 would leave the EMA head at the init)
    g.steps_per_epoch = 5  # pi_old <- pi_theta every 5 steps (a pass over the 1,900 scenes would be 475)
    t = c.train
    t.batch_size = 4
    t.num_steps = 40  # per strategy
    t.log_every = 5
    t.checkpoint_every = 20
    e = c.eval
    e.num_scenes = 32
    e.batch_size = 16
    e.sde_samples = 4
    return c
