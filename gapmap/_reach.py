"""Loop candidates that reach past a frame's near-duplicate neighbours (video, dense stills).

At 30 fps consecutive frames overlap ~98.5 %: the frames most visually similar to frame k are the dozens just
before it, already linked to it through a short chain of consecutive links. Ranked by similarity alone they fill
every candidate slot (``search.similarity_max_candidates``), so a frame of another piece of the map, or of another
track of the same piece, seen at 30 % side overlap, is never attempted and the map stays in pieces.

The neighbour span ``r`` (`neighbour_span`): how many frames the camera takes, at its recent consecutive motion,
to leave ``1 - search.neighbour_overlap`` of the frame behind (1.5 % of the frame a frame and 0.7: 20 frames; a
still survey at 30-70 % consecutive overlap: 1, nothing changes). Then (`reaching_candidates`), best similarity
first:

- frames within ``r`` of frame k and joined to it through real links are its near-duplicate neighbours: skipped
  (their link adds nothing the chain does not know);
- a frame within ``r`` of a frame already taken and joined to it is a near duplicate of that one: suppressed
  (non-maximum suppression over time, within a piece: a frame of another piece is never suppressed by one of
  this piece, whatever their times);

so the slots go to the best frame of each distinct place: other pieces and other tracks. The inverted-file
shortlist (`features.SimilarityIndex`, ``spread``) applies the same suppression to its vote shortlist, so such
frames get their exact counts in the first place.
"""

from __future__ import annotations

import numpy as np

_LINKS_SCANNED = 400   # the most recent real links read for the consecutive motion
_STEPS = 15            # consecutive links the median motion is taken over
MAX_SPAN = 10_000


def neighbour_span(m) -> int:
    """``r >= 1``: frames over which the consecutive chain keeps frame k overlapping its predecessors by more than
    ``search.neighbour_overlap``, from the median centre motion (fraction of the frame, along its dominant
    axis) of the last consecutive links. 1 (off) before any consecutive link, or with the setting at 0."""
    keep = float(m.cfg["search"]["neighbour_overlap"])
    if keep <= 0.0 or m.image_size is None:
        return 1
    w, h = (float(v) for v in m.image_size)
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    steps = []
    for link in m._links[: -_LINKS_SCANNED - 1: -1]:
        if link.j != link.i + 1:
            continue
        s, t, tx, ty = link.z
        d = s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]) @ c + (tx, ty) - c
        steps.append(max(abs(d[0]) / w, abs(d[1]) / h))
        if len(steps) == _STEPS:
            break
    if not steps:
        return 1
    step = float(np.median(steps))
    if step <= 0.0:
        return MAX_SPAN
    return int(np.clip(np.floor((1.0 - keep) / step), 1, MAX_SPAN))


def frame_similarity(m, features, ratio: float, span: int) -> np.ndarray:
    """``(n_frames,)`` the visual-similarity counts of ``features`` against the map's frames; an inverted-file
    index shortlists with the time suppression ``span`` (an exhaustive bank counts every frame anyway)."""
    from .features import SimilarityIndex

    if isinstance(m.bank, SimilarityIndex):
        return m.bank.similarity(features, ratio, spread=span)
    return m.bank.similarity(features, ratio)


def reaching_candidates(m, k: int, sims: np.ndarray, span: int) -> list[int]:
    """The visually similar earlier frames of frame k, best first (`gapmap._loop.similar_frames`'s rule: at most
    ``similarity_max_candidates`` of frames ``0 .. k-2`` with ``>= similarity_min_matches`` counts), past the
    near-duplicates (module docstring). ``span = 1``: exactly `similar_frames`."""
    p = m.params
    sims = np.asarray(sims)[:k].copy()
    sims[k - 1] = -1
    order = np.argsort(-sims, kind="stable")
    graph = m.graph
    chosen: list[int] = []
    for c in order:
        c = int(c)
        if len(chosen) == p.max_candidates or sims[c] < p.min_matches:
            break
        if span > 1:
            if k - c <= span and graph.connected(c, k):
                continue  # frame k's own near-duplicate neighbour
            if any(abs(c - q) < span and graph.connected(c, q) for q in chosen):
                continue  # a near duplicate of a better candidate of its piece
        chosen.append(c)
    return chosen
