"""Illumination correction estimated from the survey itself: a flat field, then one gain per frame.

Model (per colour channel, frame pixel ``x``, frame ``k``): ``I_k(x) = a(x) T + b(x)`` times an exposure gain,
where ``T`` is the seabed. With a moving camera the seabed seen at a fixed frame pixel is a random sample, so
over many frames the per-pixel robust location ``mu(x)`` (median) and scale ``sigma(x)`` (1.4826 MAD) follow
the light: ``mu = a mu_T + b``, ``sigma = a sigma_T``. Both fields are fitted by a degree-4 polynomial in
normalised frame coordinates (smooth, and well behaved at the corners where a Gaussian blur is biased).

- ``model = "affine"``: ``I' = (I - mu(x)) * mean(sigma) / sigma(x) + mean(mu)``: removes the fall-off AND an
  additive veil (backscatter, which the vehicle light does not attenuate).
- ``model = "multiplicative"``: the classic flat field ``I' = I * mean(mu) / mu(x)``.
- ``model = "none"``: no flat field.

Then one gain per frame and channel (``frame_gain``), as OpenCV's ``GainCompensator``: minimise
``sum_ij n_ij (g_i m_ij - g_j m_ji)^2 / sigma_n^2 + n_ij (1 - g_i)^2 / sigma_g^2`` over the overlapping pairs (``sigma_n = 10``, ``sigma_g = 1``),
``m_ij`` the mean of corrected frame i over its overlap with frame j (measured on thumbnails, ~64 px wide).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from ..._errors import ConfigError
from ._layout import similarity_matrix

MODELS = ("affine", "multiplicative", "none")
_DEGREE = 4
_MAX_STATS_FRAMES = 400   # a median over more frames changes nothing visible and costs memory
_SIGMA_N = 10.0  # grey-level noise of an overlap mean (OpenCV's GainCompensator default)
# gain prior: OpenCV's 0.1 shrinks the gains (simulated flicker 0.92-1.05: RMS error 0.026 vs 0.007 at 1.0)
_SIGMA_G = 1.0


@dataclasses.dataclass
class Illumination:
    """Per-pixel affine map at the STORE resolution and per-frame gains.

    ``scale (h, w, 3)``, ``offset (h, w, 3)`` float32: ``I' = (I * scale + offset) * gain[k]``;
    ``gain (N, 3)`` float32; ``flat (h, w, 3)`` float32: the estimated light fall-off ``a(x)`` (mean 1).
    """

    model: str
    scale: np.ndarray | None
    offset: np.ndarray | None
    gain: np.ndarray | None
    flat: np.ndarray | None

    def apply(self, img: np.ndarray, k: int) -> np.ndarray:
        """Corrected ``(h, w, 3)`` uint8 copy of store image ``img`` of frame ``k``."""
        if self.scale is None and self.gain is None:
            return img
        f = img.astype(np.float32)
        if self.scale is not None:
            f = f * self.scale + self.offset
        if self.gain is not None:
            f *= self.gain[k]
        return np.clip(f + 0.5, 0, 255).astype(np.uint8)


def _basis(xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """``(..., P)`` monomials ``x^i y^j``, ``i + j <= _DEGREE``."""
    return np.stack([xn ** i * yn ** j for i in range(_DEGREE + 1) for j in range(_DEGREE + 1 - i)], -1)


def _grid(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised pixel-centre coordinates in [-1, 1] of a ``w x h`` image (resolution independent)."""
    xs = (np.arange(w) + 0.5) / w * 2.0 - 1.0
    ys = (np.arange(h) + 0.5) / h * 2.0 - 1.0
    return np.meshgrid(xs, ys)


def _fit(field: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Least-squares polynomial fit of ``field (th, tw, 3)``, evaluated on a ``size = (w, h)`` grid."""
    th, tw = field.shape[:2]
    B = _basis(*_grid(tw, th)).reshape(-1, (_DEGREE + 1) * (_DEGREE + 2) // 2)
    coef, *_ = np.linalg.lstsq(B, field.reshape(-1, field.shape[2]).astype(np.float64), rcond=None)
    xg, yg = _grid(*size)
    return (_basis(xg, yg) @ coef).astype(np.float32)


def flat_field(thumbs: np.ndarray, store_size: tuple[int, int], model: str):
    """``(scale, offset, flat)`` at ``store_size = (w, h)`` from ``thumbs (K, th, tw, 3)`` uint8 (see module)."""
    if model not in MODELS:
        raise ConfigError(f"mosaic.illumination must be one of {', '.join(MODELS)}, got {model!r}")
    if model == "none" or len(thumbs) < 2:
        return None, None, None
    if len(thumbs) > _MAX_STATS_FRAMES:
        thumbs = thumbs[np.linspace(0, len(thumbs) - 1, _MAX_STATS_FRAMES).astype(int)]
    stack = thumbs.astype(np.float32)
    mu = np.median(stack, axis=0)
    mu_f = np.maximum(_fit(mu, store_size), 1.0)
    if model == "multiplicative":
        mean = mu_f.reshape(-1, 3).mean(0)
        flat = mu_f / mean
        return 1.0 / flat, np.zeros_like(flat), flat
    sigma = 1.4826 * np.median(np.abs(stack - mu), axis=0)
    del stack
    sig_f = _fit(sigma, store_size)
    sig_mean = sig_f.reshape(-1, 3).mean(0)
    sig_f = np.maximum(sig_f, 0.2 * sig_mean)  # a fit that dips near zero at a corner must not explode
    scale = sig_mean / sig_f
    offset = mu_f.reshape(-1, 3).mean(0) - mu_f * scale
    return scale.astype(np.float32), offset.astype(np.float32), (sig_f / sig_mean).astype(np.float32)


def overlap_means(thumbs: np.ndarray, present: np.ndarray, params: np.ndarray, thumb_to_frame: np.ndarray,
                  image_size: tuple[int, int], min_fraction: float = 0.05):
    """Pairs ``(M, 2)``, counts ``n (M,)`` and means ``m_ij, m_ji (M, 3)`` of corrected thumbnails over overlaps.

    Candidate pairs: frame centres closer than the sum of their half diagonals (mosaic px)."""
    w, h = image_size
    n_frames, th, tw = thumbs.shape[:3]
    ok = present & np.all(np.isfinite(params), axis=1)
    idx = np.nonzero(ok)[0]
    if len(idx) < 2:
        return np.zeros((0, 2), int), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    p = params[idx]
    cen = np.stack([p[:, 0] * (np.cos(p[:, 1]) * c[0] - np.sin(p[:, 1]) * c[1]) + p[:, 2],
                    p[:, 0] * (np.sin(p[:, 1]) * c[0] + np.cos(p[:, 1]) * c[1]) + p[:, 3]], -1)
    radius = 0.5 * np.hypot(w, h) * np.abs(p[:, 0])
    pairs, counts, mij, mji = [], [], [], []
    H = [similarity_matrix(q) @ thumb_to_frame for q in p]
    Hinv = [np.linalg.inv(m) for m in H]
    ones = np.ones((th, tw), np.float32)
    order = np.argsort(cen[:, 0])  # sweep along x: only neighbours within reach are tested
    xs = cen[order, 0]
    reach = 2.0 * radius.max()
    for a_pos, a in enumerate(order):
        hi = np.searchsorted(xs, xs[a_pos] + reach, side="right")
        for b in order[a_pos + 1:hi]:
            if np.hypot(*(cen[a] - cen[b])) >= radius[a] + radius[b]:
                continue
            i, j = (a, b) if idx[a] < idx[b] else (b, a)
            M = (Hinv[j] @ H[i])[:2]  # thumb i px -> thumb j px
            wj = cv2.warpAffine(thumbs[idx[j]], M, (tw, th), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            valid = cv2.warpAffine(ones, M, (tw, th), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP) > 0.999
            cnt = int(valid.sum())
            if cnt < min_fraction * tw * th:
                continue
            pairs.append((idx[i], idx[j]))
            counts.append(cnt / (tw * th))
            mij.append(thumbs[idx[i]][valid].mean(0))
            mji.append(wj[valid].mean(0))
    if not pairs:
        return np.zeros((0, 2), int), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    return np.array(pairs), np.array(counts), np.array(mij), np.array(mji)


def frame_gains(n: int, pairs: np.ndarray, counts: np.ndarray, mij: np.ndarray, mji: np.ndarray) -> np.ndarray:
    """``(n, 3)`` gains minimising the GainCompensator energy (module docstring); 1 for unlinked frames."""
    gains = np.ones((n, 3), np.float32)
    if len(pairs) == 0:
        return gains
    i, j = pairs[:, 0], pairs[:, 1]
    for ch in range(3):
        a, b = mij[:, ch], mji[:, ch]
        A = np.zeros((n, n))
        rhs = np.zeros(n)
        np.add.at(A, (i, i), counts * (a * a / _SIGMA_N ** 2 + 1.0 / _SIGMA_G ** 2))
        np.add.at(A, (j, j), counts * (b * b / _SIGMA_N ** 2 + 1.0 / _SIGMA_G ** 2))
        np.add.at(A, (i, j), -counts * a * b / _SIGMA_N ** 2)
        np.add.at(A, (j, i), -counts * a * b / _SIGMA_N ** 2)
        np.add.at(rhs, i, counts / _SIGMA_G ** 2)
        np.add.at(rhs, j, counts / _SIGMA_G ** 2)
        lone = np.diag(A) == 0
        A[lone, lone] = 1.0
        rhs[lone] = 1.0
        gains[:, ch] = np.linalg.solve(A, rhs)
    return gains


def estimate_illumination(store, params: np.ndarray, model: str = "affine", gain: bool = True) -> Illumination:
    """Flat field from the store's thumbnails, then per-frame gains on the flat-fielded thumbnails."""
    present = store.present
    thumbs = store.thumbs[present]
    scale, offset, flat = flat_field(thumbs, store.size, model)
    g = None
    if gain and present.sum() >= 2:
        if scale is not None:  # the thumbnails, flat-fielded with the same fit at their own resolution
            ts, to, _ = flat_field(thumbs, store.thumb_size, model)
            corr = np.clip(store.thumbs.astype(np.float32) * ts + to, 0, 255)
        else:
            corr = store.thumbs.astype(np.float32)
        pairs, counts, mij, mji = overlap_means(corr, present, np.asarray(params, np.float64),
                                                store.thumb_to_frame, store.image_size)
        g = frame_gains(len(present), pairs, counts, mij, mji)
    return Illumination(model, scale, offset, g, flat)
