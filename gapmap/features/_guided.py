"""Guided matching: correspondences searched where a similarity hypothesis puts each keypoint.

At low overlap the ratio test over the whole frame keeps few of the true correspondences: most of a frame's
keypoints have no partner, and look-alikes elsewhere in the frame fail the test for the ones that do. Given a
hypothesis ``iHj`` (from a small MSAC consensus), each keypoint of frame j only competes with the keypoints of
frame i within ``radius`` of its predicted position: the nearest descriptor there is kept when it is no
further (in descriptor space) than the hypothesis' own inliers, and clearly better than a second candidate in
the gate. A wrong hypothesis gathers next to nothing this way, a right one the overlap's correspondences.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ._hamming import hamming_rows, to_words
from ._types import Features


def descriptor_distances(da: np.ndarray, db: np.ndarray, binary: bool) -> np.ndarray:
    """``(M,)`` distances between the rows ``da[m]`` and ``db[m]`` (``(M, D)`` each): Hamming (packed bits) or L2."""
    if binary:
        return hamming_rows(to_words(da), to_words(db))
    return np.linalg.norm(da.astype(np.float64) - db.astype(np.float64), axis=1)


@numba.njit(cache=True, nogil=True)
def _gate_pairs(kp_i, kp_j, order, params, radius):  # pragma: no cover - compiled
    """The pairs ``(i, j)`` with ``kp_i[i]`` within ``radius`` of where ``params`` (``iHj``) puts ``kp_j[j]``
    (``(Ni, 2)``, ``(Nj, 2)``; ``order``: the stable argsort of ``kp_i[:, 0]``): by j, then i, ascending.

    The mapping has `geometry.host.transform_points`' operations (``c x - s y + tx``, ``c = s cos t``), the test
    is cKDTree's (``query_ball_point``, p = 2: ``dx*dx + dy*dy <= r*r``); the candidates come from a window in x
    around each mapped point, widened by a relative 1e-9 so round-off cannot drop one."""
    xs, ys = kp_i[order, 0], kp_i[order, 1]  # sorted copies: the window scan reads them in order
    c, si = params[0] * math.cos(params[1]), params[0] * math.sin(params[1])
    r2 = radius * radius
    w = radius * (1.0 + 1e-9) + 1e-9
    n_pairs = 0
    cap = max(16, 4 * kp_j.shape[0])
    out_i, out_j = np.empty(cap, np.int64), np.empty(cap, np.int64)
    cand = np.empty(kp_i.shape[0], np.int64)
    for j in range(kp_j.shape[0]):
        qx = c * kp_j[j, 0] - si * kp_j[j, 1] + params[2]
        qy = si * kp_j[j, 0] + c * kp_j[j, 1] + params[3]
        n = 0
        for k in range(_search_left(xs, qx - w), xs.shape[0]):
            if xs[k] > qx + w:
                break
            dx, dy = xs[k] - qx, ys[k] - qy
            if dx * dx + dy * dy <= r2:
                i = order[k]
                m = n  # insertion by i: a gate holds a few keypoints
                while m > 0 and cand[m - 1] > i:
                    cand[m] = cand[m - 1]
                    m -= 1
                cand[m] = i
                n += 1
        if n_pairs + n > cap:
            cap = 2 * (n_pairs + n)
            out_i, out_j = _grow(out_i, n_pairs, cap), _grow(out_j, n_pairs, cap)
        for m in range(n):
            out_i[n_pairs], out_j[n_pairs] = cand[m], j
            n_pairs += 1
    return out_i[:n_pairs].copy(), out_j[:n_pairs].copy()


@numba.njit(cache=True, nogil=True)
def _search_left(a, v):  # pragma: no cover - compiled
    """``np.searchsorted(a, v)`` (side left) of a sorted ``a``, with numpy's order (NaN last): a bisection here
    rather than numba's searchsorted, which costs ~0.6 s more of first compilation."""
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < v or (v != v and a[mid] == a[mid]):
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(cache=True, nogil=True)
def _grow(a, n, cap):  # pragma: no cover - compiled
    b = np.empty(cap, a.dtype)
    for k in range(n):  # a loop, not b[:n] = a[:n]: numba's slice assignment compiles its broadcasting (~2 s)
        b[k] = a[k]
    return b


@numba.njit(cache=True, nogil=True)
def _select(ii, jj, d, max_distance, ratio):  # pragma: no cover - compiled
    """From gate pairs ``(ii, jj)`` grouped by j (i ascending within a group) with descriptor distances ``d``:
    per j its nearest descriptor (the lowest i on ties) if ``<= max_distance`` and ``< ratio`` times the
    second-nearest (``inf`` without one); then one-to-one, an i claimed twice going to the nearest descriptor
    (the lowest j on ties). Returns the kept ``(i, j)`` by ascending j."""
    n = jj.shape[0]
    ki, kj = np.empty(n, np.int64), np.empty(n, np.int64)
    kd = np.empty(n)
    if n == 0:
        return ki, kj
    m = 0
    start = 0
    while start < n:
        b1, d1, d2 = start, d[start], np.inf
        end = start + 1
        while end < n and jj[end] == jj[start]:
            if d[end] < d1:
                b1, d2, d1 = end, d1, d[end]
            elif d[end] < d2:
                d2 = d[end]
            end += 1
        if d1 <= max_distance and d1 < ratio * d2:
            ki[m], kj[m], kd[m] = ii[b1], jj[b1], d1
            m += 1
        start = end
    best = np.full(ii.max() + 1, -1, np.int64)  # per i: the kept entry it goes to
    for k in range(m):
        b = best[ki[k]]
        if b < 0 or kd[k] < kd[b]:
            best[ki[k]] = k
    keep = np.zeros(m, np.bool_)
    for k in range(m):
        if best[ki[k]] == k:
            keep[k] = True
    return ki[:m][keep], kj[:m][keep]


def guided_matches(fi: Features, fj: Features, params: np.ndarray, radius: float, max_distance: float,
                   ratio: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matches ``(idx_i (M,), idx_j (M,))`` of frame j's keypoints to frame i's within ``radius``
    (ORIGINAL px) of where ``params`` (``iHj``) puts them, with descriptor distance ``<= max_distance`` and, when
    the gate holds a second keypoint, ``< ratio`` times its distance. By ascending ``idx_j``."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(fi) == 0 or len(fj) == 0:
        return empty
    kp_i, kp_j = (np.ascontiguousarray(f.keypoints, np.float64) for f in (fi, fj))
    # the sort in numpy (the same stable permutation): numba's argsort costs ~1.3 s of first compilation
    order = np.argsort(kp_i[:, 0], kind="mergesort")
    ii, jj = _gate_pairs(kp_i, kp_j, order, np.asarray(params, np.float64), float(radius))
    if jj.size == 0:
        return empty
    d = descriptor_distances(fi.descriptors[ii], fj.descriptors[jj], fi.binary)
    return _select(ii, jj, d, float(max_distance), float(ratio))
