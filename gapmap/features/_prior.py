"""Prior-guided matching: a pair whose relative similarity the filter already predicts, matched where the
prediction puts each keypoint, and accepted on a smaller consensus when it agrees with the prediction.

Within one piece of the map (no open virtual link) the filter knows ``iHj`` of a loop candidate to within its
covariance. The keypoints of frame j then only compete with frame i's keypoints inside the gate of their
predicted position (`guided_matches`), and an MSAC consensus smaller than the fast path needs is kept when the
estimate passes a chi-square test against the prediction: a wrong consensus that the prediction does not
support is refused, which is what lets the consensus be smaller.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .._intrinsics import matmul as _mm
from ..geometry._host import difference_np
from ._covariance import corner_variance
from ._guided import guided_matches
from ._msac import fit_similarity_msac
from ._pair import finish_pair
from ._types import Features, PairResult, failed_pair

CHI2_4DOF_99 = 13.277  # 99 % quantile of the chi-square distribution with 4 degrees of freedom


_TWO_PI = 2.0 * np.pi


@numba.njit(cache=True, nogil=True)
def _wrap(t):  # pragma: no cover - compiled
    """`geometry.host.wrap_angle`, the same operations."""
    return t + _TWO_PI * math.floor((math.pi - t) / _TWO_PI)


@numba.njit(cache=True, nogil=True, error_model="numpy")  # IEEE division by a zero scale, as numpy
def _similarity(kind, v, w):  # pragma: no cover - compiled
    """``kind`` 0: ``relative(v, w)``, 1: ``relative(w, v)``, 2: ``compose(v, w)``, 3: ``compose(w, v)`` of ``(4,)``
    parameters, with `geometry.host`'s operations in its order (bit for bit its numpy results)."""
    a, b = (v, w) if kind == 0 or kind == 2 else (w, v)
    if kind <= 1:  # inverse(a)
        c, si = math.cos(a[1]), math.sin(a[1])
        a = np.array([1.0 / a[0], _wrap(-a[1]), -(c * a[2] + si * a[3]) / a[0], -(-si * a[2] + c * a[3]) / a[0]])
    c, s = math.cos(a[1]), math.sin(a[1])
    return np.array([a[0] * b[0], _wrap(a[1] + b[1]), a[2] + a[0] * (c * b[2] - s * b[3]),
                     a[3] + a[0] * (s * b[2] + c * b[3])])


@numba.njit(cache=True, nogil=True)
def _jacobian(kind, x, w, eps):  # pragma: no cover - compiled
    """``(4, 4)`` central-difference Jacobian in ``x`` of ``_similarity(kind, x, w)`` (angle differences wrapped),
    ``eps (4,)`` the steps."""
    J = np.empty((4, 4))
    for r in range(4):
        xp, xm = x.copy(), x.copy()
        for k in range(4):  # x + diag(eps)[r], x - diag(eps)[r], as numpy adds the zeros too
            e = eps[r] if k == r else 0.0
            xp[k], xm[k] = x[k] + e, x[k] - e
        sp, sm = _similarity(kind, xp, w), _similarity(kind, xm, w)
        for m in range(4):  # loops, not array expressions: the same operations, a shorter first compilation
            d = sp[m] - sm[m]
            J[m, r] = (_wrap(d) if m == 1 else d) / (2.0 * eps[r])
    return J


@numba.njit(cache=True, nogil=True)
def _predict(x_c, x_r, P_cc, P_cr, P_rr, z_rk, R_rk, eps):  # pragma: no cover - compiled
    """`predict_pair`: first-order propagation with finite-difference Jacobians, in numpy's former order."""
    # the kinds as int64, not literals: a literal argument compiles a specialisation of _similarity and
    # _jacobian per value (4 of each, ~3 s of the first compilation)
    k0, k1, k2, k3 = np.int64(0), np.int64(1), np.int64(2), np.int64(3)
    z_cr = _similarity(k0, x_c, x_r)
    Jc, Jr = _jacobian(k0, x_c, x_r, eps), _jacobian(k1, x_r, x_c, eps)
    X0, X1 = _mm(_mm(Jc, P_cc), Jc.T), _mm(_mm(Jr, P_rr), Jr.T)
    X2, X3 = _mm(_mm(Jc, P_cr), Jr.T), _mm(_mm(Jr, P_cr.T), Jc.T)
    P_rel = np.empty((4, 4))
    for i in range(4):  # ((X0 + X1) + X2) + X3
        for j in range(4):
            P_rel[i, j] = ((X0[i, j] + X1[i, j]) + X2[i, j]) + X3[i, j]
    A, B = _jacobian(k2, z_cr, z_rk, eps), _jacobian(k3, z_rk, z_cr, eps)
    Y0, Y1 = _mm(_mm(A, P_rel), A.T), _mm(_mm(B, R_rk), B.T)
    P = np.empty((4, 4))
    for i in range(4):  # 0.5 * (P + P.T) of P = Y0 + Y1
        for j in range(4):
            P[i, j] = 0.5 * ((Y0[i, j] + Y1[i, j]) + (Y0[j, i] + Y1[j, i]))
    return _similarity(k2, z_cr, z_rk), P


_EPS = np.array([1e-6, 1e-6, 1e-4, 1e-4])


def predict_pair(x_c: np.ndarray, x_r: np.ndarray, P_cc: np.ndarray, P_cr: np.ndarray, P_rr: np.ndarray,
                 z_rk: np.ndarray, R_rk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The predicted ``z_ck = cHk`` and its ``(4, 4)`` covariance for a new frame k placed by ``z_rk`` (with
    noise ``R_rk``) on a frame r of the filter, and a frame c of the filter; ``P_cc, P_cr, P_rr``: the joint
    covariance blocks of c and r (cross terms included: within one piece they are large and correlated).

    Central differences (steps ``_EPS``) for the Jacobians of ``relative`` and ``compose``, in one serial numba
    kernel that rounds as the former numpy code did (bit-identical)."""
    f = [np.ascontiguousarray(v, np.float64) for v in (x_c, x_r, P_cc, P_cr, P_rr, z_rk, R_rk)]
    return _predict(*f, _EPS)


def gate_radius(z: np.ndarray, P: np.ndarray, image_size: tuple[int, int], chi2: float = 9.21) -> float:
    """The radius (px) of the ``chi2`` gate (2 dof, 99 %) of the worst-placed point of frame j under ``z ~ N(z, P)``
    (its corners: a similarity's uncertainty is largest there)."""
    return float(np.sqrt(chi2 * corner_variance(z, P, image_size)))


def match_pair_prior(fi: Features, fj: Features, cfg: dict, z_pred: np.ndarray, P_pred: np.ndarray,
                     rng: np.random.Generator | int | None = None) -> PairResult:
    """Match ``(i, j)`` inside the gates of the prediction ``iHj ~ N(z_pred, P_pred)``.

    ``cfg``: the whole config (``[matching]`` thresholds, ``prior_*`` keys). The gate radius (in processing px,
    plus ``msac_threshold_proc_px``) must not exceed ``prior_max_radius_proc_px``: a prediction that vague is no
    prior. Gated matches (ratio test within the gate) -> MSAC -> at least ``prior_min_inliers`` inliers ->
    `finish_pair` (the fast path's checks and covariance) -> the chi-square test of the estimate against the
    prediction (4 dof, 99 %, covariances added). ``rng``: generator or seed for MSAC (None = seed 0).
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    mc = cfg["matching"]
    scale = float(fi.scale)
    thr = float(mc["msac_threshold_proc_px"]) / scale
    radius = gate_radius(z_pred, P_pred, fj.image_size) + thr
    if not np.isfinite(radius) or radius * scale > float(mc["prior_max_radius_proc_px"]):
        return failed_pair("prior too vague")
    ii, jj = guided_matches(fi, fj, z_pred, radius, np.inf, ratio=float(mc["ratio"]))
    need = max(int(mc["prior_min_inliers"]), 3)
    if len(ii) < need:
        return failed_pair(f"too few gated matches ({len(ii)} < {need})", len(ii))
    pts_i, pts_j = fi.keypoints[ii], fj.keypoints[jj]
    params, mask = fit_similarity_msac(pts_i, pts_j, thr, int(mc["msac_iterations"]), rng)
    n_in = int(mask.sum())
    if not np.all(np.isfinite(params)) or n_in < need:
        return failed_pair(f"too few inliers ({n_in} < {need})", len(ii), n_in)
    result = finish_pair(fi, fj, cfg, params, pts_i[mask], pts_j[mask], len(ii))
    if not result.success:
        return result
    d = difference_np(result.params, z_pred)
    try:
        m2 = float(d @ np.linalg.solve(P_pred + result.cov, d))
    except np.linalg.LinAlgError:
        return failed_pair("singular prior", len(ii), n_in)
    if not m2 <= CHI2_4DOF_99:
        return failed_pair(f"disagrees with the prediction (chi2 {m2:.1f})", len(ii), n_in)
    return result
