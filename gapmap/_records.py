"""The records every mapping method returns: pair rows (``pairs.csv``), per-frame reports, the map result."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np


class PairRow(NamedTuple):
    """One row of ``pairs.csv`` (INTERFACE.md): a matching attempt or a virtual link."""

    i: int
    j: int
    kind: str      # "consecutive" | "loop" | "virtual"
    status: str    # "matched" | "failed" (a virtual link is "failed": it stands in for a failed match)
    inliers: int


@dataclass
class FrameReport:
    """What `OnlineMapper.add_frame` did with one frame."""

    index: int
    name: str
    consecutive: str            # "first" | "matched" | "failed"
    overlap: float              # with the previous frame (0 when the match failed)
    candidates: int             # after the similarity (+ spatial) search
    attempted: int              # non-consecutive pairs matched (<= subset_size)
    loops_matched: int
    flag: int                   # the paper's Flag after this frame
    corrected: bool
    latency_s: float
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class MapResult:
    """Everything the outputs are written from (the mapper's and the baselines' common result).

    names ``[N]``; params ``(N, 4)`` ``H_i``; std ``(N, 4)`` or None; marginals ``(N, 4, 4)`` or None;
    components ``(N,)`` int; pairs ``[PairRow]``; image_size ``(w, h)``; report dict (counts, timings).
    """

    names: list[str]
    params: np.ndarray
    std: np.ndarray | None
    marginals: np.ndarray | None
    components: np.ndarray
    pairs: list[PairRow]
    image_size: tuple[int, int]
    report: dict


def percentiles_ms(latencies_s: list[float]) -> dict[str, float]:
    """``{"median", "p95", "p99", "max", "mean"}`` in ms of per-frame latencies in s (``{}`` when none)."""
    if not latencies_s:
        return {}
    a = np.asarray(latencies_s) * 1e3
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "mean": float(a.mean())}
