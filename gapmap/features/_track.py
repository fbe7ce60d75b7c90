"""Sparse optical flow between a keyframe and a later video frame: the similarity ``iHj`` from pyramidal
Lucas-Kanade tracks of the keyframe's corners (OpenCV), for the keyframe selector (`gapmap._keyframes`).

Why: a video frame that is not a keyframe only needs its overlap with the last keyframe, to decide when the next
keyframe is due. Describing it (SURF + LDB) and matching descriptors costs ~20 ms a frame at 256x144; tracking 200
corners of the keyframe into it costs ~2 ms. The keyframe's corners are found once (`anchor_points`) and every
frame after it is tracked from the keyframe directly (no drift from chaining frame to frame), resampled first by
the previous frame's similarity (``guess``), so what the pyramid must find is one frame's motion, whatever the
rotation or zoom since the keyframe.

Both images are the front-end's processing frames (`preprocess`: grey, downscaled, CLAHE); points and the result
are in ORIGINAL pixels (INTERFACE.md), converted with each image's ``(fx, fy)`` as `Extractor.describe` does.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import host

_CORNERS = 200          # keyframe corners tracked
_MIN_DISTANCE = 7       # processing px between corners
_WINDOW = (15, 15)      # LK window, processing px
_LEVELS = 2             # pyramid levels above the base (motion up to ~4 * 7 px beyond the guess)
_THRESHOLD_PROC = 1.5   # RANSAC inlier threshold, processing px
MIN_INLIERS = 30        # tracks agreeing on the similarity for a frame to count as tracked


def anchor_points(grey: np.ndarray) -> np.ndarray:
    """``grey (h, w) uint8`` processing frame -> ``(K, 1, 2) float32`` Shi-Tomasi corners in processing px
    (``K <= 200``; ``K = 0`` on a textureless frame). Deterministic."""
    pts = cv2.goodFeaturesToTrack(grey, _CORNERS, 0.01, _MIN_DISTANCE, blockSize=7)
    return np.zeros((0, 1, 2), np.float32) if pts is None else pts.astype(np.float32)


def _to_original(pts: np.ndarray, f: tuple[float, float]) -> np.ndarray:
    return np.stack([(pts[:, 0] + 0.5) / f[0] - 0.5, (pts[:, 1] + 0.5) / f[1] - 0.5], -1)


def _processing_map(guess, f_anchor, f) -> np.ndarray | None:
    """``(2, 3)`` affine of keyframe processing px to frame processing px under ``guess = iHj`` (None: identity)."""
    if guess is None:
        return None
    to_orig = np.array([[1 / f_anchor[0], 0, 0.5 / f_anchor[0] - 0.5], [0, 1 / f_anchor[1], 0.5 / f_anchor[1] - 0.5],
                        [0, 0, 1]])
    to_proc = np.array([[f[0], 0, 0.5 * f[0] - 0.5], [0, f[1], 0.5 * f[1] - 0.5], [0, 0, 1]])
    return (to_proc @ host.to_matrix(host.inverse(np.asarray(guess, np.float64))) @ to_orig)[:2]


def track_similarity(anchor: np.ndarray, corners: np.ndarray, f_anchor: tuple[float, float], grey: np.ndarray,
                     f: tuple[float, float], guess: np.ndarray | None = None) -> tuple[np.ndarray, int] | None:
    """The similarity ``iHj`` (``(4,)`` params, original px) of frame j (``grey``, scale ``f``) into keyframe i
    (``anchor``, its ``corners`` from `anchor_points`, scale ``f_anchor``), and its number of inlier tracks; None
    when fewer than `MIN_INLIERS` tracks agree (no texture, a jump, blur): the caller falls back to descriptors.

    ``guess``: ``iHj`` of a frame just before j (frame j is resampled into the keyframe's pixels by it before the
    flow); None = identity.
    """
    if len(corners) < MIN_INLIERS:
        return None
    p_i = corners.reshape(-1, 2).astype(np.float64)
    p_i_orig = _to_original(p_i, f_anchor)
    # frame j resampled into the keyframe's pixels by the guess: the windows LK compares are then the same patch
    # up to the guess's error, whatever the rotation or zoom between the two (translation-only windows lose a
    # patch turned by more than ~10 degrees: a vehicle's turn)
    A = _processing_map(guess, f_anchor, f)  # keyframe processing px -> frame j processing px
    seen = grey if A is None else cv2.warpAffine(grey, A, (anchor.shape[1], anchor.shape[0]),
                                                 flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                                 borderMode=cv2.BORDER_REPLICATE)
    q, status, _ = cv2.calcOpticalFlowPyrLK(
        anchor, seen, corners, None, winSize=_WINDOW, maxLevel=_LEVELS,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    h, w = grey.shape[:2]
    q = q.reshape(-1, 2).astype(np.float64)
    p_j = q if A is None else q @ A[:, :2].T + A[:, 2]
    ok = (status.ravel() == 1) & (p_j[:, 0] >= 0) & (p_j[:, 1] >= 0) & (p_j[:, 0] <= w - 1) & (p_j[:, 1] <= h - 1)
    if ok.sum() < MIN_INLIERS:
        return None
    src, dst = _to_original(p_j[ok], f), p_i_orig[ok]
    M, inl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=_THRESHOLD_PROC / f[0],
                                         maxIters=500, confidence=0.995, refineIters=10)
    if M is None or inl is None or int(inl.sum()) < max(MIN_INLIERS, int(0.5 * ok.sum())):
        return None
    params = host.from_matrix(np.vstack([M, [0.0, 0.0, 1.0]]))
    if not (np.all(np.isfinite(params)) and 0.5 < params[0] < 2.0):  # a video frame does not halve its scale
        return None
    return params, int(inl.sum())
