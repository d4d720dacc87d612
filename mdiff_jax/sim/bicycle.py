"""Kinematic bicycle with actuator lag (closed_loop_metrics.md §5; ``motion_model/kinematic_bicycle.py``)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from mdiff_jax.constants import DT, EGO_REAR_AXLE_TO_CENTER, EGO_WHEELBASE, MIN_SPEED_FOR_STEERING, wrap_angle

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
        return self.accel + EGO_REAR_AXLE_TO_CENTER * (self.yaw_rate ** 2 + self.yaw_accel)


def from_log(ego_rows: jnp.ndarray) -> EgoState:
    """§3 initial state from three logged rows (x, y, heading, vx, vy, ax, ay) around the current step [..., 3, 7].

    v = |(vx, vy)| and a = the longitudinal acceleration of the middle row. [dev] nuPlan starts with steering and yaw
    rate 0; here the yaw rate is the log's centred heading difference and the steering the one that turns at it, as
    the planner's ``ego_current_state`` reads them in training (below 0.2 m/s both are 0). A car that starts
    mid-curve with straight wheels drifts up to 1 m off an arc before the tracker catches it (BUILD_NOTES, Closed
    loop), and the log replay leaves the road on curves it never left.
    """
    row = ego_rows[..., 1, :]
    x, y, h, vx, vy, ax, ay = (row[..., i] for i in range(7))
    accel = ax * jnp.cos(h) + ay * jnp.sin(h)
    speed = jnp.hypot(vx, vy)
    yaw_rate = wrap_angle(ego_rows[..., 2, 2] - ego_rows[..., 0, 2]) / (2 * DT)
    moving = speed >= MIN_SPEED_FOR_STEERING
    yaw_rate = jnp.where(moving, yaw_rate, 0.0)
    steering = jnp.clip(jnp.arctan(yaw_rate * EGO_WHEELBASE / jnp.maximum(speed, 1e-6)), -MAX_STEERING, MAX_STEERING)
    z = jnp.zeros_like(x)
    return EgoState(x, y, h, speed, accel, steering, speed * jnp.tan(steering) / EGO_WHEELBASE, z)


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
