"""`correct_trajectory`: the trajectory correction of the online mapper, the batch methods and the replay.

Problem: ``N`` absolute similarities ``p (N, 4)`` (``H_i`` maps frame i into the mosaic frame) and ``M`` matched
pairs ``(i, j)`` with observed relative motions ``z[m] = params(iHj)``, 16 corner residuals per pair
(`pair_residuals`). Two costs (``cost``):

- ``"paper"`` (Eq. 4): ``sum_m w_m |r_m|^2``, unweighted; its optimum does not depend on any noise value, its
  covariance is ``corner_noise_px^2 (J^T W J)^-1``.
- ``"weighted"``: ``sum_m w_m rho(|W_m r_m|^2)``: each pair's residuals whitened by the covariance its own
  correspondences give (``pair_cov``, carried to the corners by the Jacobian of the corner transfer, `whitening`;
  per-component observation scales and the pixel noise are in ``pair_cov``), under a robust loss ``rho``
  (``robust_loss`` "none" | "huber" | "cauchy", scale ``robust_scale`` in multiples of the pair's own noise).
  The covariance is first-order at the optimum with the IRLS weights: ``(sum_m rho'(s_m) (W_m J_m)^T (W_m J_m))^-1``
  (no ``corner_noise_px``: the residuals are whitened; a down-weighted pair counts with its weight).

Frames in ``fixed`` are held at their initial value (the gauge). Solvers (one module each): ``"sparse"``
(`SparseLM`: a hand-written LM on the block-sparse normal matrix, SuperLU) and ``"optimistix"``
(`sparse_solution`: ``optx.LevenbergMarquardt`` whose step is a sparse solve of the same normal matrix,
`_lineax_sparse`); both reach the same optimum. The covariance comes from `_normal` (shared with the replay).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..._errors import GapmapError
from ..._schema import check, choices
from ...geometry import corners, host
from ._normal import NormalPattern, capacity, free_index, linearise, linearise_weighted, trajectory_covariance_host
from ._optimistix import sparse_solution
from ._residuals import whitening
from ._sparse import SparseLM

SOLVERS = choices("correction.solver")
COSTS = choices("correction.cost")
_IRLS_COST_RTOL = 1e-10  # the robust stage's cost criterion (`SparseLM`)


@dataclasses.dataclass(frozen=True)
class CorrectionResult:
    """Outcome of `correct_trajectory` (numpy arrays).

    - ``params (N, 4)``: corrected ``[s, theta, tx, ty]`` per frame (theta wrapped to (-pi, pi]).
    - ``cov (4N, 4N)``: first-order covariance, frame-major (rows ``4i..4i+3`` are frame i), zeros for fixed
      frames; ``None`` when called with ``covariance=False``.
    - ``cost``: final cost (px^2 for the paper's; whitened, dimensionless for the weighted one); ``initial_cost``:
      the same at ``init``.
    - ``steps``: LM steps taken (accepted and rejected); ``converged``: tolerances met within ``max_steps``.
    - ``grad_norm``: max-norm of the gradient over the free variables at the end.
    - ``history``: cost after every accepted step, starting with ``initial_cost`` (empty for "optimistix").
    - ``sqrt_cov (4N, 4N)``: with ``sqrt_covariance=True``, a square root of the covariance,
      ``cov = sqrt_cov @ sqrt_cov.T`` (``noise L^-T`` over the free frames, frame-major; rows and columns of
      fixed frames are zero); ``cov`` is then ``None``. Otherwise ``None``.
    - ``pair_weights (M,)``: the weighted cost's IRLS weights ``rho'(s_m)`` at the end (1: a pair counted fully);
      ``None`` for the paper's cost.
    """

    params: np.ndarray
    cov: np.ndarray | None
    cost: float
    steps: int
    converged: bool
    initial_cost: float = float("nan")
    grad_norm: float = float("nan")
    history: tuple[float, ...] = ()
    sqrt_cov: np.ndarray | None = None
    pair_weights: np.ndarray | None = None


def correction_options(cfg) -> dict:
    """The keyword arguments of `correct_trajectory` from a config's ``[correction]`` section (the mapper adds
    ``fixed``, ``pair_cov`` and ``sqrt_covariance``)."""
    c = cfg["correction"]
    return dict(solver=str(c["solver"]), max_steps=int(c["max_steps"]), rtol=float(c["rtol"]),
                atol=float(c["atol"]), corner_noise_px=float(c["corner_noise_px"]), cost=str(c["cost"]),
                robust_loss=str(c["robust_loss"]), robust_scale=float(c["robust_scale"]))


def _padded(init: np.ndarray, pairs: np.ndarray, z: np.ndarray, sqrt_w: np.ndarray):
    """Pad frames with identities and pairs with zero-weight (0, 0) identity pairs up to the capacities."""
    n, m = len(init), len(pairs)
    cn, cm = capacity(n), capacity(m)
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    P = np.tile(ident, (cn, 1))
    P[:n] = init
    pr = np.zeros((cm, 2), np.int32)
    pr[:m] = pairs
    Z = np.tile(ident, (cm, 1))
    Z[:m] = z
    W = np.zeros(cm)
    W[:m] = sqrt_w
    return P, pr, Z, W


def _padded_cov(pair_cov: np.ndarray, cm: int) -> np.ndarray:
    C = np.tile(np.eye(4), (cm, 1, 1))
    C[: len(pair_cov)] = pair_cov
    return C


def _check_inputs(init, pairs, z, fixed, weights):
    init = np.asarray(init, np.float64)
    if init.ndim != 2 or init.shape[1] != 4 or len(init) == 0:
        raise GapmapError(f"correction: init must be (N, 4) with N >= 1, got shape {init.shape}")
    n = len(init)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1, 4)
    if len(pairs) != len(z):
        raise GapmapError(f"correction: {len(pairs)} pairs but {len(z)} observations")
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= n or np.any(pairs[:, 0] == pairs[:, 1])):
        raise GapmapError(f"correction: pairs must be (i, j) with i != j in [0, {n})")
    if not (np.all(np.isfinite(init)) and np.all(np.isfinite(z))):
        raise GapmapError("correction: init and z must be finite")
    if weights is None:
        weights = np.ones(len(pairs))
    weights = np.asarray(weights, np.float64).reshape(-1)
    if len(weights) != len(pairs) or np.any(~np.isfinite(weights)) or np.any(weights <= 0):
        raise GapmapError("correction: weights must be (M,) finite and > 0")
    fixed_mask = np.zeros(n, bool)
    fixed_idx = np.asarray(list(fixed), np.int64)
    if len(fixed_idx) and (fixed_idx.min() < 0 or fixed_idx.max() >= n):
        raise GapmapError(f"correction: fixed frames must be in [0, {n})")
    fixed_mask[fixed_idx] = True
    # Every connected component needs a fixed frame, or its 4-DOF gauge is free (singular normal matrix).
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    ncomp, labels = connected_components(graph, directed=False)
    anchored = np.zeros(ncomp, bool)
    anchored[labels[fixed_mask]] = True
    if not anchored.all():
        loose = [int(np.flatnonzero(labels == c)[0]) for c in np.flatnonzero(~anchored)]
        raise GapmapError(
            f"correction: {len(loose)} connected component(s) have no fixed frame (first frames {loose[:5]}); "
            "fix one frame per component"
        )
    return init, pairs, z, weights, fixed_mask


def _check_noise_model(cost, pair_cov, m, robust_loss, robust_scale):
    check("correction.cost", cost)
    check("correction.robust_loss", robust_loss)
    check("correction.robust_scale", robust_scale)
    if cost == "paper":
        return None
    if pair_cov is None:
        raise GapmapError("correction: the weighted cost needs pair_cov (M, 4, 4)")
    pair_cov = np.asarray(pair_cov, np.float64).reshape(-1, 4, 4)
    if len(pair_cov) != m or not np.all(np.isfinite(pair_cov)):
        raise GapmapError(f"correction: pair_cov must be ({m}, 4, 4) and finite")
    pair_cov = 0.5 * (pair_cov + np.swapaxes(pair_cov, 1, 2))
    if m and np.linalg.eigvalsh(pair_cov).min() <= 0:
        raise GapmapError("correction: every pair_cov must be positive definite")
    return pair_cov


def correct_trajectory(
    init,
    pairs,
    z,
    width: float,
    height: float,
    *,
    fixed: Sequence[int] = (0,),
    solver: str = "sparse",
    max_steps: int = 100,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    corner_noise_px: float = 1.0,
    weights=None,
    covariance: bool = True,
    sqrt_covariance: bool = False,
    cost: str = "paper",
    pair_cov=None,
    robust_loss: str = "none",
    robust_scale: float = 3.0,
) -> CorrectionResult:
    """Minimise the 4-corner symmetric transfer cost over all pairs; first-order covariance at the optimum.

    Args:
        init: ``(N, 4)`` starting trajectory (frames in ``fixed`` keep these values).
        pairs: ``(M, 2)`` int, ``(i, j)`` with ``z[m] = params(iHj)`` the observed relative motion.
        z: ``(M, 4)``.
        width, height: frame size in original px (the corners ``geometry.corners(width, height)``).
        fixed: frames held at ``init`` (frame 0, and the first frame of every other connected component; a
            component without a fixed frame is an error, its gauge would be free).
        solver: ``"sparse"`` (hand-written block-sparse LM) or ``"optimistix"`` (optx.LevenbergMarquardt with
            the sparse lineax solver).
        max_steps, rtol, atol: LM limits; converged when an accepted step changes the cost by at most
            ``atol + rtol * cost`` and every variable by at most ``atol + rtol * |x|``.
        corner_noise_px: std of the corner correspondences, for the paper's ``cov = noise^2 (J^T W J)^-1``.
        weights: optional ``(M,)`` per-pair weights (> 0) of the pairs' (robust) costs.
        covariance: compute the covariance; ``False`` skips it (``cov=None``, ``sqrt_cov=None``).
        sqrt_covariance: with ``covariance``, return its square root ``sqrt_cov`` (Cholesky + triangular
            inverse: about half the work of the dense inverse, and no refactorisation in the filter) instead
            of ``cov`` (then ``None``).
        cost: ``"paper"`` (unweighted, Eq. 4) or ``"weighted"`` (module docstring).
        pair_cov: ``(M, 4, 4)`` positive definite covariances of ``z`` (the weighted cost; ignored by the paper's).
        robust_loss, robust_scale: the weighted cost's loss (``"none"``, ``"huber"``, ``"cauchy"``) and its scale
            (> 0, in multiples of the pair's own noise; a pair whose whitened norm exceeds it is down-weighted).

    Returns:
        `CorrectionResult` (numpy). Padded jit shapes: capacities ``1024 * 4^k`` in N and M.
    """
    check("correction.solver", solver)
    init, pairs, z, weights, fixed_mask = _check_inputs(init, pairs, z, fixed, weights)
    pair_cov = _check_noise_model(cost, pair_cov, len(pairs), robust_loss, float(robust_scale))
    n, m = len(init), len(pairs)
    sqrt_w = np.sqrt(weights)
    pts = corners(width, height)
    free = np.flatnonzero(~fixed_mask)
    pattern = NormalPattern(pairs, free_index(fixed_mask), len(free))
    P, pr, Z, W = _padded(init, pairs, z, sqrt_w)
    # device_put, not jnp.asarray: the latter compiles a "stage" program per shape (jax 0.10)
    args = (jax.device_put(pr), jax.device_put(Z), jax.device_put(W), pts)
    loss, scale = (robust_loss, float(robust_scale)) if cost == "weighted" else ("none", 1.0)
    white = None
    if pair_cov is not None:
        white = whitening(args[1], jax.device_put(_padded_cov(pair_cov, len(Z))), pts)
    pair_w = [None]

    def lin_with(loss_, weighted=True):
        def lin(P):
            """``(cost, CSC data, gradient)`` at the padded trajectory ``P`` (the real pairs only)."""
            if white is None or not weighted:
                c, blocks, grads = jax.device_get(linearise(jax.device_put(P), *args))
            else:
                c, blocks, grads, w = jax.device_get(linearise_weighted(jax.device_put(P), *args, white, loss_,
                                                                        scale))
                pair_w[0] = np.asarray(w[:m])
            data, g = pattern.assemble(blocks[:m], grads[:m])
            return float(c), data, g

        return lin

    lin = lin_with(loss)
    # Continuation for the weighted cost: its metric differs by pair and a redescending loss is not convex, so
    # from a broken start (a chained trajectory hundreds of px off, frames turned by ~pi) LM crawls or stalls.
    # The paper's cost converges from anywhere; from its optimum the whitened least squares, then the robust
    # loss, take few steps. Only the last solve's optimum matters (also for the implicit adjoint).
    stages = [("paper", "none")]
    if white is not None:
        stages = [("paper", "none"), ("weighted", "none")] + ([("weighted", loss)] if loss != "none" else [])
    initial_cost = lin(P)[0]
    steps, history = 0, ()
    if solver == "sparse":
        for kind, stage in stages:
            lm = SparseLM(max_steps, rtol, atol, cost_rtol=_IRLS_COST_RTOL if stage != "none" else None)
            sol = lm.solve(lin_with(stage, kind == "weighted"), P, n, free, pattern, m)
            P = np.concatenate([sol.params, P[n:]])
            steps += sol.steps
        params, cost_v, converged = sol.params, sol.cost, sol.converged
        history, gnorm, data = tuple(sol.history), sol.grad_norm, sol.normal_data
        if len(stages) == 1:
            initial_cost = sol.history[0]
        if white is not None:
            lin(P)  # the IRLS weights at the end point (the last trial may differ)
    else:
        # Padded like the sparse solver's kernels (frames, pairs, free variables to their capacities), so an
        # online series of corrections compiles once per capacity.
        start = jax.device_put(P)
        padded_fixed = np.ones(len(P), bool)
        padded_fixed[:n] = fixed_mask
        for kind, stage in stages:
            sol = sparse_solution(start, pr, args[1], args[2], pts, padded_fixed, m, capacity(len(free)),
                                  max_steps=max_steps, rtol=rtol, atol=atol,
                                  white=None if kind == "paper" else white, loss=stage, scale=scale, adjoint=False)
            start = sol.params
            steps += int(sol.steps)
        P = np.array(sol.params)
        params = P[:n]
        converged = bool(sol.converged)
        cost_v, data, g = lin(P)
        gnorm = float(np.max(np.abs(g), initial=0.0))
    params = params.copy()
    # numpy, not geometry.wrap_angle: an eager jax op on an (N,) array compiles once per N
    params[:, 1] = host.wrap_angle(params[:, 1])
    cov = sqrt_cov = None
    if covariance:
        noise = float(corner_noise_px) if cost == "paper" else 1.0
        out = trajectory_covariance_host(pattern, data, free, n, noise, sqrt_covariance)
        cov, sqrt_cov = (None, out) if sqrt_covariance else (out, None)
    return CorrectionResult(params, cov, float(cost_v), int(steps), bool(converged), float(initial_cost), gnorm,
                            history, sqrt_cov, pair_w[0])
