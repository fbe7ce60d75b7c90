"""Prior-guided matching: a pair whose relative similarity the filter already predicts, matched where the
prediction puts each keypoint, and accepted on a smaller consensus when it agrees with the prediction.

Within one piece of the map (no open virtual link) the filter knows ``iHj`` of a loop candidate to within its
covariance. The keypoints of frame j then only compete with frame i's keypoints inside the gate of their
predicted position (`guided_matches`), and an MSAC consensus smaller than the fast path needs is kept when the
estimate passes a chi-square test against the prediction: a wrong consensus that the prediction does not
support is refused, which is what lets the consensus be smaller.
"""

from __future__ import annotations

import numba
import numpy as np

from .._intrinsics import matmul as _mm
from ..geometry import host
from ._covariance import corner_variance
from ._guided import guided_matches
from ._msac import fit_similarity_msac
from ._pair import finish_pair
from ._types import Features, PairResult, failed_pair

CHI2_4DOF_99 = 13.277  # 99 % quantile of the chi-square distribution with 4 degrees of freedom


@numba.njit(cache=True, nogil=True, error_model="numpy")  # IEEE division by a zero scale, as numpy
def _predict(x_c, x_r, P_cc, P_cr, P_rr, z_rk, R_rk):  # pragma: no cover - compiled
    """`predict_pair`: first-order propagation with the group's closed-form Jacobians (`geometry.host`)."""
    z_cr, z_ck = np.empty(4), np.empty(4)
    Jc, Jr, A, B = np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4))
    host.relative_into(x_c, x_r, z_cr)
    host.relative_jacobians_into(x_c, x_r, Jc, Jr)
    X0, X1 = _mm(_mm(Jc, P_cc), Jc.T), _mm(_mm(Jr, P_rr), Jr.T)
    X2, X3 = _mm(_mm(Jc, P_cr), Jr.T), _mm(_mm(Jr, P_cr.T), Jc.T)
    P_rel = np.empty((4, 4))
    for i in range(4):  # ((X0 + X1) + X2) + X3
        for j in range(4):
            P_rel[i, j] = ((X0[i, j] + X1[i, j]) + X2[i, j]) + X3[i, j]
    host.compose_into(z_cr, z_rk, z_ck)
    host.compose_jacobians_into(z_cr, z_rk, A, B)
    Y0, Y1 = _mm(_mm(A, P_rel), A.T), _mm(_mm(B, R_rk), B.T)
    P = np.empty((4, 4))
    for i in range(4):  # 0.5 * (P + P.T) of P = Y0 + Y1
        for j in range(4):
            P[i, j] = 0.5 * ((Y0[i, j] + Y1[i, j]) + (Y0[j, i] + Y1[j, i]))
    return z_ck, P


def predict_pair(x_c: np.ndarray, x_r: np.ndarray, P_cc: np.ndarray, P_cr: np.ndarray, P_rr: np.ndarray,
                 z_rk: np.ndarray, R_rk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The predicted ``z_ck = cHk`` and its ``(4, 4)`` covariance for a new frame k placed by ``z_rk`` (with
    noise ``R_rk``) on a frame r of the filter, and a frame c of the filter; ``P_cc, P_cr, P_rr``: the joint
    covariance blocks of c and r (cross terms included: within one piece they are large and correlated).

    ``z_ck = compose(relative(x_c, x_r), z_rk)``; its covariance by first-order propagation through the
    closed-form Jacobians of ``relative`` and ``compose``, in one serial numba kernel."""
    f = [np.ascontiguousarray(v, np.float64) for v in (x_c, x_r, P_cc, P_cr, P_rr, z_rk, R_rk)]
    return _predict(*f)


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
    d = host.difference(result.params, z_pred)
    try:
        m2 = float(d @ np.linalg.solve(P_pred + result.cov, d))
    except np.linalg.LinAlgError:
        return failed_pair("singular prior", len(ii), n_in)
    if not m2 <= CHI2_4DOF_99:
        return failed_pair(f"disagrees with the prediction (chi2 {m2:.1f})", len(ii), n_in)
    return result
