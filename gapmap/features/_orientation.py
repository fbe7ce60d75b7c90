"""SURF dominant orientation (Bay et al. 2008): Haar wavelet responses around a keypoint, a sliding 60-degree
sector. Integral-image look-ups at scattered samples, one numba kernel over the keypoints (serial: the mapper's
other stages use the second core)."""

from __future__ import annotations

import numba
import numpy as np

ORI_RADIUS = 6           # orientation samples within 6 sigma (SURF)
ORI_GAUSS = 2.5          # their Gaussian weight, in sigmas (OpenCV's SURF value; the paper says 2)
ORI_WINDOW = np.pi / 3   # sliding sector of 60 degrees
ORI_STEPS = 72           # sector positions, 5 degrees apart

_ORI_OFFSETS = np.array([(i, j) for j in range(-ORI_RADIUS, ORI_RADIUS + 1)
                         for i in range(-ORI_RADIUS, ORI_RADIUS + 1) if i * i + j * j < ORI_RADIUS ** 2 + 1],
                        dtype=np.float64)  # (113, 2) in sigmas, radius <= 6, (x, y)
_ORI_WEIGHTS = np.exp(-(_ORI_OFFSETS ** 2).sum(1) / (2 * ORI_GAUSS ** 2))
_ORI_WIDTH = int(round(ORI_WINDOW / (2 * np.pi) * ORI_STEPS))  # bins per sector (12)
_BIN_SCALE = ORI_STEPS / (2 * np.pi)

# atan(z) ~ z P(z^2) on |z| <= tan(pi/8): least squares on Chebyshev nodes, max error 2.4e-10 rad (measured on 2e6
# points); it only decides bins (`_angle_bin`), libm decides every sample near a bin edge
_ATAN_P = (0.9999999993922525, -0.33333307494881864, 0.19998210834172941, -0.14239983262660308,
           0.10572815642250698, -0.060332423980471256)
_TAN_PI_8 = float(np.tan(np.pi / 8))
_EDGE_MARGIN = 1e-6  # in bins (9e-8 rad): 370x the polynomial's error


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _approx_bins(wy, wx, bin_scale):  # pragma: no cover - compiled
    """``mod(atan2(wy, wx), 2 pi) * bin_scale`` from the polynomial atan, within 3e-9 bins; 0 for a zero vector.
    Branch-free (selects, no zero-division check: ``error_model="numpy"``), so a loop over samples vectorises."""
    ax, ay = abs(wx), abs(wy)
    hi, lo = max(ax, ay), min(ax, ay)
    a = lo / (hi if hi > 0.0 else 1.0)                # tan of the angle to the nearer axis, in [0, 1]
    big = a > _TAN_PI_8                               # atan(a) = pi/4 + atan((a - 1) / (a + 1)) there
    z = (a - 1.0) / (a + 1.0) if big else a
    q = z * z
    c0, c1, c2, c3, c4, c5 = _ATAN_P
    r = (np.pi / 4 if big else 0.0) + z * (c0 + q * (c1 + q * (c2 + q * (c3 + q * (c4 + q * c5)))))
    r = np.pi / 2 - r if ay > ax else r
    r = np.pi - r if wx < 0 else r
    r = 2 * np.pi - r if wy < 0 else r
    return r * bin_scale                              # in [0, n_steps]


@numba.njit(cache=True, nogil=True)
def _angle_bin(wy, wx, t, n_steps, bin_scale):  # pragma: no cover - compiled
    """``min(int(mod(atan2(wy, wx), 2 pi) * bin_scale), n_steps - 1)`` bit for bit as with libm's atan2 (numpy's
    on this platform) given ``t = _approx_bins(wy, wx, bin_scale)``: its bin unless it is within `_EDGE_MARGIN`
    bins of an edge (a zero vector gives 0, an edge); those few take libm."""
    b = np.int64(t)
    f = t - b
    if _EDGE_MARGIN < f < 1.0 - _EDGE_MARGIN and b < n_steps:
        return b
    ang = np.arctan2(wy, wx)
    if ang < 0:
        ang += 2 * np.pi  # mod 2 pi, exact on [-pi, 0)
    return min(np.int64(ang * bin_scale), n_steps - 1)


@numba.njit(cache=True, nogil=True)
def _haar_into(ii, x, y, sigma, offsets, dx, dy):  # pragma: no cover - compiled
    """`haar_responses` of one keypoint into ``dx, dy (M,)``."""
    hh, ww = ii.shape[0] - 1, ii.shape[1] - 1
    h = np.int64(max(np.rint(2 * sigma), 1.0))   # half the Haar side
    for m in range(offsets.shape[0]):
        px = np.int64(np.rint(x + offsets[m, 0] * sigma))
        py = np.int64(np.rint(y + offsets[m, 1] * sigma))
        # the two wavelets share 8 integral-image corners: x in {px-h, px, px+h} x y in {py-h, py, py+h}
        x0, x1, x2 = min(max(px - h, 0), ww), min(max(px, 0), ww), min(max(px + h, 0), ww)
        y0, y1, y2 = min(max(py - h, 0), hh), min(max(py, 0), hh), min(max(py + h, 0), hh)
        v00, v01, v02 = ii[y0, x0], ii[y1, x0], ii[y2, x0]   # v_ij: x index i, y index j
        v10, v12 = ii[y0, x1], ii[y2, x1]
        v20, v21, v22 = ii[y0, x2], ii[y1, x2], ii[y2, x2]
        # dx = right half - left half; dy = lower half - upper half (each a box of side 2h)
        dx[m] = (v22 - v20 + v02 - v00) - 2.0 * (v12 - v10)
        dy[m] = (v22 - v02 + v20 - v00) - 2.0 * (v21 - v01)


@numba.njit(cache=True, nogil=True)
def _haar_kernel(ii, xy, sigma, offsets):  # pragma: no cover - compiled
    k, m = xy.shape[0], offsets.shape[0]
    dx, dy = np.empty((k, m)), np.empty((k, m))
    for i in range(k):
        _haar_into(ii, xy[i, 0], xy[i, 1], sigma[i], offsets, dx[i], dy[i])
    return dx, dy


def haar_responses(ii: np.ndarray, xy: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unweighted Haar wavelet responses ``(dx, dy)``, each ``(K, M)``, at the ``M = 113`` orientation samples
    ``round(xy_k + sigma_k * offset)`` of every keypoint: ``dx`` = sum of the right half minus the left half of
    the square of side ``2 round(2 sigma)`` centred on the sample (pixels ``[p - h, p + h)``), ``dy`` lower minus
    upper half; squares are clipped to the image."""
    return _haar_kernel(np.ascontiguousarray(ii, np.float64), np.ascontiguousarray(xy, np.float64),
                        np.ascontiguousarray(sigma, np.float64), _ORI_OFFSETS)


@numba.njit(cache=True, nogil=True)
def _orientation_kernel(ii, xy, sigma, offsets, weights, n_steps, width, bin_scale):  # pragma: no cover
    """`surf_orientation`'s best sector sums ``(sx, sy)`` per keypoint, ``(K,)`` each."""
    k, m = xy.shape[0], offsets.shape[0]
    dx, dy, t = np.empty(m), np.empty(m), np.empty(m)
    hx, hy = np.empty(n_steps + width), np.empty(n_steps + width)
    out_x, out_y = np.empty(k), np.empty(k)
    for i in range(k):
        _haar_into(ii, xy[i, 0], xy[i, 1], sigma[i], offsets, dx, dy)
        # a 5-degree histogram of the weighted (dx, dy) after a leading 0; each sector sums `width` whole bins
        # (circularly), so a sample counts in exactly the sectors whose bins it falls in
        hx[:] = 0.0
        hy[:] = 0.0
        for j in range(m):                        # weighted; the bins' polynomial part vectorises
            dx[j] *= weights[j]
            dy[j] *= weights[j]
            t[j] = _approx_bins(dy[j], dx[j], bin_scale)
        for j in range(m):
            b = _angle_bin(dy[j], dx[j], t[j], n_steps, bin_scale)
            hx[1 + b] += dx[j]
            hy[1 + b] += dy[j]
        for j in range(1, width):                 # the first width - 1 bins again, after the last
            hx[n_steps + j], hy[n_steps + j] = hx[j], hy[j]
        for j in range(1, n_steps + width):       # running sums: every circular sector is one difference
            hx[j] += hx[j - 1]
            hy[j] += hy[j - 1]
        bx, by, bn = 0.0, 0.0, -1.0
        for s in range(n_steps):
            sx, sy = hx[s + width] - hx[s], hy[s + width] - hy[s]
            norm = sx * sx + sy * sy
            if norm > bn:                          # the first of equal maxima, as argmax
                bx, by, bn = sx, sy, norm
        out_x[i], out_y[i] = bx, by
    return out_x, out_y


def surf_orientation(ii: np.ndarray, xy: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """SURF dominant orientation ``(K,)`` radians in ``(-pi, pi]``, angle of the gradient from +x towards +y.

    Haar responses of side ``4 sigma`` at samples ``sigma`` apart within ``6 sigma``, Gaussian-weighted; the
    60-degree sector (72 positions) with the longest summed ``(dx, dy)`` gives the angle of that sum.
    Rotating the image by ``a`` (points ``p -> R(a) p``) shifts the orientation by ``a``.
    """
    if len(xy) == 0:
        return np.zeros(0)
    sx, sy = _orientation_kernel(np.ascontiguousarray(ii, np.float64), np.ascontiguousarray(xy, np.float64),
                                 np.ascontiguousarray(sigma, np.float64), _ORI_OFFSETS, _ORI_WEIGHTS,
                                 ORI_STEPS, _ORI_WIDTH, _BIN_SCALE)
    return np.arctan2(sy, sx)
