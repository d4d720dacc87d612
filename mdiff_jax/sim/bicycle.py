"""Kinematic bicycle with actuator lag (closed_loop_metrics.md §5; ``motion_model/kinematic_bicycle.py``)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from mdiff_jax.sim.geometry import EGO_REAR_TO_CENTER, EGO_WHEELBASE, wrap_angle

MAX_STEERING = jnp.pi / 3
ACCEL_TIME_CONSTANT = 0.2
STEERING_TIME_CONSTANT = 0.05


class EgoState(NamedTuple):
    """§3 ego state (rear axle): pose, speed v, longitudinal accel a, steering delta, yaw rate w, yaw accel."""

    x: jnp.ndarray
    y: jnp.ndarray
    heading: jnp.ndarray
    speed: jnp.ndarray
    accel: jnp.ndarray
    steering: jnp.ndarray
    yaw_rate: jnp.ndarray
    yaw_accel: jnp.ndarray

    @property
    def pose(self):
        return jnp.stack([self.x, self.y, self.heading], -1)

    def center_accel_lon(self):
        """§5 centre-acceleration quirk: a + d (w^2 + dw/dt)."""
        return self.accel + EGO_REAR_TO_CENTER * (self.yaw_rate ** 2 + self.yaw_accel)


def from_log(ego_row: jnp.ndarray) -> EgoState:
    """§3 initial state from a logged row (x, y, heading, vx, vy, ax, ay): v = |(vx, vy)|, a = longitudinal accel."""
    x, y, h, vx, vy, ax, ay = (ego_row[..., i] for i in range(7))
    accel = ax * jnp.cos(h) + ay * jnp.sin(h)
    z = jnp.zeros_like(x)
    return EgoState(x, y, h, jnp.hypot(vx, vy), accel, z, z, z)


def step(state: EgoState, accel_cmd, steer_rate_cmd, dt: float = 0.1) -> EgoState:
    """§5: first-order lags (gains dt/(dt+tau)), then forward Euler on the current v, heading and steering."""
    a_f = state.accel + dt / (dt + ACCEL_TIME_CONSTANT) * (accel_cmd - state.accel)
    ideal = state.steering + dt * steer_rate_cmd
    target = state.steering + dt / (dt + STEERING_TIME_CONSTANT) * (ideal - state.steering)
    steer_rate = (target - state.steering) / dt
    x = state.x + state.speed * jnp.cos(state.heading) * dt
    y = state.y + state.speed * jnp.sin(state.heading) * dt
    heading = wrap_angle(state.heading + state.speed * jnp.tan(state.steering) / EGO_WHEELBASE * dt)
    speed = state.speed + a_f * dt
    steering = jnp.clip(state.steering + steer_rate * dt, -MAX_STEERING, MAX_STEERING)
    yaw_rate = speed * jnp.tan(steering) / EGO_WHEELBASE
    yaw_accel = (yaw_rate - state.yaw_rate) / dt
    return EgoState(x, y, heading, speed, a_f, steering, yaw_rate, yaw_accel)
