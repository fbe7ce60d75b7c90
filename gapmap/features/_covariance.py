"""First-order covariance of a least-squares similarity from noisy point correspondences."""

from __future__ import annotations

import numpy as np


def similarity_covariance(pts_i: np.ndarray, pts_j: np.ndarray, params: np.ndarray, sigma: float) -> np.ndarray:
    """``(4, 4)`` covariance of ``[s, theta, tx, ty]`` of ``iHj`` fitted by least squares to ``pts_i ~ H pts_j``.

    Model: every coordinate of both ``(K, 2)`` point sets carries independent Gaussian noise of std ``sigma``.
    The fit is linear in ``q = [a, b, tx, ty]`` (``a = s cos t``, ``b = s sin t``) with design rows
    ``[x_j, -y_j, 1, 0]`` / ``[y_j, x_j, 0, 1]``. Noise on ``pts_j`` enters the residual through the linear
    part ``s R`` of H, so to first order the residual noise is isotropic with variance ``sigma^2 (1 + s^2)``
    and ``cov(q) = sigma^2 (1 + s^2) (M^T M)^-1``; then ``(a, b) -> (s, theta)`` by its Jacobian.
    """
    pi = np.asarray(pts_i, np.float64).reshape(-1, 2)
    pj = np.asarray(pts_j, np.float64).reshape(-1, 2)
    s, t = float(params[0]), float(params[1])
    x, y = pj[:, 0], pj[:, 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    M = np.concatenate([np.stack([x, -y, one, zero], 1), np.stack([y, x, zero, one], 1)], 0)   # (2K, 4)
    if pi.shape[0] < 2 or pi.shape != pj.shape:
        return np.full((4, 4), np.inf)
    try:
        cov_q = sigma**2 * (1.0 + s**2) * np.linalg.inv(M.T @ M)
    except np.linalg.LinAlgError:
        return np.full((4, 4), np.inf)
    a, b = s * np.cos(t), s * np.sin(t)
    J = np.eye(4)
    J[0, :2] = [a / s, b / s]
    J[1, :2] = [-b / s**2, a / s**2]
    cov = J @ cov_q @ J.T
    return 0.5 * (cov + cov.T)


def corner_jacobians(params: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """``(4, 2, 4)``: d(where ``iHj = params`` puts each corner of frame j, ``image_size = (w, h)``) / d params."""
    s, t = float(params[0]), float(params[1])
    w, h = image_size
    c, sn = np.cos(t), np.sin(t)
    px = np.array([0.0, w - 1.0, w - 1.0, 0.0])
    py = np.array([0.0, 0.0, h - 1.0, h - 1.0])
    J = np.zeros((4, 2, 4))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = c * px - sn * py, s * (-sn * px - c * py), 1.0
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 3] = sn * px + c * py, s * (c * px - sn * py), 1.0
    return J


def corner_variance(params: np.ndarray, cov: np.ndarray, image_size: tuple[int, int]) -> float:
    """The largest first-order variance (px^2, along its worst direction) of where ``iHj`` (``params`` with
    covariance ``cov (4, 4)``) puts a corner of frame j in frame i."""
    J = corner_jacobians(params, image_size)
    return float(max(np.linalg.eigvalsh(J @ cov @ np.swapaxes(J, 1, 2)).max(), 0.0))


def corner_std(params: np.ndarray, cov: np.ndarray, image_size: tuple[int, int]) -> float:
    """The largest first-order standard deviation (px, along its worst direction) of where ``iHj`` (``params``
    with covariance ``cov (4, 4)``) puts a corner of frame j (``image_size = (w, h)``) in frame i.

    A link fitted to inliers in a narrow strip (a small overlap) is well placed there and poorly at the far
    corners: this is the extrapolation error the link's own covariance predicts.
    """
    return float(np.sqrt(corner_variance(params, cov, image_size)))
