"""The estimator back-ends by name (``filter.backend``), as optimistix lists its solvers."""

from __future__ import annotations

from .._schema import check
from ._active import ActiveSetEKF
from ._active_sqrt import ActiveSetSqrtEKF
from ._backend import Backend
from ._dense import DenseEKF

BACKENDS: dict[str, type[Backend]] = {DenseEKF.name: DenseEKF, ActiveSetEKF.name: ActiveSetEKF,
                                      ActiveSetSqrtEKF.name: ActiveSetSqrtEKF}


def choose_backend(filter_cfg: dict, expected_frames: int | None = None) -> str:
    """The back-end name ``filter.backend`` asks for; ``"auto"``: the dense EKF (the paper's) unless the survey is
    known to be longer than ``filter.sparse_above_frames``: then the active-set EKF (`ActiveSetEKF`)."""
    name = check("filter.backend", filter_cfg["backend"])
    if name == "auto":
        big = expected_frames is not None and expected_frames > int(filter_cfg["sparse_above_frames"])
        return ActiveSetEKF.name if big else DenseEKF.name
    return name


def make_backend(name: str, filter_cfg: dict, **kw) -> Backend:
    """A new back-end ``name`` with the mapper's shapes ``kw`` (capacity, generic_std, iterations, max_rows,
    search_rows) and its own options from ``filter_cfg`` (`Backend.config_options`)."""
    cls = BACKENDS[choose_backend({"backend": name})]
    return cls(**kw, **cls.config_options(filter_cfg))
