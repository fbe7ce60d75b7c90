"""Trajectory correction: minimise the symmetric transfer error on the 4 image corners (paper Eq. 4).

Problem: ``N`` absolute similarities ``p (N, 4)`` (``H_i`` maps frame i into the mosaic frame) and ``M`` matched
pairs ``(i, j)`` with observed relative motions ``z[m] = params(iHj)``. For every pair, 16 residuals (in px):

- the 4 corners of frame j mapped into frame i by the observed ``iHj`` minus by ``inv(H_i) H_j`` (8),
- the 4 corners of frame i mapped into frame j by the observed ``jHi = inv(iHj)`` minus by ``inv(H_j) H_i`` (8).

``cost = sum_m w_m ||r_m||^2`` (Eq. 4 with c = the 4 corners; ``w`` optional per-pair weights, default 1).
Frames in ``fixed`` are held at their initial value (the gauge). Each residual touches two frames only, so the
Gauss-Newton normal matrix is block sparse: ``4N x 4N`` with 4x4 blocks on the diagonal and at every pair.

Two solvers:

- ``"sparse"``: Levenberg-Marquardt whose per-pair residuals and 8x8 normal blocks come from one jit-compiled,
  vmapped ``jax.jacfwd`` call over padded pair/frame arrays (capacities that double, so the online loop compiles
  once per capacity), assembled into a scipy CSC matrix (structure computed once per call, values scattered with
  ``np.bincount``) and solved with SuperLU. Cost: O(M) per step plus the sparse factorisation.
- ``"optimistix"``: ``optx.least_squares`` with ``optx.LevenbergMarquardt`` and a matrix-free ``lx.Normal(lx.CG)``
  linear solve on Jacobi-scaled variables. Differentiable (``optx.ImplicitAdjoint``): see `corrected_params`.

The covariance at the optimum is first-order: ``corner_noise_px^2 (J^T W J)^-1`` over the free frames, zeros
for the fixed ones; or, cheaper (`correct_trajectory(sqrt_covariance=True)`), its square root
``corner_noise_px L^-T`` from ``J^T W J = L L^T`` (Cholesky + triangular inverse, no dense inverse), which the
filter takes as it is (`estimator.set_trajectory(sqrt_cov=...)`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import lapack
from scipy.sparse.csgraph import connected_components

from .._errors import ConfigError, GapmapError
from ..geometry import corners, inverse, relative, transform_points
from ..geometry._host import wrap_angle_np

SOLVERS = ("sparse", "optimistix")
# Padded jit shapes: 1024, 4096, ... (x4), so an online run of 1000 frames / ~3000 pairs compiles each kernel
# about twice; padding costs little (the per-pair kernels are O(capacity), ~ms).
_MIN_CAPACITY = 1024
_GROWTH = 4


@dataclasses.dataclass(frozen=True)
class CorrectionResult:
    """Outcome of `correct_trajectory` (numpy arrays).

    - ``params (N, 4)``: corrected ``[s, theta, tx, ty]`` per frame (theta wrapped to (-pi, pi]).
    - ``cov (4N, 4N)``: first-order covariance, frame-major (rows ``4i..4i+3`` are frame i), zeros for fixed
      frames; ``None`` when called with ``covariance=False``.
    - ``cost``: final ``sum w ||r||^2`` in px^2; ``initial_cost``: the same at ``init``.
    - ``steps``: LM steps taken (accepted and rejected); ``converged``: tolerances met within ``max_steps``.
    - ``grad_norm``: max-norm of ``J^T W r`` over the free variables at the end (px^2 per unit of parameter).
    - ``history``: cost after every accepted step, starting with ``initial_cost`` (empty for "optimistix").
    - ``sqrt_cov (4N, 4N)``: with ``sqrt_covariance=True``, a square root of the covariance,
      ``cov = sqrt_cov @ sqrt_cov.T`` (``corner_noise_px L^-T`` over the free frames, frame-major; rows and
      columns of fixed frames are zero); ``cov`` is then ``None``. Otherwise ``None``.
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


# ----------------------------------------------------------------------------------------------- residuals


def pair_residuals(p_i: jax.Array, p_j: jax.Array, z: jax.Array, pts: jax.Array) -> jax.Array:
    """``(16,)`` symmetric transfer residuals (px) of one pair; ``pts (4, 2)`` are the frame corners."""
    r_ij = transform_points(z, pts) - transform_points(relative(p_i, p_j), pts)  # corners of j, in frame i
    r_ji = transform_points(inverse(z), pts) - transform_points(relative(p_j, p_i), pts)  # corners of i, in j
    return jnp.concatenate([r_ij.reshape(-1), r_ji.reshape(-1)])


def _pair_fn(x8: jax.Array, z: jax.Array, pts: jax.Array) -> jax.Array:
    return pair_residuals(x8[:4], x8[4:], z, pts)


def all_residuals(params: jax.Array, pairs: jax.Array, z: jax.Array, sqrt_w: jax.Array, pts: jax.Array):
    """``(M, 16)`` weighted residuals for every pair (``sqrt_w (M,)``: square roots of the pair weights)."""
    x8 = jnp.concatenate([params[pairs[:, 0]], params[pairs[:, 1]]], -1)
    return jax.vmap(_pair_fn, in_axes=(0, 0, None))(x8, z, pts) * sqrt_w[:, None]


@jax.jit
def _linearise(params, pairs, z, sqrt_w, pts):
    """Cost, per-pair normal blocks ``J_m^T J_m (M, 8, 8)`` and gradients ``J_m^T r_m (M, 8)``."""
    x8 = jnp.concatenate([params[pairs[:, 0]], params[pairs[:, 1]]], -1)

    def one(x, zm):  # residuals and their (16, 8) Jacobian in one forward pass (8 pushed tangents)
        r, jvp = jax.linearize(lambda y: _pair_fn(y, zm, pts), x)
        return r, jax.vmap(jvp, out_axes=1)(jnp.eye(8, dtype=x.dtype))

    r, J = jax.vmap(one)(x8, z)
    r, J = r * sqrt_w[:, None], J * sqrt_w[:, None, None]
    # Broadcast-and-sum beats a batched 16x8 einsum on XLA CPU here.
    return jnp.sum(r**2), (J[:, :, :, None] * J[:, :, None, :]).sum(1), (J * r[:, :, None]).sum(1)


# ----------------------------------------------------------------------------------------------- helpers


def _capacity(n: int) -> int:
    """Smallest ``1024 * 4^k >= n``: jit shapes grow geometrically, few compilations."""
    cap = _MIN_CAPACITY
    while cap < int(n):
        cap *= _GROWTH
    return cap


def _padded(init: np.ndarray, pairs: np.ndarray, z: np.ndarray, sqrt_w: np.ndarray):
    """Pad frames with identities and pairs with zero-weight (0, 0) identity pairs up to the capacities."""
    n, m = len(init), len(pairs)
    cn, cm = _capacity(n), _capacity(m)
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


class _NormalPattern:
    """The CSC structure of the normal matrix over the free variables, computed once per call.

    ``v (M, 8)``: free-variable index of each pair's 8 parameters (-1 for a fixed frame). Per step, the
    values of the 8x8 blocks are scattered into the CSC data with one ``np.bincount``.
    """

    def __init__(self, pairs: np.ndarray, free_index: np.ndarray, n_free: int):
        m = len(pairs)
        frame = np.repeat(pairs, 4, axis=1)  # (M, 8): i i i i j j j j
        comp = np.tile(np.arange(4), 2)
        fi = free_index[frame]
        self.v = np.where(fi >= 0, 4 * fi + comp, -1)
        n = 4 * n_free
        # Always include the diagonal so damping has a slot even for an (impossible) uncovered variable.
        rows = np.concatenate([np.broadcast_to(self.v[:, :, None], (m, 8, 8)).reshape(-1), np.arange(n)])
        cols = np.concatenate([np.broadcast_to(self.v[:, None, :], (m, 8, 8)).reshape(-1), np.arange(n)])
        keep = (rows >= 0) & (cols >= 0)
        self.keep_block = keep[: m * 64]
        key = cols[keep].astype(np.int64) * n + rows[keep]  # column-major order -> CSC
        uniq, slot = np.unique(key, return_inverse=True)
        self.slot_block = slot[: int(self.keep_block.sum())]
        self.indices = (uniq % n).astype(np.int32)
        self.indptr = np.searchsorted(uniq // n, np.arange(n + 1)).astype(np.int32)
        self.diag_slots = np.searchsorted(uniq, np.arange(n, dtype=np.int64) * n + np.arange(n))
        self.nnz, self.n = len(uniq), n
        self.keep_v = self.v.reshape(-1) >= 0
        self.v_kept = self.v.reshape(-1)[self.keep_v]

    def assemble(self, blocks: np.ndarray, grads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CSC data of ``J^T J`` and the gradient ``J^T r`` from per-pair ``blocks (M,8,8)``, ``grads (M,8)``."""
        data = np.bincount(self.slot_block, weights=blocks.reshape(-1)[self.keep_block], minlength=self.nnz)
        g = np.bincount(self.v_kept, weights=grads.reshape(-1)[self.keep_v], minlength=self.n)
        return data, g

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


def _factor(A: sp.csc_matrix):
    # Symmetric positive definite: symmetric ordering, no pivoting (keeps the fill of a Cholesky).
    return spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


# ----------------------------------------------------------------------------------------------- sparse LM


def _solve_sparse(init, pairs, z, sqrt_w, pts, fixed_mask, max_steps, rtol, atol):
    n = len(init)
    free = np.flatnonzero(~fixed_mask)
    pattern = _NormalPattern(pairs, _free_index(fixed_mask), len(free))
    P, pr, Z, W = _padded(init, pairs, z, sqrt_w)
    m = len(pairs)
    # device_put, not jnp.asarray: the latter compiles a "stage" program per shape (jax 0.10)
    args = (jax.device_put(pr), jax.device_put(Z), jax.device_put(W), pts)

    def linearise(P):
        cost, blocks, grads = jax.device_get(_linearise(jax.device_put(P), *args))
        data, g = pattern.assemble(blocks[:m], grads[:m])
        return float(cost), data, g

    cost, data, g = linearise(P)
    history = [cost]
    x = P[free].reshape(-1)
    mu, nu = 1e-3, 2.0  # Marquardt damping relative to diag(J^T J) (Nielsen's update)
    steps, converged = 0, False
    if len(free) == 0 or m == 0:
        return P[:n], cost, 0, True, history, 0.0, data, pattern
    if np.max(np.abs(g)) <= atol:
        converged = True
    while not converged and steps < max_steps:
        steps += 1
        diag = data[pattern.diag_slots]
        damp = np.maximum(diag, 1e-12 * max(diag.max(), 1.0))
        damped = data.copy()
        damped[pattern.diag_slots] += mu * damp
        dx = _factor(pattern.matrix(damped)).solve(-g)
        predicted = float(-g @ dx + mu * dx @ (damp * dx))  # Gauss-Newton model decrease of the cost
        P_new = P.copy()
        P_new[free] = (x + dx).reshape(-1, 4)
        small_step = np.all(np.abs(dx) <= atol + rtol * np.abs(x))
        if predicted <= atol + rtol * cost and small_step:
            P, x, converged = P_new, x + dx, True  # the model says nothing is left to gain
            cost, data, g = linearise(P)
            history.append(cost)
            break
        # the trial point is linearised at once (one program for cost and normal blocks, ~ms): an accepted
        # step needs it next, and one kernel means one compilation per capacity
        cost_new, data_new, g_new = linearise(P_new)
        rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
        if rho > 0:
            decrease = cost - cost_new
            P, x = P_new, x + dx
            cost, data, g = cost_new, data_new, g_new
            history.append(cost)
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            converged = (decrease <= atol + rtol * cost and small_step) or np.max(np.abs(g)) <= atol
        else:
            mu *= nu
            nu *= 2.0
            if mu > 1e16:  # no descent left at machine precision: a stationary point
                converged = True
    return P[:n], cost, steps, converged, history, float(np.max(np.abs(g))), data, pattern


# ----------------------------------------------------------------------------------------------- optimistix


@functools.partial(jax.jit, static_argnames=("max_steps", "rtol", "atol", "cg_rtol", "cg_atol", "cg_max_steps"))
def _optx_solution(init, pairs, z, sqrt_w, pts, free, max_steps, rtol, atol, cg_rtol, cg_atol, cg_max_steps):
    """``(params (N,4), steps, ok)`` by optimistix LM on Jacobi-scaled free variables ``y = p / scale``.

    Jitted as a whole: the residual closure is rebuilt on every trace, so without the outer jit optimistix
    would recompile its solve at every call."""
    init = jnp.asarray(init)
    # Jacobi scaling: columns of unit norm, so CG on the normal equations sees s/theta (~1) and tx/ty (~1e3 px)
    # alike. A constant change of variables: stop_gradient keeps the implicit adjoint exact.
    _, blocks, _ = _linearise(init, pairs, z, jnp.ones(len(pairs)), pts)
    diag = jnp.zeros((init.shape[0], 4))
    diag = diag.at[pairs[:, 0]].add(jnp.diagonal(blocks[:, :4, :4], axis1=1, axis2=2))
    diag = diag.at[pairs[:, 1]].add(jnp.diagonal(blocks[:, 4:, 4:], axis1=1, axis2=2))
    scale = jax.lax.stop_gradient(1.0 / jnp.sqrt(jnp.maximum(diag[free], 1e-12)))

    def fn(y, a):
        z_, w_, base = a
        p = base.at[free].set(y * scale)
        return all_residuals(p, pairs, z_, w_, pts)

    solver = optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.CG(rtol=cg_rtol, atol=cg_atol, max_steps=cg_max_steps))
    )
    y0 = jax.lax.stop_gradient(init[free] / scale)
    sol = optx.least_squares(fn, solver, y0, args=(z, sqrt_w, init), max_steps=max_steps, throw=False,
                             adjoint=optx.ImplicitAdjoint())
    ok = sol.result == optx.RESULTS.successful
    return init.at[free].set(sol.value * scale), sol.stats["num_steps"], ok


def corrected_params(
    init,
    pairs,
    z,
    width: float,
    height: float,
    *,
    fixed: Sequence[int] = (0,),
    weights=None,
    max_steps: int = 100,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    cg_rtol: float = 1e-10,
    cg_atol: float = 1e-10,
    cg_max_steps: int | None = None,
) -> jax.Array:
    """The corrected ``(N, 4)`` trajectory by optimistix LM, as a differentiable JAX function.

    ``init (N,4)``, ``pairs (M,2)`` int, ``z (M,4)`` observed ``iHj``, ``weights (M,)`` (> 0, default 1; cost
    ``sum w ||r||^2``). ``fixed`` is static (a Python sequence). Differentiable with respect to ``z``,
    ``weights`` and ``init`` through ``optx.ImplicitAdjoint`` (the implicit function theorem at the optimum,
    a dense ``4F x 4F`` solve: meant for problems of up to a few hundred frames), e.g.::

        g = jax.grad(lambda z: loss(corrected_params(init, pairs, z, w, h)))(z)

    Unlike `correct_trajectory` it neither validates its inputs nor pads shapes (jit it yourself if you call
    it repeatedly). The adjoint is exact only at a converged optimum: keep the tolerances tight.
    """
    n = np.shape(init)[0]
    fixed_mask = np.zeros(n, bool)
    fixed_mask[np.asarray(list(fixed), np.int64)] = True
    free = jnp.asarray(np.flatnonzero(~fixed_mask))
    pairs = jnp.asarray(pairs, jnp.int32)
    z = jnp.asarray(z, jnp.float64)
    sqrt_w = jnp.ones(pairs.shape[0]) if weights is None else jnp.sqrt(jnp.asarray(weights, jnp.float64))
    pts = corners(width, height)
    params, _, _ = _optx_solution(jnp.asarray(init, jnp.float64), pairs, z, sqrt_w, pts, free, max_steps=int(max_steps),
                               rtol=float(rtol), atol=float(atol), cg_rtol=float(cg_rtol), cg_atol=float(cg_atol),
                               cg_max_steps=cg_max_steps)
    return params


# ----------------------------------------------------------------------------------------------- public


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
) -> CorrectionResult:
    """Minimise the 4-corner symmetric transfer error over all pairs; first-order covariance at the optimum.

    Args:
        init: ``(N, 4)`` starting trajectory (frames in ``fixed`` keep these values).
        pairs: ``(M, 2)`` int, ``(i, j)`` with ``z[m] = params(iHj)`` the observed relative motion.
        z: ``(M, 4)``.
        width, height: frame size in original px (the corners ``geometry.corners(width, height)``).
        fixed: frames held at ``init`` (frame 0, and the first frame of every other connected component; a
            component without a fixed frame is an error, its gauge would be free).
        solver: ``"sparse"`` (block-sparse LM, default) or ``"optimistix"`` (optx.LevenbergMarquardt + CG).
        max_steps, rtol, atol: LM limits; converged when an accepted step changes the cost by at most
            ``atol + rtol * cost`` and every variable by at most ``atol + rtol * |x|``.
        corner_noise_px: std of the corner correspondences, for ``cov = noise^2 (J^T W J)^-1``.
        weights: optional ``(M,)`` per-pair weights (> 0) of the squared residuals.
        covariance: compute the covariance; ``False`` skips it (``cov=None``, ``sqrt_cov=None``).
        sqrt_covariance: with ``covariance``, return its square root ``sqrt_cov`` (Cholesky + triangular
            inverse: about half the work of the dense inverse, and no refactorisation in the filter) instead
            of ``cov`` (then ``None``).

    Returns:
        `CorrectionResult` (numpy). Padded jit shapes: capacities ``1024 * 4^k`` in N and M.
    """
    if solver not in SOLVERS:
        raise ConfigError(f"correction.solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    init, pairs, z, weights, fixed_mask = _check_inputs(init, pairs, z, fixed, weights)
    n = len(init)
    sqrt_w = np.sqrt(weights)
    pts = corners(width, height)
    free = np.flatnonzero(~fixed_mask)
    if solver == "sparse":
        params, cost, steps, converged, history, gnorm, data, pattern = _solve_sparse(
            init, pairs, z, sqrt_w, pts, fixed_mask, int(max_steps), float(rtol), float(atol)
        )
        initial_cost = history[0]
    else:
        P, pr, Z, W = _padded(init, pairs, z, sqrt_w)
        args = (jax.device_put(pr), jax.device_put(Z), jax.device_put(W), pts)
        initial_cost = float(_linearise(jax.device_put(P), *args)[0])
        p, steps, ok = _optx_solution(jnp.asarray(init), jnp.asarray(pairs, jnp.int32), jnp.asarray(z), jnp.asarray(sqrt_w),
                                pts, jnp.asarray(free), max_steps=int(max_steps), rtol=float(rtol), atol=float(atol),
                                cg_rtol=1e-10, cg_atol=1e-10, cg_max_steps=None)
        params = np.asarray(p)
        steps, converged = int(steps), bool(ok)
        P[:n] = params
        pattern = _NormalPattern(pairs, _free_index(fixed_mask), len(free))
        cost_j, blocks, grads = jax.device_get(_linearise(jnp.asarray(P), *args))
        data, g = pattern.assemble(blocks[: len(pairs)], grads[: len(pairs)])
        cost, gnorm, history = float(cost_j), float(np.max(np.abs(g), initial=0.0)), ()
    params = params.copy()
    # numpy, not geometry.wrap_angle: an eager jax op on an (N,) array compiles once per N
    params[:, 1] = wrap_angle_np(params[:, 1])
    cov = sqrt_cov = None
    if covariance:
        out = np.zeros((4 * n, 4 * n))
        if len(free):
            normal = pattern.matrix(data).toarray()
            if sqrt_covariance:
                block = corner_noise_px * _sqrt_spd_inverse(normal)
            else:
                block = corner_noise_px**2 * _dense_spd_inverse(normal)
            idx = (4 * free[:, None] + np.arange(4)).reshape(-1)
            out[np.ix_(idx, idx)] = block
        cov, sqrt_cov = (None, out) if sqrt_covariance else (out, None)
    return CorrectionResult(params, cov, cost, steps, converged, initial_cost, gnorm, tuple(history), sqrt_cov)


def _cholesky(A: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a symmetric positive definite ``A (n, n)`` (LAPACK dpotrf, in place on a copy;
    the strict upper triangle of the result is garbage)."""
    L, info = lapack.dpotrf(A, lower=1, clean=0)
    if info != 0:
        raise GapmapError("correction: the normal matrix is singular at the optimum (an unobservable frame)")
    return L


def _dense_spd_inverse(A: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite matrix by LAPACK potrf/potri (4x cheaper than SuperLU with
    an identity right-hand side here); the output is dense, so O(n^3) is the floor of this form."""
    inv, info = lapack.dpotri(_cholesky(A), lower=1)
    inv = np.tril(inv) + np.tril(inv, -1).T
    return inv


def _sqrt_spd_inverse(A: np.ndarray) -> np.ndarray:
    """``L^-T (n, n)`` (upper triangular) with ``A = L L^T``, so ``L^-T L^-1 = A^-1``: potrf + trtri, n^3 / 3 flops
    each, against n^3 for potrf + potri (and no refactorisation of the inverse afterwards)."""
    Linv, info = lapack.dtrtri(_cholesky(A), lower=1, overwrite_c=1)
    if info != 0:
        raise GapmapError("correction: the normal matrix is singular at the optimum (an unobservable frame)")
    return np.tril(Linv).T


def _free_index(fixed_mask: np.ndarray) -> np.ndarray:
    free = np.flatnonzero(~fixed_mask)
    out = np.full(len(fixed_mask), -1, np.int64)
    out[free] = np.arange(len(free))
    return out
