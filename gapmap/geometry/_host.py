"""Numpy twins of the similarity parameterisation, for host-side code (simulator, metrics, I/O) that must not
compile a JAX program per array shape. Same conventions as `_similarity.py` (tested against it)."""

from __future__ import annotations

import numpy as np


def matrix_np(p: np.ndarray) -> np.ndarray:
    """``(..., 4)`` ``[s, theta, tx, ty]`` -> ``(..., 3, 3)`` (INTERFACE.md ``H``), numpy float64."""
    p = np.asarray(p, np.float64)
    s, t, tx, ty = np.moveaxis(p, -1, 0)
    c, si = s * np.cos(t), s * np.sin(t)
    H = np.zeros(p.shape[:-1] + (3, 3))
    H[..., 0, 0], H[..., 0, 1], H[..., 0, 2] = c, -si, tx
    H[..., 1, 0], H[..., 1, 1], H[..., 1, 2] = si, c, ty
    H[..., 2, 2] = 1.0
    return H


def wrap_angle_np(theta: np.ndarray) -> np.ndarray:
    """`wrap_angle` in numpy: angles to ``(-pi, pi]``."""
    theta = np.asarray(theta, np.float64)
    return theta + 2.0 * np.pi * np.floor((np.pi - theta) / (2.0 * np.pi))


def compose_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`compose` in numpy: ``(..., 4)`` parameters of ``H(a) @ H(b)``, theta in ``(-pi, pi]``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c, s = np.cos(a[..., 1]), np.sin(a[..., 1])
    return np.stack([a[..., 0] * b[..., 0], wrap_angle_np(a[..., 1] + b[..., 1]),
                     a[..., 2] + a[..., 0] * (c * b[..., 2] - s * b[..., 3]),
                     a[..., 3] + a[..., 0] * (s * b[..., 2] + c * b[..., 3])], -1)


def inverse_np(p: np.ndarray) -> np.ndarray:
    """`inverse` in numpy: ``(..., 4)`` parameters of ``inv(H(p))``, theta in ``(-pi, pi]``."""
    s, t, x, y = np.moveaxis(np.asarray(p, np.float64), -1, 0)
    c, si = np.cos(t), np.sin(t)
    return np.stack([1.0 / s, wrap_angle_np(-t), -(c * x + si * y) / s, -(-si * x + c * y) / s], -1)


def relative_np(p_i: np.ndarray, p_j: np.ndarray) -> np.ndarray:
    """`relative` in numpy: ``(..., 4)`` parameters of ``iHj = inv(H_i) @ H_j``."""
    return compose_np(inverse_np(p_i), p_j)


def difference_np(z: np.ndarray, z_pred: np.ndarray) -> np.ndarray:
    """`difference` in numpy: ``z - z_pred`` with the angle component wrapped to ``(-pi, pi]``."""
    d = np.asarray(z, np.float64) - np.asarray(z_pred, np.float64)
    d[..., 1] = wrap_angle_np(d[..., 1])
    return d


def transform_points_np(p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """`transform_points` in numpy: ``H(p)`` (``(4,)``) applied to points ``(K, 2)`` -> ``(K, 2)``."""
    s, t, tx, ty = (float(v) for v in p)
    c, si = s * np.cos(t), s * np.sin(t)
    pts = np.asarray(pts, np.float64)
    return np.stack([c * pts[:, 0] - si * pts[:, 1] + tx, si * pts[:, 0] + c * pts[:, 1] + ty], axis=1)


def canonical_np(params: np.ndarray) -> np.ndarray:
    """``(N, 4)`` with ``s > 0``: ``(s, theta)`` and ``(-s, theta + pi)`` are the same similarity matrix (an
    unconstrained filter can land on either); theta in ``(-pi, pi]``."""
    p = np.array(params, np.float64).reshape(-1, 4)
    neg = p[:, 0] < 0
    p[neg, 0] = -p[neg, 0]
    p[neg, 1] = p[neg, 1] + np.pi
    p[:, 1] = wrap_angle_np(p[:, 1])
    return p


def params_np(H: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` similarity matrices -> ``(..., 4)`` ``[s, theta, tx, ty]``, theta in ``(-pi, pi]``."""
    H = np.asarray(H, np.float64)
    a, b = H[..., 0, 0], H[..., 1, 0]
    return np.stack([np.hypot(a, b), np.arctan2(b, a), H[..., 0, 2], H[..., 1, 2]], -1)


def overlap_fraction_np(p_ij: np.ndarray, width: float, height: float, n: int = 10) -> np.ndarray:
    """`overlap_fraction` in numpy: the fraction of an ``n x n`` grid of frame j (border included) that
    ``iHj = H(p_ij)`` maps inside frame i; ``p_ij (..., 4)`` -> ``(...)`` in ``[0, 1]`` (same-size frames)."""
    gx, gy = np.meshgrid(np.linspace(0.0, width - 1.0, n), np.linspace(0.0, height - 1.0, n))
    g = np.stack([gx.ravel(), gy.ravel(), np.ones(n * n)])  # (3, n^2) homogeneous
    q = matrix_np(p_ij)[..., :2, :] @ g  # (..., 2, n^2)
    eps = 1e-6  # px: the grid includes the border, so round-off must not push border points outside
    inside = ((q[..., 0, :] >= -eps) & (q[..., 0, :] <= width - 1.0 + eps)
              & (q[..., 1, :] >= -eps) & (q[..., 1, :] <= height - 1.0 + eps))
    return inside.mean(-1)
