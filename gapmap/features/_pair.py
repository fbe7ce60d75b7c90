"""Matching one pair of frames: ratio-test matches, MSAC similarity, sanity checks, covariance."""

from __future__ import annotations

import math

import numba
import numpy as np

from ..geometry import host
from ._covariance import corner_std, similarity_covariance
from ._matching import match_descriptors
from ._guided import descriptor_distances, guided_matches
from ._msac import fit_similarity_lstsq, fit_similarity_msac
from ._types import Features, PairResult, failed_pair


def pair_overlap(params: np.ndarray, image_size: tuple[int, int], n: int = 10) -> float:
    """Fraction of frame j's ``n x n`` grid that ``iHj = H(params)`` maps inside frame i (same-size frames).

    `geometry.host` (a numba kernel, microseconds): a JAX program would compile once per frame size inside the
    online loop and cost more in dispatch than the arithmetic."""
    return float(host.overlap_fraction(np.asarray(params, np.float64), float(image_size[0]), float(image_size[1]),
                                       int(n)))


@numba.njit(cache=True, nogil=True)
def _extent(pts, w, h):  # pragma: no cover - compiled
    """``(hypot of the bounding-box sides of pts (K >= 1, 2), hypot(w, h))``: libm's hypot, as ``np.hypot``; a
    NaN coordinate makes the extent NaN, as ``max``/``min`` would."""
    lo_x = hi_x = pts[0, 0]
    lo_y = hi_y = pts[0, 1]
    nan = False
    for k in range(pts.shape[0]):
        x, y = pts[k, 0], pts[k, 1]
        nan |= (x != x) | (y != y)
        lo_x, hi_x = min(lo_x, x), max(hi_x, x)
        lo_y, hi_y = min(lo_y, y), max(hi_y, y)
    extent = math.nan if nan else math.hypot(hi_x - lo_x, hi_y - lo_y)
    return extent, math.hypot(w, h)


def _guided(fi: Features, fj: Features, params: np.ndarray, seed_i: np.ndarray, seed_j: np.ndarray,
            radius: float, threshold: float, rounds: int = 2, distance_factor: float = 1.0):
    """Guided matching around ``params`` (`guided_matches`: descriptor distance at most ``distance_factor`` times
    the seed consensus' largest), refit by least squares on the correspondences within
    ``threshold``, ``rounds`` times; returns ``(params, pts_i, pts_j, inlier mask)`` over the guided matches."""
    max_d = distance_factor * float(descriptor_distances(fi.descriptors[seed_i], fj.descriptors[seed_j],
                                                         fi.binary).max())
    pts_i, pts_j, mask = fi.keypoints[seed_i], fj.keypoints[seed_j], np.ones(len(seed_i), bool)
    for _ in range(rounds):
        gi, gj = guided_matches(fi, fj, params, radius, max_d)
        if len(gi) < len(seed_i):
            break
        pi, pj = fi.keypoints[gi], fj.keypoints[gj]
        m = np.linalg.norm(host.transform_points(params, pj) - pi, axis=1) < threshold
        if m.sum() < 2:
            break
        refit = fit_similarity_lstsq(pi[m], pj[m])
        if not np.all(np.isfinite(refit)):
            break
        params, pts_i, pts_j = refit, pi, pj
        mask = np.linalg.norm(host.transform_points(refit, pj) - pi, axis=1) < threshold
    return params, pts_i, pts_j, mask


def match_pair(fi: Features, fj: Features, cfg: dict, rng: np.random.Generator | int | None = None) -> PairResult:
    """Estimate ``iHj`` (maps frame j's pixels into frame i) from the features of frames i and j.

    ``cfg``: the whole config (its ``[matching]`` section is used; ``[search].overlap_grid`` if present)
    or the ``[matching]`` section alone. Thresholds given in processing px are converted to original px
    with ``fi.scale``. ``rng``: generator or seed for MSAC (None = seed 0: deterministic).
    Fails (``success=False``, identity, infinite covariance, a reason) on: too few ratio matches, too few
    inliers, a low inlier ratio, inliers spread over too small an area in either frame, an implausible
    scale, or a motion under which the frames do not overlap at all.
    """
    mc = cfg["matching"] if "matching" in cfg else cfg
    min_inliers = max(int(mc["min_inliers"]), 3)
    if fi.binary != fj.binary:
        raise ValueError("cannot match binary descriptors against float descriptors")
    ia, ib = match_descriptors(fi, fj, float(mc["ratio"]), bool(mc["mutual"]))
    n_matches = int(ia.size)
    if n_matches < min_inliers:
        return failed_pair(f"too few matches ({n_matches} < {min_inliers})", n_matches)
    scale = float(fi.scale)
    pts_i, pts_j = fi.keypoints[ia], fj.keypoints[ib]
    params, mask = fit_similarity_msac(pts_i, pts_j, float(mc["msac_threshold_proc_px"]) / scale,
                                       int(mc["msac_iterations"]), rng)
    n_in = int(mask.sum())
    seed_min = max(min(int(mc["guided_min_seed_inliers"]), min_inliers), 3)
    radius = float(mc["guided_radius_proc_px"]) / scale
    if radius > 0 and np.all(np.isfinite(params)) and n_in >= seed_min:
        # guided matching from the MSAC hypothesis: a small consensus is enough to look for the rest
        params, pts_i, pts_j, mask = _guided(fi, fj, params, ia[mask], ib[mask], radius,
                                             float(mc["msac_threshold_proc_px"]) / scale,
                                             distance_factor=float(mc["guided_distance_factor"]))
        n_matches = max(n_matches, len(mask))
        n_in = int(mask.sum())
    if not np.all(np.isfinite(params)) or n_in < min_inliers:
        return failed_pair(f"too few inliers ({n_in} < {min_inliers})", n_matches, n_in)
    if n_in < float(mc["min_inlier_ratio"]) * n_matches:
        return failed_pair(f"low inlier ratio ({n_in}/{n_matches})", n_matches, n_in)
    return finish_pair(fi, fj, cfg, params, pts_i[mask], pts_j[mask], n_matches)


def finish_pair(fi: Features, fj: Features, cfg: dict, params: np.ndarray, in_i: np.ndarray, in_j: np.ndarray,
                n_matches: int) -> PairResult:
    """The checks and the covariance every accepted consensus goes through (`match_pair`, and
    `match_pair_prior`): a plausible scale, inliers spread over both frames, some overlap, a finite covariance
    that does not put frame j's corners too far (``max_corner_std_proc_px``)."""
    mc = cfg["matching"] if "matching" in cfg else cfg
    grid = int(cfg["search"]["overlap_grid"]) if "matching" in cfg else 10  # a [matching] section alone: 10
    scale = float(fi.scale)
    n_in = len(in_i)
    smax = float(mc["max_scale_change"])
    if not (1.0 / smax <= params[0] <= smax):
        return failed_pair(f"implausible scale change {params[0]:.3g}", n_matches, n_in)
    for pts, f, name in ((in_i, fi, "i"), (in_j, fj, "j")):
        extent, diag = _extent(np.ascontiguousarray(pts, np.float64), float(f.image_size[0]), float(f.image_size[1]))
        if extent < float(mc["min_spread_frac"]) * diag:
            return failed_pair(f"degenerate inlier spread in frame {name} ({extent:.0f} px)", n_matches, n_in)
    overlap = pair_overlap(params, fj.image_size, grid) if tuple(fi.image_size) == tuple(fj.image_size) else 1.0
    if overlap <= 0.0:
        return failed_pair("estimated motion leaves no overlap", n_matches, n_in)
    sigma = float(mc["pixel_noise_std_proc_px"]) / scale
    cov = similarity_covariance(in_i, in_j, params, sigma)
    if not np.all(np.isfinite(cov)):
        return failed_pair("singular covariance", n_matches, n_in)
    max_std = float(mc["max_corner_std_proc_px"])
    if max_std > 0:
        std = corner_std(params, cov, fj.image_size) * scale
        if std > max_std:
            return failed_pair(f"poorly constrained: corner std {std:.1f} px", n_matches, n_in)
    return PairResult(True, params, cov, n_in, "ok", in_i, in_j, n_matches, overlap)

