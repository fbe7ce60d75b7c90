"""A visual-similarity index whose per-query cost does not grow with the whole survey: a binary inverted file
shortlists frames, the exact per-frame ratio-test kernel counts the shortlist.

`SimilarityIndex` has `DescriptorBank`'s API (``add(features) -> int``, ``similarity(features, ratio) ->
(n_frames,) int64``, ``len``). A frame outside the shortlist gets count 0; a shortlisted frame gets its EXACT
ratio-test count (the bank's kernel on those frames only), so what `gapmap._mapper.similar_frames` picks from
the shortlist is what the exhaustive bank would give it there.

The shortlist (binary descriptors only):
- Vocabulary: ``n_words`` k-majority centres (binary k-means under Hamming) learned, seeded, from the first
  ``train_frames`` frames of the survey (nothing downloaded). Until then, and always for float descriptors,
  `similarity` is the exhaustive bank's.
- Inverted file: every descriptor is stored (its words and its frame) in the list of its nearest centre.
- Votes: each query descriptor probes its ``probes`` nearest lists and votes once for every frame holding a
  descriptor within ``max_distance_frac`` of the descriptor's bits of it (a pair the ratio test can pass is a
  close pair; a fixed k-NN let look-alikes crowd the true matches out: measured 0.79 vs 0.95 recall at k 30 vs 10).
- Shortlist: the ``shortlist`` frames with the most votes (at least ``min_votes``), the ``expand_radius``
  acquisition neighbours of the best ``expand_top`` of them (a frame beside a good candidate overlaps the query
  too), and the ``recent`` frames before the query.
- ``max_descriptors`` > 0: the lists hold, and a query votes with, only each frame's strongest this many
  descriptors (the scan shrinks with its square; the rerank still counts every descriptor).
- A query whose probed lists hold more than `PARALLEL_SCAN` entries votes on every numba thread, its rows
  cut by scan work (`_ivf.vote_parallel`: integer counts, the same votes whatever the thread count).

Cost per query: the centre search (``n_words`` x K distances), the probed lists (``probes / n_words`` of the
survey's descriptors) and the exact rerank of the shortlist (about ``shortlist + 5 expand_top`` frames), against
the bank's K x K distances for EVERY frame.
"""

from __future__ import annotations

import numpy as np

from ._bank import DescriptorBank
from ._hamming import to_words
import numba

from ._ivf import append_to_lists, nearest_centres, train_vocabulary, vote, vote_parallel
from ._types import Features

_SEED = 0x5EA51D  # the vocabulary's sample and initial centres: deterministic for a survey
_CHUNK = 256      # entries per chunk of the inverted file's pool
PARALLEL_SCAN = 1_000_000  # list entries (~5 ms of work) above which a query votes on every numba thread


def spread_best(votes: np.ndarray, size: int, spread: int = 1) -> np.ndarray:
    """``(<= size,)`` frames with the most ``votes (n,)``, best first, none within ``spread - 1`` frames of a better
    one (non-maximum suppression over acquisition time; ``spread = 1``: the plain top ``size``)."""
    order = np.argsort(-votes, kind="stable")
    if spread <= 1:
        return order[:size]
    free = np.ones(len(votes), bool)
    out = []
    for f in order:
        if free[f]:
            out.append(f)
            if len(out) == size:
                break
            free[max(f - spread + 1, 0): f + spread] = False
    return np.asarray(out, np.int64)


def _grown(a: np.ndarray, rows: int) -> np.ndarray:
    """``a`` with its first axis grown to ``rows`` (zeros after)."""
    out = np.zeros((rows, *a.shape[1:]), a.dtype)
    out[: len(a)] = a
    return out


class SimilarityIndex:
    """`DescriptorBank` counts on an inverted-file shortlist of frames (see the module docstring).

    ``exhaustive_below``: while the index holds fewer frames, `similarity` is the exhaustive bank's (exact for
    every frame; ``search.similarity_index = "auto"``). The bank itself is kept (the exact rerank needs it).
    """

    def __init__(self, initial_capacity: int = 64, *, n_words: int = 1024, probes: int = 8,
                 max_distance_frac: float = 0.25, shortlist: int = 60, expand_top: int = 20, expand_radius: int = 2,
                 recent: int = 10, train_frames: int = 100, train_iterations: int = 6, exhaustive_below: int = 0,
                 max_descriptors: int = 0, min_votes: int = 1, expand_by: str = "votes"):
        self.bank = DescriptorBank(initial_capacity)
        self.n_words, self.probes = int(n_words), int(probes)
        self.max_distance_frac = float(max_distance_frac)
        self.shortlist_size, self.expand_top, self.expand_radius = int(shortlist), int(expand_top), int(expand_radius)
        self.recent, self.train_frames, self.train_iterations = int(recent), max(int(train_frames), 1), int(train_iterations)
        self.exhaustive_below = int(exhaustive_below)
        self.max_descriptors = int(max_descriptors)  # > 0: only each frame's strongest this many enter the lists
        self.min_votes = max(int(min_votes), 1)      # a frame needs this many votes to be reranked on its own
        if expand_by not in ("votes", "counts"):
            raise ValueError(f"expand_by must be votes or counts, got {expand_by!r}")
        self.expand_by = expand_by                  # whose best the neighbours of: the votes' or the exact counts'
        self.centres: np.ndarray | None = None      # (L, W) uint64 once trained
        # the lists (`_ivf`'s chunk pool): chunks of _CHUNK entries, each list a chain of them
        self._pool_words: np.ndarray | None = None  # (P, W, _CHUNK) uint64 descriptor words (word-major)
        self._pool_owner: np.ndarray | None = None  # (P, _CHUNK) int32 frame of each entry
        self._n_pool = 0                            # chunks in use
        self._table: np.ndarray | None = None       # (L, T) int32 chunk ids of each list, in order
        self._fill: np.ndarray | None = None        # (L,) int64 entries per list

    def __len__(self) -> int:
        return len(self.bank)

    @property
    def capacity(self) -> int:
        return self.bank.capacity

    @property
    def trained(self) -> bool:
        return self.centres is not None

    def add(self, features: Features) -> int:
        """Append a frame (to the exact bank and, once trained, to the inverted file); returns its index."""
        k = self.bank.add(features)
        if self.bank.binary:
            if self.trained:
                self._append(k, self._indexed(to_words(np.asarray(features.descriptors))))
            elif len(self.bank) >= self.train_frames:
                self._train()
        return k

    def _indexed(self, words: np.ndarray) -> np.ndarray:
        """The rows of a frame's ``words (K, W)`` the inverted file holds and votes with: its strongest
        ``max_descriptors`` (features come strongest first), all when 0."""
        return words[: self.max_descriptors] if self.max_descriptors > 0 else words

    def _frame_words(self, f: int) -> np.ndarray:
        return self._indexed(self.bank._bank[f, : self.bank._counts[f]])

    def _train(self) -> None:
        x = np.concatenate([self._frame_words(f) for f in range(len(self.bank))])
        x = np.ascontiguousarray(x)
        self.centres = train_vocabulary(x, self.n_words, self.train_iterations, _SEED)
        L, W = self.centres.shape
        chunks = 2 * (len(x) // _CHUNK + L)  # room for the training frames twice over
        self._pool_words = np.zeros((chunks, W, _CHUNK), np.uint64)
        self._pool_owner = np.zeros((chunks, _CHUNK), np.int32)
        self._n_pool = 0
        self._table = np.zeros((L, 8), np.int32)
        self._fill = np.zeros(L, np.int64)
        for f in range(len(self.bank)):
            self._append(f, self._frame_words(f))

    def _append(self, f: int, words: np.ndarray) -> None:
        words = np.ascontiguousarray(words)
        if len(words) == 0:
            return
        assign = nearest_centres(words, self.centres, 1)[:, 0]
        while True:
            n = append_to_lists(words, f, assign, self._pool_words, self._pool_owner, self._n_pool, self._table,
                                self._fill)
            if n >= 0:
                self._n_pool = n
                return
            # full: double the pool (entries) or the chunk table (the longest list), amortised O(1) per entry
            P, T = len(self._pool_words), self._table.shape[1]
            if self._n_pool + len(words) > P:  # (a frame opens at most one chunk per descriptor)
                self._pool_words = _grown(self._pool_words, 2 * P)
                self._pool_owner = _grown(self._pool_owner, 2 * P)
            longest = int(self._fill.max(initial=0)) + len(words)
            if -(-longest // _CHUNK) > T:
                self._table = _grown(self._table.T, 2 * T).T.copy()

    def _votes(self, features: Features) -> np.ndarray:
        """``(n_frames,)`` int64 votes of the inverted file for the query ``features`` (see the module docstring)."""
        n = len(self.bank)
        q = np.ascontiguousarray(self._indexed(to_words(np.asarray(features.descriptors))))
        probes = nearest_centres(q, self.centres, min(self.probes, len(self.centres)))
        max_d = int(self.max_distance_frac * 64 * q.shape[1])
        lists = (self._pool_words, self._pool_owner, self._table, self._fill)
        threads = numba.get_num_threads()
        if threads > 1 and self._fill[probes].sum() > PARALLEL_SCAN:
            return vote_parallel(q, probes, *lists, n, max_d, threads)
        return vote(q, probes, *lists, n, max_d)

    def _neighbours(self, frames: np.ndarray) -> np.ndarray:
        """The acquisition neighbours (``expand_radius`` either side) of ``frames``, in range."""
        n = len(self.bank)
        near = (frames[:, None] + np.arange(-self.expand_radius, self.expand_radius + 1)[None]).ravel()
        return near[(near >= 0) & (near < n)]

    def _ranked(self, features: Features, ratio: float | None,
                spread: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
        """The shortlist ``(S,)`` int64 sorted and, with ``expand_by = "counts"``, its exact counts ``(S,)``."""
        n = len(self.bank)
        if len(features.descriptors) == 0:
            return np.zeros(0, np.int64), None
        if not self.trained or n < self.exhaustive_below:
            return np.arange(n, dtype=np.int64), None
        votes = self._votes(features)
        best = spread_best(votes, self.shortlist_size, spread)
        best = best[votes[best] >= self.min_votes]
        recent = np.arange(max(n - self.recent, 0), n)
        if self.expand_by == "votes":
            out = np.unique(np.concatenate([best, self._neighbours(best[: self.expand_top]), recent]))
            return out.astype(np.int64), None
        if ratio is None:
            raise ValueError('expand_by = "counts" ranks by exact counts: pass the ratio')
        # the neighbours of the best by EXACT count, not by votes: counted in a second pass
        first = np.unique(np.concatenate([best, recent])).astype(np.int64)
        c1 = self.bank.similarity_of(features, ratio, first)
        rank = np.argsort(-c1, kind="stable")[: self.expand_top]
        near = np.setdiff1d(self._neighbours(first[rank][c1[rank] > 0]), first)
        c2 = self.bank.similarity_of(features, ratio, near.astype(np.int64))
        frames = np.concatenate([first, near]).astype(np.int64)
        counts = np.concatenate([c1, c2])
        order = np.argsort(frames, kind="stable")
        return frames[order], counts[order]

    def shortlist(self, features: Features, ratio: float | None = None, spread: int = 1) -> np.ndarray:
        """``(S,)`` int64 sorted frame indices whose exact counts `similarity` computes (all frames before the
        vocabulary exists or below ``exhaustive_below``; none for a frame without descriptors). ``ratio``: needed
        with ``expand_by = "counts"`` (the expansion follows the exact counts). ``spread``: see `similarity`."""
        return self._ranked(features, ratio, spread)[0]

    def similarity(self, features: Features, ratio: float, spread: int = 1) -> np.ndarray:
        """``(n_frames,) int64``: exact ratio-test counts on the shortlist, 0 elsewhere. ``spread > 1``: the vote
        shortlist takes the best frame of each stretch of ``spread`` frames (`spread_best`), so near-duplicate
        video frames do not fill it (`gapmap._reach`)."""
        n = len(self.bank)
        if not self.trained or n < self.exhaustive_below:
            return self.bank.similarity(features, ratio)
        out = np.zeros(n, np.int64)
        if len(features.descriptors) == 0:
            return out
        short, counts = self._ranked(features, ratio, spread)
        out[short] = self.bank.similarity_of(features, ratio, short) if counts is None else counts
        return out

    def memory_bytes(self) -> int:
        """Bytes held by the inverted file (not counting the exact bank, which the exhaustive search holds too)."""
        return sum(a.nbytes for a in (self.centres, self._pool_words, self._pool_owner, self._table, self._fill)
                   if a is not None)


def make_similarity_index(cfg: dict, initial_capacity: int = 64) -> DescriptorBank | SimilarityIndex:
    """The visual-similarity store the ``[search]`` settings ask for: ``similarity_index = "exhaustive"`` -> a
    `DescriptorBank`; ``"ivf"`` -> a `SimilarityIndex`; ``"auto"`` -> a `SimilarityIndex` that stays exhaustive
    below ``index_exhaustive_below`` frames. ``cfg``: the whole config (`gapmap._config.load_config`)."""
    from .._schema import check

    s = cfg["search"]
    kind = check("search.similarity_index", s["similarity_index"])
    if kind == "exhaustive":
        return DescriptorBank(initial_capacity)
    return SimilarityIndex(initial_capacity, **index_settings(cfg),
                           exhaustive_below=s["index_exhaustive_below"] if kind == "auto" else 0)


def index_settings(cfg: dict) -> dict:
    """The `SimilarityIndex` keyword arguments of the ``[search]`` settings (all but ``exhaustive_below``, which
    only ``similarity_index = "auto"`` sets)."""
    s = cfg["search"]
    return dict(n_words=s["index_words"], probes=s["index_probes"], max_distance_frac=s["index_max_distance_frac"],
                shortlist=s["index_shortlist"], expand_top=s["index_expand_top"],
                expand_radius=s["index_expand_radius"], recent=s["index_recent"], train_frames=s["index_train_frames"],
                max_descriptors=s["index_max_descriptors"], min_votes=s["index_min_votes"],
                expand_by=s["index_expand_by"])
