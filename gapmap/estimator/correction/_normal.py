"""The normal matrix of a correction and its covariance, shared by the online correction and the replay.

Each residual touches two frames, so the Gauss-Newton normal matrix ``J^T W J`` over the free frames is block
sparse: 4x4 blocks on the diagonal and at every pair. `linearise` gives, per pair, the cost, the ``8x8`` block and
the ``8``-gradient in ONE jit program (after jaxls's `_sparse_matrices.py`: per-cost blocks, then a scatter):

- ``"paper"`` cost (Eq. 4): ``cost = sum_m w_m |r_m|^2``, blocks ``w_m J_m^T J_m``, gradients ``w_m J_m^T r_m``
  (``r_m`` the 16 corner residuals, `pair_residuals`);
- ``"weighted"`` cost: ``cost = sum_m w_m rho(|W_m r_m|^2)`` (``W_m`` the pair's whitening, `whitening`), blocks
  ``w_m rho'(s_m) (W_m J_m)^T (W_m J_m)`` (IRLS: the Gauss-Newton blocks at the pairs' robust weights, without the
  ``rho''`` term), gradients ``w_m rho'(s_m) (W_m J_m)^T W_m r_m``.

Two assemblies of the same blocks: `NormalPattern` (host, scipy CSC; what the sparse LM factorises and the
online covariance inverts) and `dense_normal` (JAX, differentiable; what the replay uses). The covariance at the
optimum (after jaxls's `_covariance.py`) is first-order: ``noise^2 N^-1`` over the free frames with
``noise = corner_noise_px`` for the paper's cost and ``1`` for the weighted cost (its residuals are whitened
already; at the IRLS weights of the optimum, i.e. the robust loss's down-weighting counted as information lost).
`sqrt_covariance_host` / `sqrt_covariance_jax` give its square root ``noise L^-T`` (``N = L L^T``); `place_sqrt`
puts it in the trajectory's frame-major factor with each HELD frame's block the Cholesky factor of its marginal
(what `DenseEKF.correct` does): held frames do not move, so their rows of the factor are zero otherwise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import lapack

from ..._errors import GapmapError
from ._residuals import pair_fn, robust_rho, robust_weight

# Padded jit shapes: 1024, 4096, ... (x4), so an online run of 1000 frames / ~3000 pairs compiles each kernel
# about twice; padding costs little (the per-pair kernels are O(capacity), ~ms).
MIN_CAPACITY = 1024
GROWTH = 4


def capacity(n: int) -> int:
    """Smallest ``1024 * 4^k >= n``: jit shapes grow geometrically, few compilations."""
    cap = MIN_CAPACITY
    while cap < int(n):
        cap *= GROWTH
    return cap


def _pair_jacobians(params, pairs, z, pts):
    """``(r (M, 16), J (M, 16, 8))``: residuals and their Jacobian in one forward pass (8 pushed tangents)."""
    x8 = jnp.concatenate([params[pairs[:, 0]], params[pairs[:, 1]]], -1)

    def one(x, zm):
        r, jvp = jax.linearize(lambda y: pair_fn(y, zm, pts), x)
        return r, jax.vmap(jvp, out_axes=1)(jnp.eye(8, dtype=x.dtype))

    return jax.vmap(one)(x8, z)


@jax.jit
def linearise(params, pairs, z, sqrt_w, pts):
    """The paper's cost: ``(cost, blocks J_m^T J_m (M, 8, 8), gradients J_m^T r_m (M, 8))`` (weights ``sqrt_w^2``)."""
    r, J = _pair_jacobians(params, pairs, z, pts)
    r, J = r * sqrt_w[:, None], J * sqrt_w[:, None, None]
    # Broadcast-and-sum beats a batched 16x8 einsum on XLA CPU here.
    return jnp.sum(r**2), (J[:, :, :, None] * J[:, :, None, :]).sum(1), (J * r[:, :, None]).sum(1)


def _linearise_weighted(params, pairs, z, sqrt_w, pts, white, loss: str, scale):
    r, J = _pair_jacobians(params, pairs, z, pts)
    rw = jnp.einsum("mab,mb->ma", white, r) * sqrt_w[:, None]  # (M, 16)
    Jw = jnp.einsum("mab,mbc->mac", white, J) * sqrt_w[:, None, None]  # (M, 16, 8)
    s = jnp.sum(rw**2, -1)
    w = robust_weight(s, loss, scale)
    blocks = w[:, None, None] * jnp.einsum("mai,maj->mij", Jw, Jw)
    grads = w[:, None] * jnp.einsum("mai,ma->mi", Jw, rw)
    return jnp.sum(robust_rho(s, loss, scale)), blocks, grads, w


linearise_weighted = jax.jit(_linearise_weighted, static_argnames="loss")
linearise_weighted.__doc__ = """The weighted cost: ``(cost, blocks (M, 8, 8), gradients (M, 8), IRLS weights (M,))`` with
``white (M, 16, 16)`` the pairs' whitening, ``loss`` static, ``scale`` the robust scale (module docstring)."""


def free_index(fixed_mask: np.ndarray) -> np.ndarray:
    """``(N,)`` each frame's index among the free frames, -1 for a fixed one."""
    free = np.flatnonzero(~fixed_mask)
    out = np.full(len(fixed_mask), -1, np.int64)
    out[free] = np.arange(len(free))
    return out


class NormalPattern:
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


def factor(A: sp.csc_matrix):
    """SuperLU of a symmetric positive definite ``A``: symmetric ordering, no pivoting (a Cholesky's fill)."""
    return spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


# ------------------------------------------------------------------------------------ covariance (host)
def _cholesky(A: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of a symmetric positive definite ``A (n, n)`` (LAPACK dpotrf, in place on a copy;
    the strict upper triangle of the result is garbage)."""
    L, info = lapack.dpotrf(A, lower=1, clean=0)
    if info != 0:
        raise GapmapError("correction: the normal matrix is singular at the optimum (an unobservable frame)")
    return L


def dense_spd_inverse(A: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite matrix by LAPACK potrf/potri (4x cheaper than SuperLU with
    an identity right-hand side here); the output is dense, so O(n^3) is the floor of this form."""
    inv, info = lapack.dpotri(_cholesky(A), lower=1)
    return np.tril(inv) + np.tril(inv, -1).T


def sqrt_spd_inverse(A: np.ndarray) -> np.ndarray:
    """``L^-T (n, n)`` (upper triangular) with ``A = L L^T``, so ``L^-T L^-1 = A^-1``: potrf + trtri, n^3 / 3 flops
    each, against n^3 for potrf + potri (and no refactorisation of the inverse afterwards)."""
    Linv, info = lapack.dtrtri(_cholesky(A), lower=1, overwrite_c=1)
    if info != 0:
        raise GapmapError("correction: the normal matrix is singular at the optimum (an unobservable frame)")
    return np.tril(Linv).T


def trajectory_covariance_host(pattern: NormalPattern, data: np.ndarray, free: np.ndarray, n: int, noise: float,
                               sqrt: bool) -> np.ndarray:
    """``(4n, 4n)`` frame-major: ``noise^2 N^-1`` (or, ``sqrt``, its square root ``noise L^-T``) over the free
    frames, zeros for the fixed ones."""
    out = np.zeros((4 * n, 4 * n))
    if len(free):
        normal = pattern.matrix(data).toarray()
        block = noise * sqrt_spd_inverse(normal) if sqrt else noise**2 * dense_spd_inverse(normal)
        idx = (4 * free[:, None] + np.arange(4)).reshape(-1)
        out[np.ix_(idx, idx)] = block
    return out


# ------------------------------------------------------------------------------------- covariance (JAX)
def dense_normal(blocks: jax.Array, pairs: jax.Array, n: int) -> jax.Array:
    """``(4n, 4n)`` the normal matrix over ALL ``n`` frames (frame-major) from per-pair ``blocks (M, 8, 8)``."""
    idx = 4 * jnp.repeat(pairs, 4, axis=1) + jnp.tile(jnp.arange(4), 2)  # (M, 8) state indices
    return jnp.zeros((4 * n, 4 * n), blocks.dtype).at[idx[:, :, None], idx[:, None, :]].add(blocks)


def sqrt_covariance_jax(normal_free: jax.Array, noise) -> jax.Array:
    """``noise L^-T`` with ``normal_free = L L^T`` (differentiable): ``cov = S S^T = noise^2 normal_free^-1``."""
    L = jnp.linalg.cholesky(0.5 * (normal_free + normal_free.T))
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(L.shape[0], dtype=L.dtype), lower=True)
    return noise * Linv.T


def place_sqrt(sqrt_free: jax.Array, free: np.ndarray, held: tuple[int, ...], held_marginals: jax.Array | None,
               size: int) -> jax.Array:
    """``(size, size)`` frame-major factor: ``sqrt_free`` at the free frames' rows and columns, each held frame's
    diagonal block the Cholesky factor of ``held_marginals[h] (4, 4)``, zeros elsewhere (frame 0, unused slots).
    ``free``: the free frames (numpy, static); ``held``: frames held at their filter marginal (static)."""
    idx = (4 * np.asarray(free)[:, None] + np.arange(4)).reshape(-1)
    S = jnp.zeros((size, size), sqrt_free.dtype).at[np.ix_(idx, idx)].set(sqrt_free)
    for h, f in enumerate(held):
        Pf = held_marginals[h]
        S = S.at[4 * f : 4 * f + 4, 4 * f : 4 * f + 4].set(jnp.linalg.cholesky(0.5 * (Pf + Pf.T)))
    return S
