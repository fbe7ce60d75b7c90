"""``aga`` (all-against-all, the paper's reference trajectory): every frame pair ``i < j`` matched with the same
front-end as the online mapper (spread over worker processes), no prefilter; then the global alignment."""

from __future__ import annotations

from .._cache import CachedFrontEnd, FrameFeatures
from .._config import Config
from ..evaluation import CORRESPONDENCES
from ._bridge import bridge_pieces
from ._method import Baseline
from ._pairs import PairSet, all_pairs
from ._survey import batch_settings, map_survey
from ._workers import match_pairs


def aga_pairs(frontend: CachedFrontEnd, frames: list[FrameFeatures], workers: int, chunk: int,
              cfg: Config | None = None) -> PairSet:
    """All-against-all: every pair ``i < j`` matched; then, with the loop path on (``loop.second_chance``), the
    failed pairs between pieces get its second chance (`bridge_pieces`), as the online mapper gives them."""
    pairs = all_pairs(len(frames))
    ps = PairSet.empty().extend(pairs, match_pairs(frontend, frames, pairs, workers, chunk))
    if frontend.loop_cfg is not None and cfg is not None:
        ps = bridge_pieces(frontend, frames, ps, cfg)
    return ps


def _search(frontend, frames, cfg, workers, chunk):
    return aga_pairs(frontend, frames, workers, chunk, cfg), None, 0.0, {}


AGA = Baseline("aga", "all-against-all matching + global symmetric-transfer minimisation (the reference)",
               lambda frames, cfg, frontend, workers: map_survey("aga", _search, frames, cfg, frontend, workers),
               check=batch_settings, files=(CORRESPONDENCES,))
