"""Square-root EKF with update equations only (Elibol et al. 2016, Sec. 3).

State: the absolute similarity ``x_k = [s, theta, tx, ty]`` of every frame k to the mosaic frame (frame 0),
stacked as ``mean (C, 4)``, with covariance ``P = S S^T`` held by a square-root factor ``sqrt_cov (4C, 4C)``.
Frame 0 is the identity with zero covariance. Slots ``k >= count`` are unused: their mean is zero and their
rows and columns of ``S`` are zero, so they never influence anything.

Why the factor keeps zero columns: an update is ``S' = S (I - A F A^T)`` with ``A = S^T H^T``. A column of
``S`` that is zero gives a zero row of ``A`` and stays zero, so frame k can be augmented by writing
``diag(std)`` into the still-empty diagonal block ``(k, k)``; no triangular structure is needed.

Measurement update (block Potter / Andrews form, derived and checked against a Joseph-form EKF in
tests/test_ekf.py): with ``A = S^T H^T (4C, 4K)``, ``Sigma = A^T A + R = L L^T``, ``R = Lr Lr^T``,

    x' = x + S (A Sigma^-1 y),        S' = S - (S A) L^-T (L + Lr)^-1 A^T.

``H`` has two non-zero 4x4 blocks per observation, so ``A^T = H S`` is gathered from 8 rows of ``S`` per
observation, and ``Sigma``, ``L`` and ``F A^T = L^-T (L + Lr)^-1 A^T`` need only that thin block. The dense
factor is then visited twice (`_factor_passes`): ``S [A | u]`` as one big multi-threaded GEMM, with
``u = A Sigma^-1 y`` giving the mean increment, and ``S_b <- S_b - (S_b A) (F A^T)`` by blocks of rows, in
place in the donated buffer. A single fused pass (per block ``S_b [A | u]`` then the correction) measured
slower at every block size on the 2-core machine: its small GEMMs are compute-bound. Derivation of the factor
update: with ``X = L + Lr`` and ``F = L^-T X^-1``, ``T = I - A F A^T`` gives ``T T^T = I - A Sigma^-1 A^T`` because
``X X^T = L X^T + X L^T - A^T A`` (expand with ``A^T A = L L^T - Lr Lr^T``), so ``S' S'^T`` is the EKF
covariance ``P - P H^T Sigma^-1 H P``. Rows ``>= 4 count`` are zero and stay zero, so the pass stops there.

Capacity ``C`` is static; `ensure_capacity` grows it geometrically on the Python side (numpy padding, no
compilation), so a 1000-frame run compiles each kernel once per capacity (128, ..., 1024 with doubling: four
times; ``growth=4`` from 256: twice). The number ``K`` of one stacked update is static too (masked rows have no
effect, but cost full flops): use few sizes (the mapper: 1 for a lone link, ``1 + subset_size`` otherwise), so
the update compiles once per capacity and size.

Every kernel that returns a new state donates the old one: do not reuse a state after passing it in.
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import geometry
from .._errors import GapmapError


_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])  # geometry.identity() in numpy (jnp.asarray compiles a "stage")


class FilterState(eqx.Module):
    """EKF state: ``mean (C, 4)``, ``sqrt_cov (4C, 4C)`` with ``P = S S^T``, ``count ()`` int frames in use."""

    mean: jax.Array
    sqrt_cov: jax.Array
    count: jax.Array

    @property
    def capacity(self) -> int:
        return self.mean.shape[0]


def init_filter(capacity: int = 64) -> FilterState:
    """A filter holding frame 0 only: the identity, with zero covariance (built in numpy: no compilation)."""
    capacity = int(capacity)
    if capacity < 1:
        raise GapmapError(f"filter capacity must be at least 1, got {capacity}")
    mean = np.zeros((capacity, 4))
    mean[0] = _IDENTITY
    return FilterState(jax.device_put(mean), jax.device_put(np.zeros((4 * capacity, 4 * capacity))),
                       jax.device_put(np.int32(1)))


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _grow(state: FilterState, capacity: int) -> FilterState:
    """``state`` zero-padded to ``capacity`` frames, in numpy: a jitted pad would compile once per shape (and
    so would ``jnp.asarray`` of a numpy array, a "stage" program per shape in jax 0.10: use device_put)."""
    c0 = state.capacity
    mean = np.zeros((capacity, 4))
    mean[:c0] = np.asarray(state.mean)
    S = np.zeros((4 * capacity, 4 * capacity))
    S[: 4 * c0, : 4 * c0] = np.asarray(state.sqrt_cov)
    return FilterState(jax.device_put(mean), jax.device_put(S), state.count)


def ensure_capacity(state: FilterState, needed: int, growth: int = 2) -> FilterState:
    """``state`` with a capacity of at least ``needed`` frames, multiplying it by ``growth`` (>= 2) until it
    fits, so there are few distinct shapes (Python side, outside ``jit``)."""
    capacity = _capacity_for(state.capacity, needed, growth)
    return state if capacity == state.capacity else _grow(state, capacity)


def _capacity_for(capacity: int, needed: int, growth: int = 2) -> int:
    """``capacity`` multiplied by ``growth`` (>= 2) until it holds ``needed`` frames."""
    growth = int(growth)
    if growth < 2:
        raise GapmapError(f"filter capacity growth must be at least 2, got {growth}")
    while capacity < needed:
        capacity *= growth
    return capacity


def _append_frame(state: FilterState, do: jax.Array, mean: jax.Array, std: jax.Array) -> FilterState:
    """`augment` when ``do`` (traced bool), else ``state`` unchanged: one program for both."""
    k = state.count
    block = jnp.where(do, jnp.diag(std.astype(state.sqrt_cov.dtype)),
                      lax.dynamic_slice(state.sqrt_cov, (4 * k, 4 * k), (4, 4)))
    S = lax.dynamic_update_slice(state.sqrt_cov, block, (4 * k, 4 * k))
    x = state.mean.at[k].set(jnp.where(do, mean, state.mean[k]), mode="drop")
    return FilterState(x, S, k + do.astype(k.dtype))


@partial(jax.jit, donate_argnums=0)
def _augment(state: FilterState, generic_mean: jax.Array, generic_std: jax.Array) -> FilterState:
    return _append_frame(state, jnp.asarray(True), generic_mean, generic_std)


def augment(state: FilterState, generic_mean, generic_std, growth: int = 2) -> FilterState:
    """Append frame ``count`` with mean ``generic_mean (4,)`` and independent std ``generic_std (4,)``.

    Grows the capacity first (by ``growth``, see `ensure_capacity`) when the state is full (only possible
    outside ``jit``, where ``count`` is known). Concrete inputs go in as float64 numpy (no eager jax op).
    """
    if _is_concrete(state.count):
        state = ensure_capacity(state, int(state.count) + 1, growth)
    xp = np if _is_concrete(generic_mean) and _is_concrete(generic_std) else jnp
    return _augment(state, xp.asarray(generic_mean, xp.float64), xp.asarray(generic_std, xp.float64))


def _row_block(n: int, target: int) -> int:
    """The largest divisor of ``n`` not above ``target`` (static block height of the passes over S)."""
    return next(d for d in range(min(target, n), 0, -1) if n % d == 0)


def _n_blocks(count: jax.Array, rows_per_frame_block: int, total_blocks: int, dynamic: bool):
    """Blocks of rows a pass must visit: those holding frames ``< count`` (the rest of S is zero).

    ``dynamic=False`` visits all (static trip count: a ``fori_loop`` that stays reverse-differentiable)."""
    if not dynamic:
        return total_blocks
    return jnp.minimum((4 * count + rows_per_frame_block - 1) // rows_per_frame_block, total_blocks)


def _factor_passes(S: jax.Array, A: jax.Array, u: jax.Array, FAt: jax.Array, count: jax.Array, dynamic: bool):
    """``(S - (S A) FAt, S u)`` for ``S (n, w)``, ``A (w, r)``, ``u (w,)``, ``FAt (r, w)``: ``S [A | u]`` as one
    big (multi-threaded) GEMM, then the blocked in-place correction of the rows in use (``S - (S A) FAt``
    as written would materialise the product and read S once more)."""
    n, r = S.shape[0], A.shape[1]
    SAu = S @ jnp.concatenate([A, u[:, None]], 1)
    bs = _row_block(n, 128)

    def body(b, S):
        rows = lax.dynamic_slice_in_dim(S, b * bs, bs, 0)
        return lax.dynamic_update_slice_in_dim(S, rows - lax.dynamic_slice_in_dim(SAu[:, :r], b * bs, bs, 0) @ FAt,
                                               b * bs, 0)

    return lax.fori_loop(0, _n_blocks(count, bs, n // bs, dynamic), body, S), SAu[:, r]



def update(state: FilterState, i, j, z, R, mask, iterations: int = 2, append=None,
           growth: int = 2) -> FilterState:
    """One stacked update with K relative observations ``z_k = relative(x_i[k], x_j[k]) + v_k``.

    ``i, j (K,)`` int frame indices (``< count``), ``z (K, 4)`` observed ``iHj`` parameters, ``R (K, 4, 4)``
    their noise covariances (positive definite where ``mask``), ``mask (K,)`` bool: rows with ``False`` have no
    effect. The angle innovation is wrapped (`geometry.difference`); the updated angles are wrapped.

    ``iterations`` (static, default 2; the mapper passes ``filter.iterations``): 1 is the plain EKF. More
    relinearise at the updated mean (iterated EKF, Gauss-Newton on the same prior). Why it matters: a frame
    just augmented with generic values has its translation at the generic mean, so the Jacobian with respect
    to the OTHER frame's angle has a lever arm of that frame's distance from the origin, and a plain EKF update
    then moves the old frame's angle and inflates the new frame's covariance (recentring the new frame at
    ``x_{k-1} (+) z`` before the update removes that, and then 1 iteration suffices). Extra iterations are
    cheap: the relinearisation points (frames i, j only) come from the 8K gathered rows of S; the passes over
    S are the same whatever ``iterations`` is.

    ``append``: ``None`` or ``(mean (4,), std (4,))``: first append frame ``count`` with that mean and
    independent std (`augment`, growing the capacity by ``growth`` when full), in the same program as the
    update (the online mapper: one kernel per frame, and no separate augmentation program per capacity).
    The observations may then involve frame ``count``. With ``append=None`` nothing is appended.

    Inputs are normalised (int32 / float64 / bool arrays, in numpy when concrete: no eager jax op) before the
    jit-compiled kernel, so lists, numpy and jax arrays share one compilation per ``(capacity, K, iterations)``
    whether or not a frame is appended. Donates ``state``. Works under ``jit``/``grad``.
    """
    leaves = jax.tree_util.tree_leaves((state, i, j, z, R, mask, append))
    # Under a transformation (grad for noise tuning) the primal state is a residual of the backward pass,
    # so it must not be donated.
    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)
    xp = jnp if traced else np
    if append is not None and _is_concrete(state.count):
        state = ensure_capacity(state, int(state.count) + 1, growth)
    add = (xp.zeros(4), xp.ones(4)) if append is None else append
    args = (xp.asarray(i, xp.int32).reshape(-1), xp.asarray(j, xp.int32).reshape(-1),
            xp.asarray(z, xp.float64).reshape(-1, 4), xp.asarray(R, xp.float64).reshape(-1, 4, 4),
            xp.asarray(mask, bool).reshape(-1), xp.asarray(append is not None),
            xp.asarray(add[0], xp.float64).reshape(4), xp.asarray(add[1], xp.float64).reshape(4))
    return (_update_traced if traced else _update)(state, *args, int(iterations))


def _update_core(state: FilterState, i, j, z, R, mask, iterations: int, dynamic: bool):
    """The stacked update of ``state`` and its first pass's `Innovation` (the likelihood's terms, which `update`
    drops: XLA removes their triangular solve from its program)."""
    S, x0 = state.sqrt_cov, state.mean
    C4 = S.shape[0]
    K = z.shape[0]
    m = mask[:, None, None]
    R = jnp.where(m, R, jnp.eye(4, dtype=x0.dtype))  # masked rows: a harmless unit noise, zero H and innovation
    Lr = (jnp.eye(K, dtype=x0.dtype)[:, None, :, None] * jnp.linalg.cholesky(R)[:, :, None, :]).reshape(4 * K, 4 * K)
    Sr = S.reshape(C4 // 4, 4, S.shape[1])  # S may have more columns than rows (`ActiveSetSqrtEKF`)
    Si, Sj = Sr[i], Sr[j]  # (K, 4, 4C): the only rows of S the linearisation needs
    x0i, x0j = x0[i], x0[j]
    xi, xj = x0i, x0j
    innovation = None
    for it in range(max(int(iterations), 1)):
        Ji, Jj = geometry.relative_jacobians(xi, xj)
        Ji, Jj = jnp.where(m, Ji, 0.0), jnp.where(m, Jj, 0.0)
        # iterated-EKF innovation z - h(x) - H (x0 - x); the last term is zero on the first pass
        y = (geometry.difference(z, geometry.relative(xi, xj))
             - jnp.einsum("kab,kb->ka", Ji, geometry.difference(x0i, xi))
             - jnp.einsum("kab,kb->ka", Jj, geometry.difference(x0j, xj)))
        y = jnp.where(mask[:, None], y, 0.0).reshape(-1)
        At = (jnp.einsum("kab,kbn->kan", Ji, Si) + jnp.einsum("kab,kbn->kan", Jj, Sj)).reshape(4 * K, -1)  # H S
        L = jnp.linalg.cholesky(At @ At.T + Lr @ Lr.T)  # Sigma = H P H^T + R
        if it == 0:
            w = jax.scipy.linalg.solve_triangular(L, y, lower=True)
            innovation = Innovation(w.reshape(K, 4),
                                    jnp.where(mask[:, None], jnp.log(jnp.diagonal(L)).reshape(K, 4), 0.0))
        u = At.T @ jax.scipy.linalg.cho_solve((L, True), y)  # (4C,): x' = x0 + S u
        if it + 1 < iterations:  # the new linearisation point at frames i, j: from their rows of S
            xi, xj = x0i + jnp.einsum("kan,n->ka", Si, u), x0j + jnp.einsum("kan,n->ka", Sj, u)
            xi, xj = xi.at[:, 1].set(geometry.wrap_angle(xi[:, 1])), xj.at[:, 1].set(geometry.wrap_angle(xj[:, 1]))
    # F A^T = L^-T (L + Lr)^-1 A^T, by two triangular solves on the thin (4K, 4C) block.
    FAt = jax.scipy.linalg.solve_triangular(L, jax.scipy.linalg.solve_triangular(L + Lr, At, lower=True),
                                            lower=True, trans="T")
    S_new, dx = _factor_passes(S, At.T, u, FAt, state.count, dynamic)
    x = x0 + dx.reshape(x0.shape)
    return FilterState(x.at[:, 1].set(geometry.wrap_angle(x[:, 1])), S_new, state.count), innovation


def _update_kernel(state: FilterState, i, j, z, R, mask, do_append, append_mean, append_std, iterations: int,
                   dynamic: bool) -> FilterState:
    state = _append_frame(state, do_append, append_mean, append_std)
    return _update_core(state, i, j, z, R, mask, iterations, dynamic)[0]


# The online kernel visits only the rows in use (a dynamic trip count); the traced one (grad) all of them.
_update = jax.jit(partial(_update_kernel, dynamic=True), donate_argnums=0, static_argnums=9)
_update_traced = jax.jit(partial(_update_kernel, dynamic=False), static_argnums=9)


def virtual_update(state: FilterState, i, j, virtual_std, iterations: int = 2, rows: int = 1) -> FilterState:
    """A virtual link between frames ``i`` and ``j``: an identity observation with std ``virtual_std (4,)``.

    ``rows``: the static K of the stacked update to go through (padded with masked rows), so that virtual
    and real links share one compilation (pass ``filter.max_observations_per_frame``).
    """
    rows = max(int(rows), 1)
    xp = np if _is_concrete(virtual_std) else jnp  # a traced std when tuning the noise by gradient
    R = xp.concatenate([xp.diag(xp.asarray(virtual_std, xp.float64) ** 2)[None], xp.tile(xp.eye(4), (rows - 1, 1, 1))])
    z = np.tile(_IDENTITY, (rows, 1))
    ii, jj = np.zeros(rows, np.int32), np.zeros(rows, np.int32)
    ii[0], jj[0] = int(i), int(j)
    return update(state, ii, jj, z, R, np.arange(rows) == 0, iterations)


@jax.jit
def _full_covariance(S: jax.Array) -> jax.Array:
    return S @ S.T


def covariance(state: FilterState) -> np.ndarray:
    """``(4n, 4n)`` numpy: the joint covariance of the ``n = count`` frames in use (outside ``jit``; compiles
    once per capacity, not once per ``n``)."""
    n = int(state.count)
    return np.asarray(_full_covariance(state.sqrt_cov))[: 4 * n, : 4 * n]


@partial(jax.jit, static_argnames="jitter")
def psd_sqrt(P: jax.Array, jitter: float = 1e-12) -> jax.Array:
    """A square root ``S (n, n)`` with ``S S^T ~= P`` of a symmetric positive SEMI-definite ``P (n, n)``.

    Rows with a zero diagonal (fixed frames, unused slots) get zero rows. The rest is scaled to a
    correlation matrix (the state mixes units: s ~ 1, t ~ 1e3 px), factored by Cholesky with a relative
    ``jitter`` on the diagonal, and falls back to a clipped eigen-decomposition when Cholesky fails.
    """
    P = 0.5 * (P + P.T)
    dg = jnp.diag(P)
    active = dg > 0.0
    d = jnp.where(active, jnp.sqrt(jnp.where(active, dg, 1.0)), 0.0)
    dinv = jnp.where(active, 1.0 / jnp.where(active, d, 1.0), 0.0)
    Pn = P * dinv[:, None] * dinv[None, :]
    Pn = jnp.where(active[:, None] & active[None, :], Pn, 0.0) + jnp.diag(jnp.where(active, jitter, 1.0))
    Lc = jnp.linalg.cholesky(Pn)

    def by_eigh(_):
        w, V = jnp.linalg.eigh(Pn)
        return V * jnp.sqrt(jnp.clip(w, 0.0))[None, :]

    Lc = lax.cond(jnp.all(jnp.isfinite(Lc)), lambda _: Lc, by_eigh, None)
    return Lc * d[:, None]


def set_trajectory(state: FilterState, mean, cov=None, jitter: float = 1e-12, *, sqrt_cov=None) -> FilterState:
    """Replace the ``n`` frames' mean ``(n, 4)`` and joint covariance (after a correction).

    Give either ``cov (4n, 4n)`` (refactored by `psd_sqrt`; it may be semi-definite: frame 0, held frames) or
    ``sqrt_cov (4n, 4n)`` with ``cov = sqrt_cov sqrt_cov^T`` (any square root, e.g.
    `CorrectionResult.sqrt_cov`; used as it is, no factorisation). ``n`` may exceed the capacity (it grows);
    slots ``>= n`` become unused and ``count = n``. Built in numpy (no eager jax op: nothing compiles on
    the ``sqrt_cov`` path).
    """
    if (cov is None) == (sqrt_cov is None):
        raise GapmapError("set_trajectory expects exactly one of cov and sqrt_cov")
    mean = np.asarray(mean, np.float64)
    given = np.asarray(cov if sqrt_cov is None else sqrt_cov, np.float64)
    n = mean.shape[0]
    if mean.shape != (n, 4) or given.shape != (4 * n, 4 * n):
        which = "cov" if sqrt_cov is None else "sqrt_cov"
        raise GapmapError(f"set_trajectory expects mean (n, 4) and {which} (4n, 4n), got {mean.shape} and "
                          f"{given.shape}")
    C = _capacity_for(state.capacity, n)
    m = np.zeros((C, 4))
    m[:n] = mean
    m[:n, 1] = geometry.host.wrap_angle(m[:n, 1])
    M = np.zeros((4 * C, 4 * C))
    M[: 4 * n, : 4 * n] = given
    S = jax.device_put(M) if sqrt_cov is not None else psd_sqrt(M, jitter=float(jitter))
    return FilterState(jax.device_put(m), S, jax.device_put(np.int32(n)))


# the search moved to `_search.py`; these names stay importable from here
from ._search import (  # noqa: E402
    PairBlocks,
    centre_mahalanobis_from_blocks,
    innovation_covs_from_blocks,
    mutual_information_from_blocks,
    pair_blocks,
)


# ---------------------------------------------------------------------- update with its innovation (tuning replay)
class Innovation(eqx.Module):
    """The prior-predictive innovation of one stacked update (first linearisation, before the update):
    ``white (K, 4)`` the rows of ``L^-1 y`` with ``Sigma = H P H^T + R = L L^T`` (``y`` the stacked innovation,
    rows in order), ``log_diag (K, 4)`` the rows of ``log diag L``. Masked rows are zero. The negative
    log-likelihood of row r given the rows before it is ``0.5 |white[r]|^2 + sum log_diag[r] + 2 log 2 pi`` (the
    chain rule of the Cholesky factor)."""

    white: jax.Array
    log_diag: jax.Array


def _update_innovation_kernel(state: FilterState, i, j, z, R, mask, iterations: int):
    """`_update_kernel` (no append, every row of S visited) that also returns the first pass's `Innovation`:
    the update's own ``L`` and ``y``, no second factorisation."""
    return _update_core(state, i, j, z, R, mask, iterations, False)


_update_innovation = jax.jit(_update_innovation_kernel, static_argnums=6)


def update_with_innovation(state: FilterState, i, j, z, R, mask, iterations: int = 1):
    """`update` (no append, no donation: for use under ``jit`` / ``grad``, e.g. the tuning replay) returning
    ``(new state, Innovation)``: the whitened innovation and log-determinant terms the update computed anyway, so a
    likelihood costs no second factorisation. Same shapes and conventions as `update`."""
    return _update_innovation(state, jnp.asarray(i, jnp.int32).reshape(-1), jnp.asarray(j, jnp.int32).reshape(-1),
                              jnp.asarray(z, jnp.float64).reshape(-1, 4), jnp.asarray(R, jnp.float64).reshape(-1, 4, 4),
                              jnp.asarray(mask, bool).reshape(-1), int(iterations))
