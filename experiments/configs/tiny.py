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
    # 16 tokens train 1.8x faster to the same ADE, but GRPO then no longer makes the comfortable head the smoothest.
    c.model.mixer_tokens = 32
    c.model.mixer_channels = 64
    c.model.route_mixer_tokens = 16
    c.model.route_mixer_channels = 32
    c.model.preproj_hidden = 128
    # The decoder also reads the ego's velocity (not in the reference; model.ego_status). Synthetic
    # scenes say too little about the ego's own speed: without it, 2,000 steps give ADE 6.84 m against constant
    # velocity's 6.49 m on 500 held-out scenes; with it, 1,000 steps give 4.56 m.
    c.model.ego_status = "velocity"
    # L = L_neighbor + 10 L_ego (the reference weighs them 1:1). With 1:1 the tiny model spends its width on the ten
    # neighbours' futures: its plans start 1.7 m from where the car is and the comfortable head cannot learn to
    # smooth them. 10:1 gives ADE 3.75 m (against 4.34), starts 0.7 m off, and comfortable GRPO then lowers the jerk.
    c.diffusion.alpha_planning_loss = 10.0
    # The nearest 40 lanes and 16 neighbours (synthetic scenes average 36 lanes within 100 m and 28 agents): the
    # encoder's cost is linear in the slots, and every slot is computed, padded or not.
    c.data.lane_num = 40
    c.data.agent_num = 16
    c.data.num_synthetic = 2000
    c.data.num_eval = 100
    # More steps of 16 beat fewer of 32. 1,000 steps keep the run within 10 minutes on 2 cores; the ADE
    # is still falling there, but GRPO's recipe moved a 2,000-step model less.
    c.train.batch_size = 16
    c.train.num_steps = 1000
    c.train.learning_rate = 1e-3
    c.train.warmup_epochs = 2
    c.train.ema_decay = 0.99  # a 100-step horizon: 0.999 would leave a seventh of the initial weights after 2,000 steps
    c.train.augment = False
    c.train.ynn_fusion = "LIBRARY_FUSION_TYPE_DOT"  # YNNPACK for the dots only: 294 ms a step against 334 (xla_options)
    c.train.log_every = 25
    c.train.checkpoint_every = 250
    return c
