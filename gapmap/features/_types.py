"""Front-end data: the features of one frame and the result of matching a pair of frames (numpy)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class Features:
    """Keypoints and descriptors of one frame.

    keypoints:   ``(K, 2) float64`` ``(x, y)`` in ORIGINAL-resolution pixels (INTERFACE.md convention).
    descriptors: ``(K, D)`` ``uint8`` packed bits when ``binary`` (Hamming), else ``float32`` (L2).
    binary:      whether the descriptors are binary.
    image_size:  ``(width, height)`` of the original frame.
    scale:       processing pixels per original pixel (``<= 1``; the frame was downscaled by it).
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    binary: bool
    image_size: tuple[int, int]
    scale: float

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


@dataclass(frozen=True, eq=False)
class PairResult:
    """Matching frames ``(i, j)``: the similarity ``iHj`` (maps frame j's pixels into frame i).

    success:  whether the match passed every check; when ``False`` ``params`` is the identity, ``cov``
              is all-``inf`` and ``reason`` says why (never a garbage motion).
    params:   ``(4,)`` ``[s, theta, tx, ty]`` of ``iHj``, ORIGINAL px, theta in ``(-pi, pi]``.
    cov:      ``(4, 4)`` first-order covariance of ``params``.
    inliers:  number of MSAC inlier correspondences.
    reason:   ``"ok"`` or a short explanation of the failure.
    points_i, points_j: ``(K, 2)`` the inlier correspondences (``points_i ~ iHj points_j``), ORIGINAL px.
    matches:  number of ratio-test matches MSAC started from.
    overlap:  fraction of frame j that ``params`` maps inside frame i (``geometry.overlap_fraction``).
    """

    success: bool
    params: np.ndarray
    cov: np.ndarray
    inliers: int
    reason: str
    points_i: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    points_j: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    matches: int = 0
    overlap: float = 0.0


def failed_pair(reason: str, matches: int = 0, inliers: int = 0) -> PairResult:
    """A failed match: identity params, infinite covariance, no correspondences."""
    return PairResult(False, np.array([1.0, 0.0, 0.0, 0.0]), np.full((4, 4), np.inf), int(inliers), reason,
                      np.zeros((0, 2)), np.zeros((0, 2)), int(matches), 0.0)
