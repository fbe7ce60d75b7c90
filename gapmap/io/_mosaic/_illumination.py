"""Illumination correction estimated from the survey itself: a flat field (the light fall-off) and one gain per
frame, removed before compositing. Four models (``mosaic.illumination``):

- ``"overlaps"`` (the default, `fit_overlaps`): fall-off and gains jointly from the REGISTERED overlaps, where
  two frames see the same seabed at different frame pixels. No assumption on the scene: it works on 20 frames
  over one rock as on 1000 over a flat seabed, as long as frames overlap at varied offsets. An additive veil
  per channel (backscatter) is searched too, and kept only where the overlaps clearly ask for it.
- ``"affine"``, ``"multiplicative"``: per-pixel statistics of all frames (below), which assume that every frame
  pixel sees, over the survey, the same mix of seabed: true for long random surveys, false for a slow pass.
- ``"none"``.

Statistics model (per colour channel, frame pixel ``x``, frame ``k``): ``I_k(x) = a(x) T + b(x)`` times an
exposure gain, where ``T`` is the seabed. With a moving camera the seabed seen at a fixed frame pixel is a random
sample, so over many frames the per-pixel robust location ``mu(x)`` (median) and scale ``sigma(x)`` (1.4826 MAD) follow
the light: ``mu = a mu_T + b``, ``sigma = a sigma_T``. Both fields are fitted by a degree-4 polynomial in
normalised frame coordinates (smooth, and well behaved at the corners where a Gaussian blur is biased).

- ``model = "affine"``: ``I' = (I - mu(x)) * mean(sigma) / sigma(x) + mean(mu)``: removes the fall-off AND an
  additive veil (backscatter, which the vehicle light does not attenuate).
- ``model = "multiplicative"``: the classic flat field ``I' = I * mean(mu) / mu(x)``.
- ``model = "none"``: no flat field.

For the statistics models, then one gain per frame and channel (``frame_gain``), as OpenCV's
``GainCompensator``: minimise ``sum_ij n_ij (g_i m_ij - g_j m_ji)^2 / sigma_n^2 + n_ij (1 - g_i)^2 / sigma_g^2``
over the overlapping pairs (``sigma_n = 10``, ``sigma_g = 1``), ``m_ij`` the mean of corrected frame i over its
overlap with frame j (measured on thumbnails, ~64 px wide).
"""

from __future__ import annotations

import dataclasses

import cv2
import numba
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from ..._schema import check, choices
from ._layout import similarity_matrix

MODELS = choices("mosaic.illumination")
_DEGREE = 4
_NEIGHBOURS = 8           # overlap pairs per frame (flat field and gains)
_MAX_STATS_FRAMES = 400   # a median over more frames changes nothing visible and costs memory
_SIGMA_N = 10.0  # grey-level noise of an overlap mean (OpenCV's GainCompensator default)
# gain prior: OpenCV's 0.1 shrinks the gains (simulated flicker 0.92-1.05: RMS error 0.026 vs 0.007 at 1.0)
_SIGMA_G = 1.0
# The light fields are smooth (degree-4 polynomials): for frames above FIELD_MAX_PX they are evaluated on a grid of
# about FIELD_GRID_PX and upsampled bilinearly per frame, in row bands (two 12000x9000 frames: the fields at full
# size took 24 GB). Bilinear error on a 1 Mpx grid: < 0.01 grey level.
FIELD_MAX_PX = 1 << 22
FIELD_GRID_PX = 1 << 20
_BAND_BYTES = 64 << 20  # float32 working memory of one band of `Illumination.apply`


@dataclasses.dataclass
class Illumination:
    """Per-pixel affine map at the STORE resolution (or on a coarser grid, `field_size`) and per-frame gains.

    ``scale (h, w, 3)``, ``offset (h, w, 3)`` float32: ``I' = (I * scale + offset) * gain[k] + veil``;
    ``gain (N, 3)`` float32; ``flat (h, w, 3)`` float32: the estimated light fall-off ``a(x)`` (mean 1);
    ``veil (3,)``: the additive backscatter the overlaps model found (0 for the other models). Fields smaller
    than the image are upsampled bilinearly (pixel centres aligned) in `apply`, one band of rows at a time.
    """

    model: str
    scale: np.ndarray | None
    offset: np.ndarray | None
    gain: np.ndarray | None
    flat: np.ndarray | None
    veil: np.ndarray | None = None

    def apply(self, img: np.ndarray, k: int) -> np.ndarray:
        """Corrected ``(h, w, 3)`` uint8 copy of store image ``img`` of frame ``k``."""
        if self.scale is None and self.gain is None:
            return img
        h, w = img.shape[:2]
        if self.scale is None or self.scale.shape[:2] == (h, w):
            return self._corrected(img, k, self.scale, self.offset)
        out = np.empty(img.shape, np.uint8)
        rows = max(1, _BAND_BYTES // (w * 3 * 4 * 3))
        for y0 in range(0, h, rows):
            y1 = min(y0 + rows, h)
            out[y0:y1] = self._corrected(img[y0:y1], k, _upsampled(self.scale, (w, h), y0, y1),
                                         _upsampled(self.offset, (w, h), y0, y1))
        return out

    def _corrected(self, img: np.ndarray, k: int, scale, offset) -> np.ndarray:
        gain = np.ones(3, np.float32) if self.gain is None else np.asarray(self.gain[k], np.float32)
        veil = np.zeros(3, np.float32) if self.veil is None else np.asarray(self.veil, np.float32).reshape(3)
        src = np.ascontiguousarray(img).reshape(img.shape[0], img.shape[1], -1)
        if src.shape[2] != 3 or (scale is not None and scale.shape != src.shape):
            return self._corrected_numpy(img, k, scale, offset)
        out = np.empty(src.shape, np.uint8)
        if scale is None:
            _correct_gain(src, gain, veil, out)
        else:
            _correct_field(src, np.ascontiguousarray(scale, np.float32), np.ascontiguousarray(offset, np.float32),
                           gain, veil, out)
        return out.reshape(img.shape)

    def _corrected_numpy(self, img: np.ndarray, k: int, scale, offset) -> np.ndarray:
        """`_corrected` in numpy, for shapes the kernels do not take (the same arithmetic, in the same order)."""
        f = img.astype(np.float32)
        if scale is not None:
            f = f * scale + offset
        if self.gain is not None:
            f *= self.gain[k]
        if self.veil is not None:
            f += self.veil
        return np.clip(f + 0.5, 0, 255).astype(np.uint8)


# One pass over the frame, rows in parallel (numpy's expression makes five float32 temporaries of the frame: 46 ms
# a 1080p frame on a quiet 2-core machine, these 28 ms). Float32 in the numpy expression's order: the same bytes
# here, up to a compiler's rounding elsewhere.
@numba.njit(parallel=True, cache=True, nogil=True)
def _correct_field(img, scale, offset, gain, veil, out):  # pragma: no cover - compiled
    h, w, c = img.shape
    for y in numba.prange(h):
        for x in range(w):
            for ch in range(c):
                f = (np.float32(img[y, x, ch]) * scale[y, x, ch] + offset[y, x, ch]) * gain[ch] + veil[ch]
                f += np.float32(0.5)
                out[y, x, ch] = 0 if f <= 0 else (255 if f >= 255 else np.uint8(f))


@numba.njit(parallel=True, cache=True, nogil=True)
def _correct_gain(img, gain, veil, out):  # pragma: no cover - compiled
    h, w, c = img.shape
    for y in numba.prange(h):
        for x in range(w):
            for ch in range(c):
                f = np.float32(img[y, x, ch]) * gain[ch] + veil[ch] + np.float32(0.5)
                out[y, x, ch] = 0 if f <= 0 else (255 if f >= 255 else np.uint8(f))


def field_size(size: tuple[int, int]) -> tuple[int, int]:
    """``(w, h)`` of the grid the light fields of ``size = (w, h)`` frames are evaluated on (module constants)."""
    w, h = (int(v) for v in size)
    if w * h <= FIELD_MAX_PX:
        return w, h
    f = (FIELD_GRID_PX / (w * h)) ** 0.5
    return max(2, round(w * f)), max(2, round(h * f))


def _upsampled(field: np.ndarray, size: tuple[int, int], y0: int, y1: int) -> np.ndarray:
    """Rows ``y0:y1`` of ``field (fh, fw, 3)`` float32 resized bilinearly to ``size = (w, h)`` (as ``cv2.resize``:
    pixel centres aligned, borders replicated), without making the whole resized field."""
    fh, fw = field.shape[:2]
    w, h = size
    sx, sy = fw / w, fh / h
    M = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, (y0 + 0.5) * sy - 0.5]])
    return cv2.warpAffine(field, M, (w, y1 - y0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _basis(xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """``(..., P)`` monomials ``x^i y^j``, ``i + j <= _DEGREE``."""
    return np.stack([xn ** i * yn ** j for i in range(_DEGREE + 1) for j in range(_DEGREE + 1 - i)], -1)


def _basis_difference(u: np.ndarray, v: np.ndarray, rows: int = 1 << 16) -> np.ndarray:
    """``(m, P - 1)`` ``_basis(u) - _basis(v)`` without the constant, for points ``u, v (m, 2)``, ``rows`` at a time:
    the same numbers (element by element) without the two ``(m, P)`` temporaries (a 10,000-frame dive has ~2M
    sample rows: 460 MB of them)."""
    P = (_DEGREE + 1) * (_DEGREE + 2) // 2
    out = np.empty((len(u), P - 1))
    for s in range(0, len(u), rows):
        e = s + rows
        out[s:e] = (_basis(u[s:e, 0], u[s:e, 1]) - _basis(v[s:e, 0], v[s:e, 1]))[:, 1:]
    return out


def _grid(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised pixel-centre coordinates in [-1, 1] of a ``w x h`` image (resolution independent)."""
    xs = (np.arange(w) + 0.5) / w * 2.0 - 1.0
    ys = (np.arange(h) + 0.5) / h * 2.0 - 1.0
    return np.meshgrid(xs, ys)


def _fit(field: np.ndarray) -> np.ndarray:
    """``(P, C)`` least-squares polynomial coefficients of ``field (th, tw, C)`` (normalised coordinates)."""
    th, tw = field.shape[:2]
    B = _basis(*_grid(tw, th)).reshape(-1, (_DEGREE + 1) * (_DEGREE + 2) // 2)
    coef, *_ = np.linalg.lstsq(B, field.reshape(-1, field.shape[2]).astype(np.float64), rcond=None)
    return coef


def _evaluate(coef: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``(h, w, C)`` float32 polynomial on a ``size = (w, h)`` grid."""
    return (_basis(*_grid(*size)) @ coef).astype(np.float32)


def fit_light(thumbs: np.ndarray, model: str):
    """Polynomial coefficients ``(mu, sigma)`` (sigma None unless affine) of the robust per-pixel location and
    scale of ``thumbs (K, th, tw, 3)`` uint8; None for ``model = "none"`` or fewer than 2 frames."""
    check("mosaic.illumination", model)
    if model == "none" or len(thumbs) < 2:
        return None
    if len(thumbs) > _MAX_STATS_FRAMES:
        thumbs = thumbs[np.linspace(0, len(thumbs) - 1, _MAX_STATS_FRAMES).astype(int)]
    stack = thumbs.astype(np.float32)
    mu = np.median(stack, axis=0)
    sigma = 1.4826 * np.median(np.abs(stack - mu), axis=0) if model == "affine" else None
    return _fit(mu), (None if sigma is None else _fit(sigma))


def flat_field(fit, size: tuple[int, int], model: str):
    """``(scale, offset, flat)`` (each ``(h, w, 3)`` float32) at ``size = (w, h)`` from `fit_light`'s fit."""
    if fit is None:
        return None, None, None
    mu_f = np.maximum(_evaluate(fit[0], size), 1.0)
    if model == "multiplicative":
        flat = mu_f / mu_f.reshape(-1, 3).mean(0)
        return (1.0 / flat).astype(np.float32), np.zeros_like(flat), flat.astype(np.float32)
    sig_f = _evaluate(fit[1], size)
    sig_mean = sig_f.reshape(-1, 3).mean(0)
    sig_f = np.maximum(sig_f, 0.2 * sig_mean)  # a fit that dips near zero at a corner must not explode
    scale = sig_mean / sig_f
    offset = mu_f.reshape(-1, 3).mean(0) - mu_f * scale
    return scale.astype(np.float32), offset.astype(np.float32), (sig_f / sig_mean).astype(np.float32)


def overlap_pairs(thumbs: np.ndarray, present: np.ndarray, params: np.ndarray, thumb_to_frame: np.ndarray,
                  image_size: tuple[int, int], min_fraction: float = 0.05, neighbours: int = _NEIGHBOURS):
    """Yield ``(i, j, valid (th, tw) bool, warped_j (th, tw, 3) float32, M (2, 3))`` for overlapping frames
    ``i < j``: frame j's thumbnail resampled on frame i's thumbnail grid (``M``: thumb i px -> thumb j px).

    ``thumbs (N, th, tw, 3)``. Candidates: each frame with its ``neighbours`` nearest frame centres closer than
    the sum of their half diagonals (mosaic px): enough links to tie a survey together, a bounded cost per frame;
    pairs sharing less than ``min_fraction`` of a thumbnail are dropped."""
    from scipy.spatial import cKDTree

    w, h = image_size
    th, tw = thumbs.shape[1:3]
    ok = present & np.all(np.isfinite(params), axis=1)
    idx = np.nonzero(ok)[0]
    if len(idx) < 2:
        return
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    p = params[idx]
    cen = np.stack([p[:, 0] * (np.cos(p[:, 1]) * c[0] - np.sin(p[:, 1]) * c[1]) + p[:, 2],
                    p[:, 0] * (np.sin(p[:, 1]) * c[0] + np.cos(p[:, 1]) * c[1]) + p[:, 3]], -1)
    radius = 0.5 * np.hypot(w, h) * np.abs(p[:, 0])
    H = [similarity_matrix(q) @ thumb_to_frame for q in p]
    Hinv = [np.linalg.inv(m) for m in H]
    dist, near = cKDTree(cen).query(cen, k=min(neighbours + 1, len(idx)))
    seen = set()
    for a in range(len(idx)):
        for d, b in zip(np.atleast_1d(dist[a]), np.atleast_1d(near[a])):
            key = (min(a, b), max(a, b))
            if b == a or d >= radius[a] + radius[b] or key in seen:
                continue
            seen.add(key)
            i, j = (a, b) if idx[a] < idx[b] else (b, a)
            M = (Hinv[j] @ H[i])[:2]
            src = np.dstack([thumbs[idx[j]].astype(np.float32), np.ones((th, tw), np.float32)])  # + coverage
            wj = cv2.warpAffine(src, M, (tw, th), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            valid = wj[..., 3] > 0.999
            if valid.sum() < min_fraction * tw * th:
                continue
            yield int(idx[i]), int(idx[j]), valid, wj[..., :3], M


def overlap_means(thumbs: np.ndarray, present: np.ndarray, params: np.ndarray, thumb_to_frame: np.ndarray,
                  image_size: tuple[int, int]):
    """Pairs ``(M, 2)``, counts ``n (M,)`` (fraction of a thumbnail) and means ``m_ij, m_ji (M, 3)`` of the
    (corrected) thumbnails ``(N, th, tw, 3)`` over their overlaps (`overlap_pairs`)."""
    th, tw = thumbs.shape[1:3]
    pairs, counts, mij, mji = [], [], [], []
    for i, j, valid, wj, _ in overlap_pairs(thumbs, present, params, thumb_to_frame, image_size):
        pairs.append((i, j))
        counts.append(valid.sum() / (tw * th))
        mij.append(thumbs[i][valid].mean(0))
        mji.append(wj[valid].mean(0))
    if not pairs:
        return np.zeros((0, 2), int), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    return np.array(pairs), np.array(counts), np.array(mij), np.array(mji)


class _BorderedSolve:
    """Solves ``[[A, B^T], [B, L]] x = r`` for a small dense ``A (P, P)``, ``B (n, P)`` and a sparse SPD ``L (n, n)``
    through the Schur complement ``S = A - B^T L^-1 B``: one sparse factorisation of ``L`` (little fill: the pair
    graph), ``P`` solves with it, a ``P x P`` dense solve. A sparse LU of the whole bordered matrix fills in
    (10,000 frames, 14 border rows: 18 s and 177 MB against 0.3 s and 10 MB)."""

    def __init__(self, A: np.ndarray, B: np.ndarray, L):
        self._lu = splu(L)
        self._B = B
        self._Y = self._lu.solve(B)  # L^-1 B
        self._S = A - B.T @ self._Y

    def __call__(self, r: np.ndarray) -> np.ndarray:
        P = self._S.shape[0]
        z = self._lu.solve(np.ascontiguousarray(r[P:]))
        x1 = np.linalg.solve(self._S, r[:P] - self._B.T @ z)
        return np.vstack([x1, z - self._Y @ x1])


def fit_overlaps(thumbs: np.ndarray, present: np.ndarray, params: np.ndarray, thumb_to_frame: np.ndarray,
                 image_size: tuple[int, int], samples: int | None = None, seed: int = 0, with_veil: bool = True):
    """Flat field and gains jointly from registered overlaps, whatever the scene (model ``"overlaps"``).

    At corresponding points ``u`` (frame i) and ``v`` (frame j) the seabed is the same, so
    ``log I_i(u) - log I_j(v) = l(u) - l(v) + gamma_i - gamma_j`` with ``l`` the log fall-off (the degree-4
    polynomial without its constant, which the gains absorb) and ``gamma`` the log gain of each frame: one
    linear least-squares problem per channel over ``samples`` points per pair (None: ~300k points in all, 48 to
    400 a pair: a bounded cost for any survey), weak priors fixing what the trajectory leaves unobserved
    (the fall-off towards the frames' per-pixel median, the gains towards 1), one pass of trimming (residuals
    beyond 3 robust sigmas: parallax, moving things, misregistration).

    ``with_veil``: also an additive veil per channel ``c`` (``log(I - c)``, searched over 0-57 grey levels).

    Returns ``(coef (P, 3) of l with coef[0] = 0, gamma (N, 3), veil (3,))``, or None without usable overlaps."""
    th, tw = thumbs.shape[1:3]
    n = len(thumbs)
    rng = np.random.default_rng(seed)
    if samples is None:
        samples = int(np.clip(3e5 / max(present.sum() * _NEIGHBOURS / 2, 1), 48, 400))
    gx, gy = _grid(tw, th)
    cols = {"pi": [], "pj": [], "u": [], "v": [], "a": [], "b": []}  # per sample: pair, u, v, both values
    for i, j, valid, wj, M in overlap_pairs(thumbs, present, params, thumb_to_frame, image_size):
        ys, xs = np.nonzero(valid)
        a = thumbs[i][ys, xs].astype(np.float32)
        b = wj[ys, xs]
        good = np.all((a > 6) & (a < 250) & (b > 6) & (b < 250), axis=1)  # logs of dark / clipped px are noise
        ys, xs, a, b = ys[good], xs[good], a[good], b[good]
        if len(ys) > samples:
            pick = rng.choice(len(ys), samples, replace=False)
            ys, xs, a, b = ys[pick], xs[pick], a[pick], b[pick]
        if len(ys) == 0:
            continue
        vx = M[0, 0] * xs + M[0, 1] * ys + M[0, 2]  # the same points in thumb j px
        vy = M[1, 0] * xs + M[1, 1] * ys + M[1, 2]
        cols["pi"].append(np.full(len(ys), i))
        cols["pj"].append(np.full(len(ys), j))
        cols["u"].append(np.stack([gx[ys, xs], gy[ys, xs]], 1))
        cols["v"].append(np.stack([(vx + 0.5) / tw * 2.0 - 1.0, (vy + 0.5) / th * 2.0 - 1.0], 1))
        cols["a"].append(a)
        cols["b"].append(b)
    if not cols["a"]:
        return None
    pi, pj = np.concatenate(cols["pi"]), np.concatenate(cols["pj"])
    u, v = np.concatenate(cols["u"]), np.concatenate(cols["v"])
    va, vb = np.concatenate(cols["a"]).astype(np.float64), np.concatenate(cols["b"]).astype(np.float64)
    d = np.log(va) - np.log(vb)
    D = _basis_difference(u, v)  # (m, P): l(u) - l(v) per coefficient
    del u, v
    m_total, P = D.shape
    # Priors. What overlaps cannot tell apart (along a straight transect a linear fall-off equals a gain ramp
    # along the track) goes to the per-pixel statistics of the frames (log of their median, `fit_light`),
    # not to zero: their linear term is unbiased for a moving camera. The gains: weakly to 0.
    prior = np.zeros((P, 3))
    med = np.median(thumbs[present], axis=0) if present.sum() >= 2 else None  # uint8: 1/4 the memory, same values
    if med is not None:
        prior = _fit(np.log(np.maximum(med, 1.0)))[1:]
    ridge = np.r_[np.full(P, 1e-4 * m_total), np.full(n, 1e-2 * m_total / max(n, 1))]
    w = np.ones(m_total)
    starts = np.r_[0, np.nonzero((np.diff(pi) != 0) | (np.diff(pj) != 0))[0] + 1]  # rows come pair by pair
    qi, qj = pi[starts], pj[starts]
    for it in range(2):
        # normal equations of the unknowns [l coefficients (P), gamma (n)], 3 right-hand sides; row r has
        # D[r] in the l columns, +1 at gamma_pi[r], -1 at gamma_pj[r]; w: 0 for trimmed rows. The gamma block is
        # the pair graph's Laplacian (+ ridge): sparse (a dense N of a 10,000-frame dive is 800 MB, and its solve
        # copies it), solved through its Schur complement (`_BorderedSolve`)
        Dw = D * w[:, None]
        s_D, s_w, s_d = (np.add.reduceat(z, starts, axis=0) for z in (Dw, w, d * w[:, None]))  # per pair
        cross = np.zeros((n, P))
        np.add.at(cross, qi, s_D)
        np.add.at(cross, qj, -s_D)
        lap = sparse.coo_matrix((np.r_[s_w, s_w, -s_w, -s_w], (np.r_[qi, qj, qi, qj], np.r_[qi, qj, qj, qi])),
                                shape=(n, n))  # duplicates add up
        solve = _BorderedSolve(Dw.T @ D + np.diag(ridge[:P]), cross, (lap + sparse.diags(ridge[P:])).tocsc())
        rhs = np.zeros((P + n, 3))
        rhs[:P] = ridge[:P, None] * prior + Dw.T @ d
        np.add.at(rhs, P + qi, s_d)
        np.add.at(rhs, P + qj, -s_d)
        x = solve(rhs)
        if it == 1:
            break
        res = np.abs(D @ x[:P] + x[P + pi] - x[P + pj] - d).max(axis=1)
        w = (res < 3.0 * 1.4826 * np.median(res) + 1e-3).astype(np.float64)
    veil = np.zeros(3)
    if with_veil:
        # An additive veil c (backscatter: not attenuated by the fall-off) bends log I; the overlaps tell it:
        # log(I_i - c) - log(I_j - c) fits the same model best at the true c. N does not depend on c: one
        # factorisation, one right-hand side per candidate, per channel the candidate of least robust residual.
        lo = np.minimum(va, vb).min(axis=0)
        best = np.full(3, np.inf)
        base = None
        for c in np.arange(0.0, 60.0, 3.0):
            ok = lo > c + 3.0
            if not ok.any():
                break
            dc = np.log(np.maximum(va - c, 1.0)) - np.log(np.maximum(vb - c, 1.0))
            r = rhs.copy()
            r[:P] = ridge[:P, None] * prior + Dw.T @ dc
            dw = dc * w[:, None]
            s_c = np.add.reduceat(dw, starts, axis=0)
            r[P:] = 0.0
            np.add.at(r, P + qi, s_c)
            np.add.at(r, P + qj, -s_c)
            xc = solve(r)
            # scored in grey levels (a log residual times the level): log(I - c) inflates the noise of dark px
            res = (np.abs(D @ xc[:P] + xc[P + pi] - xc[P + pj] - dc) * np.maximum(va - c, 1.0))[w > 0]
            score = np.median(res, axis=0)
            if base is None:
                base = score  # c = 0: a veil is kept only where it fits clearly (1 %) better than none
            for ch in np.nonzero(ok & (score < best) & (score < 0.99 * base))[0]:
                best[ch], veil[ch], x[:, ch] = score[ch], c, xc[:, ch]
    coef = np.vstack([np.zeros((1, 3)), x[:P]])
    gamma = x[P:]
    return coef, (gamma - gamma[present].mean(0) if present.any() else gamma), veil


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
    if model == "overlaps":
        fit = fit_overlaps(store.thumbs, present, np.asarray(params, np.float64), store.thumb_to_frame,
                           store.image_size) if present.sum() >= 2 else None
        if fit is None:
            return Illumination(model, None, None, None, None)
        flat = np.exp(_evaluate(fit[0], field_size(store.size)))
        flat /= flat.reshape(-1, 3).mean(0)
        g = np.exp(-fit[1]).astype(np.float32) if gain else None
        veil = fit[2].astype(np.float32)
        # I' = (I - c) / flat * g + c: the veil is taken off before the fall-off and put back after
        return Illumination(model, (1.0 / flat).astype(np.float32), (-veil / flat).astype(np.float32), g,
                            flat.astype(np.float32), veil)
    fit = fit_light(store.thumbs[present], model)
    scale, offset, flat = flat_field(fit, field_size(store.size), model)
    g = None
    if gain and present.sum() >= 2:
        if scale is not None:  # the thumbnails, flat-fielded with the same fit at their own resolution
            ts, to, _ = flat_field(fit, store.thumb_size, model)
            corr = np.clip(store.thumbs.astype(np.float32) * ts + to, 0, 255)
        else:
            corr = store.thumbs.astype(np.float32)
        pairs, counts, mij, mji = overlap_means(corr, present, np.asarray(params, np.float64),
                                                store.thumb_to_frame, store.image_size)
        g = frame_gains(len(present), pairs, counts, mij, mji)
    return Illumination(model, scale, offset, g, flat)
