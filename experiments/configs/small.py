"""About an hour of pre-training on a 2-core CPU: a mid-size model on 8,000 synthetic scenes."""

from experiments.configs.common import pretrain_config


def get_config():
    c = pretrain_config()
    c.model.strategies = ("base",)
    c.model.hidden_dim = 128
    c.model.encoder_depth = 2
    c.model.decoder_depth = 2
    c.model.num_heads = 4
    c.model.ego_status = True  # as tiny: synthetic scenes say too little about the ego's speed (BUILD_NOTES, Model)
    c.data.num_synthetic = 8000
    c.data.num_eval = 400
    c.train.batch_size = 64
    c.train.num_steps = 6000
    c.train.learning_rate = 1e-3
    c.train.warmup_epochs = 2
    c.train.log_every = 50
    c.train.checkpoint_every = 500
    return c
