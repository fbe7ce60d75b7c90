"""SURF fast-Hessian detector and SURF dominant orientation (Bay et al. 2008), from box sums.

Conventions: images are ``(H, W)`` arrays, pixel coordinates ``x`` right / ``y`` down with ``(0, 0)`` at the
centre of the top-left pixel. Intensities are on the 0..255 scale, and every box-filter response is divided
by the filter area as in OpenCV's SURF, so ``threshold`` means what OpenCV's ``hessianThreshold`` means.

Scale space (Bay et al. Sec. 4.1): octave ``o`` (0-based), layer ``i`` in 0..3 has filter side
``L = 3 * ((i + 1) * 2**(o + 1) + 1)`` (9, 15, 21, 27 | 15, 27, 39, 51 | 27, 51, 75, 99 | ...), sampled every
``2**o`` pixels; a layer's Gaussian scale is ``sigma = 1.2 * L / 9``. Maxima of ``det(H) = Dxx Dyy - (0.9 Dxy)^2``
over their 26 neighbours in the middle two layers of an octave are the keypoints.

Box sums: the Hessian layers use OpenCV's running-sum box filter at every pixel (the same sums as integral-image
look-ups, faster here); the orientation's Haar wavelets are integral-image look-ups at scattered samples.
Everything is vectorised numpy/OpenCV over the whole sample grid or all keypoints at once: at 256x192 the
arrays are small enough that torch's per-op overhead and thread pool bring nothing on the 2-core machine
(and kornia's CPU detectors collapse under contention, see ../shared/notes/measured-frontend.md).
"""

from __future__ import annotations

import cv2
import numpy as np

HESSIAN_XY_WEIGHT = 0.9  # Bay et al.: balances the box-filter approximation of Dxy against Dxx, Dyy
ORI_RADIUS = 6           # orientation samples within 6 sigma (SURF)
ORI_GAUSS = 2.5          # their Gaussian weight, in sigmas (OpenCV's SURF value; the paper says 2)
ORI_WINDOW = np.pi / 3   # sliding sector of 60 degrees
ORI_STEPS = 72           # sector positions, 5 degrees apart


def integral_image(gray: np.ndarray) -> np.ndarray:
    """``(H, W)`` -> ``(H + 1, W + 1)`` float64 summed-area table, ``ii[y, x] = gray[:y, :x].sum()``."""
    return cv2.integral(np.ascontiguousarray(gray), sdepth=cv2.CV_64F)


def filter_side(octave: int, layer: int) -> int:
    """Box-filter side ``L`` of a scale-space layer (odd, 9 for octave 0 layer 0)."""
    return 3 * ((layer + 1) * 2 ** (octave + 1) + 1)


def _shift(img: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``out[y, x] = img[y + dy, x + dx]`` with edge replication (border samples are masked anyway)."""
    p = max(abs(dy), abs(dx))
    if p == 0:
        return img
    big = cv2.copyMakeBorder(img, p, p, p, p, cv2.BORDER_REPLICATE)
    h, w = img.shape
    return big[p + dy: p + dy + h, p + dx: p + dx + w]


def _box(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Unnormalised centred box sums of odd ``height x width`` at every pixel (OpenCV's running-sum box
    filter: the same sums as four integral-image look-ups, at a fraction of the memory traffic)."""
    return cv2.boxFilter(img, cv2.CV_32F, (width, height), normalize=False, borderType=cv2.BORDER_REPLICATE)


def hessian_responses(img: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-normalised box-filter ``(Dxx, Dyy, Dxy)`` of side ``L`` at every pixel of ``img (H, W)`` float32.

    Dyy: a ``3l x (2l-1)`` box with weights +1, -2, +1 over its three ``l``-tall lobes (``l = L/3``);
    Dxx its transpose; Dxy: four ``l x l`` lobes one pixel off the centre's row and column, +1 top-left and
    bottom-right, -1 top-right and bottom-left. Samples closer than ``L/2`` to the border are not meaningful.
    """
    lobe = side // 3
    dyy = _box(img, side, 2 * lobe - 1) - 3.0 * _box(img, lobe, 2 * lobe - 1)
    dxx = _box(img, 2 * lobe - 1, side) - 3.0 * _box(img, 2 * lobe - 1, lobe)
    q = _box(img, lobe, lobe)
    m = (lobe + 1) // 2  # centre of a lobe, from the filter centre
    dxy = _shift(q, -m, -m) + _shift(q, m, m) - _shift(q, -m, m) - _shift(q, m, -m)
    inv_area = np.float32(1.0 / (side * side))
    return dxx * inv_area, dyy * inv_area, dxy * inv_area


def hessian_responses_strided(ii: np.ndarray, side: int, step: int,
                              pad: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`hessian_responses` on the grid of every ``step``-th pixel, from the integral image ``ii (H+1, W+1)``:
    each box is four strided slices of the edge-padded table (coarse octaves need 1/4, 1/16 of the samples,
    so this beats filtering every pixel). Returns three ``(ceil(H/step), ceil(W/step))`` float32 arrays.
    ``pad``: ``ii`` is already edge-padded by ``pad >= side // 2 + 2`` on every side (pad once for all sides)."""
    lobe, half, mid = side // 3, side // 2, (side // 3 - 1) // 2
    if pad is None:
        pad = half + 2
        iip = np.pad(ii, pad, mode="edge")  # clamped corners: boxes leaving the image are truncated (masked)
    else:
        iip, ii = ii, ii[pad:-pad, pad:-pad]
    nr, nc = -(-(ii.shape[0] - 1) // step), -(-(ii.shape[1] - 1) // step)

    def box(dy0, dy1, dx0, dx1):  # rows dy0..dy1, columns dx0..dx1 (inclusive) around each sample
        def at(dy, dx):
            return iip[pad + dy: pad + dy + step * nr: step, pad + dx: pad + dx + step * nc: step]
        return at(dy1 + 1, dx1 + 1) - at(dy0, dx1 + 1) - at(dy1 + 1, dx0) + at(dy0, dx0)

    dyy = box(-half, half, 1 - lobe, lobe - 1) - 3.0 * box(-mid, mid, 1 - lobe, lobe - 1)
    dxx = box(1 - lobe, lobe - 1, -half, half) - 3.0 * box(1 - lobe, lobe - 1, -mid, mid)
    dxy = box(-lobe, -1, -lobe, -1) + box(1, lobe, 1, lobe) - box(-lobe, -1, 1, lobe) - box(1, lobe, -lobe, -1)
    inv_area = 1.0 / (side * side)
    return tuple((d * inv_area).astype(np.float32) for d in (dxx, dyy, dxy))


def _octave_stack(img: np.ndarray, octave: int, n_layers: int, cache: dict | None = None,
                  ii: tuple[np.ndarray, int] | None = None):
    """``det(H)`` and trace of the layers of one octave, each ``(n_layers, nr, nc)`` on its sample grid
    (every ``2**octave`` px), the mask ``(nr, nc)`` of samples where every filter of the octave fits, and the
    filter sides. ``cache`` keeps full-resolution ``(det, trace)`` per side: octaves share a third of them."""
    step = 2 ** octave
    sides = [filter_side(octave, i) for i in range(n_layers)]
    cache = {} if cache is None else cache
    dets, traces = [], []
    for side in sides:
        if side not in cache:  # a side is first met at the finest step it is used with
            if step == 1:
                dxx, dyy, dxy = hessian_responses(img, side)
            elif ii is None:
                dxx, dyy, dxy = hessian_responses_strided(integral_image(img), side, step)
            else:  # ii: (edge-padded table, its pad)
                dxx, dyy, dxy = hessian_responses_strided(ii[0], side, step, pad=ii[1])
            cache[side] = (step, dxx * dyy - (HESSIAN_XY_WEIGHT * dxy) ** 2, dxx + dyy)
        st, det_full, tr_full = cache[side]
        k = step // st
        dets.append(det_full[::k, ::k])
        traces.append(tr_full[::k, ::k])
    h, w = img.shape
    margin = sides[-1] // 2 + 1  # the largest filter of the octave fits with a pixel to spare
    ys, xs = np.arange(dets[0].shape[0]) * step, np.arange(dets[0].shape[1]) * step
    valid = ((ys >= margin) & (ys <= h - 1 - margin))[:, None] & ((xs >= margin) & (xs <= w - 1 - margin))[None, :]
    return np.stack(dets), np.stack(traces), valid, sides


def _refine(dets: np.ndarray, li: np.ndarray, r: np.ndarray, c: np.ndarray):
    """Quadratic fit of ``det`` around integer maxima ``(layer, row, col)`` -> offsets ``(K, 3)`` (col, row,
    layer) and interpolated responses ``(K,)``. Offsets beyond one sample (a bad fit) are set to zero."""
    o = np.arange(-1, 2)
    n = dets[(li[:, None, None, None] + o[:, None, None]), (r[:, None, None, None] + o[:, None]),
             (c[:, None, None, None] + o)]                                    # (K, 3, 3, 3) [layer, row, col]
    v = n[:, 1, 1, 1]
    g = 0.5 * np.stack([n[:, 1, 1, 2] - n[:, 1, 1, 0], n[:, 1, 2, 1] - n[:, 1, 0, 1],
                        n[:, 2, 1, 1] - n[:, 0, 1, 1]], -1)
    hess = np.empty((len(v), 3, 3))
    hess[:, 0, 0] = n[:, 1, 1, 2] + n[:, 1, 1, 0] - 2 * v
    hess[:, 1, 1] = n[:, 1, 2, 1] + n[:, 1, 0, 1] - 2 * v
    hess[:, 2, 2] = n[:, 2, 1, 1] + n[:, 0, 1, 1] - 2 * v
    hess[:, 0, 1] = hess[:, 1, 0] = 0.25 * (n[:, 1, 2, 2] - n[:, 1, 2, 0] - n[:, 1, 0, 2] + n[:, 1, 0, 0])
    hess[:, 0, 2] = hess[:, 2, 0] = 0.25 * (n[:, 2, 1, 2] - n[:, 2, 1, 0] - n[:, 0, 1, 2] + n[:, 0, 1, 0])
    hess[:, 1, 2] = hess[:, 2, 1] = 0.25 * (n[:, 2, 2, 1] - n[:, 2, 0, 1] - n[:, 0, 2, 1] + n[:, 0, 0, 1])
    det = np.linalg.det(hess)
    ok = np.abs(det) > 1e-12 * np.maximum(np.abs(v), 1e-300) ** 3
    off = np.zeros_like(g)
    if ok.any():
        off[ok] = -np.linalg.solve(hess[ok], g[ok][..., None])[..., 0]
    bad = ~ok | (np.abs(off) >= 1.0).any(axis=1)
    off[bad] = 0.0
    return off, v + 0.5 * np.einsum("ki,ki->k", g, off)


def fast_hessian(gray: np.ndarray, threshold: float, n_octaves: int = 3,
                 refine: bool = True) -> dict[str, np.ndarray]:
    """SURF fast-Hessian keypoints of ``gray (H, W)`` (0..255 scale, any real dtype).

    Returns a dict of arrays over ``K`` keypoints, strongest first: ``xy (K, 2)`` float64 pixel coordinates,
    ``sigma (K,)`` Gaussian scale in pixels, ``response (K,)`` det(H), ``laplacian (K,)`` int8 sign of the
    trace (+1: dark blob on bright background, as in SURF).
    """
    img = np.asarray(gray, np.float32)
    pad = filter_side(n_octaves - 1, 3) // 2 + 2
    iip = (np.pad(integral_image(img), pad, mode="edge"), pad)
    n_layers = 4
    cache: dict = {}
    xy, sig, resp, lap = [], [], [], []
    for o in range(n_octaves):
        if min(img.shape) <= filter_side(o, n_layers - 1) + 2:
            break  # the octave's largest filter does not fit
        dets32, traces, valid, sides = _octave_stack(img, o, n_layers, cache, iip)
        # 3x3 in-plane max by dilation, then the max over the layers below/above: a 3x3x3 neighbourhood
        plane_max = np.stack([cv2.dilate(dl, np.ones((3, 3), np.uint8)) for dl in dets32])
        neigh = np.maximum(np.maximum(plane_max[:-2], plane_max[2:]), plane_max[1:-1])  # middle layers
        li, r, c = np.nonzero(valid & (dets32[1:-1] > threshold) & (dets32[1:-1] >= neigh))
        if r.size == 0:
            continue
        li = li + 1
        dets = dets32.astype(np.float64)
        if refine:
            off, val = _refine(dets, li, r, c)
        else:
            off, val = np.zeros((r.size, 3)), dets[li, r, c]
        step, sides = 2 ** o, np.asarray(sides, np.float64)
        side = sides[li] + off[:, 2] * (sides[li + 1] - sides[li])   # layers are evenly spaced in L
        xy.append(np.stack([(c + off[:, 0]) * step, (r + off[:, 1]) * step], axis=1))
        sig.append(1.2 * side / 9.0)
        resp.append(val)
        lap.append(np.where(traces[li, r, c] >= 0, 1, -1).astype(np.int8))
    if not xy:
        return {"xy": np.zeros((0, 2)), "sigma": np.zeros(0), "response": np.zeros(0),
                "laplacian": np.zeros(0, np.int8)}
    xy, sig, resp, lap = np.concatenate(xy), np.concatenate(sig), np.concatenate(resp), np.concatenate(lap)
    order = np.lexsort((xy[:, 0], xy[:, 1], -resp))  # strongest first, ties by position: deterministic
    return {"xy": xy[order], "sigma": sig[order], "response": resp[order], "laplacian": lap[order]}


_ORI_OFFSETS = np.array([(i, j) for j in range(-ORI_RADIUS, ORI_RADIUS + 1)
                         for i in range(-ORI_RADIUS, ORI_RADIUS + 1) if i * i + j * j < ORI_RADIUS ** 2 + 1],
                        dtype=np.float64)  # (113, 2) in sigmas, radius <= 6, (x, y)
_ORI_WEIGHTS = np.exp(-(_ORI_OFFSETS ** 2).sum(1) / (2 * ORI_GAUSS ** 2))


def haar_responses(ii: np.ndarray, xy: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unweighted Haar wavelet responses ``(dx, dy)``, each ``(K, M)``, at the ``M = 113`` orientation samples
    ``round(xy_k + sigma_k * offset)`` of every keypoint: ``dx`` = sum of the right half minus the left half of
    the square of side ``2 round(2 sigma)`` centred on the sample (pixels ``[p - h, p + h)``), ``dy`` lower minus
    upper half; squares are clipped to the image."""
    s = sigma[:, None]
    hh, ww = ii.shape[0] - 1, ii.shape[1] - 1
    px = np.rint(xy[:, 0:1] + _ORI_OFFSETS[None, :, 0] * s).astype(np.int64)
    py = np.rint(xy[:, 1:2] + _ORI_OFFSETS[None, :, 1] * s).astype(np.int64)
    h = np.maximum(np.rint(2 * sigma), 1).astype(np.int64)[:, None]   # half the Haar side
    # the two Haar wavelets share 8 integral-image corners: x in {px-h, px, px+h} x y in {py-h, py, py+h}
    xs = [np.clip(px + d, 0, ww) for d in (-h, 0, h)]
    ys = [np.clip(py + d, 0, hh) * (ww + 1) for d in (-h, 0, h)]
    flat = ii.ravel()
    v = {(i, j): flat.take(ys[j] + xs[i]) for i in range(3) for j in range(3) if (i, j) != (1, 1)}
    # dx = right half - left half; dy = lower half - upper half (each a box of side 2h)
    dx = (v[2, 2] - v[2, 0] + v[0, 2] - v[0, 0]) - 2.0 * (v[1, 2] - v[1, 0])
    dy = (v[2, 2] - v[0, 2] + v[2, 0] - v[0, 0]) - 2.0 * (v[2, 1] - v[0, 1])
    return dx, dy


def surf_orientation(ii: np.ndarray, xy: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """SURF dominant orientation ``(K,)`` radians in ``(-pi, pi]``, angle of the gradient from +x towards +y.

    Haar responses of side ``4 sigma`` at samples ``sigma`` apart within ``6 sigma``, Gaussian-weighted; the
    60-degree sector (72 positions) with the longest summed ``(dx, dy)`` gives the angle of that sum.
    Rotating the image by ``a`` (points ``p -> R(a) p``) shifts the orientation by ``a``.
    """
    k = len(xy)
    if k == 0:
        return np.zeros(0)
    dx, dy = haar_responses(ii, xy, sigma)
    dx, dy = dx * _ORI_WEIGHTS, dy * _ORI_WEIGHTS
    # Sectors from a 5-degree histogram of (dx, dy): each sector sums 12 whole bins (circularly), so a sample
    # counts in exactly the sectors whose bins it falls in; O(K M) instead of O(K M S).
    ang = np.mod(np.arctan2(dy, dx), 2 * np.pi)
    bins = np.minimum((ang * (ORI_STEPS / (2 * np.pi))).astype(np.int64), ORI_STEPS - 1)
    flat = (bins + ORI_STEPS * np.arange(k)[:, None]).ravel()
    hx = np.bincount(flat, dx.ravel(), minlength=k * ORI_STEPS).reshape(k, ORI_STEPS)
    hy = np.bincount(flat, dy.ravel(), minlength=k * ORI_STEPS).reshape(k, ORI_STEPS)
    width = int(round(ORI_WINDOW / (2 * np.pi) * ORI_STEPS))
    cx = np.concatenate([np.zeros((k, 1)), np.cumsum(np.concatenate([hx, hx[:, : width - 1]], 1), 1)], 1)
    cy = np.concatenate([np.zeros((k, 1)), np.cumsum(np.concatenate([hy, hy[:, : width - 1]], 1), 1)], 1)
    sx = cx[:, width: width + ORI_STEPS] - cx[:, :ORI_STEPS]
    sy = cy[:, width: width + ORI_STEPS] - cy[:, :ORI_STEPS]
    best = np.argmax(sx * sx + sy * sy, axis=1)
    return np.arctan2(sy[np.arange(k), best], sx[np.arange(k), best])
