"""Euclidean distance from points to the convex hull of a few points (no ROS, numpy only).

Guidance checks how far a plan strays from its waypoints (core/planning.py) with
:func:`hull_distance`: for every sample of a segment, the distance to the hull of the
knots around it. Exact, vectorised over many hulls and many points at once, and robust
to degenerate hulls (coincident, collinear or coplanar points: most waypoint sets are
flat), which rules out a facet enumeration such as Qhull's.

Method: a point outside the hull of m points in R³ is nearest to its boundary, and the
boundary is a union of triangles with vertices among the points, so the distance is the
smallest point–triangle distance over all C(m, 3) triples. A point inside lies in one of
the C(m, 4) tetrahedra (Carathéodory), where the distance is 0. Degenerate triangles and
tetrahedra fall back to their edges (and an edge of zero length to its end point), so
every configuration is handled by the same code. Meant for small m (≤ ~10).
"""
from __future__ import annotations

from itertools import combinations

import numpy as np

__all__ = ['hull_distance', 'segment_distance', 'triangle_distance']

# A triangle whose doubled area is below this fraction of its longest edge squared is
# treated as its three edges; a tetrahedron whose volume is below this fraction of
# (longest edge)³ as its faces. Relative, so the test is scale-free.
_DEGENERATE = 1e-12


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _cross(a, b):
    """a × b over the last axis, written out: np.cross moves axes and costs ~5× more."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def segment_distance(x, a, b):
    """Distance from points x (..., 3) to the segments [a, b] (..., 3) (broadcast)."""
    ab = b - a
    den = _dot(ab, ab)
    with np.errstate(divide='ignore', invalid='ignore'):
        t = np.where(den > 0.0, _dot(x - a, ab) / den, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(x - (a + t[..., None] * ab), axis=-1)


def triangle_distance(x, a, b, c):
    """Distance from points x (..., 3) to the filled triangles (a, b, c) (broadcast).

    Interior: the distance to the plane when the projection falls inside (barycentric
    coordinates ≥ 0); otherwise, and for a degenerate triangle, the nearest edge.
    """
    ab, ac = b - a, c - a
    n = _cross(ab, ac)
    n2 = _dot(n, n)
    edge2 = np.maximum(np.maximum(_dot(ab, ab), _dot(ac, ac)), _dot(c - b, c - b))
    flat = n2 <= _DEGENERATE * edge2 * edge2
    ax = x - a
    with np.errstate(divide='ignore', invalid='ignore'):
        # barycentric coordinates of the projection: x − a = u ab + v ac + w n
        u = _dot(_cross(ax, ac), n) / n2
        v = _dot(_cross(ab, ax), n) / n2
        inside = ~flat & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0)
        plane = np.abs(_dot(ax, n)) / np.sqrt(n2)
    edges = np.minimum(np.minimum(segment_distance(x, a, b), segment_distance(x, b, c)),
                       segment_distance(x, c, a))
    return np.where(inside, plane, edges)


def _inside_tetrahedron(x, a, b, c, d):
    """True where x lies in the (non-degenerate) tetrahedron abcd (broadcast)."""
    e1, e2, e3 = b - a, c - a, d - a
    det = _dot(e1, _cross(e2, e3))
    scale = np.max(np.stack([_dot(e, e) for e in (e1, e2, e3, c - b, d - b, d - c)]),
                   axis=0) ** 1.5
    solid = np.abs(det) > _DEGENERATE * scale
    ax = x - a
    with np.errstate(divide='ignore', invalid='ignore'):
        l1 = _dot(ax, _cross(e2, e3)) / det
        l2 = _dot(e1, _cross(ax, e3)) / det
        l3 = _dot(e1, _cross(e2, ax)) / det
        return solid & (l1 >= 0.0) & (l2 >= 0.0) & (l3 >= 0.0) & (l1 + l2 + l3 <= 1.0)


def hull_distance(x, points) -> np.ndarray:
    """Distance from points to convex hulls, m.

    Parameters
    ----------
    x : (..., S, 3) query points.
    points : (..., m, 3) the points spanning each hull (m ≥ 1; repeats allowed).
        Leading dimensions broadcast against those of ``x``.

    Returns
    -------
    (..., S) distances, ≥ 0; 0 inside or on the hull.
    """
    x = np.asarray(x, dtype=float)
    P = np.asarray(points, dtype=float)[..., None, :, :]     # (..., 1, m, 3)
    m = P.shape[-2]
    if m == 1:
        return np.linalg.norm(x - P[..., 0, :], axis=-1)
    if m == 2:
        return segment_distance(x, P[..., 0, :], P[..., 1, :])
    best = None
    for i, j, k in combinations(range(m), 3):
        dist = triangle_distance(x, P[..., i, :], P[..., j, :], P[..., k, :])
        best = dist if best is None else np.minimum(best, dist)
    for i, j, k, l in combinations(range(m), 4):
        inside = _inside_tetrahedron(x, P[..., i, :], P[..., j, :], P[..., k, :],
                                     P[..., l, :])
        best = np.where(inside, 0.0, best)
    return best
