"""The attempted pairs of a whole-survey method and their outcomes (`PairSet`), and the list of every pair."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..features import PairResult


@dataclass
class PairSet:
    """Every attempted pair and its outcome, in attempt order.

    ``pairs (M, 2)`` int ``(i, j)``, ``i < j``; ``success (M,)`` bool; ``params (M, 4)`` ``params(iHj)``
    (identity when failed); ``inliers (M,)`` int; ``points_i`` / ``points_j``: M arrays ``(K_m, 2)`` of inlier
    correspondences (``points_i ~ iHj points_j``, ORIGINAL px; empty when failed).
    """

    pairs: np.ndarray
    success: np.ndarray
    params: np.ndarray
    inliers: np.ndarray
    points_i: list
    points_j: list

    @staticmethod
    def empty() -> "PairSet":
        return PairSet(np.zeros((0, 2), np.int64), np.zeros(0, bool), np.zeros((0, 4)), np.zeros(0, np.int64),
                       [], [])

    def extend(self, pairs: np.ndarray, results: list[PairResult]) -> "PairSet":
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        return PairSet(
            np.concatenate([self.pairs, pairs]),
            np.concatenate([self.success, np.array([r.success for r in results], bool)]),
            np.concatenate([self.params, np.array([r.params for r in results], np.float64).reshape(-1, 4)]),
            np.concatenate([self.inliers, np.array([r.inliers for r in results], np.int64)]),
            self.points_i + [np.asarray(r.points_i, np.float64).reshape(-1, 2) for r in results],
            self.points_j + [np.asarray(r.points_j, np.float64).reshape(-1, 2) for r in results],
        )

    @property
    def matched(self) -> np.ndarray:
        """``(M_ok, 2)`` the successful pairs."""
        return self.pairs[self.success]

    def without(self, forbid: set[tuple[int, int]]) -> "PairSet":
        """The same attempts with the pairs in ``forbid`` (``(i, j)``, ``i < j``) turned into failures (the
        experiments' "removed links": their correspondences are discarded)."""
        drop = np.array([(int(a), int(b)) in forbid for a, b in self.pairs], bool)
        ok = self.success & ~drop
        params = np.where(ok[:, None], self.params, np.array([1.0, 0.0, 0.0, 0.0]))
        empty = np.zeros((0, 2))
        return PairSet(self.pairs, ok, params, np.where(ok, self.inliers, 0),
                       [p if o else empty for p, o in zip(self.points_i, ok)],
                       [p if o else empty for p, o in zip(self.points_j, ok)])


def all_pairs(n: int) -> np.ndarray:
    """``(n (n-1) / 2, 2)`` every pair ``i < j`` of ``n`` frames, row-major (``(0,1), (0,2), ...``)."""
    i, j = np.triu_indices(int(n), 1)
    return np.stack([i, j], 1).astype(np.int64)
