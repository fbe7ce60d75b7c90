"""Photometric refinement of a loop-path link over the frames' overlap (made for 10-20 % overlap).

At 10-20 % overlap a link rests on 13-40 keypoint correspondences in one strip of the frames: it is well placed
there and extrapolates poorly to frame j's far corners (the links bench_recall counts false, 3-5 px at a corner,
are such imprecise links, not wrong ones). The strip itself holds 5,000-9,000 processing pixels: a Gauss-Newton
fit of the similarity (and a gain and bias) to all of them, started from the keypoint link, places the far
corners within 1-2 px where the keypoints put them 3-5 px off.

`refine_link(grey_i, grey_j, proc_scale, params)` works on the processing frames (`CachedFrontEnd` keeps them
for the loop path) and returns the refined ``iHj`` in ORIGINAL px with the normalised cross-correlation of the
aligned overlap, or None when the overlap is too small or the fit leaves the frames.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import host


def _to_proc(params: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """``iHj`` in original px -> processing px (``x_p = f (x_o + 0.5) - 0.5``) as ``[a, b, tx, ty]``."""
    A = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5], [0.0, 0.0, 1.0]])
    M = A @ host.to_matrix(np.asarray(params, np.float64)) @ np.linalg.inv(A)
    return np.array([0.5 * (M[0, 0] + M[1, 1]), 0.5 * (M[1, 0] - M[0, 1]), M[0, 2], M[1, 2]])


def _to_orig(q: np.ndarray, fx: float, fy: float) -> np.ndarray:
    A = np.array([[fx, 0.0, 0.5 * fx - 0.5], [0.0, fy, 0.5 * fy - 0.5], [0.0, 0.0, 1.0]])
    M = np.array([[q[0], -q[1], q[2]], [q[1], q[0], q[3]], [0.0, 0.0, 1.0]])
    return host.from_matrix(np.linalg.inv(A) @ M @ A)


def _normalise(grey: np.ndarray, sigma: float, local_sigma: float) -> np.ndarray:
    """The image smoothed by ``sigma``; with ``local_sigma > 0`` also locally normalised (minus its Gaussian mean,
    over its Gaussian standard deviation at that scale): CLAHE's tiles map the same seabed to different grey
    levels in two frames, which one gain and bias cannot undo."""
    im = cv2.GaussianBlur(np.asarray(grey, np.float32), (0, 0), sigma)
    if local_sigma <= 0:
        return im
    mu = cv2.GaussianBlur(im, (0, 0), local_sigma)
    d = im - mu
    sd = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), local_sigma)) + 1.0
    return d / sd


def _sample(images, u: np.ndarray, v: np.ndarray) -> list[np.ndarray]:
    """Bilinear samples of each image at ``(u, v)`` (``(M,)`` each), float64; the maps go to `cv2.remap` as rows
    of 1024 (it refuses maps of 32767 rows or more)."""
    n = u.size
    cols = 1024
    rows = -(-n // cols)
    mu = np.zeros(rows * cols, np.float32)
    mv = np.zeros(rows * cols, np.float32)
    mu[:n], mv[:n] = u, v
    mu, mv = mu.reshape(rows, cols), mv.reshape(rows, cols)
    return [cv2.remap(im, mu, mv, cv2.INTER_LINEAR).ravel()[:n].astype(np.float64) for im in images]


def refine_link(grey_i: np.ndarray, grey_j: np.ndarray, proc_scale, params: np.ndarray, iterations: int = 15,
                sigma: float = 1.0, margin: int = 3, min_pixels: int = 500,
                local_sigma: float = 0.0, max_pixels: int = 20_000):
    """Refine ``params`` (``iHj``, ORIGINAL px) by least squares on ``g I_i(H x) + c - I_j(x)`` over the pixels
    ``x`` of frame j (processing image ``grey_j (h, w)``) that ``H`` maps at least ``margin`` px inside frame i,
    both images smoothed by a Gaussian of ``sigma`` processing px (and locally normalised at ``local_sigma``;
    an overlap of more than ``max_pixels`` is sampled every k-th row and column). ``proc_scale``: ``(fx, fy)``
    processing px per original px. Returns ``(params (4,) ORIGINAL px, ncc, pixels)`` or None (fewer than ``min_pixels`` in the
    overlap, a singular system or a non-finite step)."""
    fx, fy = float(proc_scale[0]), float(proc_scale[1])
    Ii = _normalise(grey_i, sigma, local_sigma)
    Ij = _normalise(grey_j, sigma, local_sigma)
    gx = cv2.Sobel(Ii, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(Ii, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    hi, wi = Ii.shape
    h, w = Ij.shape
    ys, xs = np.mgrid[0:h, 0:w]
    xs, ys = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    target = Ij.ravel().astype(np.float64)
    q = _to_proc(params, fx, fy)
    g = c = None
    for it in range(iterations):
        u = q[0] * xs - q[1] * ys + q[2]
        v = q[1] * xs + q[0] * ys + q[3]
        m = (u >= margin) & (u <= wi - 1 - margin) & (v >= margin) & (v <= hi - 1 - margin)
        if m.sum() < min_pixels:
            return None
        if it == 0:
            # from here on only the pixels inside frame i at the start (the steps move them by a few px): the
            # full grid costs 5x the overlap's at 10-20 %; a large overlap: every k-th row and column is plenty
            keep = (u >= 0) & (u <= wi - 1) & (v >= 0) & (v <= hi - 1)
            if m.sum() > max_pixels:
                k = int(np.ceil(np.sqrt(m.sum() / max_pixels)))
                keep &= (xs % k == 0) & (ys % k == 0)
            xs, ys, target, u, v, m = xs[keep], ys[keep], target[keep], u[keep], v[keep], m[keep]
        Iw, Gx, Gy = _sample((Ii, gx, gy), u[m], v[m])
        x, y, t = xs[m], ys[m], target[m]
        if g is None:  # gain and bias of the start, by least squares
            A = np.stack([Iw, np.ones_like(Iw)], 1)
            g, c = np.linalg.lstsq(A, t, rcond=None)[0]
        r = g * Iw + c - t
        J = np.stack([g * (Gx * x + Gy * y), g * (Gy * x - Gx * y), g * Gx, g * Gy, Iw, np.ones_like(Iw)], 1)
        scale = np.sqrt((J * J).mean(0)) + 1e-12
        Js = J / scale
        try:
            d = np.linalg.solve(Js.T @ Js, -(Js.T @ r)) / scale
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(d)):
            return None
        q = q + d[:4]
        g, c = g + d[4], c + d[5]
        if np.abs(d[2:4]).max() < 1e-3 and np.abs(d[:2]).max() < 1e-6:
            break
    a, b = Iw - Iw.mean(), t - t.mean()
    ncc = float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-12))
    return _to_orig(q, fx, fy), ncc, int(m.sum())


def refine_loop_link(result, grey_i, grey_j, proc_scale, image_size, cfg: dict):
    """The loop path's last check of a `PairResult` ``result`` of ``(i, j)`` (`CachedFrontEnd.match_strong`):
    with ``loop.photometric_refine`` its ``params`` are replaced by `refine_link`'s when the refined overlap
    correlates (``ncc >= loop.photometric_min_ncc``) and the refinement moves frame j's corners by at most
    ``loop.photometric_max_move_sigma`` of the link's own corner std (plus ``loop.photometric_move_floor_proc_px``);
    a link the correlated pixels put further away is refused (they disagree); a link the refinement does not confirm
    stands only within ``loop.max_corner_std_unrefined_proc_px`` (the keypoint link alone). A refined link keeps
    the keypoints' covariance, scaled down to that bound where it is looser (refined links were measured within
    2 px at every corner where the keypoints put them up to 8 px off)."""
    from dataclasses import replace

    from ._covariance import corner_std
    from ._pair import pair_overlap
    from ._types import failed_pair

    lp = cfg["loop"]
    if not result.success or not lp["photometric_refine"]:
        return result
    bound = float(lp["max_corner_std_unrefined_proc_px"])
    fx = float(proc_scale[0])
    std = corner_std(result.params, result.cov, image_size)          # original px
    ref = None if grey_i is None or grey_j is None else refine_link(
        grey_i, grey_j, proc_scale, result.params, local_sigma=float(lp["photometric_local_sigma_proc_px"]))
    if ref is not None and np.all(np.isfinite(ref[0])):
        params, ncc, _ = ref
        c = host.corners(*image_size)
        move = float(np.linalg.norm(host.transform_points(params, c) - host.transform_points(result.params, c),
                                    axis=1).max())
        smax = float(cfg["matching"]["max_scale_change"])
        agree = move <= float(lp["photometric_max_move_sigma"]) * std + float(lp["photometric_move_floor_proc_px"]) / fx
        if ncc >= float(lp["photometric_min_ncc"]) and not agree:
            # the overlap's pixels, well correlated, put frame j elsewhere than the keypoints' confident link
            # (a motion-blurred frame against a sharp one: 45 inliers 12 px off at a corner, the pixels 6.6 px away)
            return failed_pair(f"keypoints and pixels disagree: corners {move:.1f} px apart", result.matches,
                               result.inliers)
        if ncc >= float(lp["photometric_min_ncc"]) and 1.0 / smax <= params[0] <= smax:
            ov = pair_overlap(params, image_size)
            if ov > 0:
                cov = result.cov
                if std * fx > bound:  # the refined link is as precise as the bound (measured: <= 2 px at a corner)
                    cov = cov * (bound / (std * fx)) ** 2
                return replace(result, params=np.asarray(params, np.float64), cov=cov, overlap=ov)
    if std * fx <= bound:
        return result
    return failed_pair(f"poorly constrained: corner std {std * fx:.1f} px, not confirmed by the overlap's pixels",
                       result.matches, result.inliers)
