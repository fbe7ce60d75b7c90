"""Exact overlap of frame footprints by convex polygon clipping (numpy, no jax).

A footprint is the quadrilateral spanned by a frame's 4 corner pixel centres
(``[0, w-1] x [0, h-1]``, INTERFACE.md) mapped by the frame's similarity ``H_i`` into the mosaic frame.
Similarities keep it convex, so Sutherland-Hodgman clipping of one quad by the other is exact.
"""

from __future__ import annotations

import numpy as np

from ..geometry import host


def footprints(params: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(N, 4)`` frame similarities -> ``(N, 4, 2)`` corner quads (clockwise in image axes, y down)."""
    w, h = width - 1.0, height - 1.0
    corners = np.array([[0.0, 0.0, 1.0], [w, 0.0, 1.0], [w, h, 1.0], [0.0, h, 1.0]])
    H = host.to_matrix(np.atleast_2d(params))
    return np.einsum("nij,kj->nki", H, corners)[..., :2]


def polygon_area(poly: np.ndarray) -> float:
    """Unsigned area of a simple polygon ``(K, 2)`` (shoelace); 0 for fewer than 3 vertices."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _orientation(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection of a convex polygon ``subject (K, 2)`` with a convex polygon ``clip (M, 2)``.

    Sutherland-Hodgman; either vertex order. Returns ``(L, 2)``, possibly empty (``L = 0``).
    """
    sign = 1.0 if _orientation(clip) > 0 else -1.0
    out = [tuple(v) for v in np.asarray(subject, np.float64)]
    clip = np.asarray(clip, np.float64)
    for a, b in zip(clip, np.roll(clip, -1, axis=0)):
        if not out:
            break
        ex, ey = b[0] - a[0], b[1] - a[1]

        def side(p, ex=ex, ey=ey, a=a):  # > 0 inside (left of the edge for a positive orientation)
            return sign * (ex * (p[1] - a[1]) - ey * (p[0] - a[0]))

        inp, out = out, []
        prev = inp[-1]
        sp = side(prev)
        for cur in inp:
            sc = side(cur)
            if sc >= 0:
                if sp < 0:
                    t = sp / (sp - sc)
                    out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
                out.append(cur)
            elif sp >= 0:
                t = sp / (sp - sc)
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            prev, sp = cur, sc
    return np.asarray(out, np.float64).reshape(-1, 2)


def intersection_area(a: np.ndarray, b: np.ndarray) -> float:
    """Area of the intersection of two convex polygons."""
    return polygon_area(clip_convex(a, b))


def consecutive_overlaps(quads: np.ndarray) -> np.ndarray:
    """``(N, 4, 2)`` footprints -> ``(N-1,)`` intersection areas of frames ``k`` and ``k+1``."""
    return np.array([intersection_area(quads[k], quads[k + 1]) for k in range(len(quads) - 1)])


def overlapping_pairs(quads: np.ndarray, min_area: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Every pair ``i < j`` whose footprints intersect in more than ``min_area`` (square mosaic px).

    Returns ``pairs (M, 2)`` int and their intersection ``areas (M,)``. Candidate pairs come from a
    vectorised bounding-circle test, only those are clipped, so 1000 frames stay fast.
    """
    quads = np.asarray(quads, np.float64)
    n = len(quads)
    centres = quads.mean(axis=1)
    radii = np.linalg.norm(quads - centres[:, None], axis=2).max(axis=1)
    pairs, areas = [], []
    for i in range(n - 1):
        d = np.linalg.norm(centres[i + 1:] - centres[i], axis=1)
        for j in np.nonzero(d < radii[i] + radii[i + 1:])[0] + i + 1:
            area = intersection_area(quads[i], quads[j])
            if area > min_area:
                pairs.append((i, int(j)))
                areas.append(area)
    return np.asarray(pairs, np.int64).reshape(-1, 2), np.asarray(areas, np.float64)


def components(n: int, pairs: np.ndarray) -> np.ndarray:
    """``(n,)`` connected-component label of every frame in the graph of ``pairs`` (labels 0, 1, ...
    in order of each component's first frame): `gapmap.estimator.components_of`, the package's one union-find."""
    from ..estimator import components_of

    return components_of(n, pairs)
