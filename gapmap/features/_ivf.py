"""Numba kernels of the binary inverted file behind `SimilarityIndex`: k-majority vocabulary, list assignment,
and the per-frame vote of a query frame's descriptors (a leaf module apart from `_hamming`).

Descriptors are ``(N, W)`` uint64 words (`_hamming.to_words`). A vocabulary is ``(L, W)`` uint64 centres
(binary k-means under Hamming distance: assign to the nearest centre, a centre is the per-bit majority of its
members). A descriptor lives in the list of its nearest centre; a query descriptor probes its ``nprobe`` nearest
lists and votes once for every frame that holds a descriptor within ``max_distance`` bits of it there.
"""

from __future__ import annotations

import numba
import numpy as np

from ._hamming import _popcount


@numba.njit(cache=True, nogil=True)
def _nearest_row(x, i, centres, k, out):  # pragma: no cover - compiled
    """``out[i] = `` the ``k`` nearest centres of row ``i`` of ``x`` (nearest first; ties: lowest index)."""
    W = x.shape[1]
    L = centres.shape[0]
    d = np.empty(L, np.int32)
    for c in range(L):
        s = 0
        for w in range(W):
            s += _popcount(x[i, w] ^ centres[c, w])
        d[c] = s
    if k == 1:
        out[i, 0] = np.argmin(d)
        return
    # the k smallest by insertion (a stable argsort of all L centres per row cost 11 of the 20 ms a query took
    # at 1000 frames): strict < keeps the lowest index first among ties, as the stable sort did
    best_d = np.full(k, 1 << 30, np.int32)
    best_i = np.zeros(k, np.int32)
    for c in range(L):
        dc = d[c]
        if dc < best_d[k - 1]:
            j = k - 1
            while j > 0 and best_d[j - 1] > dc:
                best_d[j] = best_d[j - 1]
                best_i[j] = best_i[j - 1]
                j -= 1
            best_d[j] = dc
            best_i[j] = c
    for j in range(k):
        out[i, j] = best_i[j]


# One frame's few hundred rows: serial (a parallel launch for 1 ms of work cost 5-10 ms on a loaded machine);
# the vocabulary's tens of thousands of rows: parallel.
@numba.njit(cache=True, nogil=True)
def nearest_centres(x, centres, k):  # pragma: no cover - compiled
    """``(N, k)`` int32 indices of the ``k`` nearest centres of each row of ``x (N, W)`` uint64."""
    out = np.empty((x.shape[0], k), np.int32)
    for i in range(x.shape[0]):
        _nearest_row(x, i, centres, k, out)
    return out


@numba.njit(parallel=True, cache=True, nogil=True)
def _nearest_parallel(x, centres, k):  # pragma: no cover - compiled
    """`nearest_centres`, parallel over rows."""
    out = np.empty((x.shape[0], k), np.int32)
    for i in numba.prange(x.shape[0]):
        _nearest_row(x, i, centres, k, out)
    return out


@numba.njit(cache=True, nogil=True)
def _majority(x, assign, L, bits):  # pragma: no cover - compiled
    """``(L, W)`` per-bit majority of the rows of ``x`` assigned to each centre, and the ``(L,)`` member counts."""
    N, W = x.shape
    ones = np.zeros((L, bits), np.int32)
    size = np.zeros(L, np.int64)
    for i in range(N):
        c = assign[i]
        size[c] += 1
        for w in range(W):
            v = x[i, w]
            for b in range(64):
                ones[c, w * 64 + b] += np.int32((v >> np.uint64(b)) & np.uint64(1))
    out = np.zeros((L, W), np.uint64)
    for c in range(L):
        for w in range(W):
            v = np.uint64(0)
            for b in range(64):
                if 2 * ones[c, w * 64 + b] > size[c]:
                    v |= np.uint64(1) << np.uint64(b)
            out[c, w] = v
    return out, size


def train_vocabulary(x: np.ndarray, n_words: int, iterations: int, seed: int) -> np.ndarray:
    """``(L, W)`` uint64 k-majority centres of ``x (N, W)`` uint64 (``L = min(n_words, N)``), seeded: centres start
    at a random sample of rows; an emptied centre is re-seeded at a random row."""
    rng = np.random.default_rng(seed)
    L = int(min(n_words, len(x)))
    centres = x[rng.choice(len(x), L, replace=False)].copy()
    for _ in range(iterations):
        assign = _nearest_parallel(x, centres, 1)[:, 0]
        new, size = _majority(x, assign, L, 64 * x.shape[1])
        empty = np.flatnonzero(size == 0)
        new[empty] = x[rng.choice(len(x), len(empty), replace=False)]
        centres = new
    return centres


# The inverted file's storage: a pool of fixed-size chunks (``pool_words (P, W, B)`` uint64, word-major so the
# distance loop runs over contiguous entries; ``pool_owner (P, B)`` int32), each list a chain of chunks (``table (L, T)`` int32 chunk ids, ``fill (L,)`` entries). Memory follows
# the total number of entries, not L times the longest list (a skewed vocabulary on a repetitive seabed put a
# tenth of the descriptors in one word: L x its length x 32 bytes ran out of memory).


@numba.njit(cache=True, nogil=True)
def append_to_lists(words, owner, assign, pool_words, pool_owner, n_pool, table, fill):  # pragma: no cover
    """Append descriptors ``words (n, W)`` of frame ``owner`` to their lists ``assign (n,)``. Returns the new
    number of chunks in use, or -1 (and appends nothing) when the pool or a list's chunk table is full."""
    L, T = table.shape
    B = pool_words.shape[2]
    need = np.zeros(L, np.int64)
    for i in range(words.shape[0]):
        need[assign[i]] += 1
    new = 0
    for c in range(L):
        if need[c]:
            have = -(-fill[c] // B)
            want = -(-(fill[c] + need[c]) // B)
            if want > T:
                return -1
            new += want - have
    if n_pool + new > pool_words.shape[0]:
        return -1
    for i in range(words.shape[0]):
        c = assign[i]
        pos = fill[c]
        ch = pos // B
        if pos % B == 0:  # the list's last chunk is full (or it has none): chain a fresh one
            table[c, ch] = n_pool
            n_pool += 1
        slot = table[c, ch]
        pool_words[slot, :, pos % B] = words[i]
        pool_owner[slot, pos % B] = owner
        fill[c] = pos + 1
    return n_pool


@numba.njit(cache=True, nogil=True)
def _vote_rows(query, a0, a1, probes, pool_words, pool_owner, table, fill, max_distance, votes):  # pragma: no cover
    """Add to ``votes (n_frames,)`` the votes of query rows ``a0 .. a1-1`` (see `vote`).

    (Grouping the queries by list to read each list once was 2x slower: most lists are probed by 1-3 queries.)"""
    W = query.shape[1]
    B = pool_words.shape[2]
    stamp = np.full(votes.shape[0], -1, np.int64)  # the last query that voted for the frame: one vote per query
    dist = np.empty(B, np.int32)
    for a in range(a0, a1):
        for p in range(probes.shape[1]):
            c = probes[a, p]
            for ch in range(-(-fill[c] // B)):
                words, owners = pool_words[table[c, ch]], pool_owner[table[c, ch]]
                m = min(B, fill[c] - ch * B)
                for r in range(m):  # entries contiguous per word: this loop vectorises (as `_hamming`'s)
                    dist[r] = 0
                for w in range(W):
                    qw = query[a, w]
                    for r in range(m):
                        dist[r] += np.int32(_popcount(qw ^ words[w, r]))
                for r in range(m):
                    if dist[r] <= max_distance:
                        f = owners[r]
                        if stamp[f] != a:
                            stamp[f] = a
                            votes[f] += 1


@numba.njit(cache=True, nogil=True)
def vote(query, probes, pool_words, pool_owner, table, fill, n_frames, max_distance):  # pragma: no cover
    """``(n_frames,)`` int64: for each frame, how many query descriptors ``query (Q, W)`` have a descriptor of that
    frame within ``max_distance`` bits in one of their probed lists ``probes (Q, P)``."""
    votes = np.zeros(n_frames, np.int64)
    _vote_rows(query, 0, query.shape[0], probes, pool_words, pool_owner, table, fill, max_distance, votes)
    return votes


@numba.njit(parallel=True, cache=True, nogil=True)
def vote_parallel(query, probes, pool_words, pool_owner, table, fill, n_frames, max_distance, parts):  # pragma: no cover
    """`vote` split over ``parts`` threads: the query rows cut into ``parts`` runs of about equal list entries to
    scan, each counted into its own votes, summed (integer counts: the same result as `vote`, whatever ``parts``)."""
    Q = query.shape[0]
    work = np.zeros(Q + 1, np.int64)  # work[a]: list entries the rows before a scan
    for a in range(Q):
        s = 0
        for p in range(probes.shape[1]):
            s += fill[probes[a, p]]
        work[a + 1] = work[a] + s
    cut = np.zeros(parts + 1, np.int64)
    for t in range(1, parts):
        cut[t] = np.searchsorted(work, work[Q] * t // parts)
    cut[parts] = Q
    out = np.zeros((parts, n_frames), np.int64)
    for t in numba.prange(parts):
        _vote_rows(query, cut[t], cut[t + 1], probes, pool_words, pool_owner, table, fill, max_distance, out[t])
    return out.sum(axis=0)
