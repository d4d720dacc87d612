"""Physically impossible frames in recorded tracks: detection, repair by interpolation, and what cannot be repaired.

Each frame is judged against the motion of its neighbours. A quadratic through the nearest accepted frames (two on
either side; three on one side at the end of a track; all within :data:`MAX_GAP` steps) predicts where the agent
should be. Reaching the logged position instead takes an acceleration of ``2 |error| / tau^2`` within ``tau`` (the
time to the nearest of those frames); reaching the logged heading takes a yaw rate of ``|error| / tau``; and the
step to the nearest accepted neighbour has a speed. A frame whose implied acceleration, yaw rate or step speed
exceeds its agent type's limit (and, where velocities are measured rather than derived, whose velocity needs an
acceleration or speed beyond them) is rejected, the worst first, and its neighbours are judged again without it, so a
single bad frame does not condemn the good frames around it.

Rejected runs of at most :data:`MAX_REPAIR_FRAMES` frames are *repaired*: position, heading and velocity are replaced
by the quadratic through the accepted frames around them (interpolation; at a track's end, extrapolation from the
next three). Longer runs are *not isolated* and are returned as a mask for the caller to drop. Frames that pass are
never touched, so a clean track comes back bit for bit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mdiff_jax.constants import wrap_angle

# Agent kinds, as in mdiff_jax.data.scenarionet (sim_agent_type order).
VEHICLE, PEDESTRIAN, BICYCLE = 0, 1, 2

# One-step limits, set well beyond what each agent can do so that only log errors exceed them.
# Acceleration: road tyres give about 1 g (10 m/s^2) of braking or cornering. 2 g leaves room for position noise at
# 10 Hz and for the kinks of nuScenes' 2 Hz annotations interpolated to 10 Hz (a speed change concentrated at one
# kink reads about 3x its true acceleration), while the ego pose jumps of nuScenes logs (24-300 m/s^2) exceed it.
MAX_ACCEL = 20.0  # m/s^2, every agent type
# Speed: above anything on the roads these logs come from; a teleporting pose exceeds it by far.
MAX_SPEED = {VEHICLE: 70.0, PEDESTRIAN: 15.0, BICYCLE: 50.0}  # m/s (252 km/h; sprint record 12.4; motorcycles)
# Yaw rate: a car's yaw rate is bounded by sqrt(lateral grip / turning radius), about sqrt(10 / 4) = 1.6 rad/s;
# cyclists turn tighter; a pedestrian turning on the spot a full turn per second is beyond a person. A heading that
# flips by pi for one frame (a tracker's front / back confusion) implies 31 rad/s.
MAX_YAW_RATE = {VEHICLE: 2.5, PEDESTRIAN: 2 * np.pi, BICYCLE: 4.0}  # rad/s
MAX_REPAIR_FRAMES = 2  # longest rejected run that is interpolated; longer runs are dropped
MAX_GAP = 5  # steps: farther frames do not predict a frame (0.5 s of unknown motion)
# Frames: an accepted stretch this short between a rejected run too long to repair and other rejected frames is
# rejected with them. A displaced stretch of a few frames is self-consistent, so it is the clean frames at its
# borders that look wrong; the stretch between them is the suspect one.
ISLAND = 10
_NEIGHBOURS = 2  # accepted frames used on each side (three on one side at a track's end)
OFFSETS = np.concatenate([np.arange(-MAX_GAP, 0), np.arange(1, MAX_GAP + 1)])  # the neighbours a frame may use

# What is judged: (ScenarioNet state field, quantity, unit). Velocity checks apply to measured velocities only.
CHECKS = (("position", "acceleration", "m/s^2"), ("position", "speed", "m/s"), ("heading", "yaw rate", "rad/s"),
          ("velocity", "acceleration", "m/s^2"), ("velocity", "speed", "m/s"))


def _limits(kind: int) -> tuple[float, ...]:
    """The limits of CHECKS for an agent kind (inf: not checked)."""
    if kind not in MAX_SPEED:
        return (np.inf,) * len(CHECKS)
    return MAX_ACCEL, MAX_SPEED[kind], MAX_YAW_RATE[kind], MAX_ACCEL, MAX_SPEED[kind]


@dataclasses.dataclass(frozen=True)
class Glitch:
    """A run of rejected frames of one track (steps ``start`` .. ``end`` inclusive, at 10 Hz)."""

    track: str
    field: str  # ScenarioNet state field of the run's worst violation: position, heading or velocity
    quantity: str  # acceleration, speed or yaw rate
    start: int
    end: int
    action: str  # "repaired" or "dropped"
    value: float  # the worst violation of the run, in ``unit``
    limit: float
    unit: str

    @property
    def frames(self) -> int:
        return self.end - self.start + 1

    def describe(self) -> str:
        steps = f"step {self.start}" if self.start == self.end else f"steps {self.start}-{self.end}"
        return (f"track {self.track} {self.field}: {steps} {self.action} ({self.quantity} {self.value:.1f} "
                f"{self.unit} > {self.limit:g})")


def _fit_weights(ok: np.ndarray, skip: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """For every frame of rows [N, T]: the weights [N, T, O] of offsets ``OFFSETS`` used to predict it (the nearest
    accepted frames, two a side, three on one side at an end; never the neighbour at offset ``skip``) and the
    distance [N, T] in steps to the nearest of them."""
    t = ok.shape[1]
    frames = np.arange(t)[:, None] + OFFSETS[None]
    inside = (frames >= 0) & (frames < t)
    if skip is not None:
        inside = inside & (OFFSETS != skip)[None]
    accepted = np.where(inside[None], ok[:, np.clip(frames, 0, t - 1)], False)  # [N, T, O]
    left, right = accepted[..., : MAX_GAP][..., ::-1], accepted[..., MAX_GAP:]  # nearest first
    count_left, count_right = np.cumsum(left, -1), np.cumsum(right, -1)
    total_left, total_right = count_left[..., -1:], count_right[..., -1:]
    keep_left = np.where(total_right > 0, _NEIGHBOURS, _NEIGHBOURS + 1)
    keep_right = np.where(total_left > 0, _NEIGHBOURS, _NEIGHBOURS + 1)
    use_left = left & (count_left <= keep_left)
    use_right = right & (count_right <= keep_right)
    weights = np.concatenate([use_left[..., ::-1], use_right], -1).astype(np.float64)
    nearest = np.where(weights > 0, np.abs(OFFSETS)[None, None], MAX_GAP + 1).min(-1)
    return weights, nearest


def _predict(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted quadratic (linear with two points) through ``values`` [N, T, O, D] at offset 0: [N, T, D]."""
    o = OFFSETS.astype(np.float64)
    basis = np.stack([np.ones_like(o), o, o * o], -1)  # [O, 3]
    gram = np.einsum("nto,oi,oj->ntij", weights, basis, basis)
    gram[..., 2, 2] += 1e-6  # with two points the quadratic term is undetermined: it goes to 0, a straight line
    rhs = np.einsum("nto,oi,ntod->ntid", weights, basis, values)
    usable = weights.sum(-1) >= 2
    gram[~usable] = np.eye(3)
    return np.linalg.solve(gram, rhs)[..., 0, :]


def _gather(values: np.ndarray) -> np.ndarray:
    """[N, T, ...] -> [N, T, O, ...]: each frame's values at OFFSETS (clamped at the ends; weights mask them)."""
    t = values.shape[1]
    frames = np.clip(np.arange(t)[:, None] + OFFSETS[None], 0, t - 1)
    return values[:, frames]


def _scores(xy, heading, velocity, ok, limits, measured, dt, skip=None) -> tuple[np.ndarray, np.ndarray]:
    """Every frame judged against its accepted neighbours (never the one at offset ``skip``): (value / limit
    [N, T, C], values [N, T, C]) for the CHECKS ``C``; 0 where a frame cannot be judged (not accepted, or fewer than
    two neighbours)."""
    weights, nearest = _fit_weights(ok, skip)
    usable = (weights.sum(-1) >= 2) & ok
    tau = np.maximum(nearest, 1) * dt
    near = _gather(xy) - xy[:, :, None]
    accel = 2.0 * np.linalg.norm(_predict(near, weights), axis=-1) / tau ** 2
    step = np.where(weights > 0, np.linalg.norm(near, axis=-1) / (np.abs(OFFSETS) * dt), 0.0).max(-1)
    reference = _reference_heading(heading, weights)
    turn = wrap_angle(_gather(heading) - reference[..., None])[..., None]
    yaw_rate = np.abs(wrap_angle(heading - reference - _predict(turn, weights)[..., 0])) / tau
    velocity_error = np.linalg.norm(_predict(_gather(velocity) - velocity[:, :, None], weights), axis=-1)
    judged = measured[:, None] & usable
    values = np.stack([accel, step, yaw_rate, np.where(judged, velocity_error / tau, 0.0),
                       np.where(judged, np.linalg.norm(velocity, axis=-1), 0.0)], -1)
    values = np.where(usable[..., None], values, 0.0)
    return values / limits[:, None, :], values


def _reference_heading(heading: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """[N, T] the heading of each frame's nearest used neighbour: headings are fitted relative to it, so that they
    stay clear of the +-pi seam even when the frame judged is turned around."""
    t = heading.shape[1]
    order = np.argsort(np.abs(OFFSETS), kind="stable")
    first = order[np.argmax(weights[..., order] > 0, axis=-1)]  # [N, T] index into OFFSETS
    frames = np.clip(np.arange(t)[None] + OFFSETS[first], 0, t - 1)
    return np.take_along_axis(heading, frames, axis=1)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


@dataclasses.dataclass
class CheckResult:
    xy: np.ndarray  # [N, T, 2] with repaired frames replaced
    heading: np.ndarray
    velocity: np.ndarray
    dropped: np.ndarray  # [N, T] bool: frames of runs too long to repair
    glitches: list[Glitch]


def _worst_candidate(xy, heading, velocity, ok, limits, measured, dt):
    """Per row, the frame or pair of adjacent frames that most clearly breaks the limits, judged without itself.

    A pair is scored by the smaller violation of its two frames, each predicted with both left out: two frames
    displaced alike hide each other from one-at-a-time checks (each looks half right beside the other) while their
    clean neighbours look half wrong. Returns (score [N], first frame [N], pair [N] bool, check [N, 2], value [N, 2]).
    """
    args = (xy, heading, velocity, ok, limits, measured, dt)
    alone, alone_values = _scores(*args)
    without_next, next_values = _scores(*args, skip=1)
    without_previous, previous_values = _scores(*args, skip=-1)
    single = alone.max(-1)
    first, second = without_next[:, :-1].max(-1), without_previous[:, 1:].max(-1)
    pair = np.minimum(first, second)
    rows = np.arange(len(xy))
    k1, k2 = single.argmax(-1), pair.argmax(-1)
    use_pair = pair[rows, k2] > single[rows, k1]
    score = np.where(use_pair, pair[rows, k2], single[rows, k1])
    k = np.where(use_pair, k2, k1)
    c_single = alone[rows, k1].argmax(-1)
    c_first, c_second = without_next[rows, k2].argmax(-1), without_previous[rows, k2 + 1].argmax(-1)
    check = np.stack([np.where(use_pair, c_first, c_single), c_second], -1)
    value = np.stack([np.where(use_pair, next_values[rows, k2, c_first], alone_values[rows, k1, c_single]),
                      previous_values[rows, k2 + 1, c_second]], -1)
    return score, k, use_pair, check, value


def reject_frames(xy, heading, velocity, valid, kind, measured, dt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rejects the impossible frames, worst first: (rejected [N, T], check index [N, T], its value [N, T])."""
    ok = valid.copy()
    check = np.full(valid.shape, -1)
    worst = np.zeros(valid.shape)
    limits = np.array([_limits(int(k)) for k in kind], np.float64).reshape(len(kind), len(CHECKS))
    rows = np.flatnonzero(np.isfinite(limits[:, 0]) & (valid.sum(-1) >= 3))
    while len(rows):
        score, k, pair, c, value = _worst_candidate(xy[rows], heading[rows], velocity[rows], ok[rows], limits[rows],
                                                    measured[rows], dt)
        bad = score > 1.0
        rows, k, pair, c, value = rows[bad], k[bad], pair[bad], c[bad], value[bad]
        for frames, which in ((k, slice(None)), (k + 1, pair)):
            ok[rows[which], frames[which]] = False
            check[rows[which], frames[which]] = c[which, int(frames is not k)]
            worst[rows[which], frames[which]] = value[which, int(frames is not k)]
        # A track with most of its frames rejected is judged no further: all of it is dropped below.
        hopeless = (valid[rows] & ~ok[rows]).sum(-1) * 2 > valid[rows].sum(-1)
        ok[rows[hopeless]] = False
        rows = rows[~hopeless]
    return valid & ~ok, check, worst


def check_tracks(ids, xy, heading, velocity, valid, kind, measured, dt: float = 0.1) -> CheckResult:
    """Detects and repairs impossible frames in every track (see the module docstring).

    Args:
      ids: [N] track ids (for the records); xy [N, T, 2], heading [N, T], velocity [N, T, 2], valid [N, T]: the
        tracks at a fixed step ``dt``; kind [N]: agent kinds (others are not checked); measured [N] bool: velocities
        logged by the source rather than derived from positions (only those are judged).

    Returns:
      The arrays with repaired frames replaced (copies where something changed; the inputs otherwise), the mask of
      frames to drop and the glitch records.
    """
    rejected, check, worst = reject_frames(xy, heading, velocity, valid, kind, measured, dt)
    out = CheckResult(xy, heading, velocity, np.zeros_like(valid), [])
    if not rejected.any():
        return out
    out.xy, out.heading, out.velocity = xy.copy(), heading.copy(), velocity.copy()
    rejected = _swallow_islands(rejected, valid)
    ok = valid & ~rejected
    for n in np.flatnonzero(rejected.any(-1)):
        limits = _limits(int(kind[n]))
        for start, end in _runs(rejected[n]):
            at = start + int(np.argmax(worst[n, start:end + 1]))
            c = max(int(check[n, at]), 0)
            repair = end - start + 1 <= MAX_REPAIR_FRAMES and _repairable(ok[n], start, end)
            field, quantity, unit = CHECKS[c]
            out.glitches.append(Glitch(str(ids[n]), field, quantity, start, end, "repaired" if repair else "dropped",
                                       float(worst[n, at]), float(limits[c]), unit))
            if not repair:
                out.dropped[n, start:end + 1] = True
        _repair_row(out, n, ok[n], rejected[n] & ~out.dropped[n])
    return out


def _swallow_islands(rejected: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Joins rejected runs less than ISLAND frames apart where one of them is too long to repair (see ISLAND)."""
    out = rejected.copy()
    for n in np.flatnonzero(rejected.any(-1)):
        runs = _runs(rejected[n])
        for (s0, e0), (s1, e1) in zip(runs[:-1], runs[1:]):
            long_run = max(e0 - s0, e1 - s1) + 1 > MAX_REPAIR_FRAMES
            if long_run and s1 - e0 - 1 < ISLAND:
                out[n, e0 + 1:s1] = valid[n, e0 + 1:s1]
    return out


def _repairable(ok: np.ndarray, start: int, end: int) -> bool:
    """A run can be filled in if every frame of it has two accepted neighbours to fit (within MAX_GAP)."""
    weights, _ = _fit_weights(ok[None])
    return bool((weights[0, start:end + 1].sum(-1) >= 2).all())


def _repair_row(out: CheckResult, n: int, ok: np.ndarray, fix: np.ndarray) -> None:
    """Replaces the frames ``fix`` of row ``n`` by the quadratic through the accepted frames around them."""
    frames = np.flatnonzero(fix)
    if not len(frames):
        return
    weights, _ = _fit_weights(ok[None])
    weights = weights[:, frames]
    for name in ("xy", "velocity"):
        values = getattr(out, name)[n][None]
        near = _gather(values)[:, frames]
        getattr(out, name)[n, frames] = _predict(near, weights)[0]
    h = out.heading[n][None]
    reference = _reference_heading(h, _fit_weights(ok[None])[0])[:, frames]
    turn = wrap_angle(_gather(h)[:, frames] - reference[..., None])[..., None]
    out.heading[n, frames] = wrap_angle(reference[0] + _predict(turn, weights)[0, :, 0])
