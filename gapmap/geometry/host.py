"""The similarity group and frame geometry on the host (numpy in, numpy out): `gapmap.geometry`'s JAX functions
under the SAME names, for host-side code (simulator, evaluation, baselines, I/O, the front-end, the active-set
filter) that must not compile a JAX program per array shape. Use as ``from gapmap.geometry import host`` then
``host.compose(a, b)``; ``tests/test_geometry.py`` checks them against the JAX functions.

All take ``(..., 4)`` ``[s, theta, tx, ty]`` parameters (leading batch dimensions broadcast) and return numpy
float64; angles wrap to ``(-pi, pi]``. The group operations and their Jacobians run the numba kernels of
`_kernels.py`, which numba code calls directly (``host.compose_into``, ``host.relative_into``,
``host.inverse_into``, ``host.relative_jacobians_into``, ``host.compose_jacobians_into``, ``host.wrap``): one
host implementation of the group.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .._intrinsics import fma as _fma
from . import _kernels
from ._kernels import (  # noqa: F401  (the kernels, for numba callers)
    compose_into,
    compose_jacobians_into,
    inverse_into,
    relative_into,
    relative_jacobians_into,
    wrap,
)

IDENTITY = (1.0, 0.0, 0.0, 0.0)


def _rows(x: np.ndarray) -> np.ndarray:
    """``x (..., 4)`` as a writable C-ordered float64 ``(N, 4)``: the one array type the kernels compile for."""
    r = np.ascontiguousarray(np.reshape(x, (-1, 4)), np.float64)
    return r if r.flags.writeable else r.copy()


def _pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """``a, b`` broadcast against each other -> their ``(N, 4)`` rows and the batch shape."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    return _rows(a), _rows(b), a.shape[:-1]


def identity() -> np.ndarray:
    """``(4,)`` parameters of the identity."""
    return np.array(IDENTITY, np.float64)


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Angles wrapped to ``(-pi, pi]`` (``pi`` and ``-pi`` both map to ``pi``): the kernels' `wrap`, its
    operations as numpy ufuncs (a numba kernel for this one line would cost a first compilation)."""
    theta = np.asarray(theta, np.float64)
    return theta + 2.0 * np.pi * np.floor((np.pi - theta) / (2.0 * np.pi))


def to_matrix(p: np.ndarray) -> np.ndarray:
    """``(..., 4)`` parameters -> ``(..., 3, 3)`` homogeneous matrices (INTERFACE.md ``H``)."""
    p = np.asarray(p, np.float64)
    s, t, tx, ty = np.moveaxis(p, -1, 0)
    c, si = s * np.cos(t), s * np.sin(t)
    H = np.zeros(p.shape[:-1] + (3, 3))
    H[..., 0, 0], H[..., 0, 1], H[..., 0, 2] = c, -si, tx
    H[..., 1, 0], H[..., 1, 1], H[..., 1, 2] = si, c, ty
    H[..., 2, 2] = 1.0
    return H


def from_matrix(H: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` similarity matrices -> ``(..., 4)`` parameters (the first column and the translation).

    Unlike the JAX `from_matrix` the homogeneous scale is not divided out: the rows are taken as they are, which
    is exact for products of similarity matrices (last row ``0 0 1``, what every caller holds) and keeps the
    evaluation's numbers bit for bit what they were."""
    H = np.asarray(H, np.float64)
    a, b = H[..., 0, 0], H[..., 1, 0]
    return np.stack([np.hypot(a, b), np.arctan2(b, a), H[..., 0, 2], H[..., 1, 2]], -1)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Parameters of ``H(a) @ H(b)`` (apply b first), in closed form."""
    ra, rb, shape = _pair(a, b)
    return _kernels.pair_rows(0, ra, rb).reshape(shape + (4,))


def inverse(p: np.ndarray) -> np.ndarray:
    """Parameters of ``inv(H(p))``."""
    p = np.asarray(p, np.float64)
    r = _rows(p)
    return _kernels.pair_rows(2, r, r).reshape(p.shape)


def relative(p_i: np.ndarray, p_j: np.ndarray) -> np.ndarray:
    """Parameters of ``iHj = inv(H_i) @ H_j``: maps frame j's pixels into frame i (the observation model)."""
    ri, rj, shape = _pair(p_i, p_j)
    return _kernels.pair_rows(1, ri, rj).reshape(shape + (4,))


def relative_jacobians(p_i: np.ndarray, p_j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d relative / d p_i, d relative / d p_j)``, each ``(..., 4, 4)``, in closed form."""
    ri, rj, shape = _pair(p_i, p_j)
    J_i, J_j = _kernels.jacobian_rows(1, ri, rj)
    return J_i.reshape(shape + (4, 4)), J_j.reshape(shape + (4, 4))


def compose_jacobians(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d compose / d a, d compose / d b)``, each ``(..., 4, 4)``, in closed form."""
    ra, rb, shape = _pair(a, b)
    J_a, J_b = _kernels.jacobian_rows(0, ra, rb)
    return J_a.reshape(shape + (4, 4)), J_b.reshape(shape + (4, 4))


def difference(z: np.ndarray, z_pred: np.ndarray) -> np.ndarray:
    """Innovation ``z - z_pred`` with the angle component wrapped to ``(-pi, pi]``."""
    d = np.asarray(z, np.float64) - np.asarray(z_pred, np.float64)
    d[..., 1] = wrap_angle(d[..., 1])
    return d


def transform_points(p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply ``H(p)`` ``(..., 4)`` to points ``(..., K, 2)`` -> ``(..., K, 2)``."""
    s, t, tx, ty = (q[..., None] for q in np.moveaxis(np.asarray(p, np.float64), -1, 0))
    c, si = s * np.cos(t), s * np.sin(t)
    pts = np.asarray(pts, np.float64)
    x, y = pts[..., 0], pts[..., 1]
    return np.stack([c * x - si * y + tx, si * x + c * y + ty], -1)


def canonical(params: np.ndarray) -> np.ndarray:
    """``(N, 4)`` with ``s > 0``: ``(s, theta)`` and ``(-s, theta + pi)`` are the same similarity matrix (an
    unconstrained filter can land on either); theta in ``(-pi, pi]``."""
    p = np.array(params, np.float64).reshape(-1, 4)
    neg = p[:, 0] < 0
    p[neg, 0] = -p[neg, 0]
    p[neg, 1] = p[neg, 1] + np.pi
    p[:, 1] = wrap_angle(p[:, 1])
    return p


def corners(width: float, height: float) -> np.ndarray:
    """``(4, 2)`` corners, clockwise from the top-left pixel centre."""
    w, h = float(width) - 1.0, float(height) - 1.0
    return np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]], np.float64)


@numba.njit(cache=True, nogil=True, error_model="numpy")  # n = 0: NaN, as numpy's empty mean
def _overlap_kernel(p, width, height, n):  # pragma: no cover - compiled
    """`overlap_fraction` of ``p (N, 4)`` -> ``(N,)``, with the arithmetic of its former numpy form (``to_matrix``
    then ``H[:2] @ [x, y, 1]`` by OpenBLAS's FMA kernel: ``fma(-s sin t, y, s cos t * x) + tx``; ``linspace``'s
    ``k * step`` with the end point exact), so each grid point is inside or not exactly as it was."""
    out = np.empty(p.shape[0])
    xs, ys = np.empty(n), np.empty(n)
    for g, stop in ((xs, width - 1.0), (ys, height - 1.0)):
        step = stop / (n - 1) if n > 1 else stop
        for k in range(n):
            g[k] = k * step + 0.0 if step != 0.0 else (k / (n - 1)) * stop
        if n > 1:
            g[n - 1] = stop
    eps = 1e-6  # px: the grid includes the border, so round-off must not push border points outside
    xmax, ymax = width - 1.0 + eps, height - 1.0 + eps
    for b in range(p.shape[0]):
        c, si = p[b, 0] * math.cos(p[b, 1]), p[b, 0] * math.sin(p[b, 1])
        count = 0
        for iy in range(n):
            y = ys[iy]
            for ix in range(n):
                x = xs[ix]
                qx = _fma(-si, y, c * x) + p[b, 2]
                qy = _fma(c, y, si * x) + p[b, 3]
                count += (qx >= -eps) & (qx <= xmax) & (qy >= -eps) & (qy <= ymax)
        out[b] = count / (n * n)
    return out


def overlap_fraction(p_ij: np.ndarray, width: float, height: float, n: int = 10) -> np.ndarray:
    """Fraction of an ``n x n`` grid of frame j (border included) that ``iHj = H(p_ij)`` maps inside frame i;
    ``p_ij (..., 4)`` -> ``(...)`` in ``[0, 1]`` (same-size frames; a numpy scalar for one ``(4,)``)."""
    p = np.asarray(p_ij, np.float64)
    out = _overlap_kernel(np.ascontiguousarray(p.reshape(-1, 4)), float(width), float(height), int(n))
    return out.reshape(p.shape[:-1])[()]


__all__ = ["canonical", "compose", "compose_jacobians", "corners", "difference", "from_matrix", "identity", "inverse",
           "overlap_fraction", "relative", "relative_jacobians", "to_matrix", "transform_points", "wrap_angle",
           "compose_into", "compose_jacobians_into", "inverse_into", "relative_into", "relative_jacobians_into", "wrap"]
