"""Evaluation (host-side numpy): the paper's errors, alignment of trajectories, truth correspondences, the AGA
correspondences file and the scores on it, and the evaluation of a run's output folder (``gapmap eval``).

- `_errors.py`: `centre_error`, `symmetric_transfer_error` (Eq. 4), `mosaic_frame_error` (Eq. 5),
  `mosaic_error_on_correspondences`, `overlapping_pairs`;
- `_align.py`: `rebase`, `align_first`, `align_components` (per connected component);
- `_truth.py`: `truth_correspondences`, `truth_for` (a run's truth in its mosaic frame);
- `_correspondences.py`: ``correspondences.npz`` (`save_correspondences`, `load_correspondences`,
  `correspondences_for`);
- `_aga.py`: `evaluate_against_aga` (scores without ground truth);
- `_runs.py`: `evaluate_run`, `evaluate_folder` (what ``gapmap eval`` writes), `errors_against_truth`,
  `guard_metrics`.
"""

from ._aga import evaluate_against_aga
from ._align import align_components, align_first, rebase
from ._correspondences import CORRESPONDENCES, correspondences_for, load_correspondences, save_correspondences
from ._errors import (
    Stats,
    apply_matrices,
    centre_error,
    mosaic_error_on_correspondences,
    mosaic_frame_error,
    overlapping_pairs,
    symmetric_transfer_error,
)
from ._runs import METRICS, errors_against_truth, evaluate_folder, evaluate_run, guard_metrics
from ._truth import truth_correspondences, truth_for

__all__ = [
    "CORRESPONDENCES", "METRICS", "Stats", "align_components", "align_first", "apply_matrices", "centre_error",
    "correspondences_for", "errors_against_truth", "evaluate_against_aga", "evaluate_folder", "evaluate_run",
    "guard_metrics", "load_correspondences", "mosaic_error_on_correspondences", "mosaic_frame_error",
    "overlapping_pairs", "rebase", "save_correspondences", "symmetric_transfer_error", "truth_correspondences",
    "truth_for",
]
