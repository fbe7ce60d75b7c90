"""Descriptor matching: two nearest neighbours and Lowe's distance-ratio test (Hamming or L2)."""

from __future__ import annotations

import cv2
import numpy as np

from ._hamming import hamming_top2, to_words
from ._types import Features

_MATCHERS: dict[int, cv2.BFMatcher] = {}


def _matcher(norm: int) -> cv2.BFMatcher:
    if norm not in _MATCHERS:
        _MATCHERS[norm] = cv2.BFMatcher(norm, crossCheck=False)
    return _MATCHERS[norm]


def _descriptors(f) -> tuple[np.ndarray, bool]:
    if isinstance(f, Features):
        return f.descriptors, f.binary
    d = np.asarray(f)
    return d, d.dtype == np.uint8


def ratio_test(d1: np.ndarray, d2: np.ndarray, ratio: float) -> np.ndarray:
    """``d1 < ratio * d2`` (nearest clearly better than second), as a mask; the one rule used everywhere."""
    return np.asarray(d1) < ratio * np.asarray(d2)


def match_descriptors(fa, fb, ratio: float, mutual: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """2-NN ratio-test matches from ``fa`` to ``fb`` (`Features` or ``(K, D)`` descriptor arrays).

    ``mutual``: keep only matches whose ``fb`` descriptor has the ``fa`` one as its own nearest neighbour
    (mutual nearest neighbours; with a looser ratio this keeps the matches of a small overlap that the ratio
    test alone loses to look-alikes elsewhere in the frame).

    Binary (uint8 packed bits) descriptors use Hamming distance, float descriptors L2.
    Returns ``(idx_a (M,), idx_b (M,))`` int64: descriptor ``idx_a[m]`` of ``fa`` matches ``idx_b[m]`` of ``fb``.
    Fewer than two descriptors in ``fb`` (no second neighbour): no matches.
    """
    ia, ib = _ratio_matches(fa, fb, ratio)
    if mutual and ia.size:
        back_a, back_b = _ratio_matches(fb, fa, np.inf)  # nearest neighbours of fb in fa, no ratio test
        nn_of_b = np.full(len(_descriptors(fb)[0]), -1, np.int64)
        nn_of_b[back_a] = back_b
        keep = nn_of_b[ib] == ia
        ia, ib = ia[keep], ib[keep]
    return ia, ib


def _ratio_matches(fa, fb, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """`match_descriptors` without the mutual check (``ratio = inf``: every nearest neighbour)."""
    da, binary = _descriptors(fa)
    db, _ = _descriptors(fb)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(da) == 0 or len(db) < 2:
        return empty
    if da.shape[1] != db.shape[1]:
        raise ValueError(f"descriptor widths differ: {da.shape[1]} vs {db.shape[1]}")
    if binary:
        # Same exact 2-NN as BFMatcher NORM_HAMMING knnMatch(k=2) (a tie at d1 = d2 fails the ratio either way),
        # fused XOR-popcount: measured 3-5x faster than knnMatch + DMatch unpacking at 250 x 250.
        best, d1, d2 = hamming_top2(np.ascontiguousarray(to_words(da).T), to_words(db))
        keep = np.flatnonzero(ratio_test(d1, d2, ratio))
        return keep.astype(np.int64), best[keep].astype(np.int64)
    norm = cv2.NORM_L2
    da, db = np.asarray(da, np.float32), np.asarray(db, np.float32)
    knn = _matcher(norm).knnMatch(da, db, k=2)
    arr = np.array([(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance) for m in knn if len(m) == 2],
                   dtype=np.float64).reshape(-1, 4)
    keep = ratio_test(arr[:, 2], arr[:, 3], ratio)
    return arr[keep, 0].astype(np.int64), arr[keep, 1].astype(np.int64)
