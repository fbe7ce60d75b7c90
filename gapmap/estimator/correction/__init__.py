"""Trajectory correction (the paper's Eq. 4 and a noise-weighted robust variant), one topic per module:

- `_residuals`: the 16 corner residuals of a pair, their whitening by the pair's covariance, robust losses;
- `_normal`: per-pair normal blocks (one jit program per cost), their sparse (host) and dense (JAX) assembly,
  and the first-order covariance at the optimum with held frames: shared by the online correction and the replay;
- `_sparse`: `SparseLM` (LM on the block-sparse normal matrix, SuperLU);
- `_lineax_sparse`: `SparseNormalLM` and `SparseHessian`, lineax solvers over the block-sparse structure (the LM
  step and the implicit adjoint's solve, by compressed products and a host sparse factorisation);
- `_optimistix`: `sparse_solution` (optx LM with those solvers), `OptimistixLM` (optx LM, matrix-free CG, for
  traced pairs) and the differentiable `corrected_params`;
- `_correct`: `correct_trajectory` (validation, padding, solver choice, covariance) and `correction_options`.
"""

from ._correct import COSTS, SOLVERS, CorrectionResult, correct_trajectory, correction_options
from ._normal import (capacity, dense_normal, free_index, linearise, linearise_weighted, NormalPattern, place_sqrt,
                      sqrt_covariance_jax)
from ._lineax_sparse import SparseHessian, SparseNormalLM
from ._optimistix import OptimistixLM, OptxSolution, corrected_params, sparse_solution
from ._residuals import LOSSES, all_residuals, pair_fn, pair_residuals, robust_rho, robust_weight, whitening
from ._sparse import SparseLM, SparseSolution

__all__ = [
    "COSTS", "SOLVERS", "LOSSES", "CorrectionResult", "correct_trajectory", "correction_options", "corrected_params",
    "SparseLM", "SparseSolution", "OptimistixLM", "sparse_solution", "SparseNormalLM", "SparseHessian",
    "OptxSolution", "pair_residuals", "all_residuals", "whitening",
    "robust_rho", "robust_weight", "linearise", "linearise_weighted", "NormalPattern", "dense_normal",
    "sqrt_covariance_jax", "place_sqrt", "capacity", "free_index", "pair_fn",
]
