"""Driving-style rewards for GRPO (paper §3.4): named metrics, validity masks and per-strategy weightings.

A reward is a weighted sum of named metrics (waymax ``LinearCombinationReward`` style)::

    reward(tau) = sum_name weight[name] * where(valid[name], value[name], fill[name])

Every metric is a pure function of ONE ego plan ``[F, 4]`` (x, y, cos h, sin h) in metres at ``dt`` = 0.1 s, in
the scene's ego frame (rear axle at the origin, x forward), and ONE raw (un-normalised) scene without a batch axis
(``mdiff_jax.data.scene`` layout); vmap it over trajectories and scenes. Weights are validated against
:data:`TERMS`: an unknown name raises, naming it and listing the known ones.

Metrics (value, valid; ``fill`` replaces the value where it is undefined):

==========================  ======  ==============================================================================
name                        unit    definition
==========================  ======  ==============================================================================
``velocity``                m/s     mean over the F steps of the speed ``|p_k - p_{k-1}| / dt``, p_0 = current pose
``acceleration``            m/s^2   mean ``|(v_k - v_{k-1}) / dt|``, v_0 = ``|(vx, vy)|`` of ``ego_current_state``
``jerk``                    m/s^3   mean ``|(a_k - a_{k-1}) / dt|`` over the plan's own accelerations (F - 1 values)
``lateral_acceleration`` *  m/s^2   mean ``|v_k * yaw_rate_k|``, yaw rate from the plan's heading differences
``following_distance``      m       mean over steps of the bumper-to-bumper gap to the lead, capped at
                                    ``max_following_distance`` (D); invalid (fill D) when no step has a lead
``collision`` *             0 / 1   1 if the ego box overlaps a neighbour or static-object box at any step
``off_road`` *              0..1    fraction of steps with an ego box corner outside every lane (within the map
                                    crop's coverage; see *Drivable corridor*)
``speeding`` *              m/s     mean ``max(v_k - limit_k, 0)``; limit of the nearest lane with a known limit;
                                    invalid (fill 0) when no lane has one
==========================  ======  ==============================================================================

Marked *: not named by the paper, which lists "average velocity, average acceleration, average jerk, and average
following distance" and says safety constraints are preserved without giving their form: lateral acceleration and
the penalty form of the safety costs (collision, off-road, speeding as negative reward terms) are this port's. The
``paper`` design (:func:`strategy_weights`) uses the four named terms only.

Geometry (:class:`RewardSettings`): the ego box is 2.297 m x 5.176 m, its centre 1.461 m ahead of the rear axle
along the plan's heading. Neighbours: pose at step k from ``neighbor_agents_future[:, k]`` (x, y, heading; all-zero
= absent), width / length from the current frame of ``neighbor_agents_past`` (channels 6, 7); the future is the
logged (non-reactive) one. Static objects: ``static_objects`` channels 0..5 (x, y, cos, sin, width, length).
Overlap is the separating-axis test on the two oriented boxes.

*Lead vehicle* at step k: any present neighbour (every agent type) whose centre, in the ego box frame at step k, lies
ahead (longitudinal offset > 0) and within ``lane_half_width`` (1.75 m) laterally, with a gap
``lon - ego_length/2 - length/2`` below D; the nearest such one. The lane is approximated by the ego's own heading
(no map matching); a cut-in counts once its centre is within the half-width.

*Drivable corridor*: a point is on road when it lies within some lane, i.e. its distance to the lane's centreline
polyline (``lanes`` channels 0, 1; segments between consecutive non-padding points) is less than that lane's
half-width on its side: ``|left-centre offset|`` (channels 4, 5) or ``|right-centre offset|`` (channels 6, 7),
interpolated along the segment, plus ``drivable_margin`` (default: the closed-loop drivable-area tolerance
``mdiff_jax.sim.geometry.DRIVABLE_TOLERANCE``, 0.3 m, so a corner counts as off road when it is at least that far
outside every lane, as in ``mdiff_jax.sim.metrics.drivable_area_compliance``). Scenes without lanes give
``off_road`` invalid (fill 0).

*Map coverage*: the ``lanes`` of a scene are a crop (the lanes within ``map_radius`` = 100 m of the ego, nearest
first, at most ``lane_num`` of them), so nothing is known about the road beyond it: only corners inside the crop's
coverage disc are judged. The disc is centred on the ego origin with radius ``map_radius``, or, when every lane slot
is used (the crop may have dropped farther lanes), the distance of the farthest kept lane from the origin (all lanes
nearer than it are in the set). Before this rule a fast expert that drove past the 100 m crop was "off road" in 14-32 %
of synthetic scenes (BUILD_NOTES, open-loop evaluation).

Strategy weights (``mdiff_jax.rl.config.reward_config``; scale: advantages are group-normalised, so only each
weight times the within-group spread of its metric matters). Safety terms are constraints in both designs: a
collision (-10) outweighs any style gain reachable within a group (it is worth 10 m/s of mean speed), a fully
off-road plan costs -5 (each 10 % of off-road steps 0.5), and speeding costs 2 per m/s of excess, more than
``velocity`` pays (at most 1), so above the limit the net marginal reward of speed is negative.

* ``explicit`` (style terms dominate, the appendix ablation's "explicit rewards": strong biases that align
  quickly and cost general quality):

  - aggressive: velocity +1, acceleration +0.2, following_distance -0.05 (10 m closer = +0.5);
  - conservative: velocity -1, acceleration -0.3, following_distance +0.1;
  - comfortable: acceleration -1, lateral_acceleration -1, jerk -0.2;
  - each + collision -10, off_road -5, speeding -2.

* ``implicit`` (one high-weight style term on top of general safety, smoothness and efficiency; the ablation's
  "implicit rewards": stable quality, weaker separation). General part: collision -10, off_road -5, speeding -2,
  jerk -0.05, acceleration -0.1, lateral_acceleration -0.1, velocity +0.1; then aggressive sets velocity +1,
  conservative adds following_distance +0.2, comfortable sets jerk -0.5.

* ``paper`` (the paper's form): the ``explicit`` weights of the four named terms, no other term (no safety
  penalty, no lateral acceleration): aggressive velocity +1, acceleration +0.2, following_distance -0.05;
  conservative velocity -1, acceleration -0.3, following_distance +0.1; comfortable acceleration -1, jerk -0.2.

``base`` gets the general part in every design (it is not fine-tuned by default). The paper gives no values; these
are this port's choices.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping, NamedTuple

import chex
import jax.numpy as jnp

from mdiff_jax.constants import DT, EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from mdiff_jax.sim.geometry import DRIVABLE_TOLERANCE

Array = jnp.ndarray

_TINY = 1e-12
# Weight tables of ``config.grpo.rewards`` (``mdiff_jax.rl.config.reward_config``).
DESIGNS = ("explicit", "implicit", "paper")


@dataclasses.dataclass(frozen=True)
class RewardSettings:
    """Static constants of the reward metrics (hashable, so a jit static argument).

    Attributes:
        dt: time between plan waypoints, s.
        ego_width: ego box width, m.
        ego_length: ego box length, m.
        rear_axle_to_center: distance from the rear axle (the plan's reference point) to the box centre, m.
        lane_half_width: lateral band of the lead-vehicle test, m.
        max_following_distance: gap cap D and lead-search range, m.
        drivable_margin: slack added to every lane half-width in the off-road test, m (the closed-loop
            drivable-area tolerance).
        map_radius: radius of the scene's lane crop around the ego (the data's query radius), m; corners beyond the
            lane set's coverage are not judged off road.
    """

    dt: float = DT
    ego_width: float = EGO_WIDTH
    ego_length: float = EGO_LENGTH
    rear_axle_to_center: float = EGO_REAR_AXLE_TO_CENTER
    lane_half_width: float = 1.75
    max_following_distance: float = 50.0
    drivable_margin: float = DRIVABLE_TOLERANCE
    map_radius: float = 100.0

    @classmethod
    def from_config(cls, rewards_config) -> "RewardSettings":
        """From ``config.grpo.rewards`` (every field of this class is read by name; missing ones keep defaults)."""
        fields = {f.name: float(rewards_config[f.name]) for f in dataclasses.fields(cls) if f.name in rewards_config}
        return cls(**fields)


class MetricResult(NamedTuple):
    """A metric value and whether it is defined (waymax ``MetricResult``): both scalars per trajectory."""

    value: Array
    valid: Array


MetricFn = Callable[[Array, Mapping[str, Array], RewardSettings], MetricResult]


class Term(NamedTuple):
    """A registered reward term: the metric and the value the weighted sum uses where it is invalid."""

    fn: MetricFn
    fill: Callable[[RewardSettings], float]
    unit: str


# ----------------------------------------------------------------------------------------------------------------
# Geometry helpers (single trajectory, single scene)
# ----------------------------------------------------------------------------------------------------------------


def _norm(v: Array) -> Array:
    """Euclidean norm over the last axis, with a finite gradient at 0."""
    sq = jnp.sum(v * v, axis=-1)
    safe = jnp.where(sq > _TINY, sq, 1.0)
    return jnp.where(sq > _TINY, jnp.sqrt(safe), 0.0)


def _present(x: Array) -> Array:
    """True where a raw row is not padding (padding rows are all zero)."""
    return jnp.any(x != 0, axis=-1)


def _unit_heading(plan: Array) -> Array:
    """[F, 2] unit (cos h, sin h) of the plan (the network's (cos, sin) need not be unit length)."""
    cs = plan[:, 2:4]
    n = _norm(cs)[:, None]
    return jnp.where(n > 0, cs / jnp.where(n > 0, n, 1.0), jnp.array([1.0, 0.0], cs.dtype))


def kinematics(plan: Array, scene: Mapping[str, Array], s: RewardSettings) -> dict[str, Array]:
    """Speed [F], longitudinal acceleration [F], jerk [F - 1], yaw rate [F] by finite differences from the current
    state (``ego_current_state``: x, y, cos, sin, vx, vy)."""
    ego = jnp.asarray(scene["ego_current_state"], plan.dtype)
    positions = jnp.concatenate([ego[None, :2], plan[:, :2]], axis=0)
    speed = _norm(positions[1:] - positions[:-1]) / s.dt
    speeds = jnp.concatenate([_norm(ego[4:6])[None], speed])
    accel = (speeds[1:] - speeds[:-1]) / s.dt
    jerk = (accel[1:] - accel[:-1]) / s.dt
    headings = jnp.concatenate([jnp.arctan2(ego[3], ego[2])[None], jnp.arctan2(plan[:, 3], plan[:, 2])])
    dh = headings[1:] - headings[:-1]
    yaw_rate = jnp.arctan2(jnp.sin(dh), jnp.cos(dh)) / s.dt
    return {"speed": speed, "accel": accel, "jerk": jerk, "yaw_rate": yaw_rate}


def _ego_boxes(plan: Array, s: RewardSettings) -> tuple[Array, Array]:
    """Ego box centres [F, 2] and unit headings [F, 2]."""
    u = _unit_heading(plan)
    return plan[:, :2] + s.rear_axle_to_center * u, u


def _perp(u: Array) -> Array:
    return jnp.stack([-u[..., 1], u[..., 0]], axis=-1)


def boxes_overlap(c1: Array, u1: Array, half1: Array, c2: Array, u2: Array, half2: Array) -> Array:
    """Separating-axis test of two oriented rectangles (broadcasting over leading axes).

    The four candidate axes are each box's length and width directions. Projected on box 1's axes, box 2's radius
    is h_len |cos a| + h_wid |sin a| (and swapped for the width axis), a the relative heading, and vice versa; so
    the test needs only cos a = u1.u2 and sin a = u1 x u2. Computed component-wise: on CPU, XLA is several times
    faster without a trailing axis of size 2.

    Args:
        c1, c2: [..., 2] centres.
        u1, u2: [..., 2] unit heading (length axis) vectors.
        half1, half2: [..., 2] (half length, half width).

    Returns:
        [...] bool, True where the boxes overlap (touching counts as overlap).
    """
    dx, dy = c2[..., 0] - c1[..., 0], c2[..., 1] - c1[..., 1]
    u1x, u1y, u2x, u2y = u1[..., 0], u1[..., 1], u2[..., 0], u2[..., 1]
    len1, wid1, len2, wid2 = half1[..., 0], half1[..., 1], half2[..., 0], half2[..., 1]
    cos_a = jnp.abs(u1x * u2x + u1y * u2y)
    sin_a = jnp.abs(u1x * u2y - u1y * u2x)
    return ((jnp.abs(dx * u1x + dy * u1y) <= len1 + len2 * cos_a + wid2 * sin_a)
            & (jnp.abs(dy * u1x - dx * u1y) <= wid1 + len2 * sin_a + wid2 * cos_a)
            & (jnp.abs(dx * u2x + dy * u2y) <= len2 + len1 * cos_a + wid1 * sin_a)
            & (jnp.abs(dy * u2x - dx * u2y) <= wid2 + len1 * sin_a + wid1 * cos_a))


def _neighbor_states(scene: Mapping[str, Array], dtype) -> tuple[Array, Array, Array, Array]:
    """Neighbour centres [N, F, 2], unit headings [N, F, 2], (length, width) [N, 2] and presence [N, F]."""
    future = jnp.asarray(scene["neighbor_agents_future"], dtype)
    current = jnp.asarray(scene["neighbor_agents_past"], dtype)[:, -1]
    present = _present(future) & _present(current)[:, None]
    heading = future[..., 2]
    u = jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
    size = jnp.stack([current[:, 7], current[:, 6]], axis=-1)
    return future[..., :2], u, size, present


def _lane_segments(scene: Mapping[str, Array], dtype) -> dict[str, Array]:
    """Centreline segments [L, V - 1] of every lane: start point, direction, endpoint half-widths, validity.

    Stored component-wise (no trailing axis of size 2): on CPU, XLA is an order of magnitude faster on the
    [points, lanes, segments] broadcasts this way.
    """
    lanes = jnp.asarray(scene["lanes"], dtype)
    point_ok = _present(lanes[..., :8])
    x, y = lanes[..., 0], lanes[..., 1]
    left, right = _norm(lanes[..., 4:6]), _norm(lanes[..., 6:8])
    dx, dy = x[:, 1:] - x[:, :-1], y[:, 1:] - y[:, :-1]
    return {
        "ax": x[:, :-1], "ay": y[:, :-1], "dx": dx, "dy": dy,
        "inv_len2": 1.0 / jnp.maximum(dx * dx + dy * dy, _TINY),
        "left_a": left[:, :-1], "left_b": left[:, 1:], "right_a": right[:, :-1], "right_b": right[:, 1:],
        "valid": point_ok[:, :-1] & point_ok[:, 1:],
    }


def _segment_query(points: Array, seg: dict[str, Array]) -> tuple[Array, Array]:
    """Squared distance from points [M, 2] to every segment [M, L, V - 1], and the lane half-width there on the
    point's side (left / right boundary offset, interpolated along the segment)."""
    qx = points[:, 0, None, None] - seg["ax"]
    qy = points[:, 1, None, None] - seg["ay"]
    u = jnp.clip((qx * seg["dx"] + qy * seg["dy"]) * seg["inv_len2"], 0.0, 1.0)
    ex, ey = qx - u * seg["dx"], qy - u * seg["dy"]
    on_left = seg["dx"] * qy - seg["dy"] * qx >= 0
    half_a = jnp.where(on_left, seg["left_a"], seg["right_a"])
    half_b = jnp.where(on_left, seg["left_b"], seg["right_b"])
    return ex * ex + ey * ey, half_a + u * (half_b - half_a)


# ----------------------------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------------------------


def _always(value: Array) -> MetricResult:
    return MetricResult(value, jnp.ones((), bool))


def velocity(plan, scene, s: RewardSettings) -> MetricResult:
    """Average speed, m/s."""
    return _always(jnp.mean(kinematics(plan, scene, s)["speed"]))


def acceleration(plan, scene, s: RewardSettings) -> MetricResult:
    """Average absolute longitudinal acceleration (speed derivative), m/s^2."""
    return _always(jnp.mean(jnp.abs(kinematics(plan, scene, s)["accel"])))


def jerk(plan, scene, s: RewardSettings) -> MetricResult:
    """Average absolute longitudinal jerk, m/s^3 (F - 1 values: derivative of the plan's own accelerations)."""
    return _always(jnp.mean(jnp.abs(kinematics(plan, scene, s)["jerk"])))


def lateral_acceleration(plan, scene, s: RewardSettings) -> MetricResult:
    """Average absolute lateral acceleration speed x yaw rate, m/s^2."""
    kin = kinematics(plan, scene, s)
    return _always(jnp.mean(jnp.abs(kin["speed"] * kin["yaw_rate"])))


def following_distance(plan, scene, s: RewardSettings) -> MetricResult:
    """Average bumper-to-bumper gap to the in-lane lead, capped at D (see the module docstring)."""
    centre, u = _ego_boxes(plan, s)
    n_centre, _, n_size, present = _neighbor_states(scene, plan.dtype)
    dx, dy = n_centre[..., 0] - centre[None, :, 0], n_centre[..., 1] - centre[None, :, 1]  # component-wise: faster
    lon = dx * u[None, :, 0] + dy * u[None, :, 1]
    lat = dy * u[None, :, 0] - dx * u[None, :, 1]
    gap = lon - 0.5 * s.ego_length - 0.5 * n_size[:, None, 0]
    lead = present & (lon > 0) & (jnp.abs(lat) < s.lane_half_width) & (gap < s.max_following_distance)
    step_gap = jnp.min(jnp.where(lead, jnp.maximum(gap, 0.0), s.max_following_distance), axis=0)
    return MetricResult(jnp.mean(step_gap), jnp.any(lead))


def collision(plan, scene, s: RewardSettings) -> MetricResult:
    """1.0 if the ego box overlaps any neighbour (at the same step) or static object (any step), else 0.0."""
    centre, u = _ego_boxes(plan, s)
    ego_half = jnp.array([0.5 * s.ego_length, 0.5 * s.ego_width], plan.dtype)
    n_centre, n_u, n_size, present = _neighbor_states(scene, plan.dtype)
    hit_agents = present & boxes_overlap(centre[None], u[None], ego_half, n_centre, n_u, 0.5 * n_size[:, None])
    static = jnp.asarray(scene["static_objects"], plan.dtype)
    s_u = static[:, 2:4] / jnp.maximum(_norm(static[:, 2:4]), _TINY)[:, None]
    s_half = 0.5 * jnp.stack([static[:, 5], static[:, 4]], -1)
    hit_static = _present(static)[:, None] & boxes_overlap(
        centre[None], u[None], ego_half, static[:, None, :2], s_u[:, None], s_half[:, None])
    return _always((jnp.any(hit_agents) | jnp.any(hit_static)).astype(plan.dtype))


def _box_corners(centre: Array, u: Array, s: RewardSettings) -> Array:
    """[F, 4, 2] ego box corners."""
    v = _perp(u)
    signs = jnp.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], centre.dtype)
    offsets = (signs[:, 0, None, None] * 0.5 * s.ego_length * u[None]
               + signs[:, 1, None, None] * 0.5 * s.ego_width * v[None])
    return jnp.swapaxes(centre[None] + offsets, 0, 1)


def _map_coverage_radius(seg: dict[str, Array], s: RewardSettings) -> Array:
    """Radius of the disc around the ego origin within which the scene's lane set is complete (see *Map coverage*).

    ``map_radius``; when every lane row holds a lane, the crop may have dropped lanes beyond its farthest one, so the
    radius shrinks to that lane's distance from the origin (the nearest point of its centreline segments).
    """
    dist2, _ = _segment_query(jnp.zeros((1, 2), seg["ax"].dtype), seg)
    lane_dist = jnp.sqrt(jnp.min(jnp.where(seg["valid"], dist2[0], jnp.inf), axis=1))  # [L], inf for empty rows
    present = jnp.any(seg["valid"], axis=1)
    farthest = jnp.max(jnp.where(present, lane_dist, 0.0))
    return jnp.where(jnp.all(present), jnp.minimum(farthest, s.map_radius), s.map_radius)


def off_road(plan, scene, s: RewardSettings) -> MetricResult:
    """Fraction of steps at which some ego box corner inside the map's coverage lies at least ``drivable_margin``
    outside every lane (0..1); see *Drivable corridor* and *Map coverage*."""
    centre, u = _ego_boxes(plan, s)
    corners = _box_corners(centre, u, s).reshape(-1, 2)
    seg = _lane_segments(scene, plan.dtype)
    dist2, half = _segment_query(corners, seg)
    limit = half + s.drivable_margin
    inside = jnp.any(seg["valid"][None] & (dist2 < limit * limit), axis=(1, 2))
    judged = jnp.sum(corners * corners, axis=-1) <= jnp.square(_map_coverage_radius(seg, s))
    step_off = jnp.any((judged & ~inside).reshape(plan.shape[0], 4), axis=1)
    return MetricResult(jnp.mean(step_off.astype(plan.dtype)), jnp.any(seg["valid"]))


def speeding(plan, scene, s: RewardSettings) -> MetricResult:
    """Mean speed excess over the limit of the nearest lane (to the box centre) with a known limit, m/s."""
    centre, _ = _ego_boxes(plan, s)
    seg = _lane_segments(scene, plan.dtype)
    dist2, _ = _segment_query(centre, seg)
    has_limit = jnp.asarray(scene["lanes_has_speed_limit"], bool)[:, 0] & jnp.any(seg["valid"], axis=1)
    lane_dist = jnp.min(jnp.where(seg["valid"][None], dist2, jnp.inf), axis=2)
    nearest = jnp.argmin(jnp.where(has_limit[None], lane_dist, jnp.inf), axis=1)
    limit = jnp.asarray(scene["lanes_speed_limit"], plan.dtype)[:, 0][nearest]
    excess = jnp.maximum(kinematics(plan, scene, s)["speed"] - limit, 0.0)
    valid = jnp.any(has_limit)
    return MetricResult(jnp.where(valid, jnp.mean(excess), 0.0), valid)


def _zero(_: RewardSettings) -> float:
    return 0.0


TERMS: dict[str, Term] = {
    "velocity": Term(velocity, _zero, "m/s"),
    "acceleration": Term(acceleration, _zero, "m/s^2"),
    "jerk": Term(jerk, _zero, "m/s^3"),
    "lateral_acceleration": Term(lateral_acceleration, _zero, "m/s^2"),
    "following_distance": Term(following_distance, lambda s: s.max_following_distance, "m"),
    "collision": Term(collision, _zero, "0/1"),
    "off_road": Term(off_road, _zero, "fraction"),
    "speeding": Term(speeding, _zero, "m/s"),
}


# ----------------------------------------------------------------------------------------------------------------
# Weighted rewards
# ----------------------------------------------------------------------------------------------------------------


def validate_weights(weights: Mapping[str, float]) -> dict[str, float]:
    """Checks term names against :data:`TERMS` and returns a plain {name: float} dict.

    Raises:
        ValueError: naming every unknown term and listing the registered ones.
    """
    weights = {str(k): float(v) for k, v in dict(weights).items()}
    unknown = sorted(set(weights) - set(TERMS))
    if unknown:
        raise ValueError(f"unknown reward term(s) {unknown}; registered terms: {sorted(TERMS)}")
    if not weights:
        raise ValueError("a reward needs at least one weighted term")
    return weights


def evaluate_terms(plan: Array, scene: Mapping[str, Array], names, settings: RewardSettings = RewardSettings()
                   ) -> dict[str, MetricResult]:
    """The named metrics of one plan; invalid values are replaced by each term's fill.

    Args:
        plan: [F, 4] ego plan (x, y, cos h, sin h), metres.
        scene: one raw scene (no batch axis).
        names: term names (validated).
        settings: metric constants.

    Returns:
        {name: MetricResult(value, valid)} with scalar entries.
    """
    chex.assert_shape(plan, (None, 4))
    out = {}
    for name in validate_weights({n: 1.0 for n in names}):
        term = TERMS[name]
        result = term.fn(plan, scene, settings)
        out[name] = MetricResult(jnp.where(result.valid, result.value, term.fill(settings)), result.valid)
    return out


def weighted_reward(plan: Array, scene: Mapping[str, Array], weights: Mapping[str, float],
                    settings: RewardSettings = RewardSettings()) -> tuple[Array, dict[str, MetricResult]]:
    """``sum_name w * value`` (after fills) and the per-term results; pure and vmappable."""
    weights = validate_weights(weights)
    terms = evaluate_terms(plan, scene, tuple(weights), settings)
    reward = sum(w * terms[name].value for name, w in weights.items())
    return jnp.asarray(reward, plan.dtype), terms


def strategy_weights(rewards_config, strategy: str) -> dict[str, float]:
    """The validated weights of ``strategy`` under ``rewards_config.design`` (one of :data:`DESIGNS`).

    Raises:
        ValueError: unknown design, a strategy without weights, or unknown term names.
    """
    design = str(rewards_config.design)
    if design not in DESIGNS or design not in rewards_config:
        raise ValueError(f"rewards.design must be one of {DESIGNS} (with its weight table), got {design!r}")
    table = rewards_config[design]
    if strategy not in table:
        raise ValueError(f"no {design} reward weights for strategy {strategy!r}; configured: {sorted(table)}")
    return validate_weights(table[strategy])


def make_reward_fn(rewards_config, strategy: str) -> Callable[[Array, Mapping[str, Array]],
                                                               tuple[Array, dict[str, MetricResult]]]:
    """``reward_fn(plan [F, 4], scene) -> (reward, terms)`` for one strategy, validated now (not at trace time)."""
    weights = strategy_weights(rewards_config, strategy)
    settings = RewardSettings.from_config(rewards_config)

    def reward_fn(plan, scene):
        return weighted_reward(plan, scene, weights, settings)

    return reward_fn
