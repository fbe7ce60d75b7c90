"""Numba Hamming kernels on packed binary descriptors (a leaf module: imports nothing from the package).

Descriptors are ``(K, D)`` uint8 packed bits, viewed as ``(K, W)`` uint64 words (``W = ceil(D/8)``, zero-padded:
padding XORs to zero, distances unchanged). Queries are passed transposed, ``(W, Q)``, so the inner loop runs
over contiguous queries and vectorises.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic


@intrinsic
def _popcount(typingctx, x):
    """LLVM ctpop on a uint64 (vectorises to VPOPCNTQ where the CPU has it)."""
    sig = types.uint64(types.uint64)

    def codegen(context, builder, signature, args):
        return builder.ctpop(args[0])

    return sig, codegen


@numba.njit(cache=True, nogil=True, inline="always")
def _frame_ratio_count(query_t, bank, f, n, ratio):  # pragma: no cover - compiled
    """Ratio-test matches of the queries ``query_t (W, Q)`` against the ``n`` descriptors of bank frame ``f``."""
    W, Q = query_t.shape
    d1 = np.full(Q, 1 << 30, np.int32)  # int32 lanes: twice the SIMD width of int64 (measured 40 -> 32 ms)
    d2 = np.full(Q, 1 << 30, np.int32)
    if W == 4:
        # 256-bit descriptors (the default LDB): the four words' distance in registers, no distance array
        # (the same counts; 0.7x the time of the general loop, measured on the dive's descriptors)
        q0, q1, q2, q3 = query_t[0], query_t[1], query_t[2], query_t[3]
        for k in range(n):
            b0, b1, b2, b3 = bank[f, k, 0], bank[f, k, 1], bank[f, k, 2], bank[f, k, 3]
            for a in range(Q):
                d = np.int32(_popcount(q0[a] ^ b0) + _popcount(q1[a] ^ b1) + _popcount(q2[a] ^ b2)
                             + _popcount(q3[a] ^ b3))
                m1 = d1[a]  # branchless running top-2
                d2[a] = min(d2[a], max(d, m1))
                d1[a] = min(m1, d)
    else:
        dist = np.empty(Q, np.int32)
        for k in range(n):
            for a in range(Q):
                dist[a] = 0
            for w in range(W):
                b = bank[f, k, w]
                for a in range(Q):
                    dist[a] += np.int32(_popcount(query_t[w, a] ^ b))
            for a in range(Q):
                d, m1 = dist[a], d1[a]
                d2[a] = min(d2[a], max(d, m1))
                d1[a] = min(m1, d)
    c = 0
    for a in range(Q):
        if d1[a] < ratio * d2[a]:
            c += 1
    return c


@numba.njit(parallel=True, cache=True, nogil=True)
def _hamming_ratio_counts(query_t, bank, counts, n_frames, ratio):  # pragma: no cover - compiled
    """query_t ``(W, Q)`` uint64 (transposed: queries contiguous), bank ``(C, K, W)`` uint64 -> ``(n_frames,)``."""
    out = np.zeros(n_frames, np.int64)
    for f in numba.prange(n_frames):
        if counts[f] >= 2:
            out[f] = _frame_ratio_count(query_t, bank, f, counts[f], ratio)
    return out


@numba.njit(cache=True, nogil=True)
def hamming_top2(query_t, train):  # pragma: no cover - compiled
    """Exact 2-NN by Hamming distance: query_t ``(W, Q)`` uint64, train ``(N, W)`` uint64 ->
    ``(best index (Q,), d1 (Q,), d2 (Q,))`` int32 (nearest, second-nearest distance; ties keep the lowest index).
    """
    W, Q = query_t.shape
    d1 = np.full(Q, 1 << 30, np.int32)
    d2 = np.full(Q, 1 << 30, np.int32)
    best = np.zeros(Q, np.int32)
    dist = np.empty(Q, np.int32)
    for k in range(train.shape[0]):
        for a in range(Q):
            dist[a] = 0
        for w in range(W):
            b = train[k, w]
            for a in range(Q):
                dist[a] += np.int32(_popcount(query_t[w, a] ^ b))
        for a in range(Q):
            d, m1 = dist[a], d1[a]
            d2[a] = min(d2[a], max(d, m1))
            if d < m1:
                best[a] = k
            d1[a] = min(m1, d)
    return best, d1, d2


@numba.njit(cache=True, nogil=True)
def hamming_rows(wa, wb):  # pragma: no cover - compiled
    """``(M,)`` float64 Hamming distances between the rows of ``(M, W)`` uint64 words ``wa`` and ``wb``."""
    out = np.empty(wa.shape[0])
    for m in range(wa.shape[0]):
        c = 0
        for w in range(wa.shape[1]):
            c += _popcount(wa[m, w] ^ wb[m, w])
        out[m] = c
    return out


def to_words(desc: np.ndarray) -> np.ndarray:
    """``(K, D)`` uint8 packed bits -> ``(K, ceil(D/8))`` uint64, zero-padded (padding XORs to zero)."""
    desc = np.asarray(desc, np.uint8)
    K, D = desc.shape
    W = -(-D // 8)
    if D == 8 * W and desc.flags.c_contiguous:
        return desc.view(np.uint64)
    buf = np.zeros((K, W * 8), np.uint8)
    buf[:, :D] = desc
    return buf.view(np.uint64)


@numba.njit(parallel=True, cache=True, nogil=True)
def _hamming_ratio_counts_of(query_t, bank, counts, frames, ratio):  # pragma: no cover - compiled
    """`_hamming_ratio_counts` for the bank frames ``frames (F,)`` int64 only -> ``(F,)`` int64 (same counts)."""
    out = np.zeros(frames.shape[0], np.int64)
    for i in numba.prange(frames.shape[0]):
        f = frames[i]
        if counts[f] >= 2:
            out[i] = _frame_ratio_count(query_t, bank, f, counts[f], ratio)
    return out
