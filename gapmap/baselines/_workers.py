"""Matching many pairs, spread over worker processes (spawned: jax does not survive a fork)."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os

import numpy as np

from .._cache import CachedFrontEnd, FrameFeatures, MatchCache
from .._config import Config
from ..features import PairResult

_WORKER: dict = {}


def _worker_init(cfg: Config, cache_dir: str | None, seed: int, frames: list[FrameFeatures]) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core per worker: the pool is the parallelism
    cache = MatchCache(cache_dir) if cache_dir else None
    _WORKER["fe"] = CachedFrontEnd(cfg, cache, seed=seed)
    _WORKER["frames"] = frames


def _worker_match(chunk: np.ndarray) -> list[PairResult]:
    fe, frames = _WORKER["fe"], _WORKER["frames"]
    return [fe.match(frames[int(i)], frames[int(j)]) for i, j in chunk]


def match_pairs(frontend: CachedFrontEnd, frames: list[FrameFeatures], pairs: np.ndarray, workers: int = 2,
                chunk: int = 256, pool: cf.Executor | None = None) -> list[PairResult]:
    """`PairResult` of every pair ``(i, j)`` of ``pairs (M, 2)`` (``params = iHj``), in order.

    ``workers > 1`` spreads chunks of ``chunk`` pairs over that many processes, each with its own connection to
    the same match cache; results are identical to the serial path (every pair has its own MSAC seed).
    ``pool``: an executor from `matching_pool` to reuse (no start-up cost).
    """
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return []
    if pool is None and (workers <= 1 or len(pairs) < 2 * chunk):
        return [frontend.match(frames[int(i)], frames[int(j)]) for i, j in pairs]
    chunks = [pairs[s:s + chunk] for s in range(0, len(pairs), chunk)]
    own = pool is None
    pool = pool or matching_pool(frontend, frames, workers)
    try:
        out: list[PairResult] = []
        for res in pool.map(_worker_match, chunks):
            out.extend(res)
        return out
    finally:
        if own:
            pool.shutdown()


def matching_pool(frontend: CachedFrontEnd, frames: list[FrameFeatures], workers: int) -> cf.ProcessPoolExecutor:
    """A process pool whose workers hold ``frames`` and a front-end like ``frontend`` (same cache, same seed)."""
    cache_dir = None if frontend.cache is None else str(frontend.cache.directory)
    return cf.ProcessPoolExecutor(max_workers=max(1, int(workers)), mp_context=mp.get_context("spawn"),
                                  initializer=_worker_init,
                                  initargs=(frontend.cfg, cache_dir, frontend.seed, list(frames)))
