"""The correction through ``optx.LevenbergMarquardt``: `sparse_solution` (the lineax solvers of `_lineax_sparse`
over the block-sparse structure, for the step and for ``optx.ImplicitAdjoint``), `OptimistixLM` (the same LM with
a matrix-free normal CG, for pair lists that are traced and so have no host structure), and `corrected_params`,
the differentiable correction.

Both minimise on Jacobi-scaled free variables ``y = p / scale`` (``scale`` from the diagonal of the normal matrix
at the start; a constant change of variables under ``stop_gradient``, so the implicit adjoint stays exact):
optimistix damps with ``lam I``, which on these variables is Marquardt's ``lam diag(J^T J)`` at the start, and CG
sees s/theta (~1) and tx/ty (~1e3 px) alike. The sparse path is ``optx.LevenbergMarquardt`` with its trust
region's constants set (`TRUST`).

The weighted cost goes to optimistix as a plain least-squares problem: per pair the 16 whitened residuals
``W r`` times ``sqrt(rho(s) / s)`` (`robust_ratio`), whose squared norm is ``rho(s)`` exactly; same optimum as the
hand-written solver's IRLS, and the implicit adjoint linearises the exact gradient of that cost (the robust
loss's curvature included).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ...geometry import corners
from ._lineax_sparse import SparseHessian, SparseNormalLM, structure
from ._normal import free_index, linearise, linearise_weighted
from ._residuals import all_residuals, robust_ratio, whitening


class OptxSolution(NamedTuple):
    """``params (N, 4)`` (angles not wrapped), ``steps`` taken, ``converged`` (``optx.RESULTS.successful``)."""

    params: jax.Array
    steps: jax.Array
    converged: jax.Array


def _weighted_residuals(params, pairs, z, sqrt_w, pts, white, loss: str, scale):
    """``(M, 16)`` residuals whose squared norms are the pairs' ``w_m rho(s_m)`` (module docstring)."""
    r = all_residuals(params, pairs, z, jnp.ones_like(sqrt_w), pts)
    rw = jnp.einsum("mab,mb->ma", white, r) * sqrt_w[:, None]
    s = jnp.sum(rw**2, -1)
    return rw * jnp.sqrt(robust_ratio(s, loss, scale))[:, None]


# optimistix's LM damps by ``lam = 1 / step_size`` (step size 1 at the start) on the scaled variables, whose
# normal diagonal is ``1 / MU0`` at the start: Marquardt's damping ``lam diag(J^T J)`` with ``mu = MU0``.
# Trust-region constants (high cutoff, low cutoff, high constant, low constant of ``optx.ClassicalTrustRegion``;
# optimistix's defaults 0.99, 0.01, 3.5, 0.25 let the damping fall only after a near-perfect model fit). Measured
# on the 1000-frame lawnmower problem of bench_correction.py (hand-written LM: 39 steps): defaults 70 steps;
# (0.5, 0.01, 3.5, 0.25) 39; the textbook (0.75, 0.25, 3, 0.5) 36; MU0 1e-2 64 and 1e-3 72 (at 250 frames).
MU0 = 1.0
TRUST = (0.75, 0.25, 3.0, 0.5)


def _jacobi(P, pairs, z, live, pts, white):
    """``(N, 4)`` the diagonal of the normal matrix at ``P`` (unit weights on the ``live`` pairs)."""
    if white is None:
        _, blocks, _ = linearise(P, pairs, z, live, pts)
    else:
        _, blocks, _, _ = linearise_weighted(P, pairs, z, live, pts, white, "none", 1.0)
    diag = jnp.zeros((P.shape[0], 4), P.dtype)
    diag = diag.at[pairs[:, 0]].add(jnp.diagonal(blocks[:, :4, :4], axis1=1, axis2=2))
    return diag.at[pairs[:, 1]].add(jnp.diagonal(blocks[:, 4:, 4:], axis1=1, axis2=2))


@functools.partial(jax.jit, static_argnames=("ncol1", "ncol2", "max_steps", "rtol", "atol", "loss", "mu0",
                                             "trust"))
def _sparse_core(P, pairs, z, sqrt_w, pts, free_pad, a, b, real, colour1, colour2, ncol1, ncol2, max_steps, rtol,
                 atol, white=None, loss="none", scale=1.0, mu0=MU0, trust=TRUST):
    """`OptxSolution` (``params`` over all of ``P (N, 4)``) by optimistix LM with `SparseNormalLM` and
    `SparseHessian` (`sparse_solution` builds the structure). ``free_pad (Fcap,)``: the free frames, the dummy
    variables pointing at a scratch row ``N`` that no pair reads."""
    P = jnp.asarray(P)
    base = jnp.concatenate([P, P[:1]])  # + the scratch row of the dummy variables
    live = (sqrt_w > 0).astype(P.dtype)
    diag = _jacobi(P, pairs, z, live, pts, white)
    col = jnp.where(real[:, None],
                    jnp.sqrt(mu0 / jnp.maximum(jnp.concatenate([diag, diag[:1]])[free_pad], 1e-12)), 1.0)
    col = jax.lax.stop_gradient(col)

    def fn(y, args):
        z_, w_, base_, white_, scale_ = args
        p = base_.at[free_pad].set(y * col)[:-1]
        if white_ is None:
            return all_residuals(p, pairs, z_, w_, pts)
        return _weighted_residuals(p, pairs, z_, w_, pts, white_, loss, scale_)

    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol,
                                     linear_solver=SparseNormalLM(a, b, colour1, real, ncol1))
    solver = eqx.tree_at(lambda s: s.search, solver, optx.ClassicalTrustRegion(*trust))
    adjoint = optx.ImplicitAdjoint(linear_solver=SparseHessian(a, b, colour2, real, ncol2))
    y0 = jax.lax.stop_gradient(base[free_pad] / col)
    sol = optx.least_squares(fn, solver, y0, args=(z, sqrt_w, base, white, scale), max_steps=max_steps,
                             throw=False, adjoint=adjoint)
    ok = sol.result == optx.RESULTS.successful
    return OptxSolution(base.at[free_pad].set(sol.value * col)[:-1], sol.stats["num_steps"], ok)


def sparse_solution(P, pairs, z, sqrt_w, pts, fixed_mask: np.ndarray, m: int, f_cap: int | None = None, *,
                    max_steps: int, rtol: float, atol: float, white=None, loss: str = "none", scale=1.0,
                    adjoint: bool = True, mu0: float = MU0, trust=TRUST) -> OptxSolution:
    """Optimistix LM over the block-sparse structure (module docstring). ``P (N, 4)``, ``pairs (Mcap, 2)`` (numpy:
    the structure is built on the host; the first ``m`` real, the rest zero-weight padding), ``z (Mcap, 4)``,
    ``sqrt_w (Mcap,)``, ``fixed_mask (N,)``; ``f_cap``: the padded count of free variables (None: exact).
    ``adjoint`` False skips the adjoint's colouring (a caller that never differentiates). Differentiable in
    ``P``, ``z``, ``sqrt_w``, ``white`` and ``scale`` through ``optx.ImplicitAdjoint``."""
    fi = free_index(fixed_mask)
    free = np.flatnonzero(~fixed_mask)
    f_cap = len(free) if f_cap is None else int(f_cap)
    pairs_np = np.asarray(pairs)
    a, b, real, c1, k1, c2, k2 = structure(pairs_np, fi, m, f_cap, len(pairs_np), adjoint=adjoint)
    free_pad = np.full(f_cap, len(fixed_mask), np.int32)
    free_pad[: len(free)] = free
    dev = jax.device_put
    return _sparse_core(P, dev(pairs_np.astype(np.int32)), z, sqrt_w, pts, dev(free_pad), dev(a), dev(b), dev(real),
                        dev(c1), dev(c2), k1, k2, int(max_steps), float(rtol), float(atol), white=white, loss=loss,
                        scale=scale, mu0=float(mu0), trust=tuple(trust))


@functools.partial(jax.jit, static_argnames=("max_steps", "rtol", "atol", "cg_rtol", "cg_atol", "cg_max_steps",
                                             "loss"))
def _optx_solution(init, pairs, z, sqrt_w, pts, free, max_steps, rtol, atol, cg_rtol, cg_atol, cg_max_steps,
                   white=None, loss="none", scale=1.0):
    """`OptxSolution` by optimistix LM on Jacobi-scaled free variables ``y = p / scale``; ``white`` None: the
    paper's cost, else the weighted cost with that whitening, ``loss`` and ``scale``.

    Jitted as a whole: the residual closure is rebuilt on every trace, so without the outer jit optimistix
    would recompile its solve at every call."""
    init = jnp.asarray(init)
    # Jacobi scaling: columns of unit norm, so CG on the normal equations sees s/theta (~1) and tx/ty (~1e3 px)
    # alike. A constant change of variables: stop_gradient keeps the implicit adjoint exact.
    if white is None:
        _, blocks, _ = linearise(init, pairs, z, jnp.ones(len(pairs)), pts)
    else:
        _, blocks, _, _ = linearise_weighted(init, pairs, z, jnp.ones(len(pairs)), pts, white, "none", 1.0)
    diag = jnp.zeros((init.shape[0], 4))
    diag = diag.at[pairs[:, 0]].add(jnp.diagonal(blocks[:, :4, :4], axis1=1, axis2=2))
    diag = diag.at[pairs[:, 1]].add(jnp.diagonal(blocks[:, 4:, 4:], axis1=1, axis2=2))
    col = jax.lax.stop_gradient(1.0 / jnp.sqrt(jnp.maximum(diag[free], 1e-12)))

    def fn(y, a):
        z_, w_, base, white_, scale_ = a
        p = base.at[free].set(y * col)
        if white_ is None:
            return all_residuals(p, pairs, z_, w_, pts)
        return _weighted_residuals(p, pairs, z_, w_, pts, white_, loss, scale_)

    solver = optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.CG(rtol=cg_rtol, atol=cg_atol, max_steps=cg_max_steps))
    )
    y0 = jax.lax.stop_gradient(init[free] / col)
    sol = optx.least_squares(fn, solver, y0, args=(z, sqrt_w, init, white, scale), max_steps=max_steps, throw=False,
                             adjoint=optx.ImplicitAdjoint())
    ok = sol.result == optx.RESULTS.successful
    return OptxSolution(init.at[free].set(sol.value * col), sol.stats["num_steps"], ok)


class OptimistixLM:
    """``optx.LevenbergMarquardt(rtol, atol)`` with ``lx.Normal(lx.CG(cg_rtol, cg_atol, cg_max_steps))``."""

    def __init__(self, max_steps: int, rtol: float, atol: float, cg_rtol: float = 1e-10, cg_atol: float = 1e-10,
                 cg_max_steps: int | None = None):
        self.kw = dict(max_steps=int(max_steps), rtol=float(rtol), atol=float(atol), cg_rtol=float(cg_rtol),
                       cg_atol=float(cg_atol), cg_max_steps=cg_max_steps)

    def solve(self, init, pairs, z, sqrt_w, pts, free, white=None, loss: str = "none", scale=1.0) -> OptxSolution:
        """JAX arrays in and out (differentiable in ``z``, ``sqrt_w``, ``init``, ``white`` and ``scale``)."""
        return _optx_solution(init, pairs, z, sqrt_w, pts, free, white=white, loss=loss, scale=scale, **self.kw)


class _Sparse:
    """`sparse_solution` behind `OptimistixLM.solve`'s signature (``free`` unused: from ``fixed_mask``)."""

    def __init__(self, pairs: np.ndarray, fixed_mask: np.ndarray, max_steps: int, rtol: float, atol: float):
        self.pairs, self.fixed_mask = pairs, fixed_mask
        self.kw = dict(max_steps=int(max_steps), rtol=float(rtol), atol=float(atol))

    def solve(self, init, pairs, z, sqrt_w, pts, free, white=None, loss: str = "none", scale=1.0) -> OptxSolution:
        return sparse_solution(init, self.pairs, z, sqrt_w, pts, self.fixed_mask, len(self.pairs), white=white,
                               loss=loss, scale=scale, **self.kw)


def corrected_params(
    init,
    pairs,
    z,
    width: float,
    height: float,
    *,
    fixed: Sequence[int] = (0,),
    weights=None,
    cost: str = "paper",
    pair_cov=None,
    robust_loss: str = "none",
    robust_scale=3.0,
    max_steps: int = 100,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    cg_rtol: float = 1e-10,
    cg_atol: float = 1e-10,
    cg_max_steps: int | None = None,
) -> jax.Array:
    """The corrected ``(N, 4)`` trajectory by optimistix LM, as a differentiable JAX function.

    ``init (N,4)``, ``pairs (M,2)`` int, ``z (M,4)`` observed ``iHj``, ``weights (M,)`` (> 0, default 1).
    ``cost="paper"``: ``sum w ||r||^2`` (Eq. 4); ``cost="weighted"``: ``sum w rho(|W r|^2)`` with ``W`` the
    whitening by ``pair_cov (M, 4, 4)`` and the robust loss ``robust_loss`` (static) of scale ``robust_scale``
    (`correct_trajectory`). ``fixed`` is static (a Python sequence). Differentiable with respect to ``z``,
    ``weights``, ``init``, ``pair_cov`` and ``robust_scale`` through ``optx.ImplicitAdjoint`` (the implicit
    function theorem at the optimum), e.g.::

        g = jax.grad(lambda z: loss(corrected_params(init, pairs, z, w, h)))(z)

    With concrete ``pairs`` (numpy or a concrete array) the LM step and the adjoint are sparse solves
    (`sparse_solution`); traced ``pairs`` have no host structure, so they go to `OptimistixLM` (matrix-free CG,
    ``cg_*``) with optimistix's default adjoint solve, a dense ``4F x 4F`` matrix (a few hundred frames at most).
    Unlike `correct_trajectory` it neither validates its inputs nor pads shapes. The adjoint is exact only at a
    converged optimum: keep the tolerances tight.
    """
    n = np.shape(init)[0]
    fixed_mask = np.zeros(n, bool)
    fixed_mask[np.asarray(list(fixed), np.int64)] = True
    free = jnp.asarray(np.flatnonzero(~fixed_mask))
    try:
        pairs_np = np.asarray(pairs, np.int32)
    except jax.errors.TracerArrayConversionError:
        pairs_np = None
    pairs = jnp.asarray(pairs, jnp.int32)
    z = jnp.asarray(z, jnp.float64)
    sqrt_w = jnp.ones(pairs.shape[0]) if weights is None else jnp.sqrt(jnp.asarray(weights, jnp.float64))
    pts = corners(width, height)
    white = None
    if cost == "weighted":
        white = whitening(z, jnp.asarray(pair_cov, jnp.float64), pts)
    if pairs_np is None:
        solver = OptimistixLM(max_steps, rtol, atol, cg_rtol, cg_atol, cg_max_steps)
    else:
        solver = _Sparse(pairs_np, fixed_mask, max_steps, rtol, atol)
    loss = robust_loss if cost == "weighted" else "none"
    scale = jnp.asarray(robust_scale, jnp.float64)
    start = jnp.asarray(init, jnp.float64)
    if white is not None:  # continuation: the paper's cost, then the whitened least squares (`correct_trajectory`)
        stages = [(None, "none")] + ([(white, "none")] if loss != "none" else [])
        for w_, l_ in stages:
            first = solver.solve(start, pairs, z, sqrt_w, pts, free, white=w_, loss=l_, scale=scale).params
            start = start.at[free].set(jax.lax.stop_gradient(first[free]))  # fixed frames keep init (and gradient)
    return solver.solve(start, pairs, z, sqrt_w, pts, free, white=white, loss=loss, scale=scale).params
