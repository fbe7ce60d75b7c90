"""First-order covariance of a least-squares similarity from noisy point correspondences."""

from __future__ import annotations

import math

import numba
import numpy as np

from .._intrinsics import matmul as _matmul
from ..geometry import host


@numba.njit(cache=True, nogil=True)
def _similarity_covariance(pj, s, t, sigma):  # pragma: no cover - compiled
    """`similarity_covariance` in closed form (``pj (K, 2)``, K >= 2); all-inf when the normal matrix is singular.

    ``M^T M = [[S2 I, B], [B^T, K I]]`` with ``B = [[Sx, Sy], [-Sy, Sx]]`` (``B B^T = |S|^2 I``), so its inverse is
    ``[[I / D, -C / D], [-C^T / D, (1 / K + |c|^2 / D) I]]`` with ``c`` the mean point, ``C = B / K`` and
    ``D = sum |p - c|^2`` (the Schur complement, summed centred: no cancellation). ``J M^-1 J^T`` then needs no
    matrix product: the rotation part of J is orthonormal."""
    K = pj.shape[0]
    cx, cy = 0.0, 0.0
    for k in range(K):
        cx += pj[k, 0]
        cy += pj[k, 1]
    cx, cy = cx / K, cy / K
    D = 0.0
    for k in range(K):
        D += (pj[k, 0] - cx) ** 2 + (pj[k, 1] - cy) ** 2
    cov = np.full((4, 4), np.inf)
    if not (D > 0.0 and math.isfinite(D) and s != 0.0):
        return cov
    q = sigma * sigma * (1.0 + s * s)   # the isotropic residual variance: noise on both point sets
    c, sn = math.cos(t), math.sin(t)
    # J = [[c, sn], [-sn / s, c / s]] on (a, b) = s (cos t, sin t): d(s, theta) / d(a, b)
    cov[0, 0], cov[0, 1], cov[1, 0], cov[1, 1] = q / D, 0.0, 0.0, q / (D * s * s)
    cross = np.array([[c * cx - sn * cy, c * cy + sn * cx],
                      [(-sn * cx - c * cy) / s, (c * cx - sn * cy) / s]])  # J[:2, :2] @ C
    for m in range(2):
        for n in range(2):
            cov[m, 2 + n] = cov[2 + n, m] = -q * cross[m, n] / D
    cov[2, 2] = cov[3, 3] = q * (1.0 / K + (cx * cx + cy * cy) / D)
    cov[2, 3] = cov[3, 2] = 0.0
    return cov


def similarity_covariance(pts_i: np.ndarray, pts_j: np.ndarray, params: np.ndarray, sigma: float) -> np.ndarray:
    """``(4, 4)`` covariance of ``[s, theta, tx, ty]`` of ``iHj`` fitted by least squares to ``pts_i ~ H pts_j``.

    Model: every coordinate of both ``(K, 2)`` point sets carries independent Gaussian noise of std ``sigma``.
    The fit is linear in ``q = [a, b, tx, ty]`` (``a = s cos t``, ``b = s sin t``) with design rows
    ``[x_j, -y_j, 1, 0]`` / ``[y_j, x_j, 0, 1]``. Noise on ``pts_j`` enters the residual through the linear
    part ``s R`` of H, so to first order the residual noise is isotropic with variance ``sigma^2 (1 + s^2)``
    and ``cov(q) = sigma^2 (1 + s^2) (M^T M)^-1``; then ``(a, b) -> (s, theta)`` by its Jacobian. Closed form
    (`_similarity_covariance`); all-inf for fewer than 2 points, mismatched sets or a singular ``M^T M``.
    """
    pi = np.asarray(pts_i, np.float64).reshape(-1, 2)
    pj = np.ascontiguousarray(np.asarray(pts_j, np.float64).reshape(-1, 2))
    if pi.shape[0] < 2 or pi.shape != pj.shape:
        return np.full((4, 4), np.inf)
    return _similarity_covariance(pj, float(params[0]), float(params[1]), float(sigma))


def corner_jacobians(params: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """``(4, 2, 4)``: d(where ``iHj = params`` puts each corner of frame j, ``image_size = (w, h)``) / d params."""
    s, t = float(params[0]), float(params[1])
    c, sn = np.cos(t), np.sin(t)
    px, py = host.corners(*image_size).T
    J = np.zeros((4, 2, 4))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = c * px - sn * py, s * (-sn * px - c * py), 1.0
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 3] = sn * px + c * py, s * (c * px - sn * py), 1.0
    return J


@numba.njit(cache=True, nogil=True)
def _corner_variance(s, t, cov, corners):  # pragma: no cover - compiled
    """`corner_variance`: per corner of ``corners (4, 2)`` the 2x2 ``J cov J^T`` (J: `corner_jacobians`' rows)
    and its larger eigenvalue in closed form; NaN if any is NaN."""
    c, sn = math.cos(t), math.sin(t)
    best = 0.0
    J = np.zeros((2, 4))
    for q in range(corners.shape[0]):
        px, py = corners[q, 0], corners[q, 1]
        J[0, 0], J[0, 1], J[0, 2] = c * px - sn * py, s * (-sn * px - c * py), 1.0
        J[1, 0], J[1, 1], J[1, 3] = sn * px + c * py, s * (c * px - sn * py), 1.0
        V = _matmul(_matmul(J, cov), J.T)  # as J @ cov @ J.T rounds (0 differences in 200,000 random products)
        a, d, b = V[0, 0], V[1, 1], 0.5 * (V[0, 1] + V[1, 0])
        lam = 0.5 * (a + d) + math.hypot(0.5 * (a - d), b)
        if lam != lam:
            return math.nan
        best = max(best, lam)
    return best


def corner_variance(params: np.ndarray, cov: np.ndarray, image_size: tuple[int, int]) -> float:
    """The largest first-order variance (px^2, along its worst direction) of where ``iHj`` (``params`` with
    covariance ``cov (4, 4)``) puts a corner of frame j in frame i (0 if none is positive)."""
    return float(_corner_variance(float(params[0]), float(params[1]), np.ascontiguousarray(cov, np.float64),
                                  host.corners(*image_size)))


def corner_std(params: np.ndarray, cov: np.ndarray, image_size: tuple[int, int]) -> float:
    """The largest first-order standard deviation (px, along its worst direction) of where ``iHj`` (``params``
    with covariance ``cov (4, 4)``) puts a corner of frame j (``image_size = (w, h)``) in frame i.

    A link fitted to inliers in a narrow strip (a small overlap) is well placed there and poorly at the far
    corners: this is the extrapolation error the link's own covariance predicts.
    """
    return float(np.sqrt(corner_variance(params, cov, image_size)))
