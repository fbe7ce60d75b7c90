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


def sample_patches(gray: np.ndarray, xy: np.ndarray, sigma: np.ndarray, angle: np.ndarray,
                   patch_sigmas: float, patch_samples: int, margin: int = 0) -> np.ndarray:
    """Oriented, scaled patches ``(K, P + 2m, P + 2m)`` float32 of ``gray (H, W)`` (bilinear, border replicated).

    Sample ``(u, v)`` of keypoint ``k`` (patch axes, spacing ``t = patch_sigmas * sigma_k / P``, centred on the
    keypoint) is read at ``xy_k + R(angle_k) (u, v)``; ``m`` extra samples each side (for the gradients).
    """
    k, p = len(xy), patch_samples
    n = p + 2 * margin
    if k == 0:
        return np.zeros((0, n, n), np.float32)
    img = np.asarray(gray, np.float32)
    step = patch_sigmas * sigma / p                                       # (K,)
    grid = (np.arange(n, dtype=np.float32) - np.float32((n - 1) / 2.0))    # (n,)
    u, v = grid[None, None, :], grid[None, :, None]                        # columns, rows
    c = (np.cos(angle) * step).astype(np.float32)[:, None, None]
    s = (np.sin(angle) * step).astype(np.float32)[:, None, None]
    x0, y0 = (xy.astype(np.float32)[:, i, None, None] for i in (0, 1))
    mx = x0 + (c * u - s * v)                                              # (K, n, n)
    my = y0 + (s * u + c * v)
    out = np.empty((k, n, n), np.float32)
    # anti-aliasing: each keypoint reads the pre-blurred image closest to half its sample spacing
    want = 0.5 * step
    level = np.argmin(np.abs(np.asarray(_BLUR_LEVELS)[None, :] - want[:, None]), axis=1)
    for li in np.unique(level):
        sel = np.nonzero(level == li)[0]
        src = img if _BLUR_LEVELS[li] == 0 else cv2.GaussianBlur(img, (0, 0), _BLUR_LEVELS[li])
        for chunk in np.array_split(sel, -(-len(sel) * n // 30000)):  # remap maps must stay < 32767 rows
            remapped = cv2.remap(src, mx[chunk].reshape(-1, n), my[chunk].reshape(-1, n), cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
            out[chunk] = remapped.reshape(len(chunk), n, n)
    return out


def patch_channels(patches: np.ndarray) -> np.ndarray:
    """``(K, P + 2, P + 2)`` patches -> ``(P, P, K, 3)`` float64 channels: intensity, d/du, d/dv (central
    differences along the patch axes). Keypoints and channels last: the cumulative sums and the cell look-ups
    of `cell_means` then run over contiguous rows of ``3 K`` values."""
    p = np.ascontiguousarray(np.moveaxis(patches, 0, -1), dtype=np.float64)   # (P + 2, P + 2, K)
    out = np.empty((p.shape[0] - 2, p.shape[1] - 2, p.shape[2], 3))
    out[..., 0] = p[1:-1, 1:-1]
    out[..., 1] = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    out[..., 2] = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    return out


def cell_means(channels: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Means ``(K, 3, C)`` of ``channels (P, P, K, 3)`` over the cells ``bounds (C, 4) [r0, r1, c0, c1]``
    (half-open, in samples), each from four look-ups in the channels' integral images."""
    p, _, k, ch = channels.shape
    ii = np.zeros((p + 1, p + 1, k * ch))
    ii[1:, 1:] = channels.reshape(p, p, k * ch)
    # row-by-row running sums: numpy's cumsum over a leading axis is ~20x slower than P vector adds
    for i in range(2, p + 1):
        ii[i] += ii[i - 1]
    for j in range(2, p + 1):
        ii[:, j] += ii[:, j - 1]
    r0, r1, c0, c1 = bounds.T
    sums = ii[r1, c1] - ii[r0, c1] - ii[r1, c0] + ii[r0, c0]                   # (C, 3K)
    means = sums / ((r1 - r0) * (c1 - c0)).astype(np.float64)[:, None]
    return means.reshape(-1, k, ch).transpose(1, 2, 0)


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
    if len(xy) == 0:
        return np.zeros((0, (n_out + 7) // 8), np.uint8)
    patches = sample_patches(gray, np.asarray(xy, np.float64), np.asarray(sigma, np.float64),
                             np.asarray(angle, np.float64), patch_sigmas, patch_samples, margin=1)
    means = cell_means(patch_channels(patches), bounds)                   # (K, 3, C)
    bits = means[:, chan, a] > means[:, chan, b]                          # (K, B)
    return np.packbits(bits, axis=1)
