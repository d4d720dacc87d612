"""The pre-training optimiser (reference ``train_predictor.py``): AdamW, global-norm clipping, per-epoch warm-up
(then constant, or a cosine decay), EMA."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax


def warmup_then_constant(base_lr: float, steps_per_epoch: int, warmup_epochs: int, start_factor: float = 0.1):
    """The reference schedule (``utils/lr_schedule.py``, misnamed CosineAnnealingWarmUpRestarts: there is no cosine).

    ``LinearLR(start_factor, total_iters=warmup_epochs - 1)`` stepped once per epoch, then constant: with 5 warm-up
    epochs the factors are 0.1, 0.325, 0.55, 0.775, 1.0, 1.0, ... The factor changes only at epoch boundaries.
    """
    ramp_epochs = max(warmup_epochs - 1, 1)

    def schedule(step):
        epoch = jnp.asarray(step) // max(steps_per_epoch, 1)
        fraction = jnp.minimum(epoch / ramp_epochs, 1.0)
        return base_lr * (start_factor + (1.0 - start_factor) * fraction)

    if warmup_epochs <= 1:
        return optax.constant_schedule(base_lr)
    return schedule


def warmup_then_cosine(base_lr: float, steps_per_epoch: int, warmup_epochs: int, total_steps: int,
                       final_fraction: float = 0.0):
    """The reference's per-epoch warm-up, then a cosine decay from ``base_lr`` to ``final_fraction * base_lr`` at
    ``total_steps``. [dev] The reference holds the rate constant over its many epochs; a short run that ends at a
    constant 1e-3 ends wherever its last few hundred noisy steps left it."""
    warmup = warmup_then_constant(base_lr, steps_per_epoch, warmup_epochs)
    start = max(warmup_epochs - 1, 0) * max(steps_per_epoch, 1)
    span = max(total_steps - start, 1)

    def schedule(step):
        progress = jnp.clip((jnp.asarray(step, jnp.float32) - start) / span, 0.0, 1.0)
        cosine = final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
        return jnp.where(jnp.asarray(step) < start, warmup(step), base_lr * cosine)

    return schedule


LR_SCHEDULES = ("constant", "cosine")


def make_optimizer(train_config, steps_per_epoch: int) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Clip the global norm, then AdamW with weight decay on every parameter (PyTorch's default, no exclusions).

    ``train_config.lr_schedule``: 'constant' after the warm-up (the reference) or 'cosine' to
    ``train_config.lr_final_fraction`` of the rate at ``num_steps`` (:func:`warmup_then_cosine`).
    """
    kind = train_config.get("lr_schedule", "constant")
    if kind not in LR_SCHEDULES:
        raise ValueError(f"train.lr_schedule must be one of {LR_SCHEDULES}, got {kind!r}")
    if kind == "cosine":
        schedule = warmup_then_cosine(train_config.learning_rate, steps_per_epoch, train_config.warmup_epochs,
                                      train_config.num_steps, float(train_config.get("lr_final_fraction", 0.0)))
    else:
        schedule = warmup_then_constant(train_config.learning_rate, steps_per_epoch, train_config.warmup_epochs)
    tx = optax.chain(
        optax.clip_by_global_norm(train_config.grad_clip_norm),
        optax.adamw(schedule, b1=0.9, b2=0.999, eps=1e-8, weight_decay=train_config.weight_decay),
    )
    return tx, schedule


def ema_update(ema_params, params, decay: float):
    """timm ``ModelEma``: ema <- decay * ema + (1 - decay) * params, every step, no warm-up."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema_params, params)
