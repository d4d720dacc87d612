"""Pieces shared by the experiment configs: the training block and the synthetic-data defaults."""

from __future__ import annotations

import ml_collections

from mdiff_jax.config import get_base_config


def pretrain_config() -> ml_collections.ConfigDict:
    """The base config plus the data source, training and evaluation blocks of ``experiments.pretrain``."""
    c = get_base_config()
    c.data.dir = ""  # a directory or list file of scene npz files; empty: synthetic scenes in <workdir>/data
    c.data.eval_dir = ""  # held-out scenes; empty: the last data.num_eval files of data.dir, or synthetic
    c.data.num_synthetic = 2000  # simulated worlds generated when data.dir is empty ...
    c.data.synthetic_windows = 1  # ... each giving this many training scenes along its drive (generator.to_scenes)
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
    c.train.lr_schedule = "constant"  # the reference; 'cosine': decay to lr_final_fraction x the rate by num_steps
    c.train.lr_final_fraction = 0.0
    c.train.ema_decay = 0.999
    # Diffusion times of the x0 loss: 'uniform' in t (the reference) or 'log_snr', uniform in half log-SNR
    # (mdiff_jax.diffusion.loss.sample_t_and_noise).
    c.train.time_sampling = "uniform"
    c.train.augment = True  # the reference's current-state perturbation (StatePerturbation)
    c.train.augment_prob = 0.5
    c.train.dropout = True  # dropout / drop-path at the model config's rates
    c.train.log_every = 50
    # XLA:CPU's YNNPACK fusions for the train step (mdiff_jax.xla_options): XLA's default set is fastest at the paper's size
    c.train.ynn_fusion = "xla_default"
    c.train.checkpoint_every = 1000
    c.train.keep_checkpoints = 3
    c.train.async_checkpoints = True
    return c


def grpo_experiment_config() -> ml_collections.ConfigDict:
    """The blocks of ``experiments.grpo`` (``mdiff_jax.training.grpo_run``); the model, data layout and diffusion
    settings come from the ``--init`` run. A ``model`` / ``diffusion`` field added here must equal the init's."""
    from mdiff_jax.rl.config import grpo_config

    c = ml_collections.ConfigDict()
    c.strategy = "all"  # a head, comma-separated heads (trained in that order), or 'all': every head but base
    c.seed = 0  # rollout noise: strategy s uses fold_in(key(seed), strategy id)
    c.init_from = "ema_params"  # the tree of the init checkpoint GRPO starts from: 'ema_params' | 'params'
    c.data = ml_collections.ConfigDict()
    c.data.dir = ""  # empty: the init run's scenes (data.dir, or its synthetic scenes)
    c.data.eval_dir = ""
    c.grpo = grpo_config()
    c.train = ml_collections.ConfigDict()
    c.train.batch_size = 8  # scenes per step; each is a group of grpo.group_size rollouts
    c.train.num_steps = 1000  # per strategy
    c.train.log_every = 10
    c.train.checkpoint_every = 100
    c.train.keep_checkpoints = 3
    c.train.async_checkpoints = True
    c.eval = ml_collections.ConfigDict()
    c.eval.num_scenes = 200  # the first held-out scenes (file order), before and after each strategy
    c.eval.batch_size = 16
    c.eval.seed = 0  # planner noise (the same for before and after)
    c.eval.sde_samples = 4  # stochastic rollouts per scene for reward_sde_before / _after (0: skip)
    c.selection = ml_collections.ConfigDict()
    c.selection.every = 0  # > 0: score the EMA head on validation scenes every this many steps; keep the best
    c.selection.validation_scenes = 64  # the last training scenes, left out of GRPO's batches while selecting
    return c
