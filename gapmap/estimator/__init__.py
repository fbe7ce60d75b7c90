"""The estimator: back-ends behind one interface (`Backend`; `DenseEKF`, the paper's square-root EKF with update
equations only, pure JAX), the candidate search's covariance blocks, the link graph, trajectory correction."""

from ._ekf import (
    FilterState,
    augment,
    covariance,
    ensure_capacity,
    init_filter,
    psd_sqrt,
    set_trajectory,
    update,
    virtual_update,
)
from ._search import (
    PairBlocks,
    centre_mahalanobis_from_blocks,
    innovation_covs_from_blocks,
    mutual_information_from_blocks,
    pair_blocks,
    spatial_gate,
)
from ._graph import LinkGraph, components_of
from ._observations import Observations
from ._backend import Backend, CorrectionOutcome, CorrectionProblem, SearchResult
from ._dense import DenseEKF
from ._registry import BACKENDS, choose_backend, make_backend
from .correction import CorrectionResult, correct_trajectory, corrected_params, correction_options

__all__ = [
    "FilterState", "augment", "covariance", "ensure_capacity", "init_filter", "psd_sqrt", "set_trajectory", "update",
    "virtual_update", "LinkGraph", "components_of",
]
__all__ += ["PairBlocks", "pair_blocks", "innovation_covs_from_blocks", "mutual_information_from_blocks",
            "centre_mahalanobis_from_blocks", "spatial_gate"]
__all__ += ["CorrectionResult", "correct_trajectory", "corrected_params", "correction_options"]
__all__ += ["Observations", "Backend", "CorrectionOutcome", "CorrectionProblem", "SearchResult", "DenseEKF", "BACKENDS",
            "choose_backend", "make_backend"]
