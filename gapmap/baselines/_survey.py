"""The frame of the whole-survey methods (AGA, the similarity-matrix method): features of every frame first,
then the method's pairs, then one global alignment (`global_alignment`) of the matched ones."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from .._cache import CachedFrontEnd, FrameFeatures
from .._config import Config
from .._errors import InputError
from .._schema import check
from ._alignment import global_alignment
from ._method import Outcome
from ._pairs import PairSet
from ._report import map_result

# (frontend, frames, cfg, workers, chunk) -> (attempts, similarity matrix or None, similarity_s, stats)
PairSearch = Callable[[CachedFrontEnd, list, Config, int, int], tuple[PairSet, "np.ndarray | None", float, dict]]


def extract_frames(source, frontend: CachedFrontEnd) -> tuple[list[FrameFeatures], tuple[int, int], list]:
    """Features of every frame of a `FrameSource` (or any iterable of ``(index, name, image)``), in order:
    ``(frames, image_size (w, h), rejected [(name, reason)])`` (a frame whose size differs or whose features
    fail; the source's own ``skipped`` are not repeated)."""
    frames: list[FrameFeatures] = []
    size = None
    own: list = []
    for fr in source:
        img = np.asarray(fr.image)
        s = (int(img.shape[1]), int(img.shape[0]))
        if size is not None and s != size:
            own.append((fr.name, f"size {s[0]}x{s[1]} differs from {size[0]}x{size[1]}"))
            continue
        try:
            frames.append(frontend.features(fr.name, img))
        except InputError as e:
            own.append((fr.name, str(e)))
            continue
        size = s
    if len(frames) < 2:
        raise InputError(f"need at least 2 readable frames, got {len(frames)}")
    return frames, size, own


def batch_settings(cfg: Config, workers: int | None) -> tuple[int, int]:
    """``(workers, chunk_pairs)`` of the ``[offline]`` section (``workers`` overrides ``offline.workers``)."""
    o = cfg["offline"]
    w = int(o["workers"]) if workers is None else check("offline.workers", workers, "--workers (offline.workers)")
    return w, int(o["chunk_pairs"])


def map_survey(method: str, search: PairSearch, source, cfg: Config, frontend: CachedFrontEnd,
               workers: int | None) -> Outcome:
    """Run a whole-survey method whose pairs ``search`` finds. The report carries the run times (``extract_s``,
    ``similarity_s``, ``match_s``, ``alignment_s``, ``runtime_s``), the pool size and the cache counts."""
    workers, chunk = batch_settings(cfg, workers)
    t0 = time.perf_counter()
    frames, size, rejected = extract_frames(source, frontend)
    t_extract = time.perf_counter() - t0
    t = time.perf_counter()
    ps, S, t_sim, stats = search(frontend, frames, cfg, workers, chunk)
    t_match = time.perf_counter() - t - t_sim
    ok = ps.success
    al = global_alignment(len(frames), ps.pairs[ok], ps.params[ok], size[0], size[1], cfg, ps.inliers[ok])
    cache = frontend.cache
    report = {"runtime_s": time.perf_counter() - t0, "extract_s": t_extract, "similarity_s": t_sim,
              "match_s": t_match, "alignment_s": al.runtime_s, "workers": workers, "pairs_attempted": len(ps.pairs),
              "rejected_frames": [{"name": n, "reason": r} for n, r in rejected],
              **({"offline": stats} if stats else {}),
              "cache": None if cache is None else {"hits": cache.hits, "misses": cache.misses,
                                                    "dir": str(cache.directory)}}
    return Outcome(map_result(method, frames, size, ps, al, report), ps, S)
