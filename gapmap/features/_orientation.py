"""SURF dominant orientation (Bay et al. 2008): Haar wavelet responses around a keypoint, a sliding 60-degree
sector. Integral-image look-ups at scattered samples, vectorised over all keypoints at once."""

from __future__ import annotations

import numpy as np

ORI_RADIUS = 6           # orientation samples within 6 sigma (SURF)
ORI_GAUSS = 2.5          # their Gaussian weight, in sigmas (OpenCV's SURF value; the paper says 2)
ORI_WINDOW = np.pi / 3   # sliding sector of 60 degrees
ORI_STEPS = 72           # sector positions, 5 degrees apart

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
