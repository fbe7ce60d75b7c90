"""SURF fast-Hessian detector and SURF dominant orientation (Bay et al. 2008), from box sums.

Conventions: images are ``(H, W)`` arrays, pixel coordinates ``x`` right / ``y`` down with ``(0, 0)`` at the
centre of the top-left pixel. Intensities are on the 0..255 scale, and every box-filter response is divided
by the filter area as in OpenCV's SURF, so ``threshold`` means what OpenCV's ``hessianThreshold`` means.

Scale space (Bay et al. Sec. 4.1): octave ``o`` (0-based), layer ``i`` in 0..3 has filter side
``L = 3 * ((i + 1) * 2**(o + 1) + 1)`` (9, 15, 21, 27 | 15, 27, 39, 51 | 27, 51, 75, 99 | ...), sampled every
``2**o`` pixels; a layer's Gaussian scale is ``sigma = 1.2 * L / 9``. Maxima of ``det(H) = Dxx Dyy - (0.9 Dxy)^2``
over their 26 neighbours in the middle two layers of an octave are the keypoints.

Box sums: the full-resolution Hessian layers are OpenCV filters at every pixel, the coarse octaves strided
look-ups in an edge-padded integral image; the orientation's Haar wavelets are integral-image look-ups at
scattered samples. For a uint8 image every box sum and table entry is an integer, exact in float32 below 2^24
(float64 below 2^53) whatever the order or grouping of the additions, so its fast paths (separable filters with
integer taps, separable look-up passes, a float32 table where it is exact) give the same bits as four corners
per box; float images keep the box-filter / four-corner paths, which fix their float rounding.
Everything is vectorised numpy/OpenCV over the whole sample grid or all keypoints at once: at 256x192 the
arrays are small enough that torch's per-op overhead and thread pool bring nothing on the 2-core machine
(and kornia's CPU detectors collapse under contention, see ../shared/notes/measured-frontend.md).
"""

from __future__ import annotations

from functools import lru_cache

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


def _box(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Unnormalised centred box sums of odd ``height x width`` at every pixel, float32 (OpenCV's running-sum box
    filter: the same sums as four integral-image look-ups, at a fraction of the memory traffic)."""
    return cv2.boxFilter(img, cv2.CV_32F, (width, height), normalize=False, borderType=cv2.BORDER_REPLICATE)


def _box_sums(img: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unnormalised ``(Dxx, Dyy, Dxy)`` box-filter sums of ``img (H, W)`` float32 from five box filters."""
    lobe = side // 3
    dyy = _box(img, side, 2 * lobe - 1)
    dyy -= 3.0 * _box(img, lobe, 2 * lobe - 1)
    dxx = _box(img, 2 * lobe - 1, side)
    dxx -= 3.0 * _box(img, 2 * lobe - 1, lobe)
    # Dxy from one edge-replicated copy of the lobe sums q: q(-m,-m) + q(m,m) - q(-m,m) - q(m,-m), m px off
    q = _box(img, lobe, lobe)
    m = (lobe + 1) // 2
    h, w = q.shape
    qp = cv2.copyMakeBorder(q, m, m, m, m, cv2.BORDER_REPLICATE)
    dxy = qp[:h, :w] + qp[2 * m:, 2 * m:] - qp[:h, 2 * m:] - qp[2 * m:, :w]
    return dxx, dyy, dxy


@lru_cache(maxsize=16)
def _separable_kernels(side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-D factors of the three filters of side ``L = 3 l``: ``(2l-1)`` ones, lobes ``+1 -2 +1`` (``3l``), and
    ``l`` ones, a zero, ``l`` minus ones (``2l+1``, Dxy's lobes along either axis), float32."""
    lobe = side // 3
    return (np.ones(2 * lobe - 1, np.float32), np.repeat(np.float32([1, -2, 1]), lobe),
            np.concatenate([np.ones(lobe, np.float32), [0], -np.ones(lobe, np.float32)]).astype(np.float32))


def _separable_sums(img: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_box_sums` of a uint8 ``img`` as three separable filters: integer taps on integer pixels, so every
    partial sum is an exact float32 integer and the sums are the same bits (where the filter fits inside the
    image: the borders are replicated differently), in 3 passes of OpenCV instead of 5 box filters + 7 of numpy."""
    ones, lobes, pair = _separable_kernels(side)
    border = cv2.BORDER_REPLICATE
    return (cv2.sepFilter2D(img, cv2.CV_32F, lobes, ones, borderType=border),
            cv2.sepFilter2D(img, cv2.CV_32F, ones, lobes, borderType=border),
            cv2.sepFilter2D(img, cv2.CV_32F, pair, pair, borderType=border))


def hessian_responses(img: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-normalised box-filter ``(Dxx, Dyy, Dxy)`` of side ``L`` at every pixel of ``img (H, W)`` float32 or
    uint8 (exact integer sums by separable filters: the same float32 responses as its float32 copy wherever
    the filter fits inside the image).

    Dyy: a ``3l x (2l-1)`` box with weights +1, -2, +1 over its three ``l``-tall lobes (``l = L/3``);
    Dxx its transpose; Dxy: four ``l x l`` lobes one pixel off the centre's row and column, +1 top-left and
    bottom-right, -1 top-right and bottom-left. Samples closer than ``L/2`` to the border are not meaningful.
    """
    dxx, dyy, dxy = (_separable_sums if img.dtype == np.uint8 else _box_sums)(img, side)  # exact for uint8
    inv_area = np.float32(1.0 / (side * side))
    dxx *= inv_area
    dyy *= inv_area
    dxy *= inv_area
    return dxx, dyy, dxy


def _padded(ii: np.ndarray, pad: int) -> np.ndarray:
    """The summed-area table edge-padded by ``pad``: clamped corners, so boxes leaving the image are truncated."""
    return cv2.copyMakeBorder(ii, pad, pad, pad, pad, cv2.BORDER_REPLICATE)


def hessian_responses_strided(ii: np.ndarray, side: int, step: int,
                              pad: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`hessian_responses` on the grid of every ``step``-th pixel, from the integral image ``ii (H+1, W+1)``:
    each box is four strided slices of the edge-padded table (coarse octaves need 1/4, 1/16 of the samples,
    so this beats filtering every pixel). Returns three ``(ceil(H/step), ceil(W/step))`` float32 arrays.
    ``pad``: ``ii`` is already edge-padded by ``pad >= side // 2 + 2`` on every side (pad once for all sides)."""
    lobe, half, mid = side // 3, side // 2, (side // 3 - 1) // 2
    if pad is None:
        pad = half + 2
        iip = _padded(ii, pad)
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
    return _normalised(side, dxx, dyy, dxy)


def _normalised(side: int, *sums: np.ndarray) -> tuple[np.ndarray, ...]:
    """Box-filter sums -> float32 responses divided by the area ``side^2`` in float64 (as the strided path
    always has: the full-resolution path divides in float32)."""
    inv_area = 1.0 / (side * side)
    return tuple(np.multiply(d, inv_area, dtype=np.float64).astype(np.float32) for d in sums)


def _strided_exact(iip: np.ndarray, side: int, step: int, pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`hessian_responses_strided` for a table of exact integers (integer image; float32 while its sums stay
    below 2^24): every response is separable, so one pass of look-up differences along one axis over the rows
    (columns) the filter reaches, then one along the other axis on the sample grid, about half the passes of
    four corners per box. The sums are exact in any grouping, so the responses are the same bits."""
    lobe, half, mid = side // 3, side // 2, (side // 3 - 1) // 2
    nr, nc = -(-(iip.shape[0] - 2 * pad - 1) // step), -(-(iip.shape[1] - 2 * pad - 1) // step)

    def grid(d, n):  # table indices d px off the n grid points along an axis
        return slice(pad + d, pad + d + step * n, step)

    def band(n, reach):  # every table index within offsets -reach..reach + 1 of the n grid points
        return slice(pad - reach, pad + step * (n - 1) + reach + 2)

    def on(d, n, reach):  # `grid` inside `band`
        return slice(reach + d, reach + d + step * n, step)

    rows, cols = band(nr, half), band(nc, half)
    # Dyy: the (2l - 1)-wide box sum of each band row, then row lobes +1 -2 +1 (outer box - 3 inner box)
    col_box = iip[rows, grid(lobe, nc)] - iip[rows, grid(1 - lobe, nc)]
    dyy = (col_box[on(half + 1, nr, half)] - col_box[on(-half, nr, half)]) \
        - 3.0 * (col_box[on(mid + 1, nr, half)] - col_box[on(-mid, nr, half)])
    row_box = iip[grid(lobe, nr), cols] - iip[grid(1 - lobe, nr), cols]
    dxx = (row_box[:, on(half + 1, nc, half)] - row_box[:, on(-half, nc, half)]) \
        - 3.0 * (row_box[:, on(mid + 1, nc, half)] - row_box[:, on(-mid, nc, half)])
    # Dxy: upper minus lower lobe (rows -l..-1, 1..l) of each band column (contiguous rows: faster than
    # columns first), then left minus right lobe
    cols = band(nc, lobe)
    ud = (iip[grid(0, nr), cols] - iip[grid(-lobe, nr), cols]) \
        - (iip[grid(lobe + 1, nr), cols] - iip[grid(1, nr), cols])
    dxy = (ud[:, on(0, nc, lobe)] - ud[:, on(-lobe, nc, lobe)]) \
        - (ud[:, on(lobe + 1, nc, lobe)] - ud[:, on(1, nc, lobe)])
    return _normalised(side, dxx, dyy, dxy)


def _det_trace(dxx: np.ndarray, dyy: np.ndarray, dxy: np.ndarray, det: np.ndarray, trace: np.ndarray) -> None:
    """``det = Dxx Dyy - (0.9 Dxy)^2`` and ``trace = Dxx + Dyy`` (float32) into the given arrays; ``dxy`` is
    overwritten."""
    np.multiply(dxx, dyy, out=det)
    dxy *= HESSIAN_XY_WEIGHT
    np.multiply(dxy, dxy, out=dxy)
    det -= dxy
    np.add(dxx, dyy, out=trace)


def _table(img: np.ndarray, pad: int, n_octaves: int) -> tuple[np.ndarray, int, bool]:
    """``(summed-area table edge-padded by pad, pad, exact)`` of ``img (H, W)`` for the strided octaves.

    ``exact``: ``img`` is uint8, so every box sum is an integer and any grouping of the look-ups gives the same
    bits; the table is then float32 where those sums stay below 2^24 (half the memory traffic), else float64.
    """
    if img.dtype != np.uint8:
        return _padded(integral_image(img), pad), pad, False
    lobe = filter_side(n_octaves - 1, 3) // 3
    small = 255 * max(img.size, 3 * lobe * (2 * lobe - 1)) < 2 ** 24  # the table, and 3x the widest inner lobe
    ii = cv2.integral(img, sdepth=cv2.CV_32F if small else cv2.CV_64F)
    return _padded(ii, pad), pad, True


def _octave_stack(img: np.ndarray, octave: int, n_layers: int, cache: dict, table: tuple[np.ndarray, int, bool]):
    """``det(H)`` and trace of the layers of one octave, each ``(n_layers, nr, nc)`` float32 on its sample grid
    (every ``2**octave`` px), the half-open box ``(r0, r1, c0, c1)`` of samples where every filter of the
    octave fits, and the filter sides. ``cache`` keeps ``(step, det, trace)`` per side at the finest step it
    was met with: octaves share a third of them. ``table``: `_table` of ``img``."""
    step = 2 ** octave
    sides = [filter_side(octave, i) for i in range(n_layers)]
    h, w = img.shape
    nr, nc = -(-h // step), -(-w // step)
    dets, traces = np.empty((2, n_layers, nr, nc), np.float32)
    iip, pad, exact = table
    for i, side in enumerate(sides):
        if side in cache:
            st, det_full, tr_full = cache[side]
            k = step // st
            dets[i], traces[i] = det_full[::k, ::k], tr_full[::k, ::k]
            continue
        if step == 1:
            responses = hessian_responses(img, side)
        elif exact:
            responses = _strided_exact(iip, side, step, pad)
        else:
            responses = hessian_responses_strided(iip, side, step, pad=pad)
        _det_trace(*responses, dets[i], traces[i])
        cache[side] = (step, dets[i], traces[i])
    margin = sides[-1] // 2 + 1  # the largest filter of the octave fits with a pixel to spare
    rows = np.flatnonzero((np.arange(nr) * step >= margin) & (np.arange(nr) * step <= h - 1 - margin))
    cols = np.flatnonzero((np.arange(nc) * step >= margin) & (np.arange(nc) * step <= w - 1 - margin))
    box = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) if rows.size and cols.size else (0, 0, 0, 0)
    return dets, traces, box, sides


_DILATE_3X3 = np.ones((3, 3), np.uint8)


def _maxima(dets: np.ndarray, box: tuple[int, int, int, int], threshold: float):
    """``(layer, row, col)`` int arrays of the samples of the middle layers of ``dets (n, nr, nc)`` inside
    ``box`` that exceed ``threshold`` and are ``>=`` their 26 neighbours, in row-major order."""
    n, nr, nc = dets.shape
    # 3x3 in-plane max of all layers in one dilation of the layers stacked as one tall image: rows 0 and nr - 1,
    # where the next layer leaks in, are never within one row of the box (its margin is >= 12 samples)
    plane_max = cv2.dilate(dets.reshape(n * nr, nc), _DILATE_3X3).reshape(n, nr, nc)
    r0, r1, c0, c1 = box
    pm, mid = plane_max[:, r0:r1, c0:c1], dets[1:-1, r0:r1, c0:c1]
    neigh = np.maximum(np.maximum(pm[:-2], pm[2:]), pm[1:-1])  # then the max over the layers below/above
    peak = (mid > threshold) & (mid >= neigh)
    li, r, c = np.unravel_index(np.flatnonzero(peak), peak.shape)  # 1-D nonzero: ~10x faster than 3-D
    return li + 1, r + r0, c + c0


def _neighbourhoods(dets: np.ndarray, li: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The ``3 x 3 x 3`` samples ``(K, 3, 3, 3)`` float64 ``[layer, row, col]`` of ``dets`` around ``(li, r, c)``."""
    o = np.arange(-1, 2)
    n = dets[(li[:, None, None, None] + o[:, None, None]), (r[:, None, None, None] + o[:, None]),
             (c[:, None, None, None] + o)]
    return n.astype(np.float64)


def _refine(n: np.ndarray):
    """Quadratic fit of ``det`` around integer maxima from their neighbourhoods ``n (K, 3, 3, 3)`` -> offsets
    ``(K, 3)`` (col, row, layer) and interpolated responses ``(K,)``. Offsets beyond one sample (a bad fit) are
    set to zero. Each maximum is fitted on its own (batched LAPACK), so they may come from several octaves."""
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
    """SURF fast-Hessian keypoints of ``gray (H, W)`` (0..255 scale, any real dtype; uint8 takes the exact
    integer box-sum path, the same responses as its float32 copy, faster).

    Returns a dict of arrays over ``K`` keypoints, strongest first: ``xy (K, 2)`` float64 pixel coordinates,
    ``sigma (K,)`` Gaussian scale in pixels, ``response (K,)`` det(H), ``laplacian (K,)`` int8 sign of the
    trace (+1: dark blob on bright background, as in SURF).
    """
    gray = np.asarray(gray)
    img = np.ascontiguousarray(gray) if gray.dtype == np.uint8 else np.asarray(gray, np.float32)
    n_layers = 4
    table = _table(img, filter_side(n_octaves - 1, n_layers - 1) // 2 + 2, n_octaves)
    cache: dict = {}
    found = []  # per octave with maxima: (27-neighbourhoods or centres, step, col, row, sides lo/hi, laplacian)
    for o in range(n_octaves):
        if min(img.shape) <= filter_side(o, n_layers - 1) + 2:
            break  # the octave's largest filter does not fit
        dets, traces, box, sides = _octave_stack(img, o, n_layers, cache, table)
        li, r, c = _maxima(dets, box, threshold)
        if r.size == 0:
            continue
        sides = np.asarray(sides, np.float64)
        around = _neighbourhoods(dets, li, r, c) if refine else dets[li, r, c].astype(np.float64)
        found.append((around, np.full(r.size, 2.0 ** o), c, r, sides[li], sides[li + 1],
                      np.where(traces[li, r, c] >= 0, 1, -1).astype(np.int8)))
    if not found:
        return {"xy": np.zeros((0, 2)), "sigma": np.zeros(0), "response": np.zeros(0),
                "laplacian": np.zeros(0, np.int8)}
    around, step, c, r, lo, hi, lap = (np.concatenate(a) for a in zip(*found))
    if refine:  # one batched fit for every octave
        off, resp = _refine(around)
    else:
        off, resp = np.zeros((r.size, 3)), around
    side = lo + off[:, 2] * (hi - lo)   # layers are evenly spaced in L
    xy = np.stack([(c + off[:, 0]) * step, (r + off[:, 1]) * step], axis=1)
    sig = 1.2 * side / 9.0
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
    ang = np.arctan2(dy, dx)
    ang += (ang < 0) * (2 * np.pi)  # np.mod(ang, 2 pi) bit for bit on [-pi, pi] (fmod is exact there), 8x faster
    bins = np.minimum((ang * (ORI_STEPS / (2 * np.pi))).astype(np.int64), ORI_STEPS - 1)
    flat = (bins + ORI_STEPS * np.arange(k)[:, None]).ravel()
    width = int(round(ORI_WINDOW / (2 * np.pi) * ORI_STEPS))
    # (dx, dy) histograms (2, K, 1 + S + width - 1): a leading 0, the bins, the first width - 1 bins again;
    # their running sums give every circular sector as one difference (bincount sums are never -0.0, so the
    # leading 0 adds nothing)
    hist = np.zeros((2, k, ORI_STEPS + width))
    for i, w in enumerate((dx, dy)):
        hist[i, :, 1: ORI_STEPS + 1] = np.bincount(flat, w.ravel(), minlength=k * ORI_STEPS).reshape(k, ORI_STEPS)
    hist[:, :, ORI_STEPS + 1:] = hist[:, :, 1: width]
    run = np.cumsum(hist, axis=2)
    sx, sy = run[:, :, width: width + ORI_STEPS] - run[:, :, :ORI_STEPS]
    best = np.argmax(sx * sx + sy * sy, axis=1)
    return np.arctan2(sy[np.arange(k), best], sx[np.arange(k), best])
