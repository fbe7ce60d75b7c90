"""The loop search of frame k (the paper's step 9, `gapmap._mapper`): visual similarity, the candidates (visually
similar, inside the spatial gate), their mutual-information ranking, and their matches (the fast path, then the
prior-guided match within a piece, the loop path's second chance across pieces). Functions of the mapper ``m``.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from . import estimator as est
from ._mapper_steps import Observed, match, record_failure, record_match
from ._reach import frame_similarity, neighbour_span, reaching_candidates
from .features import predict_pair


def bank_view(f, max_descriptors: int):
    """The frame's strongest ``max_descriptors`` descriptors (all when 0; features are strongest first), what the
    visual similarity sees (``search.similarity_max_descriptors``): its cost is the product of the query's and
    each bank frame's descriptor counts."""
    if max_descriptors <= 0 or len(f) <= max_descriptors:
        return f
    m = max_descriptors
    return dataclasses.replace(f, keypoints=f.keypoints[:m], descriptors=f.descriptors[:m])


def similar_frames(sims: np.ndarray, k: int, max_candidates: int, min_matches: int) -> list[int]:
    """The visually similar earlier frames of frame k, best first: of ``sims (>= k,)`` (`DescriptorBank` counts),
    the best ``max_candidates`` among frames ``0 .. k-2`` (k-1 is the consecutive pair, attempted already) with at
    least ``min_matches`` matches."""
    sims = np.asarray(sims)[:k].copy()
    sims[k - 1] = -1
    order = np.argsort(-sims, kind="stable")
    return [int(c) for c in order[:max_candidates] if sims[c] >= min_matches]


def loop_step(m, k: int, ff, consecutive, overlap: float, tm: dict) -> tuple[list[Observed], int, int, list[int]]:
    """The non-consecutive overlapping pairs of frame k, searched when ``overlap`` is below the threshold.
    Returns the successful matches, how many candidates the search produced, how many were attempted
    (<= subset_size) and the candidates whose second chance was handed to the worker (``loop.defer_frames``;
    their outcome is integrated later, `Bridges.integrate`).

    While a bridge of frame k's own piece is in flight (a jump's first frame asked it; frame k is linked to
    that frame), the search waits for its outcome: the pieces, Flag and so the spatial gate and the
    prior-guided matches depend on it. Frame k's visual similarity (which does not) is kept, the rest runs
    when the bridge is integrated, as it would have run had the bridge been inline."""
    p = m.params
    if not (overlap < p.overlap_threshold and p.subset_size > 0 and k >= 2):
        return [], 0, 0, []
    t = time.perf_counter()
    sims = frame_similarity(m, bank_view(ff.features, p.max_descriptors), p.similarity_ratio, neighbour_span(m))
    tm["similarity"] += time.perf_counter() - t
    if m.bridges.wait(m.graph, k, sims, consecutive):
        return [], 0, 0, []
    return search_and_match(m, k, ff, sims, consecutive, tm)


def search_and_match(m, k: int, ff, sims: np.ndarray, consecutive,
                     tm: dict) -> tuple[list[Observed], int, int, list[int]]:
    """The candidates of frame k (`candidates`) and their matches: the fast path, then within a piece the
    prior-guided match, across pieces the loop path's second chance (inline, or asked of the worker unless
    a bridge of the piece is in flight: a late search then records the failure)."""
    p = m.params
    t = time.perf_counter()
    chosen, n_cand, priors = candidates(m, k, sims, consecutive)
    tm["search"] += time.perf_counter() - t
    t = time.perf_counter()
    loops, second, asked = [], 0, []
    for c in chosen:
        r = match(m, c, k, ff)
        if not r.success and c in priors and m.graph.connected(c, k):
            # within a piece: the filter predicts the pair; match inside the prediction's gates
            r = match(m, c, k, ff, prior=predict_pair(*priors[c]))
            m.counts["prior_guided_attempts"] += 1
            m.counts["prior_guided_matched"] += int(r.success)
        if (not r.success and second < p.max_second and m._degree[c] > 0
                and not m.graph.connected(c, k)):
            # the loop path: a second chance, with stronger features, for a pair that would join two
            # pieces of the map (a bridge across a gap; within a piece the prior above serves).
            # Not to a frame nothing has matched (blurred, textureless): it is no bridge.
            if not p.defer:
                second += 1
                r = match(m, c, k, ff, strong=True)
                m.counts["second_chance_attempts"] += 1
                m.counts["second_chance_matched"] += int(r.success)
            elif (c, k) not in m.forbid_pairs and m.bridges.of_piece(m.graph, k) is None:
                second += 1  # off the critical path (gapmap._bridges)
                m.bridges.submit(c, k, m.frontend.match_strong, m.frames[c], ff)
                m.counts["second_chance_attempts"] += 1
                asked.append(c)
                continue  # its outcome is recorded when it is integrated
        if r.success:
            record_match(m, c, k, "loop", r)
            loops.append(Observed(c, k, r, "loop"))
        else:
            record_failure(m, c, k, "loop")
    tm["match_loops"] += time.perf_counter() - t
    return loops, n_cand, len(chosen), asked


def candidates(m, k: int, sims: np.ndarray, consecutive) -> tuple[list[int], int, dict]:
    """Frames to attempt with frame k (best first), how many candidates the search produced, and (when the
    spatial gate ran and ``loop.prior_guided``) the arguments of `predict_pair` per candidate.

    Visually similar frames (`similar_frames`); when Flag == 0 and the consecutive match succeeded, those inside
    the spatial gate around frame k-1 (`estimator.spatial_gate`); more than ``subset_size``: the top by mutual
    information with one shared R (one search program, `estimator.Backend.search`)."""
    p = m.params
    cand = reaching_candidates(m, k, sims, neighbour_span(m))  # past its near-duplicate neighbours
    if not cand:
        return [], 0, {}
    # the reference frame for the gate and the ranking: k-1 while frame k is not in the estimator yet
    ref = k - 1 if consecutive is not None else k
    gate = m.flag == 0 and consecutive is not None
    if not gate and len(cand) <= p.subset_size:
        return cand, len(cand), {}
    w, h = m.image_size
    sr = m.estimator.search(ref, cand, p.R_omi, float(w), float(h))
    mi = sr.mi
    priors = {}
    if gate and p.prior_guided:
        # the filter's prediction of each pair (c, k) through frame k-1 and the consecutive link
        z, R = np.asarray(consecutive.params, np.float64), 0.5 * (consecutive.cov + consecutive.cov.T)
        priors = {c: (sr.xi[i], sr.xk, sr.Pii[i], sr.Pik[i], sr.Pkk, z, R) for i, c in enumerate(cand)}
    if gate:
        ok = est.spatial_gate(sr.xi, sr.xk, np.asarray(consecutive.params, np.float64), sr.d2, float(w),
                              float(h), p.radius_frac, p.chi2)
        cand, mi = [c for c, o in zip(cand, ok) if o], mi[ok]
    if len(cand) > p.subset_size:
        order = np.argsort(-mi, kind="stable")
        return [cand[o] for o in order[: p.subset_size]], len(cand), priors
    return cand, len(cand), priors
