"""``offline`` (the paper's ref. [7], a similarity-matrix topology estimator): the visual-similarity matrix of all
frames first (`similarity_matrix`, the paper's Fig. 6), then matching guided by it:

1. a spanning tree grown Kruskal-style over the similarity graph: pairs tried in decreasing similarity and only
   between frames not yet joined, a failed pair dropped from the graph (a maximum-similarity spanning tree of
   the pairs that match);
2. the trajectory chained through that tree and minimised (`global_alignment`);
3. every pair the current trajectory predicts to overlap is tried, in decreasing similarity, and the trajectory
   minimised again (``offline.refine_rounds`` times).

Our reading of [7]: its EKF-based ranking of candidate pairs is replaced by the similarity ranking plus
predicted overlap; the final minimisation is the same as AGA's.
"""

from __future__ import annotations

import time

import jax.numpy as jnp
import numpy as np

from .._cache import CachedFrontEnd, FrameFeatures
from .._config import Config
from ..estimator import LinkGraph
from ..evaluation import CORRESPONDENCES
from ..geometry import overlap_fraction, relative
from ._alignment import global_alignment
from ._method import Baseline
from ._pairs import PairSet, all_pairs
from ._similarity import similarity_matrix
from ._survey import batch_settings, map_survey
from ._workers import match_pairs


def _predicted_overlap(params: np.ndarray, pairs: np.ndarray, width: float, height: float, grid: int,
                       block: int = 65536) -> np.ndarray:
    """``(M,)`` fraction of frame j inside frame i predicted by the trajectory ``params (N, 4)``."""
    out = np.zeros(len(pairs))
    P = jnp.asarray(params)
    for s in range(0, len(pairs), block):
        pr = pairs[s:s + block]
        out[s:s + len(pr)] = np.asarray(overlap_fraction(relative(P[pr[:, 0]], P[pr[:, 1]]), width, height, grid))
    return out


def offline_pairs(frontend: CachedFrontEnd, frames: list[FrameFeatures], S: np.ndarray, cfg: Config,
                  workers: int, chunk: int) -> tuple[PairSet, dict]:
    """The similarity-matrix method's matching (see the module docstring); returns the attempts and stats."""
    o = cfg["offline"]
    n = len(frames)
    w, h = frames[0].features.image_size
    min_sim = int(o["similarity_min_matches"])
    grid = int(cfg["search"]["overlap_grid"])
    done: set[tuple[int, int]] = set()
    ps = PairSet.empty()

    # (1) Kruskal over the similarity graph: the best remaining pair between two unjoined parts is tried
    cand = all_pairs(n)
    sims = S[cand[:, 0], cand[:, 1]]
    keep = sims >= min_sim
    cand, sims = cand[keep], sims[keep]
    order = np.argsort(-sims, kind="stable")
    graph = LinkGraph()

    joined = 1
    tree_attempts = 0
    for m in order:
        if joined == n:
            break
        a, b = int(cand[m, 0]), int(cand[m, 1])
        if graph.connected(a, b):
            continue
        r = frontend.match(frames[a], frames[b])
        if not r.success and frontend.loop_cfg is not None:
            r = frontend.match_strong(frames[a], frames[b])  # a pair between two parts: the loop path's chance
        tree_attempts += 1
        done.add((a, b))
        ps = ps.extend(np.array([[a, b]]), [r])
        if r.success:
            graph.add_link(a, b)
            joined += 1

    # (2)-(3) align, then every pair the trajectory predicts to overlap, best similarity first
    rounds = []
    for _ in range(int(o["refine_rounds"])):
        ok = ps.success
        al = global_alignment(n, ps.pairs[ok], ps.params[ok], w, h, cfg, ps.inliers[ok], covariance=False)
        todo = all_pairs(n)
        todo = todo[[(int(a), int(b)) not in done for a, b in todo]] if done else todo
        pred = _predicted_overlap(al.params, todo, w, h, grid)
        todo = todo[pred >= float(o["min_predicted_overlap"])]
        todo = todo[np.argsort(-S[todo[:, 0], todo[:, 1]], kind="stable")]
        done.update((int(a), int(b)) for a, b in todo)
        res = match_pairs(frontend, frames, todo, workers, chunk)
        ps = ps.extend(todo, res)
        rounds.append({"attempted": int(len(todo)), "matched": int(sum(r.success for r in res))})
        if len(todo) == 0:
            break
    return ps, {"tree_attempts": tree_attempts, "tree_edges": joined - 1, "rounds": rounds}


def _search(frontend, frames, cfg, workers, chunk):
    t = time.perf_counter()
    S = similarity_matrix(frames, float(cfg["matching"]["ratio"]))
    t_sim = time.perf_counter() - t
    ps, stats = offline_pairs(frontend, frames, S, cfg, workers, chunk)
    return ps, S, t_sim, stats


OFFLINE = Baseline("offline", "similarity-matrix topology estimation (paper ref. [7]) + the same minimisation",
                   lambda frames, cfg, frontend, workers: map_survey("offline", _search, frames, cfg, frontend,
                                                                     workers),
                   check=batch_settings, files=(CORRESPONDENCES, "similarity.npy", "similarity.png"))
