"""Pieces shared by the experiment configs: the training block and the synthetic-data defaults."""

from __future__ import annotations

import ml_collections

from mdiff_jax.config import get_base_config


def pretrain_config() -> ml_collections.ConfigDict:
    """The base config plus the data source, training and evaluation blocks of ``experiments.pretrain``."""
    c = get_base_config()
    c.data.dir = ""  # a directory or list file of scene npz files; empty: synthetic scenes in <workdir>/data
    c.data.eval_dir = ""  # held-out scenes; empty: the last data.num_eval files of data.dir, or synthetic
    c.data.num_synthetic = 2000  # scenes generated when data.dir is empty
    c.data.num_eval = 200  # held-out scenes for the final open-loop ADE
    c.data.skip_bad = False  # True: skip (and report) unreadable or malformed scene files instead of stopping
    c.data.prefetch = 4
    c.data.num_workers = 2

    c.train = ml_collections.ConfigDict()
    c.train.batch_size = 2048  # global batch, split over all local devices
    c.train.num_steps = 244_000
    c.train.learning_rate = 5e-4
    c.train.weight_decay = 0.01
    c.train.grad_clip_norm = 5.0
    c.train.warmup_epochs = 5
    c.train.ema_decay = 0.999
    c.train.augment = True  # the reference's current-state perturbation (StatePerturbation)
    c.train.augment_prob = 0.5
    c.train.dropout = True  # dropout / drop-path at the model config's rates
    c.train.log_every = 50
    c.train.checkpoint_every = 1000
    c.train.keep_checkpoints = 3
    c.train.async_checkpoints = True
    return c
