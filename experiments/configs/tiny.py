"""Minutes on a CPU: a small model on 2,000 synthetic scenes generated into the workdir.

``python -m experiments.pretrain --config=experiments/configs/tiny.py --workdir=/tmp/tiny``
"""

from experiments.configs.common import pretrain_config


def get_config():
    c = pretrain_config()
    c.model.strategies = ("base",)
    c.model.hidden_dim = 64
    c.model.encoder_depth = 2
    c.model.decoder_depth = 2
    c.model.num_heads = 4
    c.model.mixer_tokens = 32
    c.model.mixer_channels = 64
    c.model.route_mixer_tokens = 16
    c.model.route_mixer_channels = 32
    c.model.preproj_hidden = 128
    c.data.num_synthetic = 2000
    c.data.num_eval = 100
    c.train.batch_size = 32
    c.train.num_steps = 1500
    c.train.learning_rate = 1e-3
    c.train.warmup_epochs = 2
    c.train.ema_decay = 0.99  # a 100-step horizon: 0.999 would leave a fifth of the initial weights after 1,500 steps
    c.train.augment = False
    c.train.log_every = 25
    c.train.checkpoint_every = 250
    return c
