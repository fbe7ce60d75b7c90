"""LDB, the Local Difference Binary descriptor (Yang & Cheng 2012, 2014), vectorised over keypoints.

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
    grid = (np.arange(n, dtype=np.float32) - np.float32((n - 1) / 2.0))    # (n,)
    u, v = grid[None, None, :], grid[None, :, None]                        # columns, rows
    c = (np.cos(angle) * step).astype(np.float32)[:, None, None]
    s = (np.sin(angle) * step).astype(np.float32)[:, None, None]
    x0, y0 = (xy.astype(np.float32)[:, i, None, None] for i in (0, 1))
    mx = np.subtract(c * u, s * v)                                        # (K, n, n), then + x0 in place
    mx += x0
    my = np.add(s * u, c * v)
    my += y0
    mx, my = mx.reshape(-1, n), my.reshape(-1, n)                         # (K n, n): keypoint k's rows k n..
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


def _raw_channels(patches: np.ndarray) -> np.ndarray:
    """``(K, P + 2, P + 2)`` float32 patches -> ``(P, P, 3, K)`` float64: intensity and the central differences
    ``2 d/du``, ``2 d/dv`` along the patch axes, twice the gradients: halving is exact (a power of two), so it
    scales every cell sum and mean exactly and no comparison of them needs it. Keypoints last, so the running
    sums of `_cell_sums` are vector adds over whole rows; channels before keypoints, so each channel is
    written contiguously."""
    k, n, _ = patches.shape
    p = cv2.transpose(patches.reshape(k, n * n)).astype(np.float64).reshape(n, n, k)   # (P + 2, P + 2, K)
    out = np.empty((n - 2, n - 2, 3, k))
    out[:, :, 0] = p[1:-1, 1:-1]
    np.subtract(p[1:-1, 2:], p[1:-1, :-2], out=out[:, :, 1])
    np.subtract(p[2:, 1:-1], p[:-2, 1:-1], out=out[:, :, 2])
    return out


def patch_channels(patches: np.ndarray) -> np.ndarray:
    """``(K, P + 2, P + 2)`` patches -> ``(P, P, K, 3)`` float64 channels: intensity, d/du, d/dv (central
    differences along the patch axes)."""
    out = _raw_channels(np.asarray(patches, np.float32))
    out[:, :, 1:] *= 0.5
    return np.moveaxis(out, 2, 3)


@lru_cache(maxsize=32)
def _corner_rows(bounds_key: bytes, n_cells: int):
    """The summed-area-table rows and columns ``bounds`` uses (``edges (E,)`` sorted, 0 first) and each cell's
    corners as indices into them ``(C, 4) [r0, r1, c0, c1]``."""
    bounds = np.frombuffer(bounds_key, np.int64).reshape(n_cells, 4)
    r_edges, c_edges = np.unique(np.concatenate([[0], bounds[:, :2].ravel()])), \
        np.unique(np.concatenate([[0], bounds[:, 2:].ravel()]))
    idx = np.stack([np.searchsorted(r_edges, bounds[:, 0]), np.searchsorted(r_edges, bounds[:, 1]),
                    np.searchsorted(c_edges, bounds[:, 2]), np.searchsorted(c_edges, bounds[:, 3])], 1)
    return r_edges, c_edges, idx


def _cell_sums(x: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Sums ``(C, N)`` of ``x (P, P, N)`` float64 over the cells ``bounds (C, 4)``, OVERWRITING ``x``.

    The summed-area table ``ii[r, c] = x[:r, :c].sum()`` is accumulated down the rows first, then along them
    (that order fixes the float rounding), but kept only at the rows and columns the cells' corners use: the
    row pass runs in place in ``x``, the column pass on the corner rows only, column-major so that both passes
    are adds of contiguous blocks."""
    p = x.shape[0]
    r_edges, c_edges, idx = _corner_rows(np.ascontiguousarray(bounds, np.int64).tobytes(), len(bounds))
    # row-by-row running sums: numpy's cumsum over a leading axis is ~8x slower than P vector adds
    for i in range(1, p):
        x[i] += x[i - 1]
    cols = np.empty((p, len(r_edges) - 1, x.shape[2]))         # ii rows r_edges[1:], column-major  (P, R, N)
    for i, r in enumerate(r_edges[1:] - 1):                     # (a transposing copy per row: 15x faster here)
        cols[:, i] = x[r]
    for j in range(1, p):
        cols[j] += cols[j - 1]
    ii = np.zeros((len(r_edges), len(c_edges), x.shape[2]))
    ii[1:, 1:] = cols[c_edges[1:] - 1].transpose(1, 0, 2)
    r0, r1, c0, c1 = idx.T
    return ii[r1, c1] - ii[r0, c1] - ii[r1, c0] + ii[r0, c0]


def cell_means(channels: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Means ``(K, 3, C)`` of ``channels (P, P, K, 3)`` over the cells ``bounds (C, 4) [r0, r1, c0, c1]``
    (half-open, in samples), each from four look-ups in the channels' integral images."""
    p, _, k, ch = channels.shape
    sums = _cell_sums(np.array(channels, np.float64, order="C").reshape(p, p, k * ch), bounds)  # (C, 3K)
    means = sums / _cell_areas(bounds)[:, None]
    return means.reshape(-1, k, ch).transpose(1, 2, 0)


def _cell_areas(bounds: np.ndarray) -> np.ndarray:
    """Sample counts ``(C,)`` float64 of the cells ``bounds (C, 4)``."""
    r0, r1, c0, c1 = bounds.T
    return ((r1 - r0) * (c1 - c0)).astype(np.float64)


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
    ch = _raw_channels(patches)                                            # (P, P, 3, K), gradients x 2
    p = ch.shape[0]
    means = _cell_sums(ch.reshape(p, p, 3 * k), bounds).reshape(-1, 3, k)  # (C, 3, K)
    means /= _cell_areas(bounds)[:, None, None]
    bits = means[a, chan] > means[b, chan]                                 # (B, K)
    out = np.empty((k, (n_out + 7) // 8), np.uint8)
    out[order] = np.packbits(bits, axis=0).T
    return out
