"""Descriptor bank for the visual-similarity search: per-frame 2-NN ratio-test match counts.

For a query frame, the count for bank frame f is the number of query descriptors whose nearest and
second-nearest neighbours AMONG FRAME f's DESCRIPTORS pass the ratio test (what a pairwise BFMatcher
knnMatch k=2 + ratio test gives). One global knn over the concatenated bank is a different, wrong
quantity (its second neighbour comes from another frame).

Storage: ``(capacity, K_max, D)`` padded descriptors plus per-frame counts; capacity doubles when full.
Binary descriptors are zero-padded to a multiple of 8 bytes and viewed as uint64 words (zero padding XORs
to zero, distances unchanged); a fused XOR-popcount kernel (numba, parallel over frames) keeps the top
two distances per query without materialising the distance matrix. Float descriptors (SIFT) use
chunked float32 matmuls for squared L2 distances.
"""

from __future__ import annotations

import numpy as np

from ._hamming import _hamming_ratio_counts, _hamming_ratio_counts_of, to_words
from ._matching import ratio_test
from ._types import Features


class DescriptorBank:
    """Descriptors of every frame added so far; `similarity` counts ratio-test matches per frame.

    ``add(features) -> frame index``; ``similarity(features, ratio) -> (n_frames,) int64``.
    All frames must share the descriptor kind (binary or float) and width.
    """

    def __init__(self, initial_capacity: int = 64, frame_chunk: int = 64):
        self._cap0 = max(int(initial_capacity), 1)
        self._chunk = max(int(frame_chunk), 1)
        self._bank: np.ndarray | None = None      # (C, K_max, W) uint64 or (C, K_max, D) float32
        self._sqnorm: np.ndarray | None = None    # (C, K_max) float32 (float banks)
        self._counts = np.zeros(0, np.int64)
        self._n = 0
        self.binary: bool | None = None
        self.width: int | None = None             # descriptor width D (bytes or floats)

    def __len__(self) -> int:
        return self._n

    @property
    def capacity(self) -> int:
        return 0 if self._bank is None else self._bank.shape[0]

    _words = staticmethod(to_words)

    def _check(self, f: Features) -> None:
        d = f.descriptors
        if self.binary is not None and (bool(f.binary) != self.binary or d.shape[1] != self.width):
            raise ValueError(f"descriptor kind/width {f.binary}/{d.shape[1]} differs from the bank's "
                             f"{self.binary}/{self.width}")

    def add(self, features: Features) -> int:
        """Append a frame's descriptors; returns its index in the bank."""
        d = np.asarray(features.descriptors)
        if self.binary is None:
            self.binary, self.width = bool(features.binary), int(d.shape[1])
        self._check(features)
        rows = self._words(d) if self.binary else np.asarray(d, np.float32)
        k = rows.shape[0]
        if self._bank is None:
            self._bank = np.zeros((self._cap0, max(k, 1), rows.shape[1]), rows.dtype)
            self._sqnorm = None if self.binary else np.zeros((self._cap0, max(k, 1)), np.float32)
            self._counts = np.zeros(self._cap0, np.int64)
        C, K, _ = self._bank.shape
        if self._n == C or k > K:  # grow geometrically (frames) / to the new widest frame (descriptors)
            C2, K2 = (2 * C if self._n == C else C), max(K, k)
            bank = np.zeros((C2, K2, self._bank.shape[2]), self._bank.dtype)
            bank[:C, :K] = self._bank
            counts = np.zeros(C2, np.int64)
            counts[:C] = self._counts
            if not self.binary:
                sq = np.zeros((C2, K2), np.float32)
                sq[:C, :K] = self._sqnorm
                self._sqnorm = sq
            self._bank, self._counts = bank, counts
        self._bank[self._n, :k] = rows
        self._bank[self._n, k:] = 0
        if not self.binary:
            self._sqnorm[self._n, :k] = np.einsum("kd,kd->k", rows, rows)
        self._counts[self._n] = k
        self._n += 1
        return self._n - 1

    def similarity(self, features: Features, ratio: float) -> np.ndarray:
        """``(n_frames,) int64``: ratio-test matches of ``features`` against each frame in the bank."""
        if self._n == 0 or len(features.descriptors) == 0:
            return np.zeros(self._n, np.int64)
        self._check(features)
        if self.binary:
            q = np.ascontiguousarray(self._words(np.asarray(features.descriptors)).T)
            return _hamming_ratio_counts(q, self._bank, self._counts, self._n, float(ratio))
        return self._float_counts(np.asarray(features.descriptors, np.float32), float(ratio))

    def similarity_of(self, features: Features, ratio: float, frames: np.ndarray) -> np.ndarray:
        """``(len(frames),) int64``: `similarity` for the bank frames ``frames`` only (same counts, cost ~ len(frames))."""
        frames = np.asarray(frames, np.int64)
        if self._n == 0 or len(features.descriptors) == 0 or len(frames) == 0:
            return np.zeros(len(frames), np.int64)
        self._check(features)
        if self.binary:
            q = np.ascontiguousarray(self._words(np.asarray(features.descriptors)).T)
            return _hamming_ratio_counts_of(q, self._bank, self._counts, frames, float(ratio))
        return self.similarity(features, ratio)[frames]

    def _float_counts(self, q: np.ndarray, ratio: float) -> np.ndarray:
        out = np.zeros(self._n, np.int64)
        qn = np.einsum("qd,qd->q", q, q)
        K = self._bank.shape[1]
        pad = np.arange(K)[None, :] >= self._counts[:, None]        # (C, K)
        D = self._bank.shape[2]
        for s in range(0, self._n, self._chunk):
            e = min(s + self._chunk, self._n)
            # one contiguous SGEMM per chunk (batched matmul on transposed views fell off BLAS: 15 s at 1000)
            dot = (self._bank[s:e].reshape(-1, D) @ q.T).reshape(e - s, K, -1)                  # (F, K, Q)
            d2 = self._sqnorm[s:e, :, None] + qn[None, None, :] - 2.0 * dot
            d2 = np.where(pad[s:e, :, None], np.inf, np.maximum(d2, 0.0))
            if K < 2:
                continue
            top = np.partition(d2, 1, axis=1)[:, :2, :]                                         # (F, 2, Q)
            ok = ratio_test(np.sqrt(top[:, 0]), np.sqrt(top[:, 1]), ratio) & np.isfinite(top[:, 1])
            out[s:e] = ok.sum(axis=1)
        return out
