"""SURF fast-Hessian detector (Bay et al. 2008): the scale space of box-filter responses (`_box_responses`), its
maxima, their sub-sample refinement. The orientation is `_orientation`.

Conventions: images are ``(H, W)`` arrays, pixel coordinates ``x`` right / ``y`` down with ``(0, 0)`` at the
centre of the top-left pixel. Intensities are on the 0..255 scale.

Scale space (Bay et al. Sec. 4.1): octave ``o`` (0-based), layer ``i`` in 0..3 has filter side
``L = 3 * ((i + 1) * 2**(o + 1) + 1)`` (9, 15, 21, 27 | 15, 27, 39, 51 | 27, 51, 75, 99 | ...), sampled every
``2**o`` pixels; a layer's Gaussian scale is ``sigma = 1.2 * L / 9``. Maxima of ``det(H) = Dxx Dyy - (0.9 Dxy)^2``
over their 26 neighbours in the middle two layers of an octave are the keypoints.

Every layer is four-corner look-ups in an edge-padded integral image on its sample grid (`_box_responses`: a
serial numba kernel on the exact table of a uint8 image, the float64 numpy reference for a float one), the
maxima a serial numba pass; the sub-sample fits stay batched numpy (LAPACK). Serial: at 256x192 a second thread
brings little, and the mapper's other stages use the second core (torch's per-op overhead and kornia's CPU
detectors were slower still, see ../shared/notes/measured-frontend.md).
"""

from __future__ import annotations

import numba
import numpy as np

from ._box_responses import det_trace, filter_side, table
from ._box_responses import hessian_responses, hessian_responses_strided  # noqa: F401  (test_surf_ldb imports them)
from ._box_responses import integral_image  # noqa: F401  (re-exported: part of the detector's API)
from ._orientation import haar_responses  # noqa: F401  (re-exported: part of the detector's API)


def _octave_stack(img: np.ndarray, octave: int, n_layers: int, cache: dict, tab: tuple[np.ndarray, int, bool]):
    """``det(H)`` and trace of the layers of one octave, each ``(n_layers, nr, nc)`` float32 on its sample grid
    (every ``2**octave`` px), the half-open box ``(r0, r1, c0, c1)`` of samples where every filter of the
    octave fits, and the filter sides. ``cache`` keeps ``(step, det, trace)`` per side at the finest step it
    was met with: octaves share a third of them. ``tab``: `_box_responses.table` of ``img``."""
    step = 2 ** octave
    sides = [filter_side(octave, i) for i in range(n_layers)]
    h, w = img.shape
    nr, nc = -(-h // step), -(-w // step)
    dets, traces = np.empty((2, n_layers, nr, nc), np.float32)
    for i, side in enumerate(sides):
        if side in cache:
            st, det_full, tr_full = cache[side]
            k = step // st
            dets[i], traces[i] = det_full[::k, ::k], tr_full[::k, ::k]
            continue
        det_trace(tab, side, step, dets[i], traces[i])
        cache[side] = (step, dets[i], traces[i])
    margin = sides[-1] // 2 + 1  # the largest filter of the octave fits with a pixel to spare
    # samples s with margin <= s * step <= size - 1 - margin
    r0, r1, c0, c1 = -(-margin // step), (h - 1 - margin) // step + 1, -(-margin // step), (w - 1 - margin) // step + 1
    box = (r0, r1, c0, c1) if r1 > r0 and c1 > c0 else (0, 0, 0, 0)
    return dets, traces, box, sides


@numba.njit(cache=True, nogil=True)
def _maxima_kernel(dets, r0, r1, c0, c1, thr):  # pragma: no cover - compiled
    """`_maxima` as ``(K, 3)`` int64 rows ``(layer, row, col)``. The 27-neighbourhood max is separable (along
    the columns, the rows, then the layers), each pass branch-free over slices indexed from 0 (so they
    vectorise); no NaN here, so ``v >= max`` is ``v >=`` every neighbour."""
    n, h, w = dets.shape[0], r1 - r0, c1 - c0
    if h <= 0 or w <= 0:
        return np.empty((0, 3), np.int64)
    across = np.empty((h + 2, w), np.float32)      # 1x3 max, rows r0 - 1 .. r1
    plane = np.empty((n, h, w), np.float32)        # 3x3 max
    for li in range(n):
        for r in range(h + 2):
            d, o = dets[li, r0 - 1 + r, c0 - 1: c1 + 1], across[r]
            for c in range(w):
                m = max(d[c], d[c + 1])
                o[c] = max(m, d[c + 2])
        for r in range(h):
            a, b, e, o = across[r], across[r + 1], across[r + 2], plane[li, r]
            for c in range(w):
                m = max(a[c], b[c])
                o[c] = max(m, e[c])
    out = np.empty(((n - 2) * h * w, 3), np.int64)
    k = 0
    for li in range(1, n - 1):
        for r in range(h):
            v, a, b, e = dets[li, r0 + r, c0: c1], plane[li - 1, r], plane[li, r], plane[li + 1, r]
            for c in range(w):
                m = max(max(a[c], b[c]), e[c])
                if v[c] > thr and v[c] >= m:
                    out[k, 0], out[k, 1], out[k, 2] = li, r0 + r, c0 + c
                    k += 1
    return out[:k]


def _maxima(dets: np.ndarray, box: tuple[int, int, int, int], threshold: float):
    """``(layer, row, col)`` int arrays of the samples of the middle layers of ``dets (n, nr, nc)`` inside
    ``box`` that exceed ``threshold`` (compared in float32, as numpy compares a float32 array with a Python
    float) and are ``>=`` their 26 neighbours, in row-major order."""
    found = _maxima_kernel(dets, *(int(v) for v in box), np.float32(threshold))
    return found[:, 0], found[:, 1], found[:, 2]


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
    tab = table(img, filter_side(n_octaves - 1, n_layers - 1) // 2 + 2, n_octaves)
    cache: dict = {}
    found = []  # per octave with maxima: (27-neighbourhoods or centres, step, col, row, sides lo/hi, laplacian)
    for o in range(n_octaves):
        if min(img.shape) <= filter_side(o, n_layers - 1) + 2:
            break  # the octave's largest filter does not fit
        dets, traces, box, sides = _octave_stack(img, o, n_layers, cache, tab)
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
