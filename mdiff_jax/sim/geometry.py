"""Geometry kernels for the closed-loop simulator and metrics (closed_loop_metrics.md §7 "Geometry kernels").

Every function works on single objects and broadcasts / ``vmap``s; static shapes, masks instead of ragged lists.
"""

from __future__ import annotations

import jax.numpy as jnp

from mdiff_jax.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WHEELBASE, EGO_WIDTH, wrap_angle  # noqa: F401

# A box corner at least this far from every drivable polygon is off road (nuPlan drivable-area compliance, §8.2);
# the GRPO off-road reward (mdiff_jax.rl.rewards) uses the same tolerance.
DRIVABLE_TOLERANCE = 0.3


def box_corners(x, y, heading, width, length):
    """Oriented-box corners [..., 4, 2] in the order [FL, RL, RR, FR] (§3, §7)."""
    c, s = jnp.cos(heading), jnp.sin(heading)
    hl, hw = length / 2, width / 2
    lon = jnp.stack([hl, -hl, -hl, hl], -1)
    lat = jnp.stack([hw, hw, -hw, -hw], -1)
    cx = x[..., None] + lon * c[..., None] - lat * s[..., None]
    cy = y[..., None] + lon * s[..., None] + lat * c[..., None]
    return jnp.stack([cx, cy], -1)


def ego_center(pose):
    """Box centre pose [..., 3] from rear-axle poses [..., 3] (§3)."""
    return jnp.concatenate([pose[..., :2] + EGO_REAR_AXLE_TO_CENTER * jnp.stack(
        [jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])], -1), pose[..., 2:3]], -1)


def ego_corners(pose):
    """Ego box corners [..., 4, 2] from rear-axle poses [..., 3]."""
    c = ego_center(pose)
    shape = c.shape[:-1]
    return box_corners(c[..., 0], c[..., 1], c[..., 2], jnp.full(shape, EGO_WIDTH), jnp.full(shape, EGO_LENGTH))


def _edge_normals(poly):
    """Edge normals [..., V, 2] of a closed convex polygon [..., V, 2]."""
    edge = jnp.roll(poly, -1, axis=-2) - poly
    return jnp.stack([-edge[..., 1], edge[..., 0]], -1)


def convex_overlap(a, b, touching: bool = True):
    """Separating-axis test between two convex polygons [..., Va, 2] and [..., Vb, 2] (§7: OBB-OBB, segment-OBB).

    A segment is a 2-vertex polygon (its two edges share one normal). ``touching=True`` counts contact as overlap
    (shapely ``intersects`` parity).
    """
    batch = jnp.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = jnp.broadcast_to(a, batch + a.shape[-2:])
    b = jnp.broadcast_to(b, batch + b.shape[-2:])
    axes = jnp.concatenate([_edge_normals(a), _edge_normals(b)], axis=-2)  # [..., K, 2]
    pa = jnp.einsum("...kd,...vd->...kv", axes, a)
    pb = jnp.einsum("...kd,...vd->...kv", axes, b)
    gap1 = pb.min(-1) - pa.max(-1)
    gap2 = pa.min(-1) - pb.max(-1)
    sep = jnp.maximum(gap1, gap2)
    if touching:
        return jnp.all(sep <= 0.0, axis=-1)
    return jnp.all(sep < 0.0, axis=-1)


def point_in_polygon(point, poly, valid):
    """Crossing-number test of points [..., 2] in (non-convex) polygons [..., V, 2] with vertex mask [..., V] (§7).

    Invalid vertices are skipped: the polygon is the valid vertices in order, closed from the last to the first.
    """
    idx = jnp.arange(poly.shape[-2])
    n = valid.sum(-1, keepdims=True)
    # Next valid vertex index (valid vertices are a prefix in every table this project builds).
    nxt = jnp.where(idx + 1 < n, idx + 1, 0)
    q = jnp.take_along_axis(poly, jnp.broadcast_to(nxt[..., None], poly.shape), axis=-2)
    px, py = point[..., None, 0], point[..., None, 1]
    x1, y1, x2, y2 = poly[..., 0], poly[..., 1], q[..., 0], q[..., 1]
    crosses = (y1 > py) != (y2 > py)
    xint = x1 + (py - y1) * (x2 - x1) / jnp.where(y2 == y1, 1e-12, y2 - y1)
    hit = crosses & (px < xint) & valid
    return (hit.sum(-1) % 2) == 1


def point_segment_distance(point, a, b):
    """Distance from points [..., 2] to segments a-b [..., 2]."""
    ab = b - a
    t = jnp.clip(jnp.sum((point - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(point - (a + t[..., None] * ab), axis=-1)


def point_polygon_distance(point, poly, valid):
    """Distance from points [..., 2] to polygons [..., V, 2] (0 inside, inf for an empty polygon) (§7)."""
    idx = jnp.arange(poly.shape[-2])
    n = valid.sum(-1, keepdims=True)
    nxt = jnp.where(idx + 1 < n, idx + 1, 0)
    q = jnp.take_along_axis(poly, jnp.broadcast_to(nxt[..., None], poly.shape), axis=-2)
    d = point_segment_distance(point[..., None, :], poly, q)
    d = jnp.where(valid, d, jnp.inf).min(-1)
    return jnp.where(point_in_polygon(point, poly, valid), 0.0, d)


def project_polyline(point, line, valid):
    """shapely-style ``project`` of points [..., 2] on polylines [..., Q, 2] with point mask [..., Q] (§7).

    Returns:
      (s, lateral distance, segment heading): arc length of the nearest point (first segment on ties), its distance,
      and the heading of that segment.
    """
    a, b = line[..., :-1, :], line[..., 1:, :]
    seg_valid = valid[..., :-1] & valid[..., 1:]
    ab = b - a
    seg_len = jnp.linalg.norm(ab, axis=-1)
    t = jnp.clip(jnp.sum((point[..., None, :] - a) * ab, -1) / jnp.maximum(seg_len ** 2, 1e-12), 0.0, 1.0)
    foot = a + t[..., None] * ab
    dist = jnp.where(seg_valid, jnp.linalg.norm(point[..., None, :] - foot, axis=-1), jnp.inf)
    k = jnp.argmin(dist, axis=-1)
    cum = jnp.concatenate([jnp.zeros_like(seg_len[..., :1]), jnp.cumsum(jnp.where(seg_valid, seg_len, 0.0), -1)], -1)
    take = lambda arr: jnp.take_along_axis(jnp.broadcast_to(arr, dist.shape), k[..., None], axis=-1)[..., 0]
    s = take(cum[..., :-1]) + take(t) * take(seg_len)
    heading = jnp.arctan2(take(ab[..., 1]), take(ab[..., 0]))
    return s, take(dist), heading


def lane_polygons(left, right, valid):
    """Lane polygons [..., 2Q, 2] (left boundary, then the right one reversed) and their vertex masks (§8.0).

    Valid vertices come first so :func:`point_in_polygon` closes the ring correctly.
    """
    n = valid.sum(-1, keepdims=True)
    q = left.shape[-2]
    idx = jnp.arange(2 * q)
    # Vertex i < n: left[i]; n <= i < 2n: right[2n - 1 - i]; else padding.
    li = jnp.clip(idx, 0, q - 1)
    ri = jnp.clip(2 * n - 1 - idx, 0, q - 1)
    lv = jnp.take_along_axis(left, jnp.broadcast_to(li[..., None], left.shape[:-2] + (2 * q, 2)), axis=-2)
    rv = jnp.take_along_axis(right, jnp.broadcast_to(ri[..., None], right.shape[:-2] + (2 * q, 2)), axis=-2)
    poly = jnp.where((idx < n)[..., None], lv, rv)
    return poly, idx < 2 * n
