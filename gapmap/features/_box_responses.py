"""SURF box-filter responses (Bay et al. 2008): the Hessian entries ``(Dxx, Dyy, Dxy)`` of a scale-space layer, from
box sums.

Every box-filter response is divided by the filter area as in OpenCV's SURF, so a detector threshold means what
OpenCV's ``hessianThreshold`` means. Dyy: a ``3l x (2l-1)`` box with weights +1, -2, +1 over its three ``l``-tall
lobes (``L = 3 l`` the filter side); Dxx its transpose; Dxy: four ``l x l`` lobes one pixel off the centre's row
and column, +1 top-left and bottom-right, -1 top-right and bottom-left.

Two ways to the same sums:

- the reference, `hessian_responses_strided`: four corners per box in an edge-padded summed-area table, on the
  grid of every ``step``-th pixel (``step = 1``: every pixel), in float64; what a float image takes;
- the exact integer paths of a uint8 image (what the extractor's processing frame is): every box sum and table
  entry is an integer, exact in float32 below 2^24 (float64 below 2^53) whatever the order or grouping of the
  additions, so separable filters with integer taps (full resolution, `hessian_responses`) and separable
  look-up passes (coarse octaves, `strided_exact`, a float32 table where it is exact) give the same bits as four
  corners per box, faster.

Full-resolution responses are divided by the area in float32, strided ones in float64 (`_normalised`).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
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
    """Area-normalised box-filter ``(Dxx, Dyy, Dxy)`` of side ``L`` at every pixel of ``img (H, W)`` uint8 (exact
    integer sums by separable filters) or float (the reference's four corners per box), float32, divided by the
    area in float32. An integer-valued float image gives the uint8 image's bits wherever the filter fits inside
    the image; samples closer than ``L/2`` to the border are not meaningful.
    """
    if img.dtype == np.uint8:
        dxx, dyy, dxy = _separable_sums(img, side)
    else:
        pad = side // 2 + 2
        dxx, dyy, dxy = (d.astype(np.float32) for d in _corner_sums(_padded(integral_image(img), pad), side, 1, pad))
    inv_area = np.float32(1.0 / (side * side))
    dxx *= inv_area
    dyy *= inv_area
    dxy *= inv_area
    return dxx, dyy, dxy


def _normalised(side: int, *sums: np.ndarray) -> tuple[np.ndarray, ...]:
    """Box-filter sums -> float32 responses divided by the area ``side^2`` in float64 (as the strided path
    always has: the full-resolution path divides in float32)."""
    inv_area = 1.0 / (side * side)
    return tuple(np.multiply(d, inv_area, dtype=np.float64).astype(np.float32) for d in sums)


def strided_exact(iip: np.ndarray, side: int, step: int, pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def table(img: np.ndarray, pad: int, n_octaves: int) -> tuple[np.ndarray, int, bool]:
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
