"""Recorded driving scenes in the ScenarioNet format -> scenes in the Diffusion Planner npz layout plus ``sim_*``.

ScenarioNet ("scenario description") pickles unify nuScenes, nuPlan, Waymo Open Motion and Argoverse 2: one ``dict``
per scene with ``metadata`` (``sdc_id``, ``dataset``, ``map``, ``ts``, ``sample_rate``, Waymo ``current_time_index``),
``tracks[id]`` (``type``, ``state``: ``position (T,3)``, ``heading``, ``velocity (T,2)``, ``valid``, ``length``,
``width``, ``height``), ``map_features[id]`` (lanes with ``polyline`` and, depending on the source, ``polygon``,
``entry_lanes`` / ``exit_lanes``, ``left_neighbor`` / ``right_neighbor``, ``left_boundaries`` /
``right_boundaries``, ``speed_limit_mph``; road lines / edges; crosswalks) and ``dynamic_map_states[id]``
(traffic lights: ``state.object_state`` per step, the controlled ``lane``). Coordinates are global metres.

One scene file becomes sliding windows (:func:`convert_scenario`): at every ``stride``-th step (on the grid of
the source's ``current_time_index`` where it has one) with ``time_len`` past frames (2 s, current included) and
``future_len`` future steps (8 s) at 10 Hz, the window is expressed in the ego frame at the current step (origin the
rear axle, x forward, y left) and written with :func:`mdiff_jax.data.io.save_scene`, so it is validated like every
other scene. The planner keys follow ``shared/design/reference_architecture.md`` §8 and the synthetic assembly
(:mod:`mdiff_jax.data.synthetic.assembly`, whose neighbour selection, lane features and ego state this module
imports); the ``sim_*`` keys are those documented in :mod:`mdiff_jax.data.synthetic` (T = time_len + ``sim_future``
steps), so ``experiments.evaluate`` runs on converted scenes. Where the sources lack something the choices are:

* **Rate**: sources at another rate than 10 Hz (``metadata.ts``, else ``sample_rate``) are resampled linearly
  (headings unwrapped; a resampled step is valid where both neighbouring source steps are; lights hold the previous
  state).
* **Dtypes / shapes**: float64 or float32, ``(T,1)`` or ``(T,)`` sizes, float or bool ``valid`` all read alike;
  missing optional fields get defaults (no velocity: differences of the positions; no heading: the direction of
  motion; no size: a default per type; no map / lights: none).
* **Velocities**: where the source's velocities are forward differences of its positions (nuScenes: ScenarioNet's
  converter derives them so and zeroes the last valid step of every track), they are re-derived as a local
  quadratic fit (Savitzky-Golay, 0.7 s) of the positions over each contiguous valid stretch; measured velocities
  (Waymo) are kept. The ego acceleration is the same fit's derivative of its velocity (1.1 s).
* **Ego reference point**: nuScenes logs the ego's rear axle, the others its box centre; the rear axle is taken
  1.461 m behind the centre (the simulator's ego, nuPlan's Pacifica), so a replayed ego box lies where the log has it.
* **Neighbours**: the vehicles, pedestrians and cyclists present at the current step, nearest to the ego first, at
  most 10 pedestrians + bicycles unless slots would stay empty (the reference rule); static objects (cones,
  barriers, signs, generic objects) the nearest ``static_objects_num``.
* **Lanes**: every lane (lane connectors / interpolated intersection lanes included, bike lanes excluded) with a
  point within 100 m, nearest first, resampled to ``lane_len`` points by arc length. Boundaries per resampled point
  by casting the lane normal, left and right, against (1) the lane's polygon (nuScenes), else (2) the boundary
  features the lane lists (Waymo ``left_boundaries`` / ``right_boundaries``: road lines and edges), else (3) any road
  line or road edge within 2.5 m; a point with no hit takes the lane's median hit on that side, else the other
  side's, else :data:`DEFAULT_HALF_WIDTH` (1.75 m, half a 3.5 m lane).
* **Speed limits**: Waymo's ``speed_limit_mph`` where > 0. nuScenes lanes carry none (the 100 km/h that
  ScenarioNet puts on nuScenes lane connectors is a placeholder, not a posted limit): unknown.
* **Traffic lights**: each light's per-step state (GO / ARROW_GO green, CAUTION yellow, STOP / ARROW_STOP /
  FLASHING_STOP red, else unknown; MetaDrive's ``TRAFFIC_LIGHT_*`` names and Waymo's enum integers too) on the lane
  it controls; lanes without a light are unknown.
* **Topology and route**: successors from ``exit_lanes`` where the source has them, else inferred from geometry (a
  lane starting within 1.5 m of another's end, heading within 60 degrees). Route lanes are the lanes the logged ego
  path (the whole source log) runs along (:func:`match_path`: rear axle inside the lane polygon, heading within
  60 degrees, staying on a lane while it holds the ego and preferring its successors), detours that the topology
  does not connect dropped, gaps bridged through successors, and, where the source has them, the left / right
  neighbours of every route lane added unless either is an intersection lane (a connector, Waymo ``interpolating``):
  Waymo's roadblock. nuScenes (no topology) thus gets the lanes its ego drove along, linked by the inferred
  successors. Beyond the end of the log the route is unknown (nuPlan's mission goal has no counterpart).
  Roadblocks (``sim_lane_roadblock``): lanes joined by left / right neighbour links.
* **Impossible frames** (:mod:`mdiff_jax.data.glitches`): every vehicle, pedestrian and cyclist track (the ego's
  too) is checked at 10 Hz, before velocities are derived, for frames needing an acceleration, yaw rate or speed
  beyond set limits. Runs of one or two such frames are interpolated from their neighbours; longer runs drop the
  windows that hold them where they are the ego's, and are marked unobserved where they are another agent's. Every
  run is recorded in :attr:`SourceScene.glitches` (track, field, steps, value) and logged.
* **Short history**: a window needs the full ``time_len`` past, except at the source's own ``current_time_index``
  (Waymo's 1.1 s of history), which is always admitted (:func:`min_past_frames`; ``min_past_steps`` overrides).
  Frames before the log are all zero in ``neighbor_agents_past``: invalid, as the reference marks missing steps.
* **Sources**: scene pickles, folders of them, and ScenarioNet databases (``dataset_summary.pkl`` and
  ``dataset_mapping.pkl``, scenes in worker subfolders) read through their summary and mapping
  (:func:`source_files`).
* **Skipped windows** (:class:`Skip`) carry a reason: ``too_short`` (the file has no window with the past and
  future asked for), ``ego_invalid`` (the ego is unobserved at some step of the window), ``glitch`` (the ego has
  impossible frames too many to repair in the window), ``no_lanes`` (no lane within 100 m of the ego),
  ``invalid_scene`` (the converted window fails the data config's checks); whole files fail as ``unreadable`` or
  ``bad_format`` (naming what is missing).
"""

from __future__ import annotations

import dataclasses
import logging
import pickle
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

from mdiff_jax.data import glitches, io
from mdiff_jax.data.synthetic import geometry
from mdiff_jax.data.synthetic.assembly import (
    QUERY_RADIUS,
    SIM_CROSSWALKS,
    SIM_INTERSECTION_VERTICES,
    SIM_LANE_POINTS,
    SIM_NUM_AGENTS,
    SIM_NUM_LANES,
    SIM_ROUTE_LANES,
    SIM_SUCCESSORS,
    EgoFrame,
    nearest_fill,
    padded,
    ego_current_state,
    fill_lane_slots,
    select_neighbours,
    write_sim_agent_rows,
)
from mdiff_jax.data.synthetic.traffic import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WHEELBASE, EGO_WIDTH

log = logging.getLogger(__name__)

DT = 0.1  # s, the planner's step
RATE_TOLERANCE = 0.02  # relative: sources within 2 % of 10 Hz are taken as 10 Hz (Waymo logs 0.09999 s)
DEFAULT_HALF_WIDTH = 1.75  # m, half a 3.5 m lane, where no boundary is found
POLYGON_REACH = 5.0  # m, farthest lane polygon / listed boundary accepted as a lane's boundary
ROAD_LINE_REACH = 2.5  # m, farthest unlisted road line / edge accepted (half a lane plus a margin)
DENSE_SPACING = 1.0  # m, lane centre lines are densified to this spacing for distances
SUCCESSOR_GAP = 1.5  # m, inferred topology: a lane starting this close to another's end follows it ...
SUCCESSOR_ANGLE = np.deg2rad(60.0)  # ... if their headings there differ by less than this
ROUTE_ANGLE = np.deg2rad(60.0)  # ego heading vs lane heading for a path point to lie on a lane
BRIDGE_DEPTH = 3  # lanes inserted at most between two consecutive matched route lanes
VELOCITY_WINDOW = 7  # steps of the Savitzky-Golay fit of derived velocities (0.7 s)
ACCEL_WINDOW = 11  # steps of the fit of the ego acceleration (1.1 s)
DERIVED_VELOCITY_TOLERANCE = 1e-3  # m/s: velocities this close to forward differences are derived, not measured

VEHICLE, PEDESTRIAN, BICYCLE, STATIC = 0, 1, 2, 3  # sim_agent_type / neighbour one-hot order
CZONE_SIGN, BARRIER, TRAFFIC_CONE, GENERIC = 0, 1, 2, 3  # static_objects one-hot order
GREEN, YELLOW, RED, UNKNOWN = 0, 1, 2, 3  # lane traffic-light one-hot order

_AGENT_TYPES = {"VEHICLE": VEHICLE, "PEDESTRIAN": PEDESTRIAN, "CYCLIST": BICYCLE, "BICYCLE": BICYCLE,
                "MOTORCYCLIST": BICYCLE}
_STATIC_TYPES = {"TRAFFIC_CONE": TRAFFIC_CONE, "TRAFFIC_BARRIER": BARRIER, "TRAFFIC_OBJECT": GENERIC,
                 "CZONE_SIGN": CZONE_SIGN}
_DEFAULT_SIZE = {VEHICLE: (1.9, 4.5), PEDESTRIAN: (0.6, 0.6), BICYCLE: (0.7, 1.8), STATIC: (0.5, 0.5)}  # width, length
_LIGHT_NAMES = {
    "GO": GREEN, "ARROW_GO": GREEN, "GREEN": GREEN,
    "CAUTION": YELLOW, "ARROW_CAUTION": YELLOW, "FLASHING_CAUTION": YELLOW, "YELLOW": YELLOW,
    "STOP": RED, "ARROW_STOP": RED, "FLASHING_STOP": RED, "RED": RED,
}
# Waymo's TrafficSignalLaneState enum: unknown, arrow stop / caution / go, stop, caution, go, flashing stop / caution.
_LIGHT_ENUM = (UNKNOWN, RED, YELLOW, GREEN, RED, YELLOW, GREEN, RED, YELLOW)
# Where the source logs the ego: nuScenes its rear axle (the ego_pose frame); the others the box centre.
_EGO_AT_REAR_AXLE = frozenset({"nuscenes"})
# Sources whose lane speed limits are placeholders (ScenarioNet's nuScenes converter: 100 km/h on connectors).
_NO_SPEED_LIMITS = frozenset({"nuscenes"})

SKIP_REASONS = ("too_short", "ego_invalid", "glitch", "no_lanes", "invalid_scene")
FILE_FAILURES = ("unreadable", "bad_format")


class ScenarioFormatError(ValueError):
    """A scene dict lacks something the conversion needs (the message names it)."""


@dataclasses.dataclass(frozen=True)
class Skip:
    """A window (or a whole file) that was not written, and why (``reason`` is one of :data:`SKIP_REASONS`)."""

    step: int | None  # the window's current step in the (10 Hz) source log, None for the whole file
    reason: str
    detail: str


class SkipWindow(Exception):
    """A window that cannot be converted (``reason`` in :data:`SKIP_REASONS`)."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


# ----------------------------------------------------------------------------------------------------------------
# Reading a scene dict into uniform arrays.


@dataclasses.dataclass
class Lanes:
    """The lanes of one scene (L rows), world frame, with boundaries computed on demand per resolution."""

    ids: list[str]
    dense: list[np.ndarray]  # [P_l, 2] centre lines at DENSE_SPACING
    polygon: list[np.ndarray | None]
    left_segments: list[np.ndarray | None]  # [S, 2, 2] listed boundary segments, or None
    right_segments: list[np.ndarray | None]
    line_segments: np.ndarray  # [S, 2, 2] every road line / edge segment of the map
    speed_limit: np.ndarray  # [L] m/s, 0 where unknown
    has_speed_limit: np.ndarray  # [L] bool
    is_connector: np.ndarray  # [L] bool
    successors: list[list[int]]
    left_neighbors: list[list[int]]
    right_neighbors: list[list[int]]
    roadblock: np.ndarray  # [L]
    topology_from_source: bool
    _polylines: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)

    def polylines(self, num_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centre, left, right) [L, num_points, 2]: centre lines resampled by arc length and boundary points."""
        if num_points not in self._polylines:
            out = np.zeros((3, len(self), num_points, 2))
            for n in range(len(self)):
                out[:, n] = self._lane_polyline(n, num_points)
            self._polylines[num_points] = (out[0], out[1], out[2])
        return self._polylines[num_points]

    def _lane_polyline(self, n: int, num_points: int) -> np.ndarray:
        centre = geometry.resample_polyline(self.dense[n], num_points)
        heading = geometry.tangent_headings(centre)
        normal = np.stack([-np.sin(heading), np.cos(heading)], -1)  # to the left
        polygon = self.polygon[n]
        if polygon is not None:
            ring = _segments(polygon, closed=True)
            left = _ray_distance(centre, normal, ring, POLYGON_REACH)
            right = _ray_distance(centre, -normal, ring, POLYGON_REACH)
        else:
            sides = []
            for listed, sign in ((self.left_segments[n], 1.0), (self.right_segments[n], -1.0)):
                if listed is not None and len(listed):
                    sides.append(_ray_distance(centre, sign * normal, listed, POLYGON_REACH))
                else:
                    near = _near_segments(self.line_segments, centre, ROAD_LINE_REACH)
                    sides.append(_ray_distance(centre, sign * normal, near, ROAD_LINE_REACH))
            left, right = sides
        left, right = _fill_offsets(left, right)
        return np.stack([centre, centre + left[:, None] * normal, centre - right[:, None] * normal])

    def polygons(self, num_points: int) -> np.ndarray:
        """[L, 2 num_points, 2] lane polygons: the left boundary, then the right one reversed."""
        _, left, right = self.polylines(num_points)
        return np.concatenate([left, right[:, ::-1]], axis=1)


@dataclasses.dataclass
class SourceScene:
    """One ScenarioNet scene as uniform float64 arrays at 10 Hz (N tracks, T steps), world frame."""

    name: str
    dataset: str
    map_name: str
    scenario_id: str
    source_dt: float
    anchor: int | None  # the source's current_time_index at 10 Hz, if any
    ego: int  # row of the ego track
    ids: list[str]
    kind: np.ndarray  # [N] VEHICLE / PEDESTRIAN / BICYCLE / STATIC, -1 for types not converted
    static_type: np.ndarray  # [N] for STATIC rows, else -1
    xy: np.ndarray  # [N, T, 2] box centres (the ego row: its rear axle)
    heading: np.ndarray  # [N, T]
    velocity: np.ndarray  # [N, T, 2] (the ego row: rear-axle velocity)
    valid: np.ndarray  # [N, T] bool
    size: np.ndarray  # [N, T, 2] width, length
    ego_accel: np.ndarray  # [T, 2]
    ego_yaw_rate: np.ndarray  # [T]
    ego_size: tuple[float, float]  # logged width, length
    velocity_derived: bool
    lanes: Lanes
    lights: np.ndarray  # [L, T] int8 state of each lane's light (UNKNOWN without one)
    crosswalks: list[np.ndarray]
    unsupported_types: dict[str, int]
    glitches: list = dataclasses.field(default_factory=list)  # glitches.Glitch records, repaired or dropped
    ego_dropped: np.ndarray | None = None  # [T] ego frames of impossible runs too long to repair

    @property
    def num_steps(self) -> int:
        return self.xy.shape[1]


def _array(value, name: str, dtype=np.float64) -> np.ndarray:
    try:
        return np.asarray(value, dtype)
    except (TypeError, ValueError) as e:
        raise ScenarioFormatError(f"{name}: not numeric ({e})") from None


def _per_step(value, steps: int, name: str) -> np.ndarray:
    """A per-step scalar as [T] from (T,), (T, 1) or a scalar."""
    a = _array(value, name)
    if a.ndim == 0:
        return np.full(steps, float(a))
    a = a.reshape(a.shape[0], -1)[:, 0]
    if a.shape[0] != steps:
        raise ScenarioFormatError(f"{name}: {a.shape[0]} steps, the track has {steps}")
    return a


def _track_arrays(track: Mapping, tid: str, steps: int | None) -> dict:
    if "state" not in track or "position" not in track["state"]:
        raise ScenarioFormatError(f"track {tid}: no state.position")
    state = track["state"]
    position = _array(state["position"], f"track {tid} position")
    if position.ndim != 2 or position.shape[1] < 2:
        raise ScenarioFormatError(f"track {tid} position: shape {position.shape}, expected (T, 2|3)")
    steps = position.shape[0] if steps is None else steps
    if position.shape[0] != steps:
        raise ScenarioFormatError(f"track {tid}: {position.shape[0]} steps, the scene has {steps}")
    xy = position[:, :2]
    if "valid" in state:
        valid = _per_step(np.asarray(state["valid"]).astype(np.float64), steps, f"track {tid} valid") > 0.5
    else:
        valid = np.isfinite(xy).all(-1) & (np.abs(xy).sum(-1) > 0)
    valid &= np.isfinite(xy).all(-1)
    velocity = None
    if "velocity" in state:
        velocity = _array(state["velocity"], f"track {tid} velocity").reshape(steps, -1)[:, :2]
    heading = _per_step(state["heading"], steps, f"track {tid} heading") if "heading" in state else None
    size = [_per_step(state[k], steps, f"track {tid} {k}") if k in state else None for k in ("width", "length")]
    return {"xy": np.where(valid[:, None], xy, 0.0), "valid": valid, "velocity": velocity, "heading": heading,
            "size": size}


def _contiguous_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges of the True runs of a 1-D mask."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], valid.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def smooth_derivative(values: np.ndarray, valid: np.ndarray, window: int, dt: float = DT) -> np.ndarray:
    """d values / dt [T, ...] from a local quadratic fit over ``window`` steps, per contiguous valid run.

    Runs shorter than the window use central differences (one-sided at the ends); single valid steps get 0.
    """
    out = np.zeros_like(values, dtype=np.float64)
    for start, end in _contiguous_runs(valid):
        run = values[start:end]
        if end - start >= window:
            out[start:end] = savgol_filter(run, window, 2, deriv=1, delta=dt, axis=0, mode="interp")
        elif end - start >= 2:
            out[start:end] = np.gradient(run, dt, axis=0)
    return out


def _velocities_are_derived(xy: np.ndarray, velocity: np.ndarray, valid: np.ndarray, dt: float) -> bool:
    """True if the velocities equal forward differences of the positions on (almost) every valid pair of steps."""
    pair = valid[:, :-1] & valid[:, 1:]
    if not pair.any():
        return False
    forward = (xy[:, 1:] - xy[:, :-1]) / dt
    error = np.abs(velocity[:, :-1] - forward).max(-1)[pair]
    return float(np.quantile(error, 0.95)) < DERIVED_VELOCITY_TOLERANCE


def _light_state(value) -> int:
    if value is None:
        return UNKNOWN
    if isinstance(value, (int, np.integer)):
        return _LIGHT_ENUM[int(value)] if 0 <= int(value) < len(_LIGHT_ENUM) else UNKNOWN
    name = str(value).upper()
    for prefix in ("LANE_STATE_", "TRAFFIC_LIGHT_"):
        if name.startswith(prefix):
            name = name[len(prefix):]
    return _LIGHT_NAMES.get(name, UNKNOWN)


def _dedupe(points: np.ndarray) -> np.ndarray:
    """Drops consecutive duplicate points (zero-length steps break the arc-length interpolation)."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=-1) > 1e-6])
    return points[keep]


def _segments(points: np.ndarray, closed: bool = False) -> np.ndarray:
    """[S, 2, 2] segments of a polyline (or a closed ring)."""
    if closed and len(points) > 2 and np.linalg.norm(points[0] - points[-1]) > 1e-6:
        points = np.concatenate([points, points[:1]])
    return np.stack([points[:-1], points[1:]], axis=1) if len(points) >= 2 else np.zeros((0, 2, 2))


def _near_segments(segments: np.ndarray, points: np.ndarray, reach: float) -> np.ndarray:
    """The segments whose bounding box comes within ``reach`` of the points' bounding box."""
    if len(segments) == 0:
        return segments
    lo, hi = points.min(0) - reach, points.max(0) + reach
    seg_lo, seg_hi = segments.min(1), segments.max(1)
    return segments[np.all((seg_hi >= lo) & (seg_lo <= hi), axis=-1)]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _ray_distance(points: np.ndarray, directions: np.ndarray, segments: np.ndarray, reach: float) -> np.ndarray:
    """[P] distance from each point along its unit direction to the nearest segment it crosses (NaN: none within
    ``reach``)."""
    if len(segments) == 0:
        return np.full(len(points), np.nan)
    a, d = segments[None, :, 0], (segments[:, 1] - segments[:, 0])[None]
    ap = a - points[:, None]
    n = directions[:, None]
    denom = _cross(n, d)
    ok = np.abs(denom) > 1e-9
    safe = np.where(ok, denom, 1.0)
    t = _cross(ap, d) / safe
    u = _cross(ap, n) / safe
    hit = ok & (u >= 0.0) & (u <= 1.0) & (t > 0.05) & (t <= reach)
    t = np.where(hit, t, np.inf).min(axis=1)
    return np.where(np.isfinite(t), t, np.nan)


def _fill_offsets(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boundary offsets with misses filled: the lane's median on that side, else the other side's, else the default."""
    medians = [float(np.nanmedian(side)) if np.isfinite(side).any() else np.nan for side in (left, right)]
    out = []
    for side, own, other in ((left, medians[0], medians[1]), (right, medians[1], medians[0])):
        fill = own if np.isfinite(own) else other if np.isfinite(other) else DEFAULT_HALF_WIDTH
        out.append(np.where(np.isfinite(side), side, fill))
    return out[0], out[1]


def _items(value) -> list:
    """A source list field (list, tuple, numpy array of any dtype, a scalar or None) as a Python list."""
    if value is None:
        return []
    if isinstance(value, np.ndarray):
        return value.reshape(-1).tolist()
    if isinstance(value, (list, tuple)):
        return list(value)
    return [value]


def _id(item) -> str:
    """A feature id (int, integral float or string) as the string the map_features dict is keyed by."""
    if isinstance(item, (float, np.floating)) and float(item).is_integer():
        return str(int(item))
    return str(item)


def _ids(value) -> list[str]:
    """Feature ids of a topology field (ids, or neighbour dicts with ``feature_id``) as strings."""
    out = []
    for item in _items(value):
        if isinstance(item, Mapping):
            item = item.get("feature_id")
        if item is not None:
            out.append(_id(item))
    return out


def _boundary_ids(value) -> list[str]:
    """The ``boundary_feature_id`` of each entry of a lane's ``left_boundaries`` / ``right_boundaries``."""
    return [_id(b["boundary_feature_id"]) for b in _items(value) if isinstance(b, Mapping) and
            b.get("boundary_feature_id") is not None]


def is_lane_type(kind: str) -> bool:
    return kind.startswith("LANE") and "BIKE" not in kind


def read_map(map_features: Mapping, dataset: str) -> tuple[Lanes, list[np.ndarray]]:
    """The lanes (with topology, boundaries, speed limits) and crosswalk polygons of a ``map_features`` dict."""
    lines, crosswalks = {}, []
    lane_rows = []
    for fid, feature in map_features.items():
        kind = str(feature.get("type", ""))
        if kind.startswith(("ROAD_LINE", "ROAD_EDGE")) and "polyline" in feature:
            points = _array(feature["polyline"], f"map feature {fid}").reshape(-1, np.shape(feature["polyline"])[-1])
            lines[str(fid)] = points[:, :2]
        elif kind == "CROSSWALK" and "polygon" in feature:
            crosswalks.append(_array(feature["polygon"], f"crosswalk {fid}")[:, :2])
        elif is_lane_type(kind) and "polyline" in feature:
            points = _array(feature["polyline"], f"lane {fid}")
            if points.ndim != 2 or len(points) < 2:
                continue
            centre = _dedupe(points[:, :2])
            if len(centre) < 2 or geometry.arc_lengths(centre)[-1] < 0.5:
                continue
            lane_rows.append((str(fid), feature, centre))

    line_segments = [_segments(p) for p in lines.values()]
    line_segments = np.concatenate(line_segments) if line_segments else np.zeros((0, 2, 2))
    index = {fid: n for n, (fid, _, _) in enumerate(lane_rows)}
    topology = any("exit_lanes" in f or "entry_lanes" in f for _, f, _ in lane_rows)
    limits_known = dataset not in _NO_SPEED_LIMITS
    dense, polygons, left_segments, right_segments = [], [], [], []
    limit, has_limit, connector, successors, left_nb, right_nb = [], [], [], [], [], []
    for fid, feature, centre in lane_rows:
        dense.append(geometry.resample_polyline_by_spacing(centre, DENSE_SPACING))
        polygon = feature.get("polygon")
        polygon = None if polygon is None or len(polygon) < 3 else _array(polygon, f"lane {fid} polygon")[:, :2]
        polygons.append(polygon)
        for key, store in (("left_boundaries", left_segments), ("right_boundaries", right_segments)):
            listed = [lines[b] for b in _boundary_ids(feature.get(key)) if b in lines]
            store.append(np.concatenate([_segments(p) for p in listed]) if listed else None)
        mph = feature.get("speed_limit_mph")
        kmh = feature.get("speed_limit_kmh")
        value = float(mph) * 0.44704 if mph is not None else float(kmh) / 3.6 if kmh is not None else 0.0
        known = limits_known and np.isfinite(value) and value > 0
        limit.append(value if known else 0.0)
        has_limit.append(known)
        connector.append(bool(feature.get("interpolating", False)) or (dataset == "nuscenes" and polygon is None))
        successors.append([index[e] for e in _ids(feature.get("exit_lanes")) if e in index])
        left_nb.append([index[e] for e in _ids(feature.get("left_neighbor")) if e in index])
        right_nb.append([index[e] for e in _ids(feature.get("right_neighbor")) if e in index])
    if not topology:
        successors = _infer_successors(dense)
    lanes = Lanes(
        ids=[fid for fid, _, _ in lane_rows], dense=dense, polygon=polygons, left_segments=left_segments,
        right_segments=right_segments, line_segments=line_segments, speed_limit=np.array(limit, np.float64),
        has_speed_limit=np.array(has_limit, bool), is_connector=np.array(connector, bool), successors=successors,
        left_neighbors=left_nb, right_neighbors=right_nb, roadblock=_roadblocks(len(lane_rows), left_nb, right_nb),
        topology_from_source=topology,
    )
    return lanes, crosswalks


def _infer_successors(dense: Sequence[np.ndarray]) -> list[list[int]]:
    """Lane b follows lane a if b starts within SUCCESSOR_GAP of a's end with a similar heading (no source topology)."""
    if not dense:
        return []
    starts = np.array([d[0] for d in dense])
    ends = np.array([d[-1] for d in dense])
    start_heading = np.array([np.arctan2(*(d[min(1, len(d) - 1)] - d[0])[::-1]) for d in dense])
    end_heading = np.array([np.arctan2(*(d[-1] - d[max(len(d) - 2, 0)])[::-1]) for d in dense])
    gap = np.linalg.norm(ends[:, None] - starts[None], axis=-1)
    turn = np.abs(geometry.wrap_angle(start_heading[None] - end_heading[:, None]))
    follows = (gap <= SUCCESSOR_GAP) & (turn <= SUCCESSOR_ANGLE)
    np.fill_diagonal(follows, False)
    return [list(np.flatnonzero(row)[np.argsort(gap[a, row], kind="stable")]) for a, row in enumerate(follows)]


def _roadblocks(count: int, left: Sequence[Sequence[int]], right: Sequence[Sequence[int]]) -> np.ndarray:
    """Roadblock ids: the connected components of the left / right neighbour links (union-find)."""
    parent = list(range(count))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a in range(count):
        for b in list(left[a]) + list(right[a]):
            parent[root(a)] = root(b)
    roots = [root(i) for i in range(count)]
    ids = {r: n for n, r in enumerate(dict.fromkeys(roots))}
    return np.array([ids[r] for r in roots], np.int64)


def _resample_tracks(ts: np.ndarray, arrays: dict, dt: float = DT) -> tuple[np.ndarray, dict]:
    """Linear resampling of [N, T, ...] track arrays from times ``ts`` to a grid of step ``dt``."""
    grid = ts[0] + dt * np.arange(int(np.floor((ts[-1] - ts[0]) / dt + 1e-6)) + 1)
    j = np.clip(np.searchsorted(ts, grid, side="right") - 1, 0, len(ts) - 2)
    w = np.clip((grid - ts[j]) / np.maximum(ts[j + 1] - ts[j], 1e-9), 0.0, 1.0)
    out = {}
    for key, value in arrays.items():
        if key == "valid":
            exact_left = w < 1e-6
            exact_right = w > 1 - 1e-6
            out[key] = ((value[:, j] & value[:, j + 1]) | (exact_left & value[:, j]) | (exact_right & value[:, j + 1]))
        elif key == "lights":  # zero-order hold
            out[key] = value[:, np.where(w > 1 - 1e-6, j + 1, j)]
        else:
            v = np.unwrap(value, axis=1) if key == "heading" else value
            wb = w.reshape((1, -1) + (1,) * (v.ndim - 2))
            r = v[:, j] * (1 - wb) + v[:, j + 1] * wb
            out[key] = geometry.wrap_angle(r) if key == "heading" else r
    return grid, out


def read_scenario(raw: Mapping, name: str = "<memory>", check_kinematics: bool = True) -> SourceScene:
    """A ScenarioNet scene dict -> :class:`SourceScene` (10 Hz, uniform dtypes and shapes).

    ``check_kinematics``: find physically impossible frames in every track and repair or drop them
    (:mod:`mdiff_jax.data.glitches`); False keeps the log as it is.

    Raises:
      ScenarioFormatError: a required field (``metadata.sdc_id``, ``tracks``, the ego track, positions) is missing
        or malformed.
    """
    if not isinstance(raw, Mapping):
        raise ScenarioFormatError(f"expected a dict, got {type(raw).__name__}")
    for key in ("metadata", "tracks"):
        if key not in raw:
            raise ScenarioFormatError(f"no '{key}'")
    meta = raw["metadata"]
    tracks = raw["tracks"]
    sdc = meta.get("sdc_id")
    if sdc is None or str(sdc) not in {str(k) for k in tracks}:
        raise ScenarioFormatError(f"metadata.sdc_id {sdc!r} names no track")
    dataset = str(meta.get("dataset", "unknown")).lower()
    ids = [str(k) for k in tracks]
    by_id = {str(k): v for k, v in tracks.items()}
    ego_arrays = _track_arrays(by_id[str(sdc)], str(sdc), None)
    steps = ego_arrays["xy"].shape[0]
    if "ts" in meta and np.size(meta["ts"]) == steps:
        ts = _array(meta["ts"], "metadata.ts").reshape(-1)
    else:
        ts = float(meta.get("sample_rate") or meta.get("timestep") or DT) * np.arange(steps)
    source_dt = float(np.median(np.diff(ts))) if steps > 1 else DT
    if not source_dt > 0:
        raise ScenarioFormatError(f"metadata.ts is not increasing (median step {source_dt})")

    arrays, kind, static_type, unsupported, has_velocity = _read_tracks(by_id, ids, str(sdc), ego_arrays, source_dt)
    valid = arrays["valid"]
    lanes, crosswalks = read_map(raw.get("map_features") or {}, dataset)
    lights = _read_lights(raw.get("dynamic_map_states") or {}, lanes, steps)
    anchor = meta.get("current_time_index")
    if abs(source_dt - DT) > RATE_TOLERANCE * DT:
        arrays["lights"] = lights
        anchor_time = ts[int(anchor)] if anchor is not None and 0 <= int(anchor) < steps else None
        grid, arrays = _resample_tracks(ts, arrays)
        lights = arrays.pop("lights")
        valid = arrays["valid"]
        anchor = None if anchor_time is None else int(round((anchor_time - grid[0]) / DT))
        steps = len(grid)
    elif anchor is not None:
        anchor = int(anchor)

    e = ids.index(str(sdc))
    xy, heading, velocity, valid, derived, check = _checked_kinematics(name, ids, e, arrays, valid, np.array(kind),
                                                                       np.array(has_velocity), check_kinematics)
    size = np.stack([arrays["width"], arrays["length"]], -1)

    at_centre = dataset not in _EGO_AT_REAR_AXLE
    xy[e], velocity[e], accel, yaw_rate, ego_size = _ego_kinematics(xy[e], heading[e], velocity[e], valid[e], size[e],
                                                                    at_centre)
    return SourceScene(
        name=name, dataset=dataset, map_name=str(meta.get("map") or dataset), scenario_id=str(
            meta.get("scenario_id", meta.get("id", raw.get("id", name)))),
        source_dt=source_dt, anchor=anchor, ego=e, ids=ids, kind=np.array(kind, np.int64),
        static_type=np.array(static_type, np.int64), xy=xy, heading=heading, velocity=velocity, valid=valid,
        size=size, ego_accel=accel, ego_yaw_rate=yaw_rate, ego_size=ego_size, velocity_derived=derived, lanes=lanes,
        lights=lights, crosswalks=crosswalks, unsupported_types=unsupported, glitches=check.glitches,
        ego_dropped=check.dropped[e].copy(),
    )


def _read_tracks(by_id: Mapping, ids: list[str], sdc: str, ego_arrays: dict, source_dt: float):
    """Every track as [N, T] arrays (missing velocities from the positions, missing headings from the motion):
    (arrays, kind, static_type, unsupported type counts, has_velocity)."""
    steps = ego_arrays["xy"].shape[0]
    kind, static_type, unsupported = [], [], {}
    rows = {k: [] for k in ("xy", "heading", "velocity", "valid", "width", "length")}
    has_velocity = []
    for tid in ids:
        track = by_id[tid]
        t = str(track.get("type", "UNSET")).upper()
        k = _AGENT_TYPES.get(t, STATIC if t in _STATIC_TYPES or "SIGN" in t else -1)
        if tid == sdc:
            k = VEHICLE
        if k < 0:
            unsupported[t] = unsupported.get(t, 0) + 1
        kind.append(k)
        static_type.append(_STATIC_TYPES.get(t, CZONE_SIGN if "SIGN" in t else GENERIC) if k == STATIC else -1)
        a = ego_arrays if tid == sdc else _track_arrays(track, tid, steps)
        rows["xy"].append(a["xy"])
        rows["valid"].append(a["valid"])
        has_velocity.append(a["velocity"] is not None)
        rows["velocity"].append(a["velocity"] if a["velocity"] is not None else np.zeros((steps, 2)))
        rows["heading"].append(a["heading"] if a["heading"] is not None else np.full(steps, np.nan))
        default = _DEFAULT_SIZE[k if k >= 0 else VEHICLE]
        for n, key in enumerate(("width", "length")):
            rows[key].append(a["size"][n] if a["size"][n] is not None else np.full(steps, default[n]))
    arrays = {k: np.stack(v) for k, v in rows.items()}
    valid = arrays["valid"]
    velocity = np.where(valid[..., None] & np.isfinite(arrays["velocity"]), arrays["velocity"], 0.0)
    for n in np.flatnonzero(~np.array(has_velocity)):  # no velocity logged: differences of the positions
        velocity[n] = smooth_derivative(arrays["xy"][n], valid[n], VELOCITY_WINDOW, source_dt)
    arrays["velocity"] = velocity
    heading = arrays["heading"]
    for n in np.flatnonzero(~np.isfinite(heading).all(axis=1)):  # no heading logged: the direction of motion
        speed = np.linalg.norm(velocity[n], axis=-1)
        moving = valid[n] & (speed > 0.5) & ~np.isfinite(heading[n])
        motion = np.where(moving, np.arctan2(velocity[n, :, 1], velocity[n, :, 0]), np.nan)
        known = np.where(np.isfinite(heading[n]), heading[n], motion)
        last = np.maximum.accumulate(np.where(np.isfinite(known), np.arange(steps), 0))  # hold the last known one
        heading[n] = np.where(np.isfinite(known[last]), known[last], 0.0)
    return arrays, kind, static_type, unsupported, has_velocity


def _read_lights(dynamic: Mapping, lanes: Lanes, steps: int) -> np.ndarray:
    """[L, T] int8 state of each lane's traffic light (UNKNOWN without one)."""
    lane_index = {fid: n for n, fid in enumerate(lanes.ids)}
    lights = np.full((len(lanes), steps), UNKNOWN, np.int8)
    for lid, light in dynamic.items():
        lane = str(light.get("lane", lid))
        states = (light.get("state") or {}).get("object_state")
        if lane not in lane_index or states is None or len(states) != steps:
            continue
        code = np.array([_light_state(s) for s in states], np.int8)
        row = lane_index[lane]
        lights[row] = np.where(lights[row] == UNKNOWN, code, lights[row])
    return lights


def _checked_kinematics(name, ids, e, arrays, valid, kind, logged, check_kinematics):
    """Impossible frames repaired or dropped (the ego's are only marked, in ``check.dropped``), then derived velocities
    re-derived: (xy, heading, velocity, valid, velocities derived?, glitches.CheckResult)."""
    xy, heading, velocity = arrays["xy"], arrays["heading"], arrays["velocity"]
    derived = bool(logged.any()) and _velocities_are_derived(xy[logged], velocity[logged], valid[logged], DT)
    check = glitches.CheckResult(xy, heading, velocity, np.zeros_like(valid), [])
    if check_kinematics:
        check = glitches.check_tracks(ids, xy, heading, velocity, valid, kind, logged & (not derived), DT)
        _log_glitches(name, check.glitches, ids[e])
        xy, heading, velocity = check.xy, check.heading, check.velocity
        others = np.arange(len(ids)) != e
        valid = valid & ~(check.dropped & others[:, None])  # other agents: unobserved where not repairable
    for n in range(len(ids)):
        if derived or not logged[n]:
            velocity[n] = smooth_derivative(xy[n], valid[n], VELOCITY_WINDOW)
    return xy, geometry.wrap_angle(np.where(valid, heading, 0.0)), velocity, valid, derived, check


def _ego_kinematics(xy, heading, velocity, valid, size, at_centre: bool):
    """The ego's rear-axle position and velocity (moved back from the box centre if ``at_centre``), acceleration,
    yaw rate and logged (width, length)."""
    yaw_rate = smooth_derivative(np.unwrap(heading), valid, VELOCITY_WINDOW)
    if at_centre:
        direction = np.stack([np.cos(heading), np.sin(heading)], -1)
        normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
        xy = np.where(valid[:, None], xy - EGO_REAR_AXLE_TO_CENTER * direction, 0.0)
        turning = EGO_REAR_AXLE_TO_CENTER * yaw_rate[:, None] * normal  # the centre also moves with the yaw rate
        velocity = np.where(valid[:, None], velocity - turning, 0.0)
    accel = smooth_derivative(velocity, valid, ACCEL_WINDOW)
    valid_sizes = size[valid] if valid.any() else size
    ego_w, ego_l = np.median(valid_sizes, axis=0)
    ego_size = (float(min(ego_w, ego_l)), float(max(ego_w, ego_l)))  # nuScenes' converter swaps the ego's
    return xy, velocity, accel, yaw_rate, ego_size


def _log_glitches(name: str, found: Sequence[glitches.Glitch], ego: str) -> None:
    """One warning per ego glitch, one line of counts (by field and action) for the other agents' glitches."""
    counts: dict[str, int] = {}
    for g in found:
        if g.track == ego:
            log.warning("%s: the ego's %s", name, g.describe())
        else:
            key = f"{g.field} {g.action}"
            counts[key] = counts.get(key, 0) + g.frames
    if counts:
        log.warning("%s: other agents' impossible frames: %s", name,
                    ", ".join(f"{key} {n}" for key, n in sorted(counts.items())))


# ----------------------------------------------------------------------------------------------------------------
# Route lanes.


def lane_membership(polygons: np.ndarray, centre: np.ndarray, points: np.ndarray, headings: np.ndarray,
                    max_angle: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Which lanes hold which points: ([L, Q] point q inside polygon l with the lane's heading at its nearest centre
    point within ``max_angle``, [L, Q] that heading difference, inf elsewhere).

    Args:
      polygons: [L, V, 2] lane polygons; centre: [L, P, 2] their centre lines; points: [Q, 2]; headings: [Q].
    """
    inside = np.zeros((len(polygons), len(points)), bool)
    diff = np.full((len(polygons), len(points)), np.inf)
    if len(polygons) == 0 or len(points) == 0:
        return inside, diff
    lane_heading = geometry.tangent_headings(centre)
    lo, hi = polygons.min(1), polygons.max(1)
    for n in range(len(polygons)):
        q = np.flatnonzero(np.all((points >= lo[n]) & (points <= hi[n]), axis=-1))
        if len(q) == 0:
            continue
        q = q[geometry.point_in_polygon(points[q], polygons[n])]
        if len(q) == 0:
            continue
        nearest = np.argmin(np.linalg.norm(points[q, None] - centre[n][None], axis=-1), axis=1)
        d = np.abs(geometry.wrap_angle(headings[q] - lane_heading[n][nearest]))
        ok = d <= max_angle
        inside[n, q[ok]], diff[n, q[ok]] = True, d[ok]
    return inside, diff


def match_path(lanes: Lanes, points: np.ndarray, headings: np.ndarray) -> list[int]:
    """The lanes a driven path runs along, in order: at each point the current lane while it still holds the point,
    else one of its successors, else the candidate with the smallest heading difference."""
    inside, diff = lane_membership(lanes.polygons(SIM_LANE_POINTS), lanes.polylines(SIM_LANE_POINTS)[0], points,
                                   headings, ROUTE_ANGLE)
    sequence, current = [], -1
    for q in range(len(points)):
        candidates = np.flatnonzero(inside[:, q])
        if len(candidates) == 0 or current in candidates:
            continue
        following = [c for c in candidates if current >= 0 and c in lanes.successors[current]]
        pool = np.array(following) if following else candidates
        current = int(pool[np.argmin(diff[pool, q])])
        if current not in sequence:
            sequence.append(current)
    return sequence


def _reachable(lanes: Lanes, start: int, goal: int) -> bool:
    return goal in lanes.successors[start] or bool(_bridge(lanes, start, goal))


def route_lanes(src: SourceScene) -> list[int]:
    """The route's lane rows in driving order (see the module docstring)."""
    lanes = src.lanes
    ok = src.valid[src.ego]
    sequence = match_path(lanes, src.xy[src.ego][ok], src.heading[src.ego][ok])
    # Drop detours: a lane from which the next one cannot be reached while the previous one reaches it.
    n = 1
    while n < len(sequence) - 1:
        a, x, b = sequence[n - 1], sequence[n], sequence[n + 1]
        if not (_reachable(lanes, a, x) and _reachable(lanes, x, b)) and _reachable(lanes, a, b):
            del sequence[n]
        else:
            n += 1
    route = []
    for lane in sequence:
        if route and lane not in lanes.successors[route[-1]]:
            route += _bridge(lanes, route[-1], lane)
        route.append(lane)
    out = []
    for lane in route:  # the roadblock: lateral neighbours, except across intersections (turns next to turns)
        lateral = [] if lanes.is_connector[lane] else lanes.left_neighbors[lane] + lanes.right_neighbors[lane]
        for member in [lane] + [m for m in lateral if not lanes.is_connector[m]]:
            if member not in out:
                out.append(member)
    return out


def _bridge(lanes: Lanes, start: int, goal: int) -> list[int]:
    """The lanes strictly between ``start`` and ``goal`` on the shortest exit-lane chain (<= BRIDGE_DEPTH), or []."""
    frontier, parent = [start], {start: None}
    for _ in range(BRIDGE_DEPTH + 1):
        nxt = []
        for lane in frontier:
            for succ in lanes.successors[lane]:
                if succ in parent:
                    continue
                parent[succ] = lane
                if succ == goal:
                    chain, node = [], parent[goal]
                    while node != start:
                        chain.append(node)
                        node = parent[node]
                    return chain[::-1]
                nxt.append(succ)
        frontier = nxt
    return []


# ----------------------------------------------------------------------------------------------------------------
# Windows.


def min_past_frames(data_config, min_past_steps: int | None = None, anchor: int | None = None) -> int:
    """Logged past frames (current included) a window needs: ``min_past_steps`` if given, else the full
    ``time_len``, except that the source's own current step (``current_time_index``: Waymo's 1.1 s of history) is
    always admitted."""
    if min_past_steps is not None:
        return min_past_steps
    return data_config.time_len if anchor is None else max(1, min(data_config.time_len, anchor + 1))


def window_starts(num_steps: int, data_config, stride: int, sim_future: int, min_past_steps: int | None = None,
                  anchor: int | None = None) -> list[int]:
    """Current steps of the windows of a log of ``num_steps`` 10 Hz steps.

    Windows sit on the grid ``anchor + k * stride`` (anchor: the source's current_time_index, else ``time_len - 1``)
    and need :func:`min_past_frames` logged past frames (the frames before the log are padded as invalid, zeros)
    and ``max(future_len, sim_future)`` future steps.
    """
    past = min_past_frames(data_config, min_past_steps, anchor)
    future = max(data_config.future_len, sim_future)
    anchor = data_config.time_len - 1 if anchor is None else anchor
    first = anchor - ((anchor - (past - 1)) // stride) * stride
    return list(range(first, num_steps - future, stride))


def _window_index(current: int, time_len: int, length: int, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Source step indices (clamped) of a window and which of them exist in the log."""
    steps = np.arange(current - time_len + 1, current - time_len + 1 + length)
    return np.clip(steps, 0, num_steps - 1), (steps >= 0) & (steps < num_steps)


def _check_ego_observed(src: SourceScene, idx: np.ndarray, present: np.ndarray) -> None:
    """Raises SkipWindow where the ego is unobserved, or has an unrepairable glitch, at a window step in the log."""
    missing = present & ~src.valid[src.ego, idx]
    if missing.any():
        k = int(np.argmax(missing))
        raise SkipWindow("ego_invalid", f"ego unobserved at window step {k} (source step {int(idx[k])})")
    if src.ego_dropped is not None and (present & src.ego_dropped[idx]).any():
        raise SkipWindow("glitch", _ego_glitch_detail(src, idx[present]))


def _ego_track(src: SourceScene, frame: EgoFrame, idx: np.ndarray) -> dict:
    """The ego's window [W] in ``frame``: ``xy``, ``heading``, ``velocity``, ``accel``, ``yaw_rate``."""
    e = src.ego
    return {
        "xy": frame.points(src.xy[e, idx]),
        "heading": frame.headings(src.heading[e, idx]),
        "velocity": frame.vectors(src.velocity[e, idx]),
        "accel": frame.vectors(src.ego_accel[idx]),
        "yaw_rate": src.ego_yaw_rate[idx],
    }


@dataclasses.dataclass(frozen=True)
class _WindowTracks:
    """The window's other tracks in the ego frame (the ego row excluded, unsupported types never chosen).

    ``rows`` [N]: their rows in the source; ``kind`` [N]; ``valid``, ``xy``, ``heading``, ``velocity`` per window step
    [N, W, ...] (invalid before the log); ``size`` [N, 2] (:func:`_sizes`); ``distance_now`` [N]: to the ego now.
    """

    rows: np.ndarray
    kind: np.ndarray
    valid: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    size: np.ndarray
    distance_now: np.ndarray


def _window_tracks(src: SourceScene, frame: EgoFrame, idx: np.ndarray, present: np.ndarray, now: int) -> _WindowTracks:
    """The other tracks of the window (:class:`_WindowTracks`)."""
    others = np.flatnonzero((np.arange(len(src.ids)) != src.ego) & (src.kind >= 0))
    valid = src.valid[others][:, idx] & present[None]
    xy = frame.points(src.xy[others][:, idx])
    return _WindowTracks(rows=others, kind=src.kind[others], valid=valid, xy=xy,
                         heading=frame.headings(src.heading[others][:, idx]),
                         velocity=frame.vectors(src.velocity[others][:, idx]),
                         size=_sizes(src.size[others][:, idx], valid, now),
                         distance_now=np.linalg.norm(xy[:, now], axis=-1))


def _fill_neighbours(scene: dict, tracks: _WindowTracks, present: np.ndarray, now: int, data_config) -> np.ndarray:
    """Writes ``neighbor_agents_past`` / ``neighbor_agents_future`` and returns the chosen rows of ``tracks``
    (:func:`select_neighbours`)."""
    c = data_config
    tl, future_len = c.time_len, c.future_len
    future = slice(now + 1, now + 1 + future_len)
    chosen = select_neighbours(tracks.kind, tracks.valid[:, now], tracks.distance_now, c.agent_num)
    past = np.arange(tl)
    # A past frame the agent was not seen in repeats its nearest observed frame.
    frames = past[nearest_fill(tracks.valid[chosen][:, past])] if len(chosen) else np.zeros((0, tl), np.int64)
    rows = chosen[:, None]
    h = tracks.heading[rows, frames]
    sizes = np.broadcast_to(tracks.size[chosen][:, None, :], h.shape + (2,))
    one_hot = np.broadcast_to(np.eye(3)[tracks.kind[chosen]][:, None, :], h.shape + (3,))
    past_rows = np.concatenate([tracks.xy[rows, frames], np.cos(h)[..., None], np.sin(h)[..., None],
                                tracks.velocity[rows, frames], sizes, one_hot], -1)
    past_rows = np.where(present[:tl, None], past_rows, 0.0)  # before the log: invalid, all zero
    scene["neighbor_agents_past"] = padded(past_rows.reshape(len(chosen), tl, c.agent_state_dim), c.agent_num)
    future_rows = np.concatenate([tracks.xy[chosen, future], tracks.heading[chosen, future][..., None]], -1)
    future_rows = np.where(tracks.valid[chosen, future][..., None], future_rows, 0.0)
    scene["neighbor_agents_future"] = padded(future_rows.reshape(len(chosen), future_len, 3), c.agent_num)
    return chosen


def _fill_static_objects(scene: dict, src: SourceScene, tracks: _WindowTracks, now: int, data_config) -> np.ndarray:
    """Writes ``static_objects`` (the nearest static tracks seen now) and returns their rows of ``tracks``."""
    c = data_config
    kind, distance_now = tracks.kind, tracks.distance_now
    statics = np.flatnonzero((kind == STATIC) & tracks.valid[:, now])
    statics = statics[np.argsort(distance_now[statics], kind="stable")][: c.static_objects_num]
    hs = tracks.heading[statics, now]
    static_rows = np.concatenate([tracks.xy[statics, now], np.cos(hs)[:, None], np.sin(hs)[:, None],
                                  tracks.size[statics], np.eye(4)[src.static_type[tracks.rows][statics]]], -1)
    scene["static_objects"] = padded(static_rows.reshape(len(statics), c.static_objects_state_dim),
                                      c.static_objects_num)
    return statics


def _fill_lanes(scene: dict, src: SourceScene, route: Sequence[int], frame: EgoFrame, current: int,
                data_config) -> None:
    """Writes the lane and route-lane keys (:func:`fill_lane_slots`) with the lights at ``current``.

    Raises:
      SkipWindow: no lane lies within :data:`QUERY_RADIUS` of the ego.
    """
    lanes = src.lanes
    lane_distance = _lane_distances(lanes, frame)
    if not (lane_distance <= QUERY_RADIUS).any():
        raise SkipWindow("no_lanes", f"no lane within {QUERY_RADIUS:.0f} m of the ego")
    light_now = src.lights[:, current]
    on_route = np.zeros(len(lanes), bool)
    on_route[list(route)] = True
    fill_lane_slots(scene, data_config, frame, lanes.polylines, lane_distance, on_route, light_now, lanes.speed_limit,
                    lanes.has_speed_limit)


def _window_keys(src: SourceScene, current: int, length: int, now: int, time_len: int) -> dict:
    """The window's bookkeeping keys: its ``sim_*`` length, current index and step, ``map_name``, ``token`` and the
    ``meta_*`` provenance."""
    return {
        "sim_num_steps": np.int32(length),
        "sim_current_index": np.int32(now),
        "sim_dt": np.float32(DT),
        "map_name": np.array(src.map_name),
        "token": np.array(f"{src.scenario_id}_{current:04d}"),
        "meta_dataset": np.array(src.dataset),
        "meta_source_file": np.array(src.name),
        "meta_current_step": np.int32(current),
        "meta_logged_past_steps": np.int32(min(current + 1, time_len)),
        "meta_source_dt": np.float32(src.source_dt),
        "meta_velocity_derived": np.bool_(src.velocity_derived),
        "meta_ego_logged_size": np.array(src.ego_size, np.float32),
    }


def convert_window(src: SourceScene, route: Sequence[int], current: int, data_config, sim_future: int) -> dict:
    """All scene arrays (planner keys, ``sim_*``, ``meta_*``) of the window whose current step is ``current``.

    Raises:
      SkipWindow: the window cannot be converted (``reason`` in :data:`SKIP_REASONS`).
    """
    c = data_config
    tl, future_len = c.time_len, c.future_len
    length = tl + max(future_len, sim_future)
    idx, present = _window_index(current, tl, length, src.num_steps)
    now = tl - 1
    _check_ego_observed(src, idx, present)

    frame = EgoFrame(src.xy[src.ego, current], float(src.heading[src.ego, current]))
    ego = _ego_track(src, frame, idx)
    future = slice(now + 1, now + 1 + future_len)
    scene = {
        "ego_current_state": ego_current_state(ego, now),
        "ego_agent_future": np.concatenate([ego["xy"], ego["heading"][:, None]], -1)[future].astype(np.float32),
    }
    tracks = _window_tracks(src, frame, idx, present, now)
    chosen = _fill_neighbours(scene, tracks, present, now, c)
    statics = _fill_static_objects(scene, src, tracks, now, c)
    _fill_lanes(scene, src, route, frame, current, c)

    lane_rows = _sim_lane_records(scene, src, route, frame, ego["xy"][present], idx)
    _sim_agent_records(scene, src, tracks.rows, chosen, statics, lane_rows, ego, tracks.xy, tracks.heading,
                       tracks.velocity, tracks.valid, tracks.size, present)
    _sim_map_records(scene, src, frame, ego["xy"][present])
    scene.update(_window_keys(src, current, length, now, tl))
    return scene


def _ego_glitch_detail(src: SourceScene, steps: np.ndarray) -> str:
    """Names the ego's unrepairable glitches among the source steps ``steps``."""
    lo, hi = int(steps.min()), int(steps.max())
    found = [g.describe() for g in src.glitches
             if g.track == src.ids[src.ego] and g.action == "dropped" and g.start <= hi and g.end >= lo]
    return "the ego's " + "; ".join(found) + f" (not isolated: more than {glitches.MAX_REPAIR_FRAMES} frames, " \
        f"window steps {lo}-{hi})"


def _sizes(size: np.ndarray, valid: np.ndarray, now: int) -> np.ndarray:
    """[N, 2] width, length: at the current step where valid, else the median over the window's valid steps."""
    out = size[:, now].copy()
    for n in np.flatnonzero(~valid[:, now]):
        if valid[n].any():
            out[n] = np.median(size[n][valid[n]], axis=0)
    return out


def _lane_distances(lanes: Lanes, frame: EgoFrame) -> np.ndarray:
    """[L] minimum distance of each lane's dense centre line to the frame origin."""
    if len(lanes) == 0:
        return np.zeros(0)
    points = np.concatenate(lanes.dense)
    starts = np.cumsum([0] + [len(d) for d in lanes.dense[:-1]])
    local = frame.points(points)
    return np.minimum.reduceat(np.sqrt(local[:, 0] ** 2 + local[:, 1] ** 2), starts)


def _point_lanes(polygons: np.ndarray, centre: np.ndarray, points: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """[Q] lane row (of ``polygons``) holding each point with the smallest heading difference, -1 none."""
    inside, diff = lane_membership(polygons, centre, points, headings)
    return np.where(inside.any(0), np.argmin(diff, axis=0), -1) if len(polygons) else np.full(len(points), -1)


def _sim_lane_records(scene, src: SourceScene, route, frame: EgoFrame, ego_path: np.ndarray, idx) -> dict:
    """Adds the ``sim_lane_*``, ``sim_traffic_light``, ``sim_route_lanes`` keys; returns the kept lanes' polylines."""
    lanes = src.lanes
    centre_all, left_all, right_all = lanes.polylines(SIM_LANE_POINTS)
    path = ego_path[::10]
    if len(lanes):
        samples = frame.points(np.concatenate(lanes.dense))
        starts = np.cumsum([0] + [len(d) for d in lanes.dense[:-1]])
        gap = np.sqrt(((samples[:, None] - path[None]) ** 2).sum(-1)).min(1)
        path_distance = np.minimum.reduceat(gap, starts)
    else:
        path_distance = np.zeros(0)
    keep = np.argsort(path_distance, kind="stable")[:SIM_NUM_LANES]
    new_index = np.full(len(lanes) + 1, -1)
    new_index[keep] = np.arange(len(keep))
    centre, left, right = (frame.points(p[keep]) for p in (centre_all, left_all, right_all))
    scene["sim_lane_centerline"] = padded(centre, SIM_NUM_LANES)
    scene["sim_lane_left"] = padded(left, SIM_NUM_LANES)
    scene["sim_lane_right"] = padded(right, SIM_NUM_LANES)
    scene["sim_lane_valid"] = padded(np.ones(centre.shape[:2], bool), SIM_NUM_LANES, False, bool)
    scene["sim_lane_speed_limit"] = padded(lanes.speed_limit[keep], SIM_NUM_LANES)
    scene["sim_lane_has_speed_limit"] = padded(lanes.has_speed_limit[keep], SIM_NUM_LANES, False, bool)

    def remap(lists, width):
        out = np.full((len(keep), width), -1, np.int64)
        for row, lane in enumerate(keep):
            kept = [int(new_index[m]) for m in lists[lane] if new_index[m] >= 0][:width]
            out[row, : len(kept)] = kept
        return out

    scene["sim_lane_successors"] = padded(remap(lanes.successors, SIM_SUCCESSORS), SIM_NUM_LANES, -1, np.int32)
    scene["sim_lane_left_neighbor"] = padded(remap(lanes.left_neighbors, 1)[:, 0], SIM_NUM_LANES, -1, np.int32)
    scene["sim_lane_right_neighbor"] = padded(remap(lanes.right_neighbors, 1)[:, 0], SIM_NUM_LANES, -1, np.int32)
    scene["sim_lane_roadblock"] = padded(lanes.roadblock[keep], SIM_NUM_LANES, -1, np.int32)
    scene["sim_lane_is_connector"] = padded(lanes.is_connector[keep], SIM_NUM_LANES, False, bool)
    scene["sim_traffic_light"] = padded(src.lights[keep][:, idx], SIM_NUM_LANES, UNKNOWN, np.int8)
    kept_route = [int(new_index[r]) for r in route if new_index[r] >= 0]
    scene["sim_route_lanes"] = padded(np.array(kept_route, np.int64), SIM_ROUTE_LANES, -1, np.int32)
    return {"centre": centre, "polygon": np.concatenate([left, right[:, ::-1]], axis=1)}


def _sim_agent_records(scene, src: SourceScene, others, chosen, statics, lane_rows, ego, xy, heading, velocity, valid,
                       size, present) -> None:
    """Adds the ``sim_ego_*`` and ``sim_agent_*`` keys (rows: the neighbour slots, then the agents nearest the ego's
    logged path)."""
    ego_state = np.concatenate([ego["xy"], ego["heading"][:, None], ego["velocity"], ego["accel"]], -1)
    scene["sim_ego_state"] = ego_state.astype(np.float32)
    polygons, centres = lane_rows["polygon"], lane_rows["centre"]
    ego_lane = _point_lanes(polygons, centres, ego["xy"], ego["heading"])
    scene["sim_ego_lane"] = ego_lane.astype(np.int32)
    scene["sim_ego_size"] = np.array([EGO_WIDTH, EGO_LENGTH], np.float32)
    scene["sim_ego_rear_axle_to_center"] = np.float32(EGO_REAR_AXLE_TO_CENTER)
    scene["sim_ego_wheelbase"] = np.float32(EGO_WHEELBASE)

    path = ego["xy"][present]
    gap = xy[:, :, None] - path[None, None, ::5]
    near = np.sqrt((gap ** 2).sum(-1)).min(-1)
    distance = np.where(valid, near, np.inf).min(axis=1)
    rest = np.setdiff1d(np.flatnonzero(np.isfinite(distance)), chosen)
    rest = rest[np.argsort(distance[rest], kind="stable")]
    rows = np.concatenate([chosen, rest])[:SIM_NUM_AGENTS].astype(np.int64)
    v = valid[rows]
    state = np.concatenate([xy[rows], heading[rows][..., None], velocity[rows]], -1)
    kind = src.kind[others][rows]
    scene["sim_agent_state"] = padded(np.where(v[..., None], state, 0.0), SIM_NUM_AGENTS)
    agent_lane = np.full(v.shape, -1)
    road_user = np.isin(kind, (VEHICLE, BICYCLE))[:, None] & v
    if road_user.any():
        a, t = np.nonzero(road_user)
        agent_lane[a, t] = _point_lanes(polygons, centres, xy[rows][a, t], heading[rows][a, t])
    write_sim_agent_rows(scene, rows, chosen, statics, v, size[rows], kind, src.static_type[others][rows], agent_lane)


def _rectangle(polygon: np.ndarray) -> np.ndarray:
    """[4, 2] a polygon's own four corners, or its oriented bounding box (principal axes)."""
    points = polygon
    if len(points) > 1 and np.linalg.norm(points[0] - points[-1]) < 1e-6:
        points = points[:-1]
    if len(points) == 4:
        return points
    centre = points.mean(0)
    _, _, axes = np.linalg.svd(points - centre)
    local = (points - centre) @ axes.T
    lo, hi = local.min(0), local.max(0)
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    return corners @ axes + centre


def _sim_map_records(scene, src: SourceScene, frame: EgoFrame, ego_path: np.ndarray) -> None:
    """Adds the crosswalks nearest the ego's path and an empty intersection polygon (ScenarioNet has none)."""
    crosswalks = np.zeros((SIM_CROSSWALKS, 4, 2), np.float32)
    crosswalk_valid = np.zeros(SIM_CROSSWALKS, bool)
    if src.crosswalks:
        local = [frame.points(_rectangle(p)) for p in src.crosswalks]
        distance = [np.sqrt(((p[:, None] - ego_path[None, ::10]) ** 2).sum(-1)).min() for p in local]
        for n, k in enumerate(np.argsort(distance, kind="stable")[:SIM_CROSSWALKS]):
            crosswalks[n], crosswalk_valid[n] = local[k], True
    scene["sim_crosswalk_polygon"], scene["sim_crosswalk_valid"] = crosswalks, crosswalk_valid
    scene["sim_intersection_polygon"] = np.zeros((1, SIM_INTERSECTION_VERTICES, 2), np.float32)
    scene["sim_intersection_valid"] = np.zeros((1, SIM_INTERSECTION_VERTICES), bool)


# ----------------------------------------------------------------------------------------------------------------
# Scenes, files, directories.


def convert_scenario(src: SourceScene, data_config, stride: int = 10, sim_future: int | None = None,
                     min_past_steps: int | None = None) -> tuple[list[tuple[int, dict]], list[Skip]]:
    """Every window of one scene: ([(current step, scene arrays)], [skipped windows])."""
    sim_future = data_config.future_len if sim_future is None else sim_future
    if sim_future < data_config.future_len:
        raise ValueError(f"sim_future={sim_future} is shorter than future_len={data_config.future_len}")
    starts = window_starts(src.num_steps, data_config, stride, sim_future, min_past_steps, src.anchor)
    if not starts:
        past = min_past_frames(data_config, min_past_steps, src.anchor)
        need = past + max(data_config.future_len, sim_future)
        return [], [Skip(None, "too_short", f"{src.num_steps} steps at 10 Hz (current_time_index "
                                            f"{src.anchor}); a window needs {need} ({past} past incl. the current "
                                            f"step + {need - past} future)")]
    route = route_lanes(src)
    written, skipped = [], []
    for current in starts:
        try:
            written.append((current, convert_window(src, route, current, data_config, sim_future)))
        except SkipWindow as e:
            skipped.append(Skip(current, e.reason, e.detail))
    return written, skipped


def scene_file_name(scene: Mapping) -> str:
    """``{map_name}_{token}.npz`` (the reference's naming), with path separators replaced."""
    return f"{scene['map_name']}_{scene['token']}.npz".replace("/", "-").replace(" ", "_")


def load_source(path) -> dict:
    """Unpickles one ScenarioNet scene file."""
    with open(path, "rb") as f:
        return pickle.load(f)


@dataclasses.dataclass
class FileReport:
    """What became of one source file: windows kept (and written), dropped with reasons, frames repaired."""

    path: str
    written: list[str] = dataclasses.field(default_factory=list)  # npz paths (none when only validating)
    skipped: list[Skip] = dataclasses.field(default_factory=list)
    failure: str | None = None  # one of FILE_FAILURES
    detail: str = ""
    dataset: str = ""
    steps: int = 0  # at 10 Hz
    kept: list[int] = dataclasses.field(default_factory=list)  # current steps of the windows kept
    short_past: int = 0  # kept windows whose past starts before the log (padded as invalid)
    ego: str = ""
    glitches: list = dataclasses.field(default_factory=list)  # glitches.Glitch

    def frame_counts(self, action: str) -> dict[str, dict[str, int]]:
        """Frames repaired or dropped (``action``), for the ego and the other agents, by field."""
        out = {"ego": {}, "others": {}}
        for g in self.glitches:
            if g.action == action:
                who = out["ego" if g.track == self.ego else "others"]
                who[g.field] = who.get(g.field, 0) + g.frames
        return out

    def as_dict(self) -> dict:
        return {"path": self.path, "scene": Path(self.path).name, "dataset": self.dataset, "steps": self.steps,
                "written": len(self.written), "kept": self.kept, "short_past_windows": self.short_past,
                "failure": self.failure, "detail": self.detail,
                "skipped": [dataclasses.asdict(s) for s in self.skipped],
                "frames_repaired": self.frame_counts("repaired"), "frames_dropped": self.frame_counts("dropped"),
                "glitches": [dict(dataclasses.asdict(g), description=g.describe()) for g in self.glitches]}


def convert_file(path, out_dir, data_config, stride: int = 10, sim_future: int | None = None,
                 min_past_steps: int | None = None, compress: bool = True, write: bool = True) -> FileReport:
    """Converts one ScenarioNet pickle into ``out_dir``; every skipped window is logged and reported.

    ``write=False`` validates only: every window is converted and checked against the data config, nothing is
    written (``out_dir`` may be None).
    """
    path = Path(path)
    report = FileReport(str(path))
    try:
        raw = load_source(path)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError) as e:
        report.failure, report.detail = "unreadable", f"{type(e).__name__}: {e}"
        log.warning("%s: unreadable (%s)", path, report.detail)
        return report
    try:
        src = read_scenario(raw, path.name)
    except ScenarioFormatError as e:
        report.failure, report.detail = "bad_format", str(e)
        log.warning("%s: %s", path, e)
        return report
    report.dataset, report.steps = src.dataset, src.num_steps
    report.ego, report.glitches = src.ids[src.ego], src.glitches
    written, report.skipped = convert_scenario(src, data_config, stride, sim_future, min_past_steps)
    for current, scene in written:
        try:
            if write:
                target = Path(out_dir) / scene_file_name(scene)
                io.save_scene(target, scene, data_config, compress=compress)
                report.written.append(str(target))
            else:
                io.validate_scene(scene, data_config, scene_file_name(scene))
        except io.SceneFileError as e:
            report.skipped.append(Skip(current, "invalid_scene", str(e)))
            continue
        report.kept.append(current)
        report.short_past += int(scene["meta_logged_past_steps"]) < data_config.time_len
    report.skipped.sort(key=lambda skip: -1 if skip.step is None else skip.step)
    for skip in report.skipped:
        where = "whole file" if skip.step is None else f"window at step {skip.step}"
        log.warning("%s: %s skipped (%s: %s)", path.name, where, skip.reason, skip.detail)
    return report


SUMMARY_FILE = "dataset_summary.pkl"  # ScenarioNet database: scene file name -> metadata dict
MAPPING_FILE = "dataset_mapping.pkl"  # scene file name -> folder holding it, relative to the database


class DatabaseError(ValueError):
    """A ScenarioNet database's summary or mapping is unreadable or inconsistent (the message names the file)."""


def _load_index(path: Path) -> Mapping:
    try:
        value = load_source(path)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError) as e:
        raise DatabaseError(f"{path}: unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(value, Mapping):
        raise DatabaseError(f"{path}: expected a dict keyed by scene file name, got {type(value).__name__}")
    return value


def database_files(folder) -> list[Path]:
    """The scene files of a ScenarioNet database directory, in its summary's order.

    ScenarioNet writes ``dataset_summary.pkl`` (scene file name -> metadata) and ``dataset_mapping.pkl`` (scene
    file name -> the folder holding it, relative to the database: ``""`` for the database itself, a worker
    subfolder such as ``nuscenes_0`` for converted or merged ones). Without a mapping every scene lies beside the
    summary (ScenarioNet's own fallback).

    Raises:
      DatabaseError: the summary or mapping is unreadable, or a summary entry has no mapping entry.
      FileNotFoundError: a listed scene file does not exist (naming the entry and the path looked at).
    """
    folder = Path(folder)
    summary = _load_index(folder / SUMMARY_FILE)
    mapping = _load_index(folder / MAPPING_FILE) if (folder / MAPPING_FILE).exists() else {}
    files, missing = [], []
    for name in summary:
        if mapping and name not in mapping:
            raise DatabaseError(f"{folder / MAPPING_FILE}: no entry for '{name}' (listed in {SUMMARY_FILE})")
        path = folder / str(mapping.get(name, "")) / str(name)
        files.append(path)
        if not path.is_file():
            missing.append((name, path))
    if missing:
        (name, path), more = missing[0], len(missing) - 1
        extra = f" ({more} more of the {len(files)} entries missing)" if more else ""
        raise FileNotFoundError(f"{folder / SUMMARY_FILE}: entry '{name}' -> {path}: no such file{extra}")
    return files


def source_files(sources: Iterable) -> list[Path]:
    """The scene pickles of the given sources: files; ScenarioNet databases (a directory with
    ``dataset_summary.pkl``, read through its summary and mapping); other directories' ``*.pkl`` (sorted, not
    recursive)."""
    files = []
    for source in sources:
        source = Path(source)
        if source.is_dir() and (source / SUMMARY_FILE).is_file():
            files += database_files(source)
        elif source.is_dir():
            files += sorted(p for p in source.glob("*.pkl") if p.name not in (SUMMARY_FILE, MAPPING_FILE))
        elif source.exists():
            files.append(source)
        else:
            raise FileNotFoundError(f"{source}: no such file or directory")
    return files


def summarize(reports: Sequence[FileReport]) -> dict:
    """Counts over files: windows kept / written, skipped windows by reason, failed files by reason, frames
    repaired and dropped (ego and other agents, by field), kept windows with a short past."""
    by_reason = {r: 0 for r in SKIP_REASONS}
    failures = {r: 0 for r in FILE_FAILURES}
    frames = {action: {"ego": {}, "others": {}} for action in ("repaired", "dropped")}
    for report in reports:
        for skip in report.skipped:
            by_reason[skip.reason] += 1
        if report.failure:
            failures[report.failure] += 1
        for action, total in frames.items():
            for who, counts in report.frame_counts(action).items():
                for field, n in counts.items():
                    total[who][field] = total[who].get(field, 0) + n
    return {"files": len(reports), "files_converted": sum(1 for r in reports if r.kept),
            "files_failed": sum(failures.values()), "failed_by_reason": failures,
            "windows_kept": sum(len(r.kept) for r in reports),
            "windows_written": sum(len(r.written) for r in reports),
            "windows_skipped": sum(by_reason.values()), "skipped_by_reason": by_reason,
            "windows_short_past": sum(r.short_past for r in reports),
            "frames_repaired": frames["repaired"], "frames_dropped": frames["dropped"]}
