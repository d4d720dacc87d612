"""State augmentation of raw scene batches: the reference's ``StatePerturbation``, as a pure JAX function.

Reference: ``diffusion_planner/utils/data_augmentation.py`` (class ``StatePerturbation`` with its helpers
``vector_transform`` and ``heading_transform``), applied in ``train_epoch.py`` to the raw (un-normalised) tensors
before the future headings become (cos, sin) and before ``ObservationNormalizer``.

Per scene of a batch it does:

1. **Decide.** The scene is perturbed when a uniform draw on [0, 1) is ``>= prob`` and the ego's current
   longitudinal speed satisfies ``not |vx| < min_speed``. So ``prob=1.0`` never fires and ``prob=0.0`` fires in
   every scene that is fast enough.
2. **Perturb the current state.** Uniform noise on [low, high] is added to [x, y, yaw, vx, vy, ax, ay, steering,
   yaw rate], whose clean values are (0, 0, 0) for the pose (the scene is ego-centric) and
   ``ego_current_state[4:10]`` for the rest. Then vx is clipped to ``>= 0``, the yaw rate to
   ``+-yaw_rate_limit``, and the steering angle is recomputed as ``atan(yaw_rate * wheel_base / |vx|)`` (clipped
   to +-2pi/3), with steering and yaw rate both zero where ``|vx| < 0.2``.
3. **Re-plan the first 2 s.** The first ``num_refine`` (20) points of the ego future, times 0.1 .. 2.0 s, are
   replaced by samples of a quintic polynomial in x(t) and y(t) over [0, (num_refine + 1) * dt] = [0, 2.1 s]. At
   t = 0 it has the perturbed position, speed ``|(vx, vy)|`` and acceleration magnitude ``|(ax, ay)|`` along the
   direction from the perturbed position to future point ``num_refine // 2`` (10), turning at the perturbed yaw
   rate. At t = 2.1 s it meets future point ``num_refine`` (20) with the ground truth's heading there, and the
   speed, acceleration magnitude and yaw rate of its backward finite differences. Headings of the new points are
   the directions of successive steps (the first from the perturbed position). Points 20.. are kept.
4. **Re-centre.** The whole scene is moved into the frame of the perturbed pose: positions are translated and
   rotated, direction-like channels (cos/sin, velocities, accelerations, lane direction vectors and boundary
   offsets) only rotated, headings shifted by the yaw and wrapped to (-pi, pi]. As in the reference, rows that
   were padding are zeroed again afterwards: a neighbour-past row whose channels 0..5 are all zero, a
   neighbour-future step whose x and y are zero, a lane / route-lane point whose channels 0..7 are all zero, and
   a static object whose channels are all zero.

Scenes that do not fire are returned bit-identical (the reference runs them through an identity re-centring,
which can only zero rows the masks call padding and wrap headings into (-pi, pi]).

Everything is vectorised over the batch (``jnp.where`` selects per scene), so the function runs under ``jax.jit``
and inside a jitted training step.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.constants import wrap_angle  # the floor modulo of the reference's normalize_angle

Array = jax.Array

# Half-ranges of the uniform noise on [x, y, yaw, vx, vy, ax, ay, steering angle, yaw rate] (reference defaults).
DEFAULT_LOW = (0.0, -0.75, -0.35, -1.0, -0.5, -0.2, -0.1, 0.0, 0.0)
DEFAULT_HIGH = (0.0, 0.75, 0.35, 1.0, 0.5, 0.2, 0.1, 0.0, 0.0)
NUM_REFINE = 20  # ego-future points replaced by the quintic (2 s at 10 Hz)
TIME_INTERVAL = 0.1  # s between future points
PACIFICA_WHEEL_BASE = 3.089  # m, nuPlan ``get_pacifica_parameters().wheel_base``
YAW_RATE_LIMIT = 0.85  # rad/s
STEERING_MIN_SPEED = 0.2  # m/s; below it steering and yaw rate are zero (as in the data processing)
STEERING_LIMIT = 2.0 * math.pi / 3.0

# Keys the re-centring touches. For each: the channel pairs that are positions (translated and rotated), the pairs
# that are directions (only rotated), the channel holding a heading angle (or None), and how many leading channels
# must all be zero for a row to count as padding (None: the key has no padding rows).
_GEOMETRY = {
    "neighbor_agents_past": ((0,), (2, 4), None, 6),
    "neighbor_agents_future": ((0,), (), 2, 2),
    "static_objects": ((0,), (2,), None, 10),
    "lanes": ((0,), (2, 4, 6), None, 8),
    "route_lanes": ((0,), (2, 4, 6), None, 8),
    "ego_agent_future": ((0,), (), 2, None),
}


def _per_scene(v: Array, ndim: int) -> Array:
    """Reshapes a (B,) array to broadcast against an array of ``ndim`` dimensions with a leading batch axis."""
    return v.reshape(v.shape + (1,) * (ndim - 1))


def draw_perturbation(rng: Array, batch_size: int, *, low: Sequence[float] = DEFAULT_LOW,
                      high: Sequence[float] = DEFAULT_HIGH, dtype=jnp.float32) -> tuple[Array, Array]:
    """Draws the random numbers of one augmentation call.

    Args:
        rng: A JAX PRNG key.
        batch_size: Number of scenes B.
        low: Lower bounds of the uniform noise on [x, y, yaw, vx, vy, ax, ay, steering, yaw rate] (9 floats).
        high: Upper bounds of that noise (9 floats).
        dtype: Floating dtype of the results.

    Returns:
        ``(fire_draw, noise)``: a (B,) uniform draw on [0, 1) compared with ``prob``, and the (B, 9) noise, uniform
        on [low, high] per channel.
    """
    fire_key, noise_key = jax.random.split(rng)
    fire_draw = jax.random.uniform(fire_key, (batch_size,), dtype)
    low = jnp.asarray(low, dtype)
    high = jnp.asarray(high, dtype)
    noise = low + (high - low) * jax.random.uniform(noise_key, (batch_size, low.shape[0]), dtype)
    return fire_draw, noise


def perturb_ego_state(ego_current_state: Array, noise: Array, *, wheel_base: float = PACIFICA_WHEEL_BASE,
                      yaw_rate_limit: float = YAW_RATE_LIMIT) -> Array:
    """The perturbed current ego state, in the original (un-perturbed) ego frame.

    Args:
        ego_current_state: (B, 10) raw states x, y, cos h, sin h, vx, vy, ax, ay, steering, yaw rate, with the pose
            (0, 0, 1, 0).
        noise: (B, 9) noise on [x, y, yaw, vx, vy, ax, ay, steering, yaw rate].
        wheel_base: Wheel base in metres, for the steering angle.
        yaw_rate_limit: The perturbed yaw rate is clipped to +-this (rad/s).

    Returns:
        (B, 10) state: (x, y) = noise, (cos, sin) of the yaw noise, perturbed vx (clipped >= 0), vy, ax, ay, the
        steering angle recomputed from the clipped yaw rate, and that yaw rate (both zero where |vx| < 0.2).
        Channels beyond 10 are copied.
    """
    s = ego_current_state
    dtype = s.dtype
    noise = noise.astype(dtype)
    vx = jnp.maximum(s[:, 4] + noise[:, 3], 0.0)
    vy = s[:, 5] + noise[:, 4]
    ax = s[:, 6] + noise[:, 5]
    ay = s[:, 7] + noise[:, 6]
    yaw_rate = jnp.clip(s[:, 9] + noise[:, 8], -yaw_rate_limit, yaw_rate_limit)
    moving = jnp.abs(vx) >= STEERING_MIN_SPEED
    safe_speed = jnp.where(moving, jnp.abs(vx), 1.0)
    steering = jnp.clip(jnp.arctan(yaw_rate * wheel_base / safe_speed), -STEERING_LIMIT, STEERING_LIMIT)
    zero = jnp.zeros_like(vx)
    state = jnp.stack([
        noise[:, 0], noise[:, 1], jnp.cos(noise[:, 2]), jnp.sin(noise[:, 2]), vx, vy, ax, ay,
        jnp.where(moving, steering, zero), jnp.where(moving, yaw_rate, zero),
    ], axis=-1).astype(dtype)
    return jnp.concatenate([state, s[:, 10:]], axis=-1)


@functools.lru_cache(maxsize=None)
def _quintic_tables(num_refine: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The inverse boundary matrix (6, 6) and the monomials t^k (num_refine, 6) at t = dt .. num_refine * dt."""
    T = (num_refine + 1) * dt
    boundary = np.array([
        [1, 0, 0, 0, 0, 0],
        [0, 1, 0, 0, 0, 0],
        [0, 0, 2, 0, 0, 0],
        [1, T, T**2, T**3, T**4, T**5],
        [0, 1, 2 * T, 3 * T**2, 4 * T**3, 5 * T**4],
        [0, 0, 2, 6 * T, 12 * T**2, 20 * T**3],
    ], dtype=np.float64)
    t = dt * np.arange(1, num_refine + 1, dtype=np.float64)
    return np.linalg.inv(boundary), t[:, None] ** np.arange(6)[None, :]


def quintic_refine(state: Array, ego_future: Array, *, num_refine: int = NUM_REFINE,
                   dt: float = TIME_INTERVAL) -> Array:
    """Replaces the first ``num_refine`` ego-future points with a quintic from ``state`` to point ``num_refine``.

    Args:
        state: (B, >=10) ego states (x, y, cos, sin, vx, vy, ax, ay, steering, yaw rate) in the frame of
            ``ego_future``, the polynomial's start at t = 0.
        ego_future: (B, F, 3) ego future x, y, heading at t = dt, 2 dt, ..., with F > ``num_refine``.
        num_refine: Number of leading points replaced (static).
        dt: Time between future points in seconds.

    Returns:
        (B, F, 3): the quintic's samples at t = dt .. num_refine * dt (headings from successive steps), then the
        input's points ``num_refine`` onward unchanged.
    """
    dtype = ego_future.dtype
    P = num_refine
    if ego_future.shape[1] <= P:
        raise ValueError(f"ego future has {ego_future.shape[1]} points; the quintic needs more than {P}")
    inv_boundary, monomials = (jnp.asarray(m, dtype) for m in _quintic_tables(P, float(dt)))

    x0, y0 = state[:, 0], state[:, 1]
    mid = ego_future[:, P // 2]
    theta0 = jnp.arctan2(mid[:, 1] - y0, mid[:, 0] - x0)
    v0 = jnp.linalg.norm(state[:, 4:6], axis=-1)
    a0 = jnp.linalg.norm(state[:, 6:8], axis=-1)
    omega0 = state[:, 9]

    end, before, before2 = ego_future[:, P], ego_future[:, P - 1], ego_future[:, P - 2]
    xT, yT, thetaT = end[:, 0], end[:, 1], end[:, 2]
    vT = jnp.linalg.norm(end[:, :2] - before[:, :2], axis=-1) / dt
    aT = jnp.linalg.norm(end[:, :2] - 2.0 * before[:, :2] + before2[:, :2], axis=-1) / dt**2
    omegaT = wrap_angle(end[:, 2] - before[:, 2]) / dt

    c0, s0, cT, sT = jnp.cos(theta0), jnp.sin(theta0), jnp.cos(thetaT), jnp.sin(thetaT)
    bx = jnp.stack([x0, v0 * c0, a0 * c0 - v0 * s0 * omega0, xT, vT * cT, aT * cT - vT * sT * omegaT], axis=-1)
    by = jnp.stack([y0, v0 * s0, a0 * s0 + v0 * c0 * omega0, yT, vT * sT, aT * sT + vT * cT * omegaT], axis=-1)

    # Tiny contractions written as broadcast sums: exact float32 on every backend (no TF32 / bf16 matmul passes).
    def evaluate(b):
        coeffs = jnp.sum(inv_boundary[None] * b[:, None, :], axis=-1)  # (B, 6)
        return jnp.sum(monomials[None] * coeffs[:, None, :], axis=-1)  # (B, P)

    traj_x, traj_y = evaluate(bx), evaluate(by)
    prev_x = jnp.concatenate([x0[:, None], traj_x[:, :-1]], axis=1)
    prev_y = jnp.concatenate([y0[:, None], traj_y[:, :-1]], axis=1)
    heading = jnp.arctan2(traj_y - prev_y, traj_x - prev_x)
    refined = jnp.stack([traj_x, traj_y, heading], axis=-1).astype(dtype)
    return jnp.concatenate([refined, ego_future[:, P:]], axis=1)


def _recenter(x: Array, spec, center: Array, cos: Array, sin: Array) -> Array:
    """Moves one (B, ..., C) feature array into the frame at ``center`` (B, 2) with heading (cos, sin) (B,)."""
    positions, directions, heading_channel, padding_channels = spec
    c, s = _per_scene(cos, x.ndim - 1), _per_scene(sin, x.ndim - 1)
    cx, cy = _per_scene(center[:, 0], x.ndim - 1), _per_scene(center[:, 1], x.ndim - 1)
    out = x
    for i in positions + directions:
        u, v = x[..., i], x[..., i + 1]
        if i in positions:
            u, v = u - cx, v - cy
        out = out.at[..., i].set(c * u + s * v).at[..., i + 1].set(c * v - s * u)
    if heading_channel is not None:
        h = x[..., heading_channel]
        ch, sh = jnp.cos(h), jnp.sin(h)
        out = out.at[..., heading_channel].set(jnp.arctan2(c * sh - s * ch, c * ch + s * sh))
    if padding_channels is not None:
        padding = jnp.all(x[..., :padding_channels] == 0, axis=-1, keepdims=True)
        out = jnp.where(padding, jnp.zeros_like(out), out)
    return out


def apply_state_perturbation(batch: Mapping[str, Array], fire: Array, noise: Array, *,
                             wheel_base: float = PACIFICA_WHEEL_BASE, yaw_rate_limit: float = YAW_RATE_LIMIT,
                             num_refine: int = NUM_REFINE, dt: float = TIME_INTERVAL) -> dict:
    """Applies steps 2-4 of the augmentation (see the module docstring) with a given decision and noise.

    Args:
        batch: Raw scenes with a leading batch axis; needs ``ego_current_state`` (B, 10) and ``ego_agent_future``
            (B, F, 3). ``neighbor_agents_past``, ``neighbor_agents_future``, ``static_objects``, ``lanes`` and
            ``route_lanes`` are re-centred when present; every other key is passed through as it is.
        fire: (B,) bool, the scenes to perturb.
        noise: (B, 9) noise on [x, y, yaw, vx, vy, ax, ay, steering, yaw rate].
        wheel_base: Wheel base in metres (steering from yaw rate).
        yaw_rate_limit: Clip of the perturbed yaw rate (rad/s).
        num_refine: Ego-future points replaced by the quintic (static).
        dt: Time between future points in seconds.

    Returns:
        A new dict with the same keys, shapes and dtypes; scenes where ``fire`` is False are bit-identical.
    """
    ego = jnp.asarray(batch["ego_current_state"])
    state = perturb_ego_state(ego, noise, wheel_base=wheel_base, yaw_rate_limit=yaw_rate_limit)
    center, cos, sin = state[:, :2], state[:, 2], state[:, 3]
    fire = jnp.asarray(fire, bool)

    new = {}
    # The ego state in its own new frame: the pose is the frame's origin, so it is written exactly.
    c, s = cos[:, None], sin[:, None]
    pose = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0, 0.0], ego.dtype), (ego.shape[0], 4))
    vel, acc = state[:, 4:6], state[:, 6:8]
    vel = jnp.concatenate([c * vel[:, :1] + s * vel[:, 1:], c * vel[:, 1:] - s * vel[:, :1]], axis=-1)
    acc = jnp.concatenate([c * acc[:, :1] + s * acc[:, 1:], c * acc[:, 1:] - s * acc[:, :1]], axis=-1)
    new["ego_current_state"] = jnp.concatenate([pose, vel, acc, state[:, 8:]], axis=-1).astype(ego.dtype)

    future = jnp.asarray(batch["ego_agent_future"])
    future = quintic_refine(state, future, num_refine=num_refine, dt=dt)
    new["ego_agent_future"] = _recenter(future, _GEOMETRY["ego_agent_future"], center, cos, sin)
    for key, spec in _GEOMETRY.items():
        if key != "ego_agent_future" and key in batch:
            new[key] = _recenter(jnp.asarray(batch[key]), spec, center, cos, sin)

    out = dict(batch)
    for key, value in new.items():
        original = jnp.asarray(batch[key])
        out[key] = jnp.where(_per_scene(fire, original.ndim), value.astype(original.dtype), original)
    return out


@functools.partial(jax.jit, static_argnames=("low", "high", "wheel_base", "yaw_rate_limit", "num_refine", "dt"))
def _perturb(rng, geometry, prob, min_speed, *, low, high, wheel_base, yaw_rate_limit, num_refine, dt):
    ego = geometry["ego_current_state"]
    fire_draw, noise = draw_perturbation(rng, ego.shape[0], low=low, high=high, dtype=ego.dtype)
    fire = (fire_draw >= prob) & ~(jnp.abs(ego[:, 4]) < min_speed)
    return apply_state_perturbation(geometry, fire, noise, wheel_base=wheel_base, yaw_rate_limit=yaw_rate_limit,
                                    num_refine=num_refine, dt=dt)


def perturb_current_state(rng: Array, batch: Mapping[str, Array], *, prob: float | Array = 0.5,
                          min_speed: float | Array = 2.0, low: Sequence[float] = DEFAULT_LOW,
                          high: Sequence[float] = DEFAULT_HIGH, wheel_base: float = PACIFICA_WHEEL_BASE,
                          yaw_rate_limit: float = YAW_RATE_LIMIT, num_refine: int = NUM_REFINE,
                          dt: float = TIME_INTERVAL) -> dict:
    """The reference ``StatePerturbation`` over a batch of raw scenes (steps 1-4 of the module docstring).

    Pure and jittable: the work is a jitted function of the geometric keys (which also inlines into an enclosing
    ``jax.jit``); other keys, including non-array ones such as ``token``, are passed through untouched.

    Args:
        rng: A JAX PRNG key; equal keys give equal outputs.
        batch: Raw (un-normalised) scenes with a leading batch axis B, keyed as in :mod:`mdiff_jax.data.scene`;
            ``ego_current_state`` and ``ego_agent_future`` are required, with more than ``num_refine`` future
            points.
        prob: A scene fires when its uniform [0, 1) draw is ``>= prob`` (reference ``augment_prob``): 1.0 never
            fires, 0.0 always (given the speed). May be a traced scalar.
        min_speed: Scenes with ``|vx| < min_speed`` (m/s, current ego state) never fire. May be traced.
        low: Lower bounds of the uniform noise on [x, y, yaw, vx, vy, ax, ay, steering, yaw rate] (9 Python floats).
        high: Upper bounds of that noise (9 Python floats).
        wheel_base: Wheel base in metres (nuPlan Pacifica).
        yaw_rate_limit: Clip of the perturbed yaw rate (rad/s).
        num_refine: Ego-future points replaced by the quintic.
        dt: Time between future points in seconds.

    Returns:
        A new dict with the same keys, shapes and dtypes as ``batch``; un-fired scenes are bit-identical.
    """
    geometry = {k: batch[k] for k in ("ego_current_state", *_GEOMETRY) if k in batch}
    new = _perturb(rng, geometry, prob, min_speed, low=tuple(float(v) for v in low),
                   high=tuple(float(v) for v in high), wheel_base=float(wheel_base),
                   yaw_rate_limit=float(yaw_rate_limit), num_refine=int(num_refine), dt=float(dt))
    return {**batch, **new}
