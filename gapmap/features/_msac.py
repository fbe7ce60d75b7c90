"""Robust 4-DOF similarity from point correspondences: MSAC with 2-point minimal samples.

Points are handled as complex numbers ``z = x + i y``: a similarity is ``z_i = A z_j + T`` with
``A = s e^{i theta}``, so a 2-point hypothesis and the least-squares refit are closed-form.

The hypotheses are scored by a serial numba kernel that does numpy's own arithmetic, operation for operation,
so the result is that of the vectorised numpy form to round-off (on CPUs whose numpy loops round as
below, bit for bit) (``r2 = |z_i - (A z_j + T)|^2`` over
``(iterations, K)``, ``cost = min(r2, t^2).sum(1)``, ``argmin``) without its ``(iterations, K)`` temporaries:
numpy 2's AVX2 loops (this x86-64) multiply complex numbers with an FMA and take ``|z|`` as
``max * sqrt(fma(q, q, 1))`` (``q = min / max``), and divide complex numbers by Smith's method; a row sum is
numpy's pairwise summation. The random draws stay in numpy (same generator, same samples).
numpy's rounded ``|e|`` is at least ``max(|ex|, |ey|)``, so ``sum min(max(|ex|, |ey|)^2, t^2)`` bounds a
hypothesis' cost from below without square roots: one that costs more than the best so far by that bound
(with a rigorous round-off margin) is dropped after a first vectorised pass; the others get numpy's exact
``|e|`` in a second one.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .._intrinsics import fma as _fma


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _cabs(re, im):  # pragma: no cover - compiled
    """numpy's ``abs`` of a complex number: its SIMD loop's ``larger * sqrt(fma(q, q, 1))``, ``q = smaller /
    larger``, with its inf/nan masks; selects only, so a loop of it vectorises (under ``error_model="numpy"``)."""
    ar, ai = abs(re), abs(im)
    ai2 = math.inf if ar == math.inf else ai
    ar2 = math.inf if ai == math.inf else ar
    ai3 = ai2 if ar2 == ar2 else math.nan
    ar3 = ar2 if ai2 == ai2 else math.nan
    larger = ar3 if ar3 > ai3 else ai3
    smaller = ai3 if ai3 < ar3 else ar3
    ratio = 0.0 if (larger == 0.0 or smaller == math.inf) else smaller / larger
    return math.sqrt(_fma(ratio, ratio, 1.0)) * larger


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _cdiv(ar, ai, br, bi):  # pragma: no cover - compiled
    """numpy's complex division (Smith's method) of ``a / b`` for ``b != 0``."""
    if abs(br) >= abs(bi):
        rat = bi / br
        scl = 1.0 / (br + bi * rat)
        return (ar + ai * rat) * scl, (ai - ar * rat) * scl
    rat = br / bi
    scl = 1.0 / (bi + br * rat)
    return (ar * rat + ai) * scl, (ai * rat - ar) * scl


@numba.njit(cache=True, nogil=True)
def _pairwise_block(a, n):  # pragma: no cover - compiled
    """numpy's pairwise summation of ``a[:n]``, ``n <= 128``: 8 accumulators (in order under 8 values)."""
    if n < 8:
        r = 0.0
        for i in range(n):
            r += a[i]
        return r
    r0, r1, r2, r3 = a[0], a[1], a[2], a[3]
    r4, r5, r6, r7 = a[4], a[5], a[6], a[7]
    i = 8
    while i < n - n % 8:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise_cblock(re, im, m):  # pragma: no cover - compiled
    """numpy's pairwise sum of the complex ``re + i im`` ``[:m]``, ``m <= 64``: 4 accumulators a part."""
    if m < 4:
        sr, si = 0.0, 0.0
        for e in range(m):
            sr += re[e]
            si += im[e]
        return sr, si
    r0, r1, r2, r3 = re[0], re[1], re[2], re[3]
    i0, i1, i2, i3 = im[0], im[1], im[2], im[3]
    e = 4
    while e < m - m % 4:
        r0 += re[e]
        r1 += re[e + 1]
        r2 += re[e + 2]
        r3 += re[e + 3]
        i0 += im[e]
        i1 += im[e + 1]
        i2 += im[e + 2]
        i3 += im[e + 3]
        e += 4
    sr, si = (r0 + r1) + (r2 + r3), (i0 + i1) + (i2 + i3)
    while e < m:
        sr += re[e]
        si += im[e]
        e += 1
    return sr, si


@numba.njit(cache=True, nogil=True)
def _pairwise(re, im, n, cplx):  # pragma: no cover - compiled
    """numpy's pairwise summation of ``re[:n]`` (float64; ``cplx`` False) or of the complex ``re + i im``
    ``[:n]`` -> ``(sum.re, sum.im)``. numpy counts a complex number as two doubles: blocks of up to 128 doubles,
    halved above that (``n2 = n // 2`` doubles, rounded down to a multiple of 8). The halving tree is walked with
    an explicit stack, not by recursion, which numba cannot cache."""
    w = 2 if cplx else 1  # doubles per value
    if w * n <= 128:  # one block: no stack
        return _pairwise_cblock(re, im, n) if cplx else (_pairwise_block(re, n), 0.0)
    los = np.empty(64, np.int64)
    ns = np.empty(64, np.int64)    # in doubles
    left_r, left_i = np.empty(64), np.empty(64)
    right_pending = np.zeros(64, np.bool_)  # a node whose left half is summed
    top = 0
    los[0], ns[0], right_pending[0] = 0, w * n, False
    while True:
        m = ns[top]
        if m > 128:  # descend into the left half
            n2 = m // 2
            n2 -= n2 % 8
            los[top + 1], ns[top + 1], right_pending[top + 1] = los[top], n2, False
            top += 1
            continue
        if cplx:
            lo = los[top] // 2
            vr, vi = _pairwise_cblock(re[lo:], im[lo:], m // 2)
        else:
            vr, vi = _pairwise_block(re[los[top]:], m), 0.0
        while True:  # hand v up: a left half waits for its right half, a right half completes its node
            top -= 1
            if top < 0:
                return vr, vi
            if not right_pending[top]:
                left_r[top], left_i[top], right_pending[top] = vr, vi, True
                n2 = ns[top] // 2
                n2 -= n2 % 8
                los[top + 1], ns[top + 1], right_pending[top + 1] = los[top] + n2, ns[top] - n2, False
                top += 1
                break
            vr, vi = left_r[top] + vr, left_i[top] + vi


@numba.njit(cache=True, nogil=True, inline="always")
def _pairwise_sum(a, n):  # pragma: no cover - compiled
    """numpy's pairwise summation of ``a[:n]`` (float64). Inlined (two calls: cheap to re-type), so MSAC's
    scoring loop calls `_pairwise_block` directly: one call level per sum, not two."""
    if n <= 128:
        return _pairwise_block(a, n)
    return _pairwise(a, a, n, np.bool_(False))[0]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _inlier_mask(Ar, Ai, Tr, Ti, xi, yi, xj, yj, t2):  # pragma: no cover - compiled
    """``|z_i - (A z_j + T)|^2 < t2`` per point, numpy's FMA complex product and ``|z|``."""
    mask = np.empty(xi.shape[0], np.bool_)
    for k in range(xi.shape[0]):
        r = _cabs(xi[k] - (_fma(Ar, xj[k], -(Ai * yj[k])) + Tr), yi[k] - (_fma(Ar, yj[k], Ai * xj[k]) + Ti))
        mask[k] = r * r < t2
    return mask


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _best_hypothesis(pi, pj, a, b, t2):  # pragma: no cover - compiled
    """The lowest-cost 2-point hypothesis ``(a[n], b[n])`` (first one on ties; a NaN cost wins, as in
    ``np.argmin``), skipping degenerate samples ``|z_j[a] - z_j[b]| <= 1e-9``.
    pi, pj: ``(K, 2)`` float64; a, b: ``(n,)`` int64; t2: squared threshold.
    Returns ``(found, A.re, A.im, T.re, T.im, inlier mask (K,) bool)`` of ``z_i = A z_j + T``.
    ``error_model="numpy"``: IEEE division, no zero-division branch, so both passes vectorise."""
    xi, yi = pi[:, 0].copy(), pi[:, 1].copy()  # contiguous columns: the first residual pass vectorises
    xj, yj = pj[:, 0].copy(), pj[:, 1].copy()
    K = xi.shape[0]
    row, ex, ey = np.empty(K), np.empty(K), np.empty(K)
    found, best_cost = False, math.inf
    bAr = bAi = bTr = bTi = 0.0
    # any float sum of K non-negative terms is within (K - 1) units of the exact sum: with a termwise lower
    # bound summed in floating point too, (K + 2) 2^-52 covers both sums and the product
    slack = (K + 2) * 2.0 ** -52
    for n in range(a.shape[0]):
        p, q = a[n], b[n]
        djr, dji = xj[p] - xj[q], yj[p] - yj[q]
        if not _cabs(djr, dji) > 1e-9:
            continue
        Ar, Ai = _cdiv(xi[p] - xi[q], yi[p] - yi[q], djr, dji)
        Tr = xi[p] - _fma(Ar, xj[p], -(Ai * yj[p]))
        Ti = yi[p] - _fma(Ar, yj[p], Ai * xj[p])
        finite = True
        for k in range(K):  # vectorised: residuals, and a lower bound of each term without the square root
            ex[k] = xi[k] - (_fma(Ar, xj[k], -(Ai * yj[k])) + Tr)
            ey[k] = yi[k] - (_fma(Ar, yj[k], Ai * xj[k]) + Ti)
            ax, ay = abs(ex[k]), abs(ey[k])
            finite &= (ax == ax) & (ay == ay)
            m = ax if ax > ay else ay
            row[k] = min(m * m, t2)  # numpy's rounded |e| >= max(|ex|, |ey|): each term >= this one
        if found and finite and _pairwise_sum(row, K) * (1.0 - slack) > best_cost:
            continue  # it costs more than the best whatever the rounding of either sum: it cannot win
        for k in range(K):  # vectorised: numpy's |e|, squared, truncated at t^2 (a NaN stays NaN)
            r = _cabs(ex[k], ey[k])
            r2 = r * r
            row[k] = t2 if r2 >= t2 else r2
        cost = 0.0 + _pairwise_sum(row, K)
        if not found or cost < best_cost or cost != cost:
            found, best_cost = True, cost
            bAr, bAi, bTr, bTi = Ar, Ai, Tr, Ti
            if cost != cost:
                break  # np.argmin returns the first NaN
    mask = _inlier_mask(bAr, bAi, bTr, bTi, xi, yi, xj, yj, t2) if found else np.zeros(K, np.bool_)
    return found, bAr, bAi, bTr, bTi, mask


@numba.njit(cache=True, nogil=True, error_model="numpy")  # no points: NaN means, as numpy
def _lstsq(xi, yi, xj, yj):  # pragma: no cover - compiled
    """`fit_similarity_lstsq` on ``(K,)`` coordinate columns -> ``(4,)``, rounding as its numpy form did: complex
    means as a pairwise sum times ``1 / K`` (numpy's complex-by-real scalar division), ``conj(d_j) * (z_i - c_i)``
    with numpy's FMA complex multiply, ``A = sum * (1 / den)``, ``T = c_i - A c_j`` (plain scalar products)."""
    K = xi.shape[0]
    sr, si = _pairwise(xi, yi, K, np.bool_(True))
    cir, cii = (0.0 + sr) * (1.0 / K), (0.0 + si) * (1.0 / K)
    sr, si = _pairwise(xj, yj, K, np.bool_(True))
    cjr, cji = (0.0 + sr) * (1.0 / K), (0.0 + si) * (1.0 / K)
    sq, pr, pim = np.empty(K), np.empty(K), np.empty(K)
    for k in range(K):
        djr, dji = xj[k] - cjr, yj[k] - cji
        r = _cabs(djr, dji)
        sq[k] = r * r
        wr, wi = xi[k] - cir, yi[k] - cii
        pr[k] = _fma(djr, wr, -((-dji) * wi))
        pim[k] = _fma(djr, wi, (-dji) * wr)
    den = 0.0 + _pairwise_sum(sq, K)
    if not (math.isfinite(den) and den > 0.0):
        return np.full(4, np.nan)
    nr, ni = _pairwise(pr, pim, K, np.bool_(True))
    Ar, Ai = (0.0 + nr) * (1.0 / den), (0.0 + ni) * (1.0 / den)
    return np.array([_cabs(Ar, Ai), math.atan2(Ai, Ar), cir - (Ar * cjr - Ai * cji), cii - (Ar * cji + Ai * cjr)])


@numba.njit(cache=True, nogil=True)
def _inliers(params, xi, yi, xj, yj, t2):  # pragma: no cover - compiled
    """`_inlier_mask` of ``params [s, theta, tx, ty]``, ``A = s e^{i theta}`` as numpy forms it (``s cos, s sin``)."""
    Ar, Ai = params[0] * math.cos(params[1]), params[0] * math.sin(params[1])
    return _inlier_mask(Ar, Ai, params[2], params[3], xi, yi, xj, yj, t2)


@numba.njit(cache=True, nogil=True)
def _count(mask):  # pragma: no cover - compiled
    """``mask.sum()`` of a bool mask."""
    n = 0
    for k in range(mask.shape[0]):
        n += mask[k]
    return n


@numba.njit(cache=True, nogil=True)
def _compress(x, mask, n):  # pragma: no cover - compiled
    """``x[mask]`` (``n`` = ``mask.sum()``)."""
    out = np.empty(n)
    m = 0
    for k in range(x.shape[0]):
        if mask[k]:
            out[m] = x[k]
            m += 1
    return out


@numba.njit(cache=True, nogil=True)
def _refine(pi, pj, params, mask, t2, refits):  # pragma: no cover - compiled
    """MSAC's least-squares refits (`fit_similarity_msac`): refit on the inliers, re-select, until the set is
    stable, ``refits`` times at most; stops (keeping the last good fit) on fewer than 2 inliers or a NaN fit.
    Counts, selections and comparisons in loops, not numba's boolean indexing and reductions (the same
    values; a shorter first compilation)."""
    xi, yi, xj, yj = pi[:, 0].copy(), pi[:, 1].copy(), pj[:, 0].copy(), pj[:, 1].copy()
    for _ in range(refits):
        n = _count(mask)
        if n < 2:
            break
        refit = _lstsq(_compress(xi, mask, n), _compress(yi, mask, n), _compress(xj, mask, n),
                       _compress(yj, mask, n))
        if not (math.isfinite(refit[0]) and math.isfinite(refit[1]) and math.isfinite(refit[2])
                and math.isfinite(refit[3])):
            break
        new_mask = _inliers(refit, xi, yi, xj, yj, t2)
        if _count(new_mask) < 2:
            break
        stop = True
        for k in range(mask.shape[0]):
            if new_mask[k] != mask[k]:
                stop = False
                break
        params, mask = refit, new_mask
        if stop:
            break
    return params, mask


def fit_similarity_lstsq(pts_i: np.ndarray, pts_j: np.ndarray) -> np.ndarray:
    """Linear least squares ``pts_i ~ H pts_j`` over ``(K, 2)`` points (K >= 2) -> ``[s, theta, tx, ty]``.

    Minimises ``sum |z_i - (A z_j + T)|^2`` in ``(Re A, Im A, tx, ty)``: centred closed form (`_lstsq`);
    NaN when the points of j coincide.
    """
    pi = np.asarray(pts_i, dtype=np.float64).reshape(-1, 2)
    pj = np.asarray(pts_j, dtype=np.float64).reshape(-1, 2)
    return _lstsq(pi[:, 0].copy(), pi[:, 1].copy(), pj[:, 0].copy(), pj[:, 1].copy())


def fit_similarity_msac(pts_i: np.ndarray, pts_j: np.ndarray, threshold: float, iterations: int,
                        rng: np.random.Generator | int | None = None, refits: int = 3
                        ) -> tuple[np.ndarray, np.ndarray]:
    """MSAC similarity ``pts_i ~ H pts_j`` (H maps frame j into frame i).

    pts_i, pts_j: ``(K, 2)`` corresponding points. threshold: inlier distance (same units).
    Hypotheses from ``iterations`` random 2-point samples are scored by the truncated quadratic
    ``sum min(r^2, t^2)``; the best is refit by least squares on its inliers ``refits`` times
    (re-selecting inliers each time). Deterministic for a given ``rng`` seed (None means seed 0).
    Returns ``(params (4,) [s, theta, tx, ty], inlier mask (K,) bool)``; fewer than 2 points or only
    degenerate samples give NaN params and an empty mask.
    """
    pts_i = np.ascontiguousarray(np.asarray(pts_i, dtype=np.float64).reshape(-1, 2))
    pts_j = np.ascontiguousarray(np.asarray(pts_j, dtype=np.float64).reshape(-1, 2))
    K = pts_i.shape[0]
    fail = (np.full(4, np.nan), np.zeros(K, bool))
    if K < 2:
        return fail
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
    t2 = float(threshold) ** 2
    a = rng.integers(0, K, size=iterations)
    b = (a + rng.integers(1, K, size=iterations)) % K  # b != a without rejection
    found, Ar, Ai, Tr, Ti, mask = _best_hypothesis(pts_i, pts_j, a, b, t2)
    if not found:
        return fail
    params = np.array([np.abs(complex(Ar, Ai)), np.angle(complex(Ar, Ai)), Tr, Ti])
    return _refine(pts_i, pts_j, params, mask, t2, int(refits))
