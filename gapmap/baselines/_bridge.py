"""The loop path's second chance for the failed pairs of a whole-survey method that would join two pieces."""

from __future__ import annotations

import numpy as np

from .._cache import CachedFrontEnd, FrameFeatures
from .._config import Config
from ..estimator import LinkGraph
from ._pairs import PairSet
from ._similarity import similarity_matrix


def bridge_pieces(frontend: CachedFrontEnd, frames: list[FrameFeatures], ps: PairSet, cfg: Config) -> PairSet:
    """The loop path's second chance for the failed pairs of ``ps`` that join two pieces of its matched pairs,
    most visually similar first (`similarity_matrix`, ``search.similarity_ratio``; pairs below
    ``search.similarity_min_matches`` are not tried), never with a frame nothing matched; a pair whose frames a
    bridge found meanwhile has joined is skipped. Successes replace the failures in place."""
    n = len(frames)
    graph = LinkGraph()
    degree = np.zeros(n, np.int64)
    for a, b in ps.matched:
        graph.add_link(int(a), int(b))
        degree[a] += 1
        degree[b] += 1
    failed = np.flatnonzero(~ps.success)
    cross = [m for m in failed if not graph.connected(ps.pairs[m, 0], ps.pairs[m, 1])
             and degree[ps.pairs[m, 0]] > 0 and degree[ps.pairs[m, 1]] > 0]
    if not cross:
        return ps
    S = similarity_matrix(frames, float(cfg["search"]["similarity_ratio"]))
    sims = np.array([S[ps.pairs[m, 0], ps.pairs[m, 1]] for m in cross])
    order = np.argsort(-sims, kind="stable")
    out = PairSet(ps.pairs, ps.success.copy(), ps.params.copy(), ps.inliers.copy(), list(ps.points_i),
                  list(ps.points_j))
    for o in order:
        if sims[o] < int(cfg["search"]["similarity_min_matches"]):
            break
        m = cross[o]
        a, b = int(ps.pairs[m, 0]), int(ps.pairs[m, 1])
        if graph.connected(a, b):
            continue
        r = frontend.match_strong(frames[a], frames[b])
        if r.success:
            graph.add_link(a, b)
            out.success[m], out.params[m], out.inliers[m] = True, r.params, r.inliers
            out.points_i[m] = np.asarray(r.points_i, np.float64).reshape(-1, 2)
            out.points_j[m] = np.asarray(r.points_j, np.float64).reshape(-1, 2)
    return out
