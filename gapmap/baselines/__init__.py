"""The paper's comparison methods (Elibol et al. 2016, Sec. 5.2), on the same front-end and match cache as the
online mapper, written like ``gapmap run`` writes its own outputs.

The registry `METHODS` lists every method (``gapmap baseline NAME``); `run_baseline` is the one driver (output
folder and files), `run_method` its in-memory core. One concept per module:

- `_iti.py` ``iti``: image-to-image, consecutive pairs only, the identity across gaps;
- `_aga.py` ``aga``: all-against-all matching (the reference trajectory);
- `_offline.py` ``offline``: the similarity-matrix topology estimator (paper ref. [7]);
- `_pairs.py` (`PairSet`, `all_pairs`), `_workers.py` (parallel matching: `match_pairs`, `matching_pool`),
  `_similarity.py` (the similarity matrix, paper Fig. 6), `_bridge.py` (the loop path's second chance between
  pieces), `_alignment.py` (Kruskal chain + global minimisation), `_survey.py` (the whole-survey methods'
  frame), `_report.py` (their `MapResult`), `_method.py` (`Baseline`, `Outcome`), `_driver.py`.
"""

from ._aga import AGA, aga_pairs
from ._alignment import Alignment, chain_trajectory, global_alignment
from ._bridge import bridge_pieces
from ._driver import get_method, run_baseline, run_method
from ._iti import ITI, run_iti
from ._method import Baseline, Outcome
from ._offline import OFFLINE, offline_pairs
from ._pairs import PairSet, all_pairs
from ._report import empty_report, map_result
from ._similarity import plot_similarity_matrix, similarity_matrix
from ._survey import batch_settings, extract_frames
from ._workers import match_pairs, matching_pool

METHODS: dict[str, Baseline] = {m.name: m for m in (ITI, AGA, OFFLINE)}
"""Every comparison method, by its command name (``gapmap baseline NAME``)."""

__all__ = [
    "AGA", "Alignment", "Baseline", "ITI", "METHODS", "OFFLINE", "Outcome", "PairSet", "aga_pairs", "all_pairs",
    "batch_settings", "bridge_pieces", "chain_trajectory", "empty_report", "extract_frames", "get_method",
    "global_alignment", "map_result", "match_pairs", "matching_pool", "offline_pairs", "plot_similarity_matrix",
    "run_baseline", "run_iti", "run_method", "similarity_matrix",
]
