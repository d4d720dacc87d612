"""The pre-training optimiser (reference ``train_predictor.py``): AdamW, global-norm clipping, per-epoch warm-up, EMA."""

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


def make_optimizer(train_config, steps_per_epoch: int) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """Clip the global norm, then AdamW with weight decay on every parameter (PyTorch's default, no exclusions)."""
    schedule = warmup_then_constant(train_config.learning_rate, steps_per_epoch, train_config.warmup_epochs)
    tx = optax.chain(
        optax.clip_by_global_norm(train_config.grad_clip_norm),
        optax.adamw(schedule, b1=0.9, b2=0.999, eps=1e-8, weight_decay=train_config.weight_decay),
    )
    return tx, schedule


def ema_update(ema_params, params, decay: float):
    """timm ``ModelEma``: ema <- decay * ema + (1 - decay) * params, every step, no warm-up."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema_params, params)
