"""One definition of what data, simulation and rewards share: the ego vehicle, the log's clock, angle wrapping.

The ego is nuPlan's Chrysler Pacifica (``get_pacifica_parameters``); its reference point is the rear axle.
"""

from __future__ import annotations

import math

import numpy as np

EGO_WIDTH = 2.297  # m
EGO_LENGTH = 5.176  # m
EGO_REAR_AXLE_TO_CENTER = 1.461  # m, rear axle -> box centre
EGO_WHEELBASE = 3.089  # m

DT = 0.1  # s per log step (10 Hz, as nuPlan and the reference data)

# The reference's clips on the derived entries of ``ego_current_state`` (reference_architecture.md §8): below
# MIN_SPEED_FOR_STEERING the steering angle is not derived from the yaw rate.
STEERING_LIMIT = 2 * math.pi / 3  # rad
YAW_RATE_LIMIT = 0.95  # rad/s
MIN_SPEED_FOR_STEERING = 0.2  # m/s


def wrap_angle(angle):
    """Wraps angles to [-pi, pi) with a floor modulo; numpy in, numpy out; jax in, jax out."""
    if isinstance(angle, (list, tuple)):
        angle = np.asarray(angle)
    return (angle + math.pi) % (2 * math.pi) - math.pi
