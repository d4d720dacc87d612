"""Driver styles: the mixture the expert ego (and the surrounding traffic) is drawn from.

Every vehicle is driven by an Intelligent Driver Model (IDM) with a first-order acceleration lag and a jerk limit,
plus curve-speed and lane-change habits. A style fixes the distribution of those parameters:

=========  ==========  ==========================================================================================
style      share       character
=========  ==========  ==========================================================================================
ordinary   70 %        about the limit, 1.5 s headway, moderate acceleration
hurried    10 %        ~1.18x the limit, short headway, brisk acceleration and braking, runs late yellows
cautious   10 %        ~0.82x the limit, long headway, gentle acceleration, stops for early yellows
smooth     10 %        about the limit, gentle acceleration and braking, slow-acting (low-jerk) control
=========  ==========  ==========================================================================================

The mixture is dominated by ordinary drivers on purpose: imitation learning on it recovers the average driver, while
the hurried / cautious / smooth tails (the paper's aggressive / conservative / comfortable strategies) are rare.
"""

from __future__ import annotations

import enum

import numpy as np


class Style(enum.IntEnum):
    """``meta_style`` values."""

    ORDINARY = 0
    HURRIED = 1
    CAUTIOUS = 2
    SMOOTH = 3


STYLE_NAMES = tuple(s.name.lower() for s in Style)
STYLE_PROBABILITIES = np.array([0.7, 0.1, 0.1, 0.1])

# Parameter name -> per style (mean, std, low, high) of a clipped normal. Units: ratio (desired speed / limit), s,
# m, m/s^2, s (acceleration lag), m/s^3, m/s^2 (lateral), m/s^2, s, fraction of the desired speed, m/s.
PARAMETERS = {
    "desired_speed_ratio": ((1.0, 0.05, 0.9, 1.1), (1.18, 0.05, 1.08, 1.3), (0.82, 0.04, 0.72, 0.9), (0.97, 0.04, 0.9, 1.04)),
    "time_headway": ((1.5, 0.2, 1.1, 2.0), (0.9, 0.12, 0.6, 1.15), (2.4, 0.25, 1.9, 3.0), (1.8, 0.2, 1.4, 2.3)),
    "min_gap": ((2.0, 0.3, 1.5, 3.0), (1.5, 0.2, 1.0, 2.0), (3.0, 0.3, 2.5, 4.0), (2.5, 0.3, 2.0, 3.2)),
    "max_accel": ((1.4, 0.2, 1.0, 1.9), (2.4, 0.25, 1.9, 3.0), (0.9, 0.12, 0.7, 1.2), (1.0, 0.12, 0.8, 1.3)),
    "comfortable_decel": ((2.0, 0.25, 1.5, 2.6), (3.0, 0.3, 2.5, 3.6), (1.5, 0.15, 1.2, 1.9), (1.4, 0.15, 1.1, 1.7)),
    "accel_time_constant": ((0.35, 0.05, 0.25, 0.5), (0.2, 0.03, 0.15, 0.28), (0.45, 0.05, 0.35, 0.6), (0.9, 0.1, 0.7, 1.1)),
    "max_jerk": ((3.0, 0.4, 2.0, 4.0), (6.0, 0.8, 4.5, 8.0), (2.0, 0.25, 1.5, 2.5), (1.2, 0.15, 0.9, 1.5)),
    "lateral_accel": ((2.0, 0.2, 1.6, 2.4), (3.0, 0.3, 2.5, 3.5), (1.4, 0.15, 1.1, 1.7), (1.4, 0.15, 1.1, 1.7)),
    "yellow_stop_decel": ((3.0, 0.3, 2.5, 3.5), (2.0, 0.25, 1.5, 2.5), (4.0, 0.3, 3.5, 4.5), (3.0, 0.3, 2.5, 3.5)),
    "lane_change_time": ((3.5, 0.3, 3.0, 4.2), (2.6, 0.2, 2.2, 3.0), (4.5, 0.3, 4.0, 5.2), (4.5, 0.3, 4.0, 5.2)),
    "speed_wander": ((0.03, 0.01, 0.01, 0.05), (0.04, 0.01, 0.02, 0.06), (0.02, 0.005, 0.01, 0.03), (0.0, 0.0, 0.0, 0.0)),
    "overtake_speed_gain": ((3.0, 0.5, 2.0, 4.0), (1.5, 0.3, 1.0, 2.0), (6.0, 0.5, 5.0, 7.0), (4.0, 0.5, 3.0, 5.0)),
}
PARAMETER_NAMES = tuple(PARAMETERS)


def sample_styles(rng: np.random.Generator, count: int, style: int | None = None) -> tuple[np.ndarray, dict]:
    """Draws ``count`` drivers from the mixture (or all of one style).

    Returns:
      (style ids [count] int32, {parameter name: [count] float64}).
    """
    styles = np.full(count, style) if style is not None else rng.choice(len(Style), size=count, p=STYLE_PROBABILITIES)
    table = np.array([PARAMETERS[name] for name in PARAMETER_NAMES])  # [P, styles, 4]
    mean, std, lo, hi = (table[:, styles, i] for i in range(4))  # each [P, count]
    values = np.clip(mean + std * rng.standard_normal(mean.shape), lo, hi)
    return styles.astype(np.int32), dict(zip(PARAMETER_NAMES, values))
