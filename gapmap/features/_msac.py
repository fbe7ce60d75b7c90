"""Robust 4-DOF similarity from point correspondences: vectorised MSAC with 2-point minimal samples.

Points are handled as complex numbers ``z = x + i y``: a similarity is ``z_i = A z_j + T`` with
``A = s e^{i theta}``, so a 2-point hypothesis and the least-squares refit are closed-form.
"""

from __future__ import annotations

import numpy as np


def _as_complex(pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    return pts[:, 0] + 1j * pts[:, 1]


def fit_similarity_lstsq(pts_i: np.ndarray, pts_j: np.ndarray) -> np.ndarray:
    """Linear least squares ``pts_i ~ H pts_j`` over ``(K, 2)`` points (K >= 2) -> ``[s, theta, tx, ty]``.

    Minimises ``sum |z_i - (A z_j + T)|^2`` in ``(Re A, Im A, tx, ty)``: centred closed form.
    """
    zi, zj = _as_complex(pts_i), _as_complex(pts_j)
    ci, cj = zi.mean(), zj.mean()
    dj = zj - cj
    den = np.sum(np.abs(dj) ** 2)
    if not np.isfinite(den) or den <= 0.0:
        return np.full(4, np.nan)
    A = np.sum(np.conj(dj) * (zi - ci)) / den
    T = ci - A * cj
    return np.array([np.abs(A), np.angle(A), T.real, T.imag])


def _residuals_sq(params: np.ndarray, zi: np.ndarray, zj: np.ndarray) -> np.ndarray:
    A = params[0] * np.exp(1j * params[1])
    T = params[2] + 1j * params[3]
    return np.abs(zi - (A * zj + T)) ** 2


def fit_similarity_msac(pts_i: np.ndarray, pts_j: np.ndarray, threshold: float, iterations: int,
                        rng: np.random.Generator | int | None = None, refits: int = 3
                        ) -> tuple[np.ndarray, np.ndarray]:
    """MSAC similarity ``pts_i ~ H pts_j`` (H maps frame j into frame i).

    pts_i, pts_j: ``(K, 2)`` corresponding points. threshold: inlier distance (same units).
    Hypotheses from ``iterations`` random 2-point samples are scored all at once by the truncated
    quadratic ``sum min(r^2, t^2)``; the best is refit by least squares on its inliers ``refits`` times
    (re-selecting inliers each time). Deterministic for a given ``rng`` seed (None means seed 0).
    Returns ``(params (4,) [s, theta, tx, ty], inlier mask (K,) bool)``; fewer than 2 points or only
    degenerate samples give NaN params and an empty mask.
    """
    pts_i = np.asarray(pts_i, dtype=np.float64).reshape(-1, 2)
    pts_j = np.asarray(pts_j, dtype=np.float64).reshape(-1, 2)
    zi, zj = _as_complex(pts_i), _as_complex(pts_j)
    K = zi.shape[0]
    fail = (np.full(4, np.nan), np.zeros(K, bool))
    if K < 2:
        return fail
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    t2 = float(threshold) ** 2
    a = rng.integers(0, K, size=iterations)
    b = (a + rng.integers(1, K, size=iterations)) % K  # b != a without rejection
    dj = zj[a] - zj[b]
    ok = np.abs(dj) > 1e-9
    if not ok.any():
        return fail
    a, b, dj = a[ok], b[ok], dj[ok]
    A = (zi[a] - zi[b]) / dj                           # (n,)
    T = zi[a] - A * zj[a]
    r2 = np.abs(zi[None, :] - (A[:, None] * zj[None, :] + T[:, None])) ** 2   # (n, K)
    cost = np.minimum(r2, t2).sum(axis=1)
    best = int(np.argmin(cost))
    params = np.array([np.abs(A[best]), np.angle(A[best]), T[best].real, T[best].imag])
    mask = r2[best] < t2
    for _ in range(refits):
        if mask.sum() < 2:
            break
        refit = fit_similarity_lstsq(pts_i[mask], pts_j[mask])
        if not np.all(np.isfinite(refit)):
            break
        new_mask = _residuals_sq(refit, zi, zj) < t2
        if new_mask.sum() < 2:
            break
        params, stop = refit, np.array_equal(new_mask, mask)
        mask = new_mask
        if stop:
            break
    return params, mask
