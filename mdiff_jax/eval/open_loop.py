"""Open-loop evaluation: plans on held-out scenes compared with the expert's logged future."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.data.loader import SceneDataset, read_batch
from mdiff_jax.planner import plan


def constant_velocity_plan(ego_current_state: jax.Array, future_len: int, dt: float = 0.1) -> jax.Array:
    """The constant-velocity baseline: [B, future_len, 2] positions v * k * dt from the current (vx, vy)."""
    steps = dt * jnp.arange(1, future_len + 1, dtype=jnp.float32)
    return ego_current_state[:, None, 4:6] * steps[None, :, None]


def displacement_errors(predicted_xy: jax.Array, expert_xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-scene (ADE, FDE): mean and final Euclidean distance over the horizon, [B] each."""
    distance = jnp.linalg.norm(predicted_xy - expert_xy, axis=-1)
    return distance.mean(axis=-1), distance[:, -1]


def ego_ade(config, params, dataset: SceneDataset, batch_size: int = 16, seed: int = 0,
            strategy_id: int = 0) -> dict[str, float]:
    """Mean ego ADE (metres) of the model's plan and of the constant-velocity baseline over ``dataset``.

    Scenes are taken in file order; a final partial batch is evaluated too. The initial noise of batch ``i`` is
    ``fold_in(key(seed), i)``, so the figure is reproducible.
    """
    planner = jax.jit(functools.partial(plan, config=config))
    model_ade, cv_ade = [], []
    for start in range(0, len(dataset), batch_size):
        batch = read_batch(dataset, range(start, min(start + batch_size, len(dataset))))
        trajectories = planner(params, batch, jnp.int32(strategy_id),
                               jax.random.fold_in(jax.random.key(seed), start // batch_size))
        expert = jnp.asarray(batch["ego_agent_future"][..., :2])
        model_ade.append(np.asarray(displacement_errors(trajectories[:, 0, :, :2], expert)[0]))
        cv = constant_velocity_plan(jnp.asarray(batch["ego_current_state"]), config.data.future_len)
        cv_ade.append(np.asarray(displacement_errors(cv, expert)[0]))
    return {"model": float(np.concatenate(model_ade).mean()),
            "constant_velocity": float(np.concatenate(cv_ade).mean()),
            "num_scenes": len(dataset)}
