"""Lineax solvers over the block-sparse structure of a correction: what optimistix's LM and its implicit adjoint
solve with, instead of a dense ``4F x 4F`` matrix.

Each residual block (one pair, 16 rows) touches two frames, so the Jacobian over the free frames' variables
``y (F, 4)`` has two nonzero ``16 x 4`` blocks per pair, and the cost's Hessian one ``4 x 4`` block per pair and
per frame. Neither solver needs to know the residual function: both read the operator lineax hands them by
compressed products (Curtis-Powell-Reid), one product per colour and component of a colouring of the frames:

- `SparseNormalLM` (the LM step): optimistix hands the tall operator ``y -> (J y, sqrt(lam) y)`` and the vector
  ``(r, 0)``. With a distance-1 colouring (the two frames of a pair have different colours) ``4 C`` Jacobian
  products give every pair's ``16 x 8`` block exactly; the per-pair ``8 x 8`` normal blocks are summed into the
  sparse damped normal matrix ``J^T J + lam I`` and solved on the host (`_normal.factor`, SuperLU) through
  ``jax.pure_callback``. The least-squares solution of the tall system is exactly that normal solve.
- `SparseHessian` (``optx.ImplicitAdjoint``): the square, symmetric Hessian of the cost at the optimum (a
  ``JacobianLinearOperator`` of the gradient). With a distance-2 colouring (no two frames with a common
  neighbour, or adjacent, share a colour) ``4 C`` Hessian-vector products give every ``4 x 4`` block exactly.
  Symmetric, so `transpose` is the identity on its state: the reverse-mode (transposed) solve of the implicit
  function theorem uses the same sparse factorisation.

Shapes are static per capacity (`_normal.capacity`): the free variables are padded to ``Fcap`` dummy frames
(no residual touches them; their rows of the system are set to the identity on the host) and the colour count
to ``ncol`` (empty colours give zero products), so an online series of corrections compiles once per capacity.
"""

from __future__ import annotations

import functools
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._normal import NormalPattern, factor


# ------------------------------------------------------------------------------------------ colourings (host)
def _adjacency(a: np.ndarray, b: np.ndarray, n_free: int) -> sp.csr_matrix:
    keep = (a >= 0) & (b >= 0) & (a != b)
    rows = np.concatenate([a[keep], b[keep]])
    cols = np.concatenate([b[keep], a[keep]])
    A = sp.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_free, n_free))
    A.sum_duplicates()
    return A


def _greedy(adj: sp.csr_matrix) -> np.ndarray:
    """Greedy colouring in index order: each vertex the smallest colour none of its neighbours has."""
    n = adj.shape[0]
    colour = np.full(n, -1, np.int64)
    indptr, indices = adj.indptr, adj.indices
    for v in range(n):
        used = colour[indices[indptr[v] : indptr[v + 1]]]
        used = used[used >= 0]
        c = 0
        if len(used):
            mark = np.zeros(len(used) + 1, bool)
            mark[used[used <= len(used)]] = True
            c = int(np.argmin(mark))
        colour[v] = c
    return colour


def frame_colours(a: np.ndarray, b: np.ndarray, n_free: int, distance: int) -> np.ndarray:
    """``(n_free,)`` colours of the free frames such that frames at graph distance ``<= distance`` (1: the two
    frames of a pair; 2: also two frames with a common neighbour) differ. ``a, b (M,)``: each pair's free-frame
    indices, -1 for a fixed frame or a padded pair."""
    adj = _adjacency(np.asarray(a), np.asarray(b), n_free)
    if distance == 2:
        adj = ((adj + adj @ adj) > 0).astype(np.int8).tocsr()
        adj.setdiag(0)
        adj.eliminate_zeros()
    return _greedy(adj)


def colour_capacity(n: int) -> int:
    """Static colour count: the next power of two, at least 8 (few compilations as the graph grows)."""
    cap = 8
    while cap < n:
        cap *= 2
    return cap


def _tangents(colour: jax.Array, ncol: int, dtype) -> jax.Array:
    """``(4 ncol, F, 4)``: tangent ``4 c + k`` is component ``k`` of every frame of colour ``c``."""
    onehot = (colour[None, :] == jnp.arange(ncol)[:, None]).astype(dtype)  # (ncol, F)
    return (onehot[:, None, :, None] * jnp.eye(4, dtype=dtype)[None, :, None, :]).reshape(4 * ncol, -1, 4)


# ---------------------------------------------------------------------------------------- host solves
@functools.lru_cache(maxsize=8)
def _pattern(key: bytes, n_free: int, m: int) -> NormalPattern:
    ab = np.frombuffer(key, np.int32).reshape(2, m)
    pairs = np.where(ab < 0, n_free, ab).T  # a fixed frame / padded pair -> a sentinel frame outside the free set
    return NormalPattern(pairs, np.concatenate([np.arange(n_free), [-1]]), n_free)


def _solve_normal(a, b, blocks, grads, lam, real, rhs_extra):
    """Host: ``(sum_m blocks_m + lam I) x = sum_m grads_m + rhs_extra`` over ``4 F`` variables, dummy rows the
    identity. ``blocks (M, 8, 8)``, ``grads (M, 8)``; returns ``x (F, 4)`` (NaN where the factorisation fails)."""
    a, b, real = np.asarray(a, np.int32), np.asarray(b, np.int32), np.asarray(real)
    pattern = _pattern(np.concatenate([a, b]).tobytes(), len(real), len(a))
    data, g = pattern.assemble(np.asarray(blocks), np.asarray(grads))
    g = g + np.asarray(rhs_extra).reshape(-1)
    dummy = ~np.repeat(real, 4)
    data[pattern.diag_slots] += float(lam)
    data[pattern.diag_slots[dummy]] = 1.0
    g[dummy] = 0.0
    try:
        x = factor(pattern.matrix(data)).solve(g)
    except RuntimeError:  # singular (an unobservable frame): let the caller see NaN
        x = np.full_like(g, np.nan)
    return x.reshape(-1, 4)


def _solve_hessian(a, b, off, diag, real, rhs):
    """Host: ``H x = rhs`` with ``H`` from its pair blocks ``off (M, 4, 4)`` (``H[a_m, b_m]``; a repeated pair
    counted once) and frame blocks ``diag (F, 4, 4)``, symmetrised; dummy rows the identity."""
    a, b, real = np.asarray(a), np.asarray(b), np.asarray(real)
    n = 4 * len(real)
    ok = (a >= 0) & (b >= 0) & (a != b)
    lo, hi = np.minimum(a, b)[ok], np.maximum(a, b)[ok]
    _, first = np.unique(lo * len(real) + hi, return_index=True)
    sel = np.flatnonzero(ok)[first]
    k = np.arange(4)
    r_off = (4 * a[sel, None, None] + k[None, :, None]).repeat(4, 2)
    c_off = (4 * b[sel, None, None] + k[None, None, :]).repeat(4, 1)
    f = np.arange(len(real))
    r_d = (4 * f[:, None, None] + k[None, :, None]).repeat(4, 2)
    c_d = (4 * f[:, None, None] + k[None, None, :]).repeat(4, 1)
    off = np.asarray(off)[sel]
    diag = np.asarray(diag).copy()
    diag[~real] = np.eye(4)
    rows = np.concatenate([r_off.ravel(), c_off.ravel(), r_d.ravel()])
    cols = np.concatenate([c_off.ravel(), r_off.ravel(), c_d.ravel()])
    vals = np.concatenate([off.ravel(), off.ravel(), diag.ravel()])  # H[b, a] = H[a, b]^T
    A = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
    A = 0.5 * (A + A.T)
    rhs = np.where(np.repeat(real, 4), np.asarray(rhs).reshape(-1), 0.0)
    try:
        x = spla.splu(A.tocsc()).solve(rhs)
    except RuntimeError:
        x = np.full_like(rhs, np.nan)
    return x.reshape(-1, 4)


def _callback(fn, shape, *args):
    return jax.pure_callback(fn, jax.ShapeDtypeStruct(shape, jnp.float64), *args, vmap_method="sequential")


def _result(x):
    return lx.RESULTS.where(jnp.all(jnp.isfinite(x)), lx.RESULTS.successful, lx.RESULTS.singular)


# ------------------------------------------------------------------------------------------ the solvers
class _BlockSparse(lx.AbstractLinearSolver):
    """The structure shared by both solvers. ``a, b (M,)``: each pair's free-frame indices (-1: a fixed frame or
    a padded pair); ``colour (F,)``: a colouring of the free frames (``ncol`` colours, static); ``real (F,)``:
    False for the dummy frames that pad ``F`` to its capacity."""

    a: jax.Array
    b: jax.Array
    colour: jax.Array
    real: jax.Array
    ncol: int = eqx.field(static=True)

    def conj(self, state, options: dict[str, Any]):
        return state, options  # real

    def assume_full_rank(self) -> bool:
        return True


class SparseNormalLM(_BlockSparse):
    """The damped Gauss-Newton step of ``optx.LevenbergMarquardt``: the least-squares solution of
    ``[J; sqrt(lam) I] x = [u; v]``, i.e. ``(J^T J + lam I) x = J^T u + sqrt(lam) v``, by a sparse factorisation.
    Needs a residual of shape ``(M, 16)`` (one row per pair) and ``y (F, 4)``; ``colour`` distance-1."""

    def init(self, operator, options: dict[str, Any]):
        E = _tangents(self.colour, self.ncol, jnp.float64)
        res, damped = jax.vmap(operator.mv)(E)  # (4 ncol, M, 16), (4 ncol, F, 4)
        sqrt_lam = jnp.sum(damped * E) / jnp.maximum(jnp.sum(E * E), 1.0)
        P = res.reshape(self.ncol, 4, res.shape[1], res.shape[2])
        m = jnp.arange(res.shape[1])

        def side(v):
            cols = P[jnp.maximum(self.colour[jnp.maximum(v, 0)], 0), :, m, :]  # (M, 4, 16)
            return jnp.where((v >= 0)[:, None, None], cols, 0.0)

        Jt = jnp.concatenate([side(self.a), side(self.b)], 1)  # (M, 8, 16): J_m^T
        return Jt, sqrt_lam

    def compute(self, state, vector, options: dict[str, Any]):
        Jt, sqrt_lam = state
        u, v = vector
        blocks = (Jt[:, :, None, :] * Jt[:, None, :, :]).sum(-1)  # (M, 8, 8)
        grads = (Jt * u.reshape(u.shape[0], 1, -1)).sum(-1)  # (M, 8)
        x = _callback(_solve_normal, self.colour.shape + (4,), self.a, self.b, blocks, grads, sqrt_lam**2,
                      self.real, sqrt_lam * v)
        return x, _result(x), {}

    def transpose(self, state, options: dict[str, Any]):
        raise NotImplementedError("SparseNormalLM is not differentiated: the LM loop runs under "
                                  "optx.ImplicitAdjoint, whose solve is SparseHessian")


class SparseHessian(_BlockSparse):
    """``H x = b`` for the symmetric block-sparse ``H`` of a square operator over ``y (F, 4)`` (the cost's
    Hessian in ``optx.ImplicitAdjoint``), by a sparse LU; ``colour`` distance-2."""

    def init(self, operator, options: dict[str, Any]):
        F = self.colour.shape[0]
        E = _tangents(self.colour, self.ncol, jnp.float64)
        HE = jax.vmap(operator.mv)(E).reshape(self.ncol, 4, F, 4)  # [colour, column comp, frame, row comp]
        f = jnp.arange(F)
        diag = jnp.swapaxes(HE[self.colour, :, f, :], 1, 2)  # (F, 4 rows, 4 cols): H[f, f]
        ok = (self.a >= 0) & (self.b >= 0)
        a, b = jnp.maximum(self.a, 0), jnp.maximum(self.b, 0)
        off = jnp.swapaxes(HE[self.colour[b], :, a, :], 1, 2)  # (M, 4, 4): H[a_m, b_m]
        return jnp.where(ok[:, None, None], off, 0.0), diag

    def compute(self, state, vector, options: dict[str, Any]):
        off, diag = state
        x = _callback(_solve_hessian, self.colour.shape + (4,), self.a, self.b, off, diag, self.real, vector)
        return x, _result(x), {}

    def transpose(self, state, options: dict[str, Any]):
        return state, options  # symmetric (the host solve symmetrises)


def structure(pairs: np.ndarray, free_index: np.ndarray, m_real: int, f_cap: int, m_cap: int,
              adjoint: bool = True):
    """``(a, b, real, colour1, ncol1, colour2, ncol2)`` for the solvers: the padded pairs ``pairs (m_cap, 2)``
    (the first ``m_real`` real) in free-frame indices (``free_index (N,)``, -1 for fixed frames), ``f_cap``
    variables' frames of which the first ``free_index.max() + 1`` real. ``adjoint`` False: no distance-2
    colouring (``colour2`` all -1: nothing will differentiate the solve)."""
    ab = np.full((2, m_cap), -1, np.int32)
    ab[:, :m_real] = free_index[np.asarray(pairs[:m_real]).T]
    n_free = int(free_index.max()) + 1 if len(free_index) else 0
    real = np.zeros(f_cap, bool)
    real[:n_free] = True
    c1 = np.zeros(f_cap, np.int32)
    c2 = np.zeros(f_cap, np.int32)
    c1[:n_free] = frame_colours(ab[0], ab[1], n_free, 1)
    c2[:n_free] = frame_colours(ab[0], ab[1], n_free, 2) if adjoint else -1
    c1[n_free:], c2[n_free:] = -1, -1  # dummy frames: in no tangent
    k1 = colour_capacity(int(c1.max(initial=0)) + 1)
    k2 = colour_capacity(int(c2.max(initial=0)) + 1)
    return ab[0], ab[1], real, c1, k1, c2, k2
