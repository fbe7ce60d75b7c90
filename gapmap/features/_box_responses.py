"""SURF box-filter responses (Bay et al. 2008): the Hessian entries ``(Dxx, Dyy, Dxy)`` of a scale-space layer, from
box sums.

Every box-filter response is divided by the filter area as in OpenCV's SURF, so a detector threshold means what
OpenCV's ``hessianThreshold`` means. Dyy: a ``3l x (2l-1)`` box with weights +1, -2, +1 over its three ``l``-tall
lobes (``L = 3 l`` the filter side); Dxx its transpose; Dxy: four ``l x l`` lobes one pixel off the centre's row
and column, +1 top-left and bottom-right, -1 top-right and bottom-left.

Two ways to the same sums:

- the reference, `hessian_responses_strided`: four corners per box in an edge-padded summed-area table, on the
  grid of every ``step``-th pixel (``step = 1``: every pixel), in float64; what a float image takes;
- the exact integer path of a uint8 image (what the extractor's processing frame is): an int32 table (float64
  when its sums would overflow int32, still exact below 2^53), every box sum an exact integer whatever the
  order or grouping of the additions, four corners per box in a serial numba kernel that also forms
  ``det(H)`` and the trace (`det_trace`), so no response plane is written.

Full-resolution responses are divided by the area in float32, strided ones in float64 (`_normalised`), on both
paths.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np


def integral_image(gray: np.ndarray) -> np.ndarray:
    """``(H, W)`` -> ``(H + 1, W + 1)`` float64 summed-area table, ``ii[y, x] = gray[:y, :x].sum()``."""
    return cv2.integral(np.ascontiguousarray(gray), sdepth=cv2.CV_64F)


def filter_side(octave: int, layer: int) -> int:
    """Box-filter side ``L`` of a scale-space layer (odd, 9 for octave 0 layer 0)."""
    return 3 * ((layer + 1) * 2 ** (octave + 1) + 1)


def _padded(ii: np.ndarray, pad: int) -> np.ndarray:
    """The summed-area table edge-padded by ``pad``: clamped corners, so boxes leaving the image are truncated."""
    return cv2.copyMakeBorder(ii, pad, pad, pad, pad, cv2.BORDER_REPLICATE)


def _corner_sums(iip: np.ndarray, side: int, step: int, pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unnormalised ``(Dxx, Dyy, Dxy)`` box sums on the grid of every ``step``-th pixel, four corners per box in the
    summed-area table ``iip`` edge-padded by ``pad >= side // 2 + 2`` (boxes leaving the image are truncated)."""
    lobe, half, mid = side // 3, side // 2, (side // 3 - 1) // 2
    nr, nc = -(-(iip.shape[0] - 2 * pad - 1) // step), -(-(iip.shape[1] - 2 * pad - 1) // step)

    def box(dy0, dy1, dx0, dx1):  # rows dy0..dy1, columns dx0..dx1 (inclusive) around each sample
        def at(dy, dx):
            return iip[pad + dy: pad + dy + step * nr: step, pad + dx: pad + dx + step * nc: step]
        return at(dy1 + 1, dx1 + 1) - at(dy0, dx1 + 1) - at(dy1 + 1, dx0) + at(dy0, dx0)

    dyy = box(-half, half, 1 - lobe, lobe - 1) - 3.0 * box(-mid, mid, 1 - lobe, lobe - 1)
    dxx = box(1 - lobe, lobe - 1, -half, half) - 3.0 * box(1 - lobe, lobe - 1, -mid, mid)
    dxy = box(-lobe, -1, -lobe, -1) + box(1, lobe, 1, lobe) - box(-lobe, -1, 1, lobe) - box(1, lobe, -lobe, -1)
    return dxx, dyy, dxy


def hessian_responses_strided(ii: np.ndarray, side: int, step: int,
                              pad: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference: area-normalised ``(Dxx, Dyy, Dxy)`` of side ``L`` on the grid of every ``step``-th pixel,
    from the integral image ``ii (H+1, W+1)``: each box is four strided slices of the edge-padded table (coarse
    octaves need 1/4, 1/16 of the samples). Returns three ``(ceil(H/step), ceil(W/step))`` float32 arrays.
    ``pad``: ``ii`` is already edge-padded by ``pad >= side // 2 + 2`` on every side (pad once for all sides)."""
    if pad is None:
        pad = side // 2 + 2
        ii = _padded(ii, pad)
    return _normalised(side, *_corner_sums(ii, side, step, pad))


HESSIAN_XY_WEIGHT = 0.9  # Bay et al.: balances the box-filter approximation of Dxy against Dxx, Dyy


@numba.njit(cache=True, nogil=True)
def _det_at(dxx, dyy, dxy):  # pragma: no cover - compiled
    """``det(H) = Dxx Dyy - (0.9 Dxy)^2`` in float32, in this order."""
    w = dxy * np.float32(HESSIAN_XY_WEIGHT)
    return dxx * dyy - w * w


@numba.njit(cache=True, nogil=True, inline="always")
def _responses_at(t, y, x, lobe, half, mid, f32_area, inv32, inv64):  # pragma: no cover - compiled
    """Area-normalised float32 ``(Dxx, Dyy, Dxy)`` at table sample ``(y, x)``: four corners per box in the
    exact-integer table ``t``, divided by the area in float32 (``f32_area``: ``inv32``) or float64 (``inv64``)."""
    u = np.uint64  # unsigned column indices: no negative-index wraparound, so the row loops vectorise
    xl, xr = u(x + 1 - lobe), u(x + lobe)
    xh0, xh1, xm0, xm1 = u(x - half), u(x + half + 1), u(x - mid), u(x + mid + 1)
    xa, xb, xc, xd = u(x - lobe), u(x), u(x + 1), u(x + lobe + 1)
    a0, a1, a2, a3 = t[y - half], t[y + half + 1], t[y - mid], t[y + mid + 1]   # Dyy's box rows
    b0, b1 = t[y + 1 - lobe], t[y + lobe]                                       # Dxx's
    c0, c1, c2, c3 = t[y - lobe], t[y], t[y + 1], t[y + lobe + 1]              # Dxy's
    # Dyy: the 3l x (2l-1) box minus 3x its middle lobe; Dxx the transpose; Dxy: (TL + BR) - (TR + BL)
    dyy = (a1[xr] - a0[xr] - a1[xl] + a0[xl]) - 3 * (a3[xr] - a2[xr] - a3[xl] + a2[xl])
    dxx = (b1[xh1] - b0[xh1] - b1[xh0] + b0[xh0]) - 3 * (b1[xm1] - b0[xm1] - b1[xm0] + b0[xm0])
    dxy = ((c1[xb] - c0[xb] - c1[xa] + c0[xa]) + (c3[xd] - c2[xd] - c3[xc] + c2[xc])) \
        - ((c1[xd] - c0[xd] - c1[xc] + c0[xc]) + (c3[xb] - c2[xb] - c3[xa] + c2[xa]))
    if f32_area:
        return np.float32(dxx) * inv32, np.float32(dyy) * inv32, np.float32(dxy) * inv32
    return np.float32(np.float64(dxx) * inv64), np.float32(np.float64(dyy) * inv64), \
        np.float32(np.float64(dxy) * inv64)


@numba.njit(cache=True, nogil=True)
def _det_trace_kernel(t, pad, side, step, f32_area, det, trace):  # pragma: no cover - compiled
    """`det_trace` of an exact-integer table ``t`` edge-padded by ``pad``."""
    nr, nc = det.shape
    lobe, half = side // 3, side // 2
    inv32, inv64 = np.float32(1.0 / (side * side)), 1.0 / (side * side)
    for i in range(nr):
        for j in range(nc):
            dxx, dyy, dxy = _responses_at(t, pad + i * step, pad + j * step, lobe, half, (lobe - 1) // 2, f32_area,
                                          inv32, inv64)
            det[i, j] = _det_at(dxx, dyy, dxy)
            trace[i, j] = dxx + dyy


@numba.njit(cache=True, nogil=True)
def _responses_kernel(t, pad, side, h, w):  # pragma: no cover - compiled
    """`hessian_responses` ``(3, H, W)`` of an exact-integer table ``t`` edge-padded by ``pad``."""
    lobe, half = side // 3, side // 2
    inv32, inv64 = np.float32(1.0 / (side * side)), 1.0 / (side * side)
    out = np.empty((3, h, w), np.float32)
    for i in range(h):
        for j in range(w):
            out[0, i, j], out[1, i, j], out[2, i, j] = _responses_at(t, pad + i, pad + j, lobe, half, (lobe - 1) // 2,
                                                                     True, inv32, inv64)
    return out


@numba.njit(cache=True, nogil=True)
def _det_trace_planes(dxx, dyy, dxy, det, trace):  # pragma: no cover - compiled
    """`det_trace` from response planes (the float reference's)."""
    nr, nc = det.shape
    for i in range(nr):
        for j in range(nc):
            det[i, j] = _det_at(dxx[i, j], dyy[i, j], dxy[i, j])
            trace[i, j] = dxx[i, j] + dyy[i, j]


def det_trace(tab: tuple[np.ndarray, int, bool], side: int, step: int, det: np.ndarray, trace: np.ndarray) -> None:
    """``det(H) = Dxx Dyy - (0.9 Dxy)^2`` and ``trace = Dxx + Dyy`` (float32) of side ``L`` on the grid of every
    ``step``-th pixel into ``det, trace (ceil(H/step), ceil(W/step))``, from ``tab`` (`table`). Full-resolution
    responses are divided by the area in float32, strided ones in float64 (as `hessian_responses`,
    `hessian_responses_strided`)."""
    iip, pad, exact = tab
    if exact:
        _det_trace_kernel(iip, pad, side, step, step == 1, det, trace)
        return
    responses = _full_resolution(iip, side, pad) if step == 1 else hessian_responses_strided(iip, side, step, pad=pad)
    _det_trace_planes(*responses, det, trace)


def _full_resolution(iip: np.ndarray, side: int, pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference's full-resolution responses: four corners per box in float64, divided in float32."""
    inv_area = np.float32(1.0 / (side * side))
    return tuple(d.astype(np.float32) * inv_area for d in _corner_sums(iip, side, 1, pad))


def hessian_responses(img: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-normalised box-filter ``(Dxx, Dyy, Dxy)`` of side ``L`` at every pixel of ``img (H, W)`` uint8 (the
    exact integer table) or float (the reference's four corners per box), float32, divided by the area in
    float32; boxes leaving the image are truncated. An integer-valued float image gives the uint8 image's bits.
    """
    if img.dtype == np.uint8:
        iip, pad, _ = _table(img, side // 2 + 2, side)
        dxx, dyy, dxy = _responses_kernel(iip, pad, side, *img.shape)
        return dxx, dyy, dxy
    pad = side // 2 + 2
    return _full_resolution(_padded(integral_image(img), pad), side, pad)


def _normalised(side: int, *sums: np.ndarray) -> tuple[np.ndarray, ...]:
    """Box-filter sums -> float32 responses divided by the area ``side^2`` in float64 (as the strided path
    always has: the full-resolution path divides in float32)."""
    inv_area = 1.0 / (side * side)
    return tuple(np.multiply(d, inv_area, dtype=np.float64).astype(np.float32) for d in sums)


def table(img: np.ndarray, pad: int, n_octaves: int) -> tuple[np.ndarray, int, bool]:
    """``(summed-area table edge-padded by pad, pad, exact)`` of ``img (H, W)``, for `det_trace`.

    ``exact``: ``img`` is uint8, so every box sum is an integer and any grouping of the look-ups gives the same
    bits; the table is then float32 where those sums stay below 2^24 (exact, and 8 lanes of the kernel's SIMD),
    else float64.
    """
    return _table(img, pad, filter_side(n_octaves - 1, 3))


def _table(img: np.ndarray, pad: int, max_side: int) -> tuple[np.ndarray, int, bool]:
    """`table` for filters of sides up to ``max_side``."""
    if img.dtype != np.uint8:
        return _padded(integral_image(img), pad), pad, False
    lobe = max_side // 3
    small = 255 * max(img.size, 3 * lobe * (2 * lobe - 1)) < 2 ** 24  # the table, and 3x the widest inner lobe
    ii = cv2.integral(img, sdepth=cv2.CV_32F if small else cv2.CV_64F)
    return _padded(ii, pad), pad, True
