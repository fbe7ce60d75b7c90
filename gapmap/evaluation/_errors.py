"""The paper's trajectory errors (Elibol et al. 2016, Sec. 5.2), each as ``{"mean", "std", "max"}`` in px.

- `centre_error`: distance between the image centres of the estimate and the truth in the mosaic frame,
  after aligning the estimate's first frame onto the truth's first frame (the paper aligns to AGA's frame 1).
- `symmetric_transfer_error` (Eq. 4): over correspondences ``(x_i, x_j)`` of matched pairs, the transfer
  distances ``|x_i - iHj x_j|`` and ``|x_j - jHi x_i|`` with ``iHj = inv(H_i) H_j`` of the estimate; both
  directions are pooled (2 distances per correspondence). Invariant to the choice of global frame; no truth.
- `mosaic_frame_error` (Eq. 5): for frames k, m that overlap (by the truth), grid points ``x_m`` of frame m
  that fall inside frame k and their true correspondences ``x_k = (kHm)_true x_m``: ``|H_k x_k - H_m x_m|``
  with the (aligned) estimate, in mosaic px (so it scales with the mosaic, as the paper notes). Both
  directions of every pair are pooled. `mosaic_error_on_correspondences`: the same on measured correspondences.

All inputs are ``(N, 4)`` ``[s, theta, tx, ty]`` trajectories (INTERFACE.md). Vectorised numpy over all
points (`gapmap.geometry.host`): evaluation code whose shapes change with every call, where eager JAX would
compile at each new shape.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from .._errors import InputError
from ..geometry import host
from ._align import align_first, check_trajectories

Stats = dict[str, float]


def apply_matrices(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """``H (..., 3, 3)`` applied to ``pts (..., K, 2)`` (broadcasting) -> ``(..., K, 2)``."""
    return np.einsum("...ij,...kj->...ki", H[..., :2, :2], pts) + H[..., None, :2, 2]


def _centre(width, height):
    return np.array([(width - 1.0) / 2.0, (height - 1.0) / 2.0])


def frame_grid(width, height, n) -> np.ndarray:
    """``(n*n, 2)`` a regular grid over a frame, border included (numpy `geometry.grid_points`)."""
    gx, gy = np.meshgrid(np.linspace(0.0, width - 1.0, n), np.linspace(0.0, height - 1.0, n))
    return np.stack([gx.ravel(), gy.ravel()], -1)


def stats(d: np.ndarray) -> Stats:
    """``{"mean", "std", "max"}`` of the distances ``d``; nothing to measure is an `InputError`."""
    d = np.asarray(d, np.float64).reshape(-1)
    if d.size == 0:
        raise InputError("metrics: nothing to measure (no points)")
    return {"mean": float(d.mean()), "std": float(d.std()), "max": float(d.max())}


def centre_error(est, truth, width: float, height: float, *, align: bool = True) -> Stats:
    """Image-centre distance error (px, mosaic frame) over all N frames."""
    est, truth = check_trajectories(est, truth)
    if align:
        est = align_first(est, truth)
    c = _centre(width, height)[None]
    d = apply_matrices(host.to_matrix(est), c) - apply_matrices(host.to_matrix(truth), c)
    return stats(np.linalg.norm(d[:, 0], axis=-1))


def symmetric_transfer_error(est, pairs, points_i: Sequence, points_j: Sequence) -> Stats:
    """Eq. 4 over correspondences: ``pairs (M, 2)``; ``points_i[m] (K_m, 2)`` in frame i, ``points_j[m]``
    the matching points in frame j (e.g. MSAC inliers of all-against-all matching)."""
    est = np.asarray(est, np.float64)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(points_i) != len(pairs) or len(points_j) != len(pairs):
        raise InputError(f"metrics: {len(pairs)} pairs but {len(points_i)} / {len(points_j)} point sets")
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= len(est)):
        raise InputError(f"metrics: pair indices must be in [0, {len(est)})")
    xi = [np.asarray(p, np.float64).reshape(-1, 2) for p in points_i]
    xj = [np.asarray(p, np.float64).reshape(-1, 2) for p in points_j]
    counts = np.array([len(a) for a in xi], np.int64)
    if np.any(counts != np.array([len(b) for b in xj], np.int64)):
        raise InputError("metrics: points_i[m] and points_j[m] must have the same number of points")
    if counts.sum() == 0:
        raise InputError("metrics: no correspondences")
    owner = np.repeat(np.arange(len(pairs)), counts)
    xi, xj = np.concatenate(xi), np.concatenate(xj)
    Hm = host.to_matrix(est)
    H_ij = (np.linalg.inv(Hm[pairs[:, 0]]) @ Hm[pairs[:, 1]])[owner]  # (K, 3, 3) iHj per correspondence
    e_i = apply_matrices(H_ij, xj[:, None])[:, 0] - xi
    e_j = apply_matrices(np.linalg.inv(H_ij), xi[:, None])[:, 0] - xj
    return stats(np.concatenate([np.linalg.norm(e_i, axis=-1), np.linalg.norm(e_j, axis=-1)]))


def overlapping_pairs(truth, width: float, height: float, grid: int = 10) -> np.ndarray:
    """``(P, 2)`` pairs ``k < m`` whose frames overlap by the truth (some grid point of one lies in the other).

    Candidates come from a k-d tree on the true frame centres (two frames can only overlap when their
    centres are closer than the sum of their half-diagonals), so this is not O(N^2) for a long survey.
    """
    truth = np.asarray(truth, np.float64)
    Hm = host.to_matrix(truth)
    c = apply_matrices(Hm, _centre(width, height)[None])[:, 0]
    radius = 2.0 * np.abs(truth[:, 0]).max() * 0.5 * np.hypot(width - 1.0, height - 1.0)
    cand = np.array(sorted(cKDTree(c).query_pairs(radius * (1 + 1e-9))), np.int64).reshape(-1, 2)
    if len(cand) == 0:
        return cand
    g = frame_grid(width, height, grid)
    inside = inside_frame(np.linalg.inv(Hm[cand[:, 0]]) @ Hm[cand[:, 1]], g, width, height)
    inside |= inside_frame(np.linalg.inv(Hm[cand[:, 1]]) @ Hm[cand[:, 0]], g, width, height)
    return cand[inside.any(-1)]


def inside_frame(H_km, g, width, height) -> np.ndarray:
    """``(P, G)``: points ``g (G, 2)`` of frame m that ``kHm (P, 3, 3)`` maps inside frame k."""
    q = apply_matrices(H_km, g)
    return (q[..., 0] >= 0) & (q[..., 0] <= width - 1.0) & (q[..., 1] >= 0) & (q[..., 1] <= height - 1.0)


def mosaic_frame_error(est, truth, width: float, height: float, grid: int = 10, *, pairs=None,
                       align: bool = True) -> Stats:
    """Eq. 5 on a ``grid x grid`` lattice of every frame, over ``pairs (P, 2)`` (default: every pair that
    overlaps by the truth, `overlapping_pairs`)."""
    est, truth = check_trajectories(est, truth)
    if align:
        est = align_first(est, truth)
    pairs = overlapping_pairs(truth, width, height, grid) if pairs is None else np.asarray(pairs).reshape(-1, 2)
    if len(pairs) == 0:
        raise InputError("metrics: no overlapping frames to measure the mosaic-frame error on")
    g = frame_grid(width, height, grid)
    k, m = pairs[:, 0], pairs[:, 1]
    Ht, He = host.to_matrix(truth), host.to_matrix(est)
    errs = []
    for a, b in ((k, m), (m, k)):  # grid of frame b, landing inside frame a
        H_ab = np.linalg.inv(Ht[a]) @ Ht[b]
        x_a = apply_matrices(H_ab, g)  # (P, G, 2) true correspondences in frame a
        ok = inside_frame(H_ab, g, width, height)
        d = apply_matrices(He[a], x_a) - apply_matrices(He[b], g)
        errs.append(np.linalg.norm(d, axis=-1)[ok])
    return stats(np.concatenate(errs))


def mosaic_error_on_correspondences(est, pairs, points_i, points_j) -> Stats:
    """Eq. 5 on measured correspondences: ``|H_i x_i - H_j x_j|`` (mosaic px) over every correspondence of
    ``pairs (M, 2)`` (``points_i[m] ~ iHj points_j[m]``); ``{"mean", "std", "max"}``."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    counts = np.array([len(p) for p in points_i], np.int64)
    owner = np.repeat(np.arange(len(pairs)), counts)
    H = host.to_matrix(np.asarray(est, np.float64))
    xi = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in points_i])
    xj = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in points_j])
    a = apply_matrices(H[pairs[owner, 0]], xi[:, None])[:, 0]
    b = apply_matrices(H[pairs[owner, 1]], xj[:, None])[:, 0]
    return stats(np.linalg.norm(a - b, axis=-1))
