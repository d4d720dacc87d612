"""Closed-loop driving in highway-env (the ``highway-env`` package, with gymnasium): the planner drives the ego.

An optional extra: ``pip install -e '.[highway]'``. Importing this module without it raises an ImportError that says
so; nothing else in ``mdiff_jax`` imports it.

Per episode (:func:`run_episode`): every 0.1 s the simulator state is recorded into a ring buffer of the last
``time_len`` frames (:class:`TrafficHistory`); every :data:`REPLAN_STEPS` steps (0.5 s) the planner's input tensors
are built from it (:meth:`HighwayAdapter.observe`, the layout of :mod:`mdiff_jax.data.scene`), one strategy head plans,
and until the next plan :class:`PurePursuit` tracks the ego plan with the env's continuous action (acceleration,
steering angle). The choices, each documented where it is made:

* **Rates.** The env is made with ``policy_frequency = 10`` (one action per planner step of 0.1 s) and
  ``simulation_frequency = 20`` (two physics steps per action; highway-env's default 15 Hz is no multiple of 10 Hz,
  and with a non-multiple its step advances the clock by 1 / policy_frequency but simulates only
  ``simulation_frequency // policy_frequency`` physics steps).
* **Frame.** highway-env's world frame is screen coordinates: y points down, so a driver's left is -y (its
  ``LANE_LEFT`` goes to lower lane ids, which lie at lower y). The adapter mirrors it (``y -> -y``,
  ``heading -> -heading``) into a right-handed frame where left is +y, so the planner sees right-hand traffic as in
  its training data, and negates the steering command on the way back. The ego frame is then the reference's: origin
  at the ego's rear axle, x forward, y left.
* **Ego geometry.** highway-env's ``Vehicle`` is a kinematic bicycle about the box centre with both axles at the box
  ends (``LENGTH`` = 5 m, lr = lf = 2.5 m, slip angle ``beta = atan(tan(delta) / 2)``), so its rear axle, the point
  whose velocity is along the heading, is ``LENGTH / 2`` behind the centre, and pure pursuit steers it with a
  wheelbase of ``LENGTH``. (nuPlan's Pacifica, for which the planner was trained, has its axle 1.461 m behind the
  centre; the planner only sees the axle's pose.)
* **Neighbours.** The road's vehicles, box centres, nearest to the ego's axle first, all typed "vehicle" (highway-env
  has no pedestrians or cyclists); width and length from each vehicle. Obstacles (``road.objects`` of type
  ``Obstacle``) are static objects of type "generic". Frames before an agent's first record (at the episode start
  that is every agent's whole past) are extrapolated backwards at its first recorded velocity: highway-env spawns
  traffic at speed, and the reference's rule (copy the nearest state) would show every car standing still with a
  velocity of 25 m/s. Gaps after the first record copy the previous frame.
* **Lanes.** Every lane of the road network (``StraightLane``, ``CircularLane``, ``SineLane``, any ``AbstractLane``)
  is cut into pieces of about :data:`SEGMENT_LENGTH` (35 m, like the synthetic scenes' 25-45 m lane segments; a
  highway-v0 lane is 10 km long, which 20 points cannot describe), fixed per lane so that a piece does not slide as
  the ego moves. Each piece is sampled at ``lane_len`` (``route_len``) points equally spaced in the lane's
  longitudinal coordinate s: centre ``lane.position(s, 0)``, boundaries ``lane.position(s, -+width_at(s) / 2)``
  (which side is left is decided geometrically, so the lateral sign convention of a lane class does not matter).
  Pieces with a point within 100 m, nearest first; speed limits from ``lane.speed_limit``; traffic lights unknown
  (highway-env has none).
* **Route.** The ego's current lane (``vehicle.lane_index``, the lane nearest its pose and heading) and its
  successors (``network.next_lane``, following ``vehicle.route`` where the ego has one, else the continuation nearest
  the lane's end) until 100 m past the ego are covered; their pieces within 100 m, nearest first.
* **Tracking.** Speeds along the plan from the LQR tracker's regularised least-squares fit
  (:func:`mdiff_jax.sim.tracker.velocity_profile`, the only part of nuPlan's LQR that fits: its lateral model assumes
  nuPlan's wheelbase and a steering-rate actuator, while highway-env takes a steering angle); acceleration = the
  profile's acceleration plus :data:`SPEED_GAIN` times the speed error, steering by pure pursuit on the plan's
  rear-axle path with a lookahead of max(:data:`MIN_LOOKAHEAD`, :data:`LOOKAHEAD_TIME` x speed). Both are clipped to
  the action ranges (5 m/s^2, pi / 4 rad); the ego is never commanded backwards.
* **Metrics** (:func:`summarize`, over episodes, each a fixed seed): ``collision_rate`` (episodes in which the ego
  crashed), ``offroad_rate`` (episodes in which the ego's centre left its lane's surface at some step, highway-env's
  ``on_road``), ``mean_speed`` (m/s, the mean over episodes of the per-episode mean speed), ``progress_m`` (metres
  along the road: the per-step displacement projected on the ego lane's direction, summed per episode, averaged),
  ``mean_abs_jerk`` (m/s^3, the mean |d^2 v / dt^2| of the speed at 0.1 s, per episode, averaged).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence

import numpy as np

try:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-v0 and the other envs with gymnasium)
    from highway_env.vehicle.objects import Obstacle
except ImportError as error:  # pragma: no cover - exercised by the test that hides the package
    raise ImportError(
        "mdiff_jax.sim.highway needs the optional highway-env extra (highway-env and gymnasium), which is not "
        f"installed ({error}). Install it with: pip install -e '.[highway]'"
    ) from error

import jax
import jax.numpy as jnp

from mdiff_jax.constants import DT, wrap_angle
from mdiff_jax.sim import observation, tracker
POLICY_FREQUENCY = 10  # Hz: one action per planner step
SIMULATION_FREQUENCY = 20  # Hz: two physics steps per action
REPLAN_STEPS = 5  # a new plan every 0.5 s
QUERY_RADIUS = 100.0  # m, as the reference
SEGMENT_LENGTH = 35.0  # m, lanes are cut into pieces of about this length
LONG_LANE = 1000.0  # m: lanes longer than this are only cut around the ego (a highway-v0 lane is 10 km)
UNKNOWN_LIGHT = 3  # one-hot index of "unknown" in green / yellow / red / unknown
VEHICLE_TYPE = 0  # one-hot index of "vehicle" in vehicle / pedestrian / bicycle
GENERIC_OBJECT = 3  # one-hot index of "generic object" in czone_sign / barrier / traffic_cone / generic
MIN_LOOKAHEAD = 5.0  # m
LOOKAHEAD_TIME = 0.8  # s
SPEED_GAIN = 2.0  # 1/s: acceleration per m/s of speed error
METRIC_KEYS = ("collision_rate", "offroad_rate", "mean_speed", "progress_m", "mean_abs_jerk")


def env_config(overrides: Mapping | None = None) -> dict:
    """The highway-env config this adapter needs (continuous action, 10 Hz policy, 20 Hz physics) plus ``overrides``.

    Raises:
      ValueError: the overrides change the action type or make the rates incompatible with 0.1 s steps.
    """
    config = {"action": {"type": "ContinuousAction"}, "policy_frequency": POLICY_FREQUENCY,
              "simulation_frequency": SIMULATION_FREQUENCY}
    config.update(dict(overrides or {}))
    if config["action"].get("type") != "ContinuousAction":
        raise ValueError(f"the planner drives with highway-env's ContinuousAction, not {config['action']}")
    if config["policy_frequency"] != POLICY_FREQUENCY or config["simulation_frequency"] % POLICY_FREQUENCY:
        raise ValueError(f"policy_frequency must be {POLICY_FREQUENCY} Hz and simulation_frequency a multiple of it, "
                         f"got {config['policy_frequency']} and {config['simulation_frequency']}")
    return config


def make_env(name: str = "highway-v0", overrides: Mapping | None = None):
    """``gymnasium.make(name)`` with :func:`env_config`. Tested: highway-v0, highway-fast-v0, exit-v0,
    intersection-v0, racetrack-v0 (merge-v0, roundabout-v0, two-way-v0 and u-turn-v0 fail inside highway-env 1.12
    with a continuous action)."""
    return gym.make(name, config=env_config(overrides))


# ----------------------------------------------------------------------------------------------------------------
# Frames.


def mirror_xy(xy) -> np.ndarray:
    """highway-env world points [..., 2] (y down) -> the right-handed world (y up, a driver's left)."""
    xy = np.asarray(xy, np.float64)
    return np.stack([xy[..., 0], -xy[..., 1]], -1)


def mirror_heading(heading):
    return -np.asarray(heading, np.float64)


def to_frame(points, pose) -> np.ndarray:
    """Points [..., 2] in the frame of ``pose`` (x, y, heading); all in the mirrored world."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = np.asarray(points, np.float64) - np.asarray(pose[:2], np.float64)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def rotate(vectors, angle) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    v = np.asarray(vectors, np.float64)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def rear_axle_pose(vehicle) -> np.ndarray:
    """(x, y, heading) of a highway-env vehicle's rear axle (``LENGTH / 2`` behind its centre), mirrored world."""
    centre, heading = mirror_xy(vehicle.position), float(mirror_heading(vehicle.heading))
    back = vehicle.LENGTH / 2
    return np.array([centre[0] - back * math.cos(heading), centre[1] - back * math.sin(heading), heading])


def _slip(steering: float) -> float:
    return math.atan(0.5 * math.tan(steering))


# ----------------------------------------------------------------------------------------------------------------
# History.


class TrafficHistory:
    """Ring buffer of the last ``time_len`` frames (0.1 s apart) of every vehicle and obstacle on the road.

    A frame maps ``id(object)`` to its (x, y, heading, vx, vy) in the mirrored world (box centre, velocity along the
    heading as highway-env's ``velocity``).
    """

    def __init__(self, time_len: int):
        self.time_len = time_len
        self.frames: deque[dict[int, np.ndarray]] = deque(maxlen=time_len)

    def reset(self) -> None:
        self.frames.clear()

    def record(self, road) -> None:
        frame = {}
        for obj in list(road.vehicles) + list(road.objects):
            xy = mirror_xy(obj.position)
            h = float(mirror_heading(obj.heading))
            v = float(getattr(obj, "speed", 0.0))
            frame[id(obj)] = np.array([xy[0], xy[1], h, v * math.cos(h), v * math.sin(h)])
        self.frames.append(frame)

    def past(self, obj) -> np.ndarray:
        """[time_len, 5] states of ``obj``, current last (it must be in the latest frame)."""
        key = id(obj)
        rows = [f.get(key) for f in self.frames]
        first = next(i for i, r in enumerate(rows) if r is not None)
        out = np.zeros((self.time_len, 5))
        offset = self.time_len - len(rows)  # frames before the episode start
        for k in range(self.time_len):
            i = k - offset
            if i < first:  # before the first record: back at the first recorded velocity
                r = rows[first].copy()
                r[:2] -= r[3:5] * DT * (first - i)
            else:
                r = rows[i] if rows[i] is not None else out[k - 1]
            out[k] = r
        return out


# ----------------------------------------------------------------------------------------------------------------
# Lanes.


@dataclasses.dataclass(frozen=True)
class LanePiece:
    """A piece [s0, s1] of one highway-env lane."""

    lane_index: tuple
    s0: float
    s1: float


def lane_pieces(lane_index, lane, around_s: float | None = None, reach: float = QUERY_RADIUS) -> list[LanePiece]:
    """The fixed pieces of a lane (about :data:`SEGMENT_LENGTH` long); for a lane longer than :data:`LONG_LANE`
    only those overlapping [around_s - reach - SEGMENT_LENGTH, around_s + reach + SEGMENT_LENGTH]."""
    length = float(lane.length)
    count = max(1, int(round(length / SEGMENT_LENGTH)))
    step = length / count
    first, last = 0, count - 1
    if length > LONG_LANE and around_s is not None:
        margin = reach + SEGMENT_LENGTH
        first = max(0, int(math.floor((around_s - margin) / step)))
        last = min(count - 1, int(math.floor((around_s + margin) / step)))
    return [LanePiece(tuple(lane_index), k * step, (k + 1) * step if k < count - 1 else length)
            for k in range(first, last + 1)]


def sample_lane(lane, s0: float, s1: float, num_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre, left and right boundary [num_points, 2] of lane piece [s0, s1] (mirrored world), equally spaced in s.

    Works for any highway-env lane (``position(s, r)`` and ``width_at(s)``); the boundary on the driver's left is
    found geometrically (the side with a positive cross product with the centre line's direction).
    """
    s = np.linspace(s0, s1, num_points)
    centre = mirror_xy([lane.position(float(si), 0.0) for si in s])
    half = np.array([lane.width_at(float(si)) / 2.0 for si in s])
    plus = mirror_xy([lane.position(float(si), float(hi)) for si, hi in zip(s, half)])
    minus = mirror_xy([lane.position(float(si), -float(hi)) for si, hi in zip(s, half)])
    heading = lane.heading_at(float((s0 + s1) / 2.0))
    direction = np.array([math.cos(-heading), math.sin(-heading)])  # mirrored
    offset = plus - centre
    side = direction[0] * offset[:, 1] - direction[1] * offset[:, 0]
    return (centre, plus, minus) if side.mean() > 0 else (centre, minus, plus)


def _polyline_distance(points: np.ndarray, origin: np.ndarray) -> float:
    """Distance from ``origin`` [2] to the polyline ``points`` [P, 2]."""
    if len(points) == 1:
        return float(np.linalg.norm(points[0] - origin))
    a, b = points[:-1], points[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", origin - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - origin, axis=-1)))


def _lane_rows(centre, left, right) -> np.ndarray:
    """[P, 12] x, y, dx, dy, left - centre, right - centre, light one-hot (unknown)."""
    delta = np.concatenate([np.diff(centre, axis=0), np.zeros((1, 2))], 0)
    light = np.broadcast_to(np.eye(4)[UNKNOWN_LIGHT], (len(centre), 4))
    return np.concatenate([centre, delta, left - centre, right - centre, light], -1)


def route_lane_indices(network, ego, reach: float = QUERY_RADIUS, limit: int = 64) -> list[tuple]:
    """The ego's current lane and its successors until ``reach`` metres past the ego are covered."""
    index = tuple(ego.lane_index)
    lane = network.get_lane(index)
    out = [index]
    ahead = float(lane.length) - float(lane.local_coordinates(ego.position)[0])
    route = list(getattr(ego, "route", None) or [])
    while ahead < reach and len(out) < limit:
        lane = network.get_lane(index)
        following = tuple(network.next_lane(index, route=route, position=lane.position(lane.length, 0.0)))
        if following in out:
            break
        out.append(following)
        index = following
        ahead += float(network.get_lane(index).length)
    return out


# ----------------------------------------------------------------------------------------------------------------
# The adapter.


class HighwayAdapter:
    """Planner inputs from a highway-env env, and env actions from tracker commands.

    Usage: ``reset(env)`` after ``env.reset``, ``record()`` after every ``env.step``, ``observe()`` to plan.
    """

    def __init__(self, data_config):
        self.config = data_config
        self.history = TrafficHistory(int(data_config.time_len))
        self.env = None
        self._samples: dict = {}
        self._ego_speeds: deque = deque(maxlen=2)

    @property
    def road(self):
        return self.env.unwrapped.road

    @property
    def ego(self):
        return self.env.unwrapped.vehicle

    def reset(self, env) -> None:
        self.env = env
        self._samples.clear()
        self.history.reset()
        self._ego_speeds.clear()
        self.record()

    def record(self) -> None:
        self.history.record(self.road)
        self._ego_speeds.append(float(self.ego.speed))

    def _piece_arrays(self, piece: LanePiece, num_points: int):
        key = (piece, num_points)
        if key not in self._samples:
            lane = self.road.network.get_lane(piece.lane_index)
            self._samples[key] = sample_lane(lane, piece.s0, piece.s1, num_points)
        return self._samples[key]

    def _lane_block(self, pieces: Sequence[LanePiece], count: int, num_points: int, pose):
        """(features [count, P, 12], speed limits [count, 1], has limit [count, 1]) of the nearest pieces."""
        origin = pose[:2]
        scored = []
        for piece in pieces:
            centre = self._piece_arrays(piece, max(num_points, 2))[0]
            d = _polyline_distance(centre, origin)
            if d <= QUERY_RADIUS:
                scored.append((d, piece))
        scored.sort(key=lambda item: item[0])
        feats = np.zeros((count, num_points, 12), np.float32)
        limit = np.zeros((count, 1), np.float32)
        has = np.zeros((count, 1), bool)
        for row, (_, piece) in enumerate(scored[:count]):
            centre, left, right = (to_frame(p, pose) for p in self._piece_arrays(piece, num_points))
            feats[row] = _lane_rows(centre, left, right)
            speed_limit = getattr(self.road.network.get_lane(piece.lane_index), "speed_limit", None)
            if speed_limit is not None and speed_limit > 0:
                limit[row, 0], has[row, 0] = speed_limit, True
        return feats, limit, has

    def _pieces(self, lane_indices) -> list[LanePiece]:
        out = []
        for index in lane_indices:
            lane = self.road.network.get_lane(index)
            out.extend(lane_pieces(index, lane, float(lane.local_coordinates(self.ego.position)[0])))
        return out

    def ego_pose(self) -> np.ndarray:
        return rear_axle_pose(self.ego)

    def ego_current_state(self) -> np.ndarray:
        """[10] in the ego frame with the reference's clips (:func:`mdiff_jax.sim.observation.ego_current_state`):
        the axle's speed, the acceleration over the last step, the yaw rate of highway-env's bicycle."""
        ego = self.ego
        steering = float(getattr(ego, "action", {}).get("steering", 0.0))
        beta = _slip(steering)
        speed = float(ego.speed) * math.cos(beta)
        yaw_rate = -float(ego.speed) * math.sin(beta) / (ego.LENGTH / 2)  # mirrored: left positive
        speeds = list(self._ego_speeds)
        accel = (speeds[-1] - speeds[-2]) / DT if len(speeds) == 2 else 0.0
        state = observation.ego_current_state(jnp.float32(speed), jnp.float32(accel), jnp.float32(0.0),
                                              jnp.float32(yaw_rate))
        return np.asarray(state, np.float32)

    def observe(self) -> dict[str, np.ndarray]:
        """The planner's inputs (``scene.INPUT_KEYS``, no batch axis) at the current step."""
        c = self.config
        pose = self.ego_pose()
        ego = self.ego
        scene = {"ego_current_state": self.ego_current_state()}

        others = [v for v in self.road.vehicles if v is not ego]
        centres = np.array([mirror_xy(v.position) for v in others]).reshape(-1, 2)
        distance = np.linalg.norm(centres - pose[:2], axis=-1)
        order = np.argsort(distance, kind="stable")[: c.agent_num]
        past = np.zeros((c.agent_num, c.time_len, c.agent_state_dim), np.float32)
        for row, n in enumerate(order):
            hist = self.history.past(others[n])
            h = wrap_angle(hist[:, 2] - pose[2])
            past[row, :, 0:2] = to_frame(hist[:, :2], pose)
            past[row, :, 2], past[row, :, 3] = np.cos(h), np.sin(h)
            past[row, :, 4:6] = rotate(hist[:, 3:5], -pose[2])
            past[row, :, 6], past[row, :, 7] = others[n].WIDTH, others[n].LENGTH
            past[row, :, 8 + VEHICLE_TYPE] = 1.0
        scene["neighbor_agents_past"] = past

        obstacles = [o for o in self.road.objects if isinstance(o, Obstacle)]
        statics = np.zeros((c.static_objects_num, c.static_objects_state_dim), np.float32)
        if obstacles:
            xy = np.array([mirror_xy(o.position) for o in obstacles])
            for row, n in enumerate(np.argsort(np.linalg.norm(xy - pose[:2], axis=-1))[: c.static_objects_num]):
                o = obstacles[n]
                h = float(wrap_angle(mirror_heading(o.heading) - pose[2]))
                statics[row, :2] = to_frame(xy[n], pose)
                statics[row, 2:6] = math.cos(h), math.sin(h), o.WIDTH, o.LENGTH
                statics[row, 6 + GENERIC_OBJECT] = 1.0
        scene["static_objects"] = statics

        network = self.road.network
        all_lanes = [(a, b, i) for a, ends in network.graph.items() for b, lanes in ends.items()
                     for i in range(len(lanes))]
        scene["lanes"], scene["lanes_speed_limit"], scene["lanes_has_speed_limit"] = self._lane_block(
            self._pieces(all_lanes), c.lane_num, c.lane_len, pose)
        route = route_lane_indices(network, ego)
        scene["route_lanes"], scene["route_lanes_speed_limit"], scene["route_lanes_has_speed_limit"] = (
            self._lane_block(self._pieces(route), c.route_num, c.route_len, pose))
        return scene

    def action(self, accel: float, steering: float) -> np.ndarray:
        """The env's normalised continuous action from an acceleration (m/s^2) and a steering angle (rad, left
        positive in the mirrored frame; negated for highway-env)."""
        action_type = self.env.unwrapped.action_type
        (a_lo, a_hi), (s_lo, s_hi) = action_type.acceleration_range, action_type.steering_range
        a = float(np.clip(accel, a_lo, a_hi))
        s = float(np.clip(-steering, s_lo, s_hi))
        return np.array([2 * (a - a_lo) / (a_hi - a_lo) - 1, 2 * (s - s_lo) / (s_hi - s_lo) - 1], np.float32)


# ----------------------------------------------------------------------------------------------------------------
# Tracking.


@jax.jit
def _speed_profile(poses):
    return tracker.velocity_profile(poses, DT)


class PurePursuit:
    """Tracks one plan: speed from the plan's fitted speed profile plus a P term, steering by pure pursuit.

    Args:
      wheelbase: of the tracked bicycle (highway-env's ``Vehicle.LENGTH``).
    """

    def __init__(self, wheelbase: float, max_steering: float = math.pi / 4):
        self.wheelbase = wheelbase
        self.max_steering = max_steering
        self.path = None

    def set_plan(self, plan_ego: np.ndarray, origin: np.ndarray) -> None:
        """``plan_ego`` [F, 3] rear-axle (x, y, heading) at 0.1 s, 0.2 s, ... in the frame of ``origin`` (the pose
        when the plan was made, mirrored world)."""
        poses = np.concatenate([np.zeros((1, 3)), np.asarray(plan_ego, np.float64)], 0)
        self.speeds = np.asarray(_speed_profile(jnp.asarray(poses, jnp.float32)), np.float64)  # [F] at k * DT
        c, s = math.cos(origin[2]), math.sin(origin[2])
        xy = poses[:, :2] @ np.array([[c, s], [-s, c]]) + origin[:2]
        self.path = xy

    def command(self, pose: np.ndarray, speed: float, elapsed: float) -> tuple[float, float]:
        """(acceleration m/s^2, steering rad, left positive) at ``elapsed`` seconds after the plan."""
        k = elapsed / DT
        grid = np.arange(len(self.speeds))
        v_ref = float(np.interp(k + 1.0, grid, self.speeds))
        a_ff = float(np.interp(k + 0.5, grid[:-1] + 0.5, np.diff(self.speeds) / DT)) if len(grid) > 1 else 0.0
        accel = a_ff + SPEED_GAIN * (v_ref - speed)
        accel = max(accel, -max(speed, 0.0) / DT)  # never backwards

        lookahead = max(MIN_LOOKAHEAD, LOOKAHEAD_TIME * max(speed, 0.0))
        local = to_frame(self.path, pose)
        dist = np.linalg.norm(local, axis=-1)
        ahead = np.flatnonzero((dist >= lookahead) & (local[:, 0] > 0))
        if len(ahead):
            i = int(ahead[0])
            if i > 0 and dist[i - 1] < lookahead:  # interpolate to the lookahead circle
                f = (lookahead - dist[i - 1]) / max(dist[i] - dist[i - 1], 1e-9)
                target = local[i - 1] + f * (local[i] - local[i - 1])
            else:
                target = local[i]
        else:
            target = local[-1] if local[-1, 0] > 0.5 else np.array([lookahead, 0.0])
        ld2 = float(target @ target)
        curvature = 2.0 * target[1] / max(ld2, 1e-6)
        steering = float(np.clip(math.atan(self.wheelbase * curvature), -self.max_steering, self.max_steering))
        return accel, steering


# ----------------------------------------------------------------------------------------------------------------
# Episodes.


PlanFn = Callable[[Mapping[str, np.ndarray], jax.Array], np.ndarray]


def model_plan_fn(planner, params, strategy_id: int) -> PlanFn:
    """A plan function over :class:`mdiff_jax.planner.Planner`: scene (no batch axis), key -> [F, 3] ego poses."""
    from mdiff_jax.data.scene import INPUT_KEYS
    from mdiff_jax.planner import ego_poses

    sid = jnp.int32(strategy_id)

    def plan(scene, key):
        batch = {k: jnp.asarray(scene[k])[None] for k in INPUT_KEYS}
        return np.asarray(ego_poses(planner.plan(params, batch, sid, key))[0], np.float64)

    return plan


def constant_velocity_plan_fn(future_len: int) -> PlanFn:
    """A baseline plan function: straight ahead along the ego's heading at its current speed."""
    t = np.arange(1, future_len + 1) * DT

    def plan(scene, key):
        del key
        v = float(scene["ego_current_state"][4])
        return np.stack([v * t, np.zeros_like(t), np.zeros_like(t)], -1)

    return plan


@dataclasses.dataclass
class Episode:
    """What one episode measured."""

    seed: int
    steps: int
    collided: bool
    offroad: bool
    offroad_steps: int
    speeds: np.ndarray  # [steps + 1] m/s at 0.1 s, the initial one first
    progress_m: float

    @property
    def mean_abs_jerk(self) -> float:
        if len(self.speeds) < 3:
            return 0.0
        return float(np.mean(np.abs(np.diff(self.speeds, 2)))) / DT**2


def run_episode(env, adapter: HighwayAdapter, plan_fn: PlanFn, seed: int, *, replan_steps: int = REPLAN_STEPS,
                max_steps: int | None = None, on_plan: Callable | None = None) -> Episode:
    """One episode with ``env.reset(seed=seed)``; the planner's noise keys are ``fold_in(key(seed), plan index)``.

    Ends when the env terminates (a crash), after ``max_steps`` 0.1 s steps (default: the env's ``duration`` x 10;
    highway-env's own truncation, ``time >= duration`` on a clock summed in steps of 0.1, would add one step), or
    when the env truncates. ``on_plan(scene, plan)`` is called with every scene and plan (for tests and figures).
    """
    env.reset(seed=seed)
    if max_steps is None and env.unwrapped.config.get("duration") is not None:
        max_steps = int(round(env.unwrapped.config["duration"] * POLICY_FREQUENCY))
    adapter.reset(env)
    ego = adapter.ego
    pursuit = PurePursuit(wheelbase=ego.LENGTH, max_steering=env.unwrapped.action_type.steering_range[1])
    key = jax.random.key(seed)
    speeds, progress, offroad_steps, collided, step = [float(ego.speed)], 0.0, 0, False, 0
    plan_origin_step = 0
    while max_steps is None or step < max_steps:
        if step % replan_steps == 0:
            scene = adapter.observe()
            plan = plan_fn(scene, jax.random.fold_in(key, step // replan_steps))
            pursuit.set_plan(plan, adapter.ego_pose())
            plan_origin_step = step
            if on_plan is not None:
                on_plan(scene, plan)
        ego = adapter.ego
        beta = _slip(float(getattr(ego, "action", {}).get("steering", 0.0)))
        accel, steering = pursuit.command(adapter.ego_pose(), float(ego.speed) * math.cos(beta),
                                          (step - plan_origin_step) * DT)
        before = np.array(ego.position, np.float64)
        _, _, terminated, truncated, _ = env.step(adapter.action(accel, steering))
        adapter.record()
        step += 1
        ego = adapter.ego
        lane = ego.lane
        direction = lane.heading_at(lane.local_coordinates(ego.position)[0])
        progress += float((np.asarray(ego.position) - before) @ np.array([math.cos(direction), math.sin(direction)]))
        speeds.append(float(ego.speed))
        offroad_steps += int(not ego.on_road)
        collided = collided or bool(ego.crashed)
        if terminated or truncated:
            break
    return Episode(seed=seed, steps=step, collided=collided, offroad=offroad_steps > 0, offroad_steps=offroad_steps,
                   speeds=np.array(speeds), progress_m=progress)


def summarize(episodes: Sequence[Episode]) -> dict:
    """The metrics over episodes (:data:`METRIC_KEYS`, plus counts)."""
    n = len(episodes)
    return {
        "collision_rate": sum(e.collided for e in episodes) / n,
        "offroad_rate": sum(e.offroad for e in episodes) / n,
        "mean_speed": float(np.mean([np.mean(e.speeds) for e in episodes])),
        "progress_m": float(np.mean([e.progress_m for e in episodes])),
        "mean_abs_jerk": float(np.mean([e.mean_abs_jerk for e in episodes])),
        "episodes": n,
        "seeds": [e.seed for e in episodes],
        "mean_steps": float(np.mean([e.steps for e in episodes])),
        "offroad_step_fraction": float(sum(e.offroad_steps for e in episodes) / max(sum(e.steps for e in episodes), 1)),
    }
