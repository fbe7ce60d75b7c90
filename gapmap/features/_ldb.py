"""LDB, the Local Difference Binary descriptor (Yang & Cheng 2012, 2014): OpenCV samples the patches, one serial
numba kernel does the rest keypoint by keypoint (channels, cell means, bit tests, packing).

For each keypoint a square patch of side ``patch_sigmas * sigma`` is sampled on a ``P x P`` grid, rotated by the
keypoint's orientation (so the patch is the same for a rotated image) and read from a Gaussian-blurred copy of
the image matched to the sample spacing (anti-aliasing for coarse scales). On the patch, three channels: the
intensity and its first-order gradients ``dx, dy`` along the patch axes (central differences). Each grid level
``n`` divides the patch into ``n x n`` cells whose channel MEANS come from the channels' integral images; every
pair of cells ``a < b`` of a level gives three bits ``[mean_a > mean_b]`` (intensity, dx, dy).

Bit layout of the full descriptor: levels in the given order, within a level the cell pairs ``(a, b)`` with
``a < b`` in row-major cell order (``itertools.combinations``), within a pair the channels I, dx, dy. Levels
(2, 3, 4, 5) give 18 + 108 + 360 + 900 = 1386 bits. ``n_bits < full`` keeps a fixed subset drawn without
replacement by ``numpy.random.default_rng(seed)`` (no learning), sorted; bits are packed with ``numpy.packbits``
(big-endian within a byte) into ``(K, n_bits / 8)`` uint8.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import cv2
import numba
import numpy as np

_BLUR_LEVELS = (0.0, 0.75, 1.5, 3.0, 6.0)  # Gaussian sigmas (px) of the pre-blurred images


def full_bit_count(levels: tuple[int, ...]) -> int:
    """Number of bits before selection: ``sum_n 3 * C(n^2, 2)``."""
    return int(sum(3 * (n * n) * (n * n - 1) // 2 for n in levels))


@lru_cache(maxsize=32)
def bit_layout(levels: tuple[int, ...], patch_samples: int, n_bits: int, seed: int):
    """The tests of a descriptor as index arrays into the per-keypoint cell-means table ``(3, C)``.

    Returns ``(cell_bounds (C, 4) int64 [r0, r1, c0, c1] half-open in patch samples, channel (B,), a (B,), b (B,))``:
    bit ``k`` is ``means[channel[k], a[k]] > means[channel[k], b[k]]``; ``C`` counts the cells of all levels.
    """
    p = patch_samples
    bounds, chan, first, second = [], [], [], []
    for n in levels:
        edges = np.rint(np.arange(n + 1) * p / n).astype(np.int64)
        base = len(bounds)
        bounds += [(edges[i], edges[i + 1], edges[j], edges[j + 1]) for i in range(n) for j in range(n)]
        for a, b in combinations(range(n * n), 2):
            for ch in range(3):
                chan.append(ch)
                first.append(base + a)
                second.append(base + b)
    chan, first, second = np.array(chan), np.array(first), np.array(second)
    full = len(chan)
    if 0 < n_bits < full:
        keep = np.sort(np.random.default_rng(seed).choice(full, size=n_bits, replace=False))
        chan, first, second = chan[keep], first[keep], second[keep]
    return np.array(bounds, dtype=np.int64), chan, first, second


def _blur_levels(sigma: np.ndarray, patch_sigmas: float, patch_samples: int) -> np.ndarray:
    """Index ``(K,)`` into `_BLUR_LEVELS` of the pre-blurred image each keypoint reads: the one closest to half
    its sample spacing (anti-aliasing)."""
    want = 0.5 * (patch_sigmas * sigma / patch_samples)
    return np.argmin(np.abs(np.asarray(_BLUR_LEVELS)[None, :] - want[:, None]), axis=1)


@numba.njit(cache=True, nogil=True)
def _sample_maps(c, s, x0, y0, n):  # pragma: no cover - compiled
    """remap's maps ``(K n, n)`` float32 of `sample_patches`: sample ``(u, v)`` (column, row offsets from the
    patch centre, ``grid = arange(n) - (n - 1) / 2``) of keypoint ``k`` at ``x = (c_k u - s_k v) + x0_k``,
    ``y = (s_k u + c_k v) + y0_k``, all float32 (``c = cos(angle) t``, ``s = sin(angle) t``)."""
    k = c.shape[0]
    grid = np.arange(n).astype(np.float32) - np.float32((n - 1) / 2.0)
    mx, my = np.empty((k * n, n), np.float32), np.empty((k * n, n), np.float32)
    for i in range(k):
        ci, si, xi, yi = c[i], s[i], x0[i], y0[i]
        for r in range(n):
            v = grid[r]
            sv, cv = si * v, ci * v
            for col in range(n):
                u = grid[col]
                mx[i * n + r, col] = (ci * u - sv) + xi
                my[i * n + r, col] = (si * u + cv) + yi
    return mx, my


def _sample_by_level(gray: np.ndarray, xy: np.ndarray, sigma: np.ndarray, angle: np.ndarray,
                     patch_sigmas: float, patch_samples: int, margin: int) -> tuple[np.ndarray, np.ndarray]:
    """`sample_patches` in blur-level order: ``(patches (K, n, n), order (K,))`` where ``patches[i]`` is the
    patch of keypoint ``order[i]``. Each level's keypoints are then one contiguous run, remapped straight
    into the output (no gathers of the maps or scatter of the patches; remap is per sample, so the values do
    not depend on the order)."""
    k, p = len(xy), patch_samples
    n = p + 2 * margin
    level = _blur_levels(sigma, patch_sigmas, p)
    order = np.argsort(level, kind="stable")
    xy, sigma, angle, level = xy[order], sigma[order], angle[order], level[order]
    img = np.asarray(gray, np.float32)
    step = patch_sigmas * sigma / p                                       # (K,)
    c = (np.cos(angle) * step).astype(np.float32)
    s = (np.sin(angle) * step).astype(np.float32)
    xy32 = xy.astype(np.float32)
    mx, my = _sample_maps(c, s, xy32[:, 0].copy(), xy32[:, 1].copy(), n)  # (K n, n): keypoint k's rows k n..
    out = np.empty((k * n, n), np.float32)
    starts = np.flatnonzero(np.diff(level, prepend=-1, append=len(_BLUR_LEVELS))).tolist()
    for a, b in zip(starts[:-1], starts[1:]):
        blur = _BLUR_LEVELS[level[a]]
        src = img if blur == 0 else cv2.GaussianBlur(img, (0, 0), blur)
        for lo in range(a * n, b * n, 30000 // n * n):  # remap maps must stay < 32767 rows
            hi = min(lo + 30000 // n * n, b * n)
            cv2.remap(src, mx[lo:hi], my[lo:hi], cv2.INTER_LINEAR, dst=out[lo:hi], borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(k, n, n), order


def sample_patches(gray: np.ndarray, xy: np.ndarray, sigma: np.ndarray, angle: np.ndarray,
                   patch_sigmas: float, patch_samples: int, margin: int = 0) -> np.ndarray:
    """Oriented, scaled patches ``(K, P + 2m, P + 2m)`` float32 of ``gray (H, W)`` (bilinear, border replicated).

    Sample ``(u, v)`` of keypoint ``k`` (patch axes, spacing ``t = patch_sigmas * sigma_k / P``, centred on the
    keypoint) is read at ``xy_k + R(angle_k) (u, v)``; ``m`` extra samples each side (for the gradients).
    Each keypoint reads the pre-blurred image closest to half its sample spacing (anti-aliasing for coarse
    scales).
    """
    n = patch_samples + 2 * margin
    if len(xy) == 0:
        return np.zeros((0, n, n), np.float32)
    patches, order = _sample_by_level(gray, np.asarray(xy, np.float64), np.asarray(sigma, np.float64),
                                      np.asarray(angle, np.float64), patch_sigmas, patch_samples, margin)
    out = np.empty_like(patches)
    out[order] = patches
    return out


@numba.njit(cache=True, nogil=True)
def _channels_into(patch, ch):  # pragma: no cover - compiled
    """``patch (P + 2, P + 2)`` float32 -> ``ch (3, P, P)`` float64: intensity and the central differences
    ``2 d/du``, ``2 d/dv`` along the patch axes, twice the gradients: halving is exact (a power of two), so it
    scales every cell sum and mean exactly and no comparison of them needs it."""
    p = ch.shape[1]
    for r in range(p):
        up, mid, down = patch[r], patch[r + 1], patch[r + 2]
        i, du, dv = ch[0, r], ch[1, r], ch[2, r]
        for c in range(p):
            i[c] = np.float64(mid[c + 1])
            du[c] = np.float64(mid[c + 2]) - np.float64(mid[c])
            dv[c] = np.float64(down[c + 1]) - np.float64(up[c + 1])


@numba.njit(cache=True, nogil=True)
def _cell_means_into(x, row_slot, col_at, idx, areas, acc, colrows, ii, means):  # pragma: no cover - compiled
    """Means ``means (C,)`` of ``x (P, P)`` float64 over the cells whose corners are ``idx (C, 4)`` (sums divided
    by the sample counts ``areas (C,)``), indices into
    the corner rows / columns of the summed-area table ``ii (R + 1, S + 1)`` (`_corner_rows`; row and column 0
    are zero, set by the caller); ``acc (P,)``, ``colrows (P, R)`` are scratch.

    ``ii[r, c] = x[:r, :c].sum()`` is accumulated down the columns first, then along the rows, each a running
    sum from its first element (that order fixes the float rounding), and kept only at the rows
    (``row_slot[r] >= 0``: table row ``r + 1`` is corner row ``row_slot[r]``) and columns (``col_at``) the
    corners use. Along the rows the corner rows run side by side (``colrows`` column-major): independent adds."""
    p = x.shape[0]
    x0 = x[0]
    for c in range(p):
        acc[c] = x0[c]
    for r in range(p):
        if r:
            xr = x[r]
            for c in range(p):
                acc[c] += xr[c]
        j = row_slot[r]
        if j >= 0:
            for c in range(p):
                colrows[c, j] = acc[c]
    n_r = colrows.shape[1]
    for c in range(1, p):
        for i in range(n_r):
            colrows[c, i] += colrows[c - 1, i]
    for j in range(col_at.shape[0]):
        for i in range(n_r):
            ii[i + 1, j + 1] = colrows[col_at[j], i]
    for k in range(idx.shape[0]):
        r0, r1, c0, c1 = idx[k, 0], idx[k, 1], idx[k, 2], idx[k, 3]
        means[k] = (ii[r1, c1] - ii[r0, c1] - ii[r1, c0] + ii[r0, c0]) / areas[k]


@numba.njit(cache=True, nogil=True)
def _channels_kernel(patches):  # pragma: no cover - compiled
    """``(K, P + 2, P + 2)`` float32 -> ``(K, 3, P, P)`` float64, `_channels_into` per patch."""
    k, n = patches.shape[0], patches.shape[1]
    out = np.empty((k, 3, n - 2, n - 2))
    for i in range(k):
        _channels_into(patches[i], out[i])
    return out


@numba.njit(cache=True, nogil=True)
def _cell_means_kernel(x, row_slot, col_at, idx, areas):  # pragma: no cover - compiled
    """Means ``(N, C)`` of the planes ``x (N, P, P)`` float64 over the cells ``idx`` (`_cell_means_into`)."""
    n, p, n_r = x.shape[0], x.shape[1], int(row_slot.max()) + 1
    acc, colrows, ii = np.empty(p), np.empty((p, n_r)), np.zeros((n_r + 1, col_at.shape[0] + 1))
    out = np.empty((n, idx.shape[0]))
    for i in range(n):
        _cell_means_into(x[i], row_slot, col_at, idx, areas, acc, colrows, ii, out[i])
    return out


@numba.njit(cache=True, nogil=True)
def _describe_kernel(patches, order, row_slot, col_at, idx, areas, chan, a, b):  # pragma: no cover - compiled
    """Packed LDB bits ``(K, ceil(B / 8))`` uint8 of ``patches (K, P + 2, P + 2)`` float32; patch ``i`` is
    keypoint ``order[i]``'s and its bytes go to that row. Per patch: the channels, their cell means, bit ``j`` =
    ``means[chan[j], a[j]] > means[chan[j], b[j]]``, big-endian within a byte (``numpy.packbits``)."""
    k, n = patches.shape[0], patches.shape[1]
    top = row_slot[0]
    for r in range(1, row_slot.shape[0]):  # row_slot.max() in a loop: numba's max costs ~0.5 s of first compilation
        top = max(top, row_slot[r])
    p, n_cells, n_bits, n_r = n - 2, idx.shape[0], chan.shape[0], int(top) + 1
    ch = np.empty((3, p, p))
    acc, colrows, ii = np.empty(p), np.empty((p, n_r)), np.zeros((n_r + 1, col_at.shape[0] + 1))
    means = np.empty((3, n_cells))
    out = np.empty((k, (n_bits + 7) // 8), np.uint8)
    for i in range(k):
        _channels_into(patches[i], ch)
        for q in range(3):
            _cell_means_into(ch[q], row_slot, col_at, idx, areas, acc, colrows, ii, means[q])
        o = order[i]
        for byte in range(out.shape[1]):
            v = 0
            for j in range(8 * byte, min(8 * byte + 8, n_bits)):
                v |= (means[chan[j], a[j]] > means[chan[j], b[j]]) << (7 - (j & 7))
            out[o, byte] = v
    return out


def patch_channels(patches: np.ndarray) -> np.ndarray:
    """``(K, P + 2, P + 2)`` patches -> ``(P, P, K, 3)`` float64 channels: intensity, d/du, d/dv (central
    differences along the patch axes)."""
    out = _channels_kernel(np.ascontiguousarray(patches, np.float32))   # (K, 3, P, P), gradients x 2
    out[:, 1:] *= 0.5
    return out.transpose(2, 3, 0, 1)


@lru_cache(maxsize=32)
def _corner_rows(bounds_key: bytes, n_cells: int, p: int):
    """What `_cell_means_into` needs of the cells ``bounds (C, 4)`` on a ``(p, p)`` plane: ``(row_slot (p,),
    col_at (S,), idx (C, 4), areas (C,) float64 sample counts)``. The summed-area-table rows (columns) the cells'
    corners use are 0 and the ``R`` (``S``) distinct nonzero bounds: table row ``r + 1`` is corner row
    ``row_slot[r]`` (-1: unused), corner column ``j + 1`` table column ``col_at[j] + 1``; ``idx`` holds each
    cell's ``[r0, r1, c0, c1]`` as corner indices."""
    bounds = np.frombuffer(bounds_key, np.int64).reshape(n_cells, 4)
    r_edges, c_edges = np.unique(np.concatenate([[0], bounds[:, :2].ravel()])), \
        np.unique(np.concatenate([[0], bounds[:, 2:].ravel()]))
    idx = np.stack([np.searchsorted(r_edges, bounds[:, 0]), np.searchsorted(r_edges, bounds[:, 1]),
                    np.searchsorted(c_edges, bounds[:, 2]), np.searchsorted(c_edges, bounds[:, 3])], 1)
    row_slot = np.full(p, -1, np.int64)
    row_slot[r_edges[1:] - 1] = np.arange(len(r_edges) - 1)
    r0, r1, c0, c1 = bounds.T
    return row_slot, (c_edges[1:] - 1).astype(np.int64), idx.astype(np.int64), \
        ((r1 - r0) * (c1 - c0)).astype(np.float64)


def _cells(bounds: np.ndarray, p: int):
    """`_corner_rows` of ``bounds (C, 4)`` on ``(p, p)`` planes (cached by value)."""
    return _corner_rows(np.ascontiguousarray(bounds, np.int64).tobytes(), len(bounds), p)


def cell_means(channels: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Means ``(K, 3, C)`` of ``channels (P, P, K, 3)`` over the cells ``bounds (C, 4) [r0, r1, c0, c1]``
    (half-open, in samples), each from four look-ups in the channels' integral images."""
    p, _, k, ch = channels.shape
    planes = np.ascontiguousarray(np.asarray(channels, np.float64).transpose(2, 3, 0, 1)).reshape(k * ch, p, p)
    return _cell_means_kernel(planes, *_cells(bounds, p)).reshape(k, ch, -1)


def ldb_describe(gray: np.ndarray, xy: np.ndarray, sigma: np.ndarray, angle: np.ndarray, *,
                 levels: tuple[int, ...] = (2, 3, 4, 5), n_bits: int = 256, seed: int = 0,
                 patch_sigmas: float = 20.0, patch_samples: int = 24) -> np.ndarray:
    """LDB descriptors ``(K, n_bits / 8)`` uint8 of keypoints ``xy (K, 2)``, ``sigma (K,)``, ``angle (K,)``.

    ``n_bits <= 0`` or ``>= full_bit_count(levels)`` keeps every bit (the full count must then be a multiple
    of 8 or is padded with zero bits to one).
    """
    levels = tuple(int(n) for n in levels)
    bounds, chan, a, b = bit_layout(levels, int(patch_samples), int(n_bits), int(seed))
    n_out = len(chan)
    k = len(xy)
    if k == 0:
        return np.zeros((0, (n_out + 7) // 8), np.uint8)
    # every step is per keypoint, so work in the patch sampler's blur-level order and put the bytes back at the end
    patches, order = _sample_by_level(gray, np.asarray(xy, np.float64), np.asarray(sigma, np.float64),
                                      np.asarray(angle, np.float64), patch_sigmas, int(patch_samples), 1)
    return _describe_kernel(patches, order.astype(np.int64), *_cells(bounds, int(patch_samples)),
                            chan.astype(np.int64), a.astype(np.int64), b.astype(np.int64))
