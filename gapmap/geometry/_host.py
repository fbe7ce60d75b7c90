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


def params_np(H: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` similarity matrices -> ``(..., 4)`` ``[s, theta, tx, ty]``, theta in ``(-pi, pi]``."""
    H = np.asarray(H, np.float64)
    a, b = H[..., 0, 0], H[..., 1, 0]
    return np.stack([np.hypot(a, b), np.arctan2(b, a), H[..., 0, 2], H[..., 1, 2]], -1)
