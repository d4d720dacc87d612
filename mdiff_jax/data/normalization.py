"""Observation and state normalisation (reference ``normalization.json`` and ``utils/normalizer.py``).

v~ = (v - mean) / std per channel, except that rows whose channels are all zero stay zero: padding remains
recognisable after normalisation, so validity masks are computed on normalised tensors as "all channels == 0".
Booleans pass through unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

_D = 20.0  # every length and speed is scaled by 20 m (m/s); x is also shifted by 10 m

OBSERVATION_STATS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "ego_current_state": ((10.0,) + (0.0,) * 9, (_D, _D, 1, 1, _D, _D, _D, _D, 1, 1)),
    "neighbor_agents_past": ((10.0,) + (0.0,) * 10, (_D, _D, 1, 1, _D, _D, _D, _D, 1, 1, 1)),
    "static_objects": ((10.0,) + (0.0,) * 9, (_D, _D, 1, 1, _D, _D, 1, 1, 1, 1)),
    "lanes": ((10.0,) + (0.0,) * 11, (_D,) * 8 + (1, 1, 1, 1)),
    "route_lanes": ((10.0,) + (0.0,) * 11, (_D,) * 8 + (1, 1, 1, 1)),
    "lanes_speed_limit": ((0.0,), (_D,)),
    "route_lanes_speed_limit": ((0.0,), (_D,)),
}
# Future trajectories as the diffusion model sees them: x, y, cos h, sin h (StateNormalizer).
STATE_MEAN = (10.0, 0.0, 0.0, 0.0)
STATE_STD = (_D, _D, 1.0, 1.0)


def _xp(x):
    return np if isinstance(x, np.ndarray) else jnp


def _normalize(x, mean, std):
    xp = _xp(x)
    mean, std = xp.asarray(mean, x.dtype), xp.asarray(std, x.dtype)
    padding = xp.all(x == 0, axis=-1, keepdims=True)
    return xp.where(padding, xp.zeros_like(x), (x - mean) / std)


def _denormalize(x, mean, std):
    xp = _xp(x)
    mean, std = xp.asarray(mean, x.dtype), xp.asarray(std, x.dtype)
    padding = xp.all(x == 0, axis=-1, keepdims=True)
    return xp.where(padding, xp.zeros_like(x), x * std + mean)


def normalize_observation(scene: Mapping) -> dict:
    """Normalises every observation key present in ``scene``; other keys are copied unchanged."""
    return {k: _normalize(v, *OBSERVATION_STATS[k]) if k in OBSERVATION_STATS else v for k, v in scene.items()}


def denormalize_observation(scene: Mapping) -> dict:
    """Inverse of :func:`normalize_observation` (exact for rows that were not all zero)."""
    return {k: _denormalize(v, *OBSERVATION_STATS[k]) if k in OBSERVATION_STATS else v for k, v in scene.items()}


def normalize_state(x):
    """StateNormalizer: trajectories [..., 4] in (x, y, cos, sin), metres -> model space.

    Unlike the observation normaliser, the reference's StateNormalizer has no padding rule: every row is shifted
    and scaled, and the loss zeroes invalid entries itself afterwards.
    """
    xp = _xp(x)
    return (x - xp.asarray(STATE_MEAN, x.dtype)) / xp.asarray(STATE_STD, x.dtype)


def denormalize_state(x):
    """Inverse StateNormalizer: model space -> metres (x, y, cos, sin)."""
    xp = _xp(x)
    return x * xp.asarray(STATE_STD, x.dtype) + xp.asarray(STATE_MEAN, x.dtype)
