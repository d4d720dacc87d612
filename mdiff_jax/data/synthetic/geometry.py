"""Planar geometry for the synthetic scene generator: polylines, smooth curves, frames and oriented boxes.

Everything is numpy and vectorised over leading axes; angles are radians, lengths metres.
"""

from __future__ import annotations

import functools

import numpy as np

from mdiff_jax.constants import wrap_angle  # noqa: F401  (the one definition, used as geometry.wrap_angle)


def arc_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length along the second-to-last axis of ``points`` [..., P, 2] -> [..., P] (0 first)."""
    step = np.diff(points, axis=-2)
    if step.shape[-1] == 2:
        steps = np.sqrt(step[..., 0] ** 2 + step[..., 1] ** 2)  # np.linalg.norm(step, axis=-1), without its overhead
    else:
        steps = np.linalg.norm(step, axis=-1)
    out = np.empty(points.shape[:-1], steps.dtype)
    out[..., 0] = 0.0
    np.cumsum(steps, axis=-1, out=out[..., 1:])
    return out


def resample_polyline(points: np.ndarray, num_points: int, s: np.ndarray | None = None) -> np.ndarray:
    """Resamples one polyline [P, 2] to ``num_points`` points equally spaced by arc length (ends kept).

    ``s``: the polyline's :func:`arc_lengths`, if already known.
    """
    s = arc_lengths(points) if s is None else s
    targets = np.linspace(0.0, s[-1], num_points)
    out = np.empty((num_points, 2))
    out[:, 0], out[:, 1] = np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])
    return out


def resample_polyline_by_spacing(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resamples one polyline [P, 2] to the most points with at least ``spacing`` between them, ends kept."""
    s = arc_lengths(points)
    return resample_polyline(points, max(2, int(np.ceil(s[-1] / spacing)) + 1), s)


def tangent_headings(points: np.ndarray) -> np.ndarray:
    """Heading of the tangent at every point of polylines [..., P, 2] (central differences, one-sided at ends)."""
    tangent = np.gradient(points, axis=-2)
    return np.arctan2(tangent[..., 1], tangent[..., 0])


def smooth_connector(
    start: np.ndarray, start_heading: float, end: np.ndarray, end_heading: float, num_points: int = 200
) -> np.ndarray:
    """A quintic Hermite curve from one pose to another with zero curvature at both ends.

    Zero second derivatives at the ends make the curvature continuous where the curve meets straight lanes, so
    vehicles following it have bounded lateral jerk (a circular arc joined to a straight would step the curvature).

    Args:
      start: [2] start point.
      start_heading: tangent direction at the start.
      end: [2] end point.
      end_heading: tangent direction at the end.
      num_points: samples along the curve parameter (not yet equally spaced by arc length).

    Returns:
      [num_points, 2] points.
    """
    chord = float(np.linalg.norm(end - start))
    # Tangent magnitude ~ chord length gives near-circular turns for 90 degree connectors.
    scale = chord * (1.0 + 0.3 * abs(np.sin(wrap_angle(end_heading - start_heading))))
    t0 = scale * np.array([np.cos(start_heading), np.sin(start_heading)])
    t1 = scale * np.array([np.cos(end_heading), np.sin(end_heading)])
    h00, h10, h01, h11 = _hermite_basis(num_points)
    return h00 * start + h10 * t0 + h01 * end + h11 * t1


@functools.lru_cache(maxsize=8)
def _hermite_basis(num_points: int) -> tuple[np.ndarray, ...]:
    """The quintic Hermite basis [num_points, 1] x 4 of :func:`smooth_connector` (read-only, cached)."""
    u = np.linspace(0.0, 1.0, num_points)[:, None]
    basis = (
        1 - 10 * u**3 + 15 * u**4 - 6 * u**5,
        u - 6 * u**3 + 8 * u**4 - 3 * u**5,
        10 * u**3 - 15 * u**4 + 6 * u**5,
        -4 * u**3 + 7 * u**4 - 3 * u**5,
    )
    for h in basis:
        h.flags.writeable = False
    return basis


def unwrap(p: np.ndarray, axis: int = -1) -> np.ndarray:
    """np.unwrap(p, axis=axis) for float arrays (the same arithmetic, without its generality's overhead)."""
    p = np.asarray(p, np.float64)
    dd = np.diff(p, axis=axis)
    ddmod = np.mod(dd + np.pi, 2 * np.pi) - np.pi
    ddmod[(ddmod == -np.pi) & (dd > 0)] = np.pi
    correction = ddmod - dd
    correction[np.abs(dd) < np.pi] = 0.0
    out = p.copy()
    rest = [slice(None)] * p.ndim
    rest[axis] = slice(1, None)
    out[tuple(rest)] = p[tuple(rest)] + np.cumsum(correction, axis=axis)
    return out


def smoothstep5(u):
    """Quintic smoothstep on [0, 1] (zero first and second derivatives at both ends) and its derivative."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u**2), 30 * u**2 * (1 - u) ** 2


def to_frame(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """Expresses world points [..., 2] in the frame at ``origin`` with x along ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    d = points - origin
    x, y = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    out = np.empty(x.shape + (2,), x.dtype)  # np.stack([x, y], -1) without its overhead
    out[..., 0], out[..., 1] = x, y
    return out


def rotate_vectors(vectors: np.ndarray, angle: float) -> np.ndarray:
    """Rotates vectors [..., 2] by ``angle`` (use -heading to express world vectors in a frame)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * vectors[..., 0] - s * vectors[..., 1], s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)


def box_corners(center: np.ndarray, heading, width, length) -> np.ndarray:
    """Corners [..., 4, 2] of oriented boxes in the order front-left, rear-left, rear-right, front-right."""
    heading, width, length = np.asarray(heading), np.asarray(width), np.asarray(length)
    forward = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * (length / 2)[..., None]
    left = np.stack([-np.sin(heading), np.cos(heading)], axis=-1) * (width / 2)[..., None]
    center = np.asarray(center)
    return np.stack(
        [center + forward + left, center - forward + left, center - forward - left, center + forward - left], axis=-2
    )


def boxes_overlap(corners_a: np.ndarray, corners_b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Separating-axis test between convex quadrilaterals [..., 4, 2] (broadcasting); True where they overlap.

    Args:
      corners_a: corners of the first boxes.
      corners_b: corners of the second boxes.
      margin: boxes closer than this count as overlapping (a positive margin is a safety buffer).
    """
    overlap = None
    for corners in (corners_a, corners_b):
        edges = np.roll(corners, -1, axis=-2) - corners
        axes = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)
        axes = axes / np.maximum(np.linalg.norm(axes, axis=-1, keepdims=True), 1e-9)
        for k in (0, 1):  # two independent axes per rectangle
            axis = axes[..., k, None, :]
            proj_a = np.sum(corners_a * axis, axis=-1)
            proj_b = np.sum(corners_b * axis, axis=-1)
            separated = (proj_a.min(-1) > proj_b.max(-1) + margin) | (proj_b.min(-1) > proj_a.max(-1) + margin)
            overlap = ~separated if overlap is None else overlap & ~separated
    return overlap


def point_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Crossing-number test of points [..., 2] against one simple polygon [V, 2]."""
    x, y = points[..., 0, None], points[..., 1, None]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.concatenate([x0[1:], x0[:1]]), np.concatenate([y0[1:], y0[:1]])  # np.roll(., -1)
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / np.where(y1 == y0, 1e-12, y1 - y0) + x0)
    return np.count_nonzero(crosses, axis=-1) % 2 == 1


def resample_polylines(points: np.ndarray, num_points: int) -> np.ndarray:
    """Resamples many polylines [L, P, 2] to [L, num_points, 2] equally spaced by arc length (vectorised)."""
    L, P = points.shape[:2]
    s = arc_lengths(points)  # [L, P]
    targets = s[:, -1:] * np.linspace(0.0, 1.0, num_points)[None]  # [L, N]
    # Samples at or before each target, by one stable sort of samples and targets per row (samples first on ties):
    # the k-th target lands at position count + k.
    order = np.argsort(np.concatenate([s, targets], axis=1), axis=1, kind="stable")
    count = np.nonzero(order >= P)[1].reshape(L, num_points) - np.arange(num_points)
    index = np.minimum(np.maximum(count - 1, 0), P - 2) + P * np.arange(L)[:, None]  # flat [L, N]
    s0, s1 = s.reshape(-1).take(index), s.reshape(-1).take(index + 1)
    frac = np.minimum(np.maximum((targets - s0) / np.maximum(s1 - s0, 1e-9), 0.0), 1.0)[..., None]
    flat = points.reshape(-1, points.shape[-1])
    return flat.take(index, axis=0) * (1 - frac) + flat.take(index + 1, axis=0) * frac
