"""The `MapResult` and report of a comparison method (what ``gapmap run``'s writers take)."""

from __future__ import annotations

import numpy as np

from .._cache import FrameFeatures
from .._records import MapResult, PairRow
from ._alignment import Alignment
from ._pairs import PairSet


def empty_report(frames: int = 0) -> dict:
    """The INTERFACE.md report counts, zeroed."""
    return {"frames": frames, "successfully_matched_pairs": 0, "unsuccessful_attempts": 0,
            "virtual_links_added": 0, "virtual_links_removed": 0, "corrections": 0, "runtime_s": 0.0}


def map_result(method: str, frames: list[FrameFeatures], size: tuple[int, int], ps: PairSet, al: Alignment,
               report: dict) -> MapResult:
    """The `MapResult` of a whole-survey method: its attempts ``ps`` and the alignment ``al`` of its matches."""
    n = len(frames)
    rows = [PairRow(int(a), int(b), "consecutive" if b == a + 1 else "loop", "matched" if ok else "failed",
                    int(k)) for (a, b), ok, k in zip(ps.pairs, ps.success, ps.inliers)]
    marg = std = None
    if al.cov is not None and np.all(np.isfinite(al.cov)):
        idx = 4 * np.arange(n)[:, None] + np.arange(4)
        marg = al.cov[idx[:, :, None], idx[:, None, :]]
        std = np.sqrt(np.maximum(np.diagonal(marg, axis1=1, axis2=2), 0.0))
    sizes = np.bincount(al.components).tolist()
    rep = {"method": method, "frames": n, "successfully_matched_pairs": int(ps.success.sum()),
           "unsuccessful_attempts": int((~ps.success).sum()), "virtual_links_added": 0,
           "virtual_links_removed": 0, "corrections": 1, **report, "components": len(sizes),
           "component_sizes": sizes, "connected": len(sizes) <= 1, "image_size": list(size),
           "correction": {"cost": al.cost, "initial_cost": al.initial_cost, "steps": al.steps,
                          "converged": al.converged, "fixed": al.roots}}
    return MapResult([f.name for f in frames], al.params, std, marg, al.components, rows, tuple(size), rep)
