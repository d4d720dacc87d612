"""A model and data layout small enough to compile and train in seconds (tests only)."""

from experiments.configs.common import pretrain_config


def get_config():
    c = pretrain_config()
    c.model.strategies = ("base",)
    c.model.hidden_dim = 32
    c.model.encoder_depth = 1
    c.model.decoder_depth = 1
    c.model.num_heads = 2
    c.model.mixer_tokens = 8
    c.model.mixer_channels = 16
    c.model.route_mixer_tokens = 8
    c.model.route_mixer_channels = 16
    c.model.preproj_hidden = 32
    d = c.data
    d.agent_num, d.time_len, d.static_objects_num = 4, 6, 2
    d.lane_num, d.lane_len, d.route_num, d.route_len = 5, 4, 3, 4
    d.future_len, d.predicted_neighbor_num = 8, 2
    d.num_eval = 4
    d.num_workers = 1
    c.train.batch_size = 4
    c.train.num_steps = 6
    c.train.learning_rate = 1e-3
    c.train.warmup_epochs = 2
    c.train.augment = False
    c.train.log_every = 1
    c.train.checkpoint_every = 2
    c.train.async_checkpoints = False
    return c
