"""About an hour of pre-training on a 2-core CPU: `tiny`'s recipe with twice the width, batch and scenes.

The step costs ~3.7 s on two cores (0.27 steps/s at batch 32, BUILD_NOTES "Measured results"), so 900 steps are
~56 minutes; data generation and the 400-scene evaluation add two or three.
"""

from experiments.configs.common import pretrain_config


def get_config():
    c = pretrain_config()
    c.model.strategies = ("base",)
    c.model.hidden_dim = 128
    c.model.encoder_depth = 2
    c.model.decoder_depth = 2
    c.model.num_heads = 4
    # As `tiny` (its comments say why): the ego's velocity as an input, its loss weighed 10x, the nearest 40 lanes
    # and 16 neighbours, no state augmentation, a 100-step EMA horizon.
    c.model.ego_status = "velocity"
    c.diffusion.alpha_planning_loss = 10.0
    c.data.lane_num = 40
    c.data.agent_num = 16
    c.data.num_synthetic = 4000
    c.data.num_eval = 400
    c.train.batch_size = 32
    c.train.num_steps = 900
    c.train.learning_rate = 1e-3
    c.train.warmup_epochs = 2  # epoch 0 (125 steps) at 0.1x, as tiny's
    c.train.ema_decay = 0.99
    c.train.augment = False
    c.train.log_every = 25
    c.train.checkpoint_every = 100
    return c
