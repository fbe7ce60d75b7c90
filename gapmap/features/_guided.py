"""Guided matching: correspondences searched where a similarity hypothesis puts each keypoint.

At low overlap the ratio test over the whole frame keeps few of the true correspondences: most of a frame's
keypoints have no partner, and look-alikes elsewhere in the frame fail the test for the ones that do. Given a
hypothesis ``iHj`` (from a small MSAC consensus), each keypoint of frame j only competes with the keypoints of
frame i within ``radius`` of its predicted position: the nearest descriptor there is kept when it is no
further (in descriptor space) than the hypothesis' own inliers, and clearly better than a second candidate in
the gate. A wrong hypothesis gathers next to nothing this way, a right one the overlap's correspondences.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import host
from ._types import Features

_POPCOUNT = np.array([bin(v).count("1") for v in range(256)], np.uint8)


def descriptor_distances(da: np.ndarray, db: np.ndarray, binary: bool) -> np.ndarray:
    """``(M,)`` distances between the rows ``da[m]`` and ``db[m]`` (``(M, D)`` each): Hamming (packed bits) or L2."""
    if binary:
        return _POPCOUNT[np.bitwise_xor(da, db)].sum(axis=1, dtype=np.int64).astype(np.float64)
    return np.linalg.norm(da.astype(np.float64) - db.astype(np.float64), axis=1)


def guided_matches(fi: Features, fj: Features, params: np.ndarray, radius: float, max_distance: float,
                   ratio: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matches ``(idx_i (M,), idx_j (M,))`` of frame j's keypoints to frame i's within ``radius``
    (ORIGINAL px) of where ``params`` (``iHj``) puts them, with descriptor distance ``<= max_distance`` and, when
    the gate holds a second keypoint, ``< ratio`` times its distance."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(fi) == 0 or len(fj) == 0:
        return empty
    gates = cKDTree(fi.keypoints).query_ball_point(host.transform_points(params, fj.keypoints), r=float(radius))
    jj = np.repeat(np.arange(len(fj)), [len(g) for g in gates])
    if jj.size == 0:
        return empty
    ii = np.fromiter((i for g in gates for i in g), np.int64, count=jj.size)
    d = descriptor_distances(fi.descriptors[ii], fj.descriptors[jj], fi.binary)
    order = np.lexsort((d, jj))                      # by keypoint of j, nearest descriptor first
    jj, ii, d = jj[order], ii[order], d[order]
    first = np.flatnonzero(np.r_[True, jj[1:] != jj[:-1]])
    has_second = np.r_[first[1:], jj.size] - first > 1
    d2 = np.where(has_second, d[np.minimum(first + 1, jj.size - 1)], np.inf)
    keep = first[(d[first] <= max_distance) & (d[first] < ratio * d2)]
    ii, jj, d = ii[keep], jj[keep], d[keep]
    if ii.size == 0:
        return empty
    # one-to-one: a keypoint of i claimed twice goes to its nearest descriptor
    o = np.lexsort((d, ii))
    uniq = o[np.r_[True, ii[o][1:] != ii[o][:-1]]]
    uniq.sort()
    return ii[uniq].astype(np.int64), jj[uniq].astype(np.int64)
