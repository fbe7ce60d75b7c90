"""The estimator (pure JAX): square-root EKF with update equations only, the link graph, trajectory correction."""

from ._ekf import (
    FilterState,
    PairBlocks,
    SearchStats,
    augment,
    centre_mahalanobis,
    centre_mahalanobis_from_blocks,
    centre_mahalanobis_from_stats,
    covariance,
    ensure_capacity,
    init_filter,
    innovation_covs,
    innovation_covs_from_stats,
    marginal_covs,
    pair_blocks,
    mutual_information,
    mutual_information_from_blocks,
    mutual_information_from_stats,
    psd_sqrt,
    search_stats,
    set_trajectory,
    update,
    virtual_update,
)
from ._graph import LinkGraph
from ._observations import Observations
from ._backend import Backend, CorrectionOutcome, CorrectionProblem, SearchResult
from ._dense import DenseEKF
from ._registry import BACKENDS, choose_backend, make_backend
from .correction import CorrectionResult, correct_trajectory, corrected_params, correction_options

__all__ = [
    "FilterState", "augment", "centre_mahalanobis", "covariance", "ensure_capacity", "init_filter",
    "innovation_covs", "marginal_covs", "mutual_information", "psd_sqrt", "set_trajectory", "update",
    "virtual_update", "LinkGraph",
]
__all__ += ["SearchStats", "search_stats", "innovation_covs_from_stats", "mutual_information_from_stats",
            "centre_mahalanobis_from_stats"]
__all__ += ["PairBlocks", "pair_blocks", "mutual_information_from_blocks", "centre_mahalanobis_from_blocks"]
__all__ += ["CorrectionResult", "correct_trajectory", "corrected_params", "correction_options"]
__all__ += ["Observations", "Backend", "CorrectionOutcome", "CorrectionProblem", "SearchResult", "DenseEKF", "BACKENDS",
            "choose_backend", "make_backend"]
