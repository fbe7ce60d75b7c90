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

    x' = x + (S A) Sigma^-1 y,        S' = S - (S A) L^-T (L + Lr)^-1 A^T.

``H`` has two non-zero 4x4 blocks per observation, so ``A^T = H S`` is gathered from 8 rows of ``S`` per
observation; the only passes over the dense factor are ``S @ A`` (one read) and the rank-4K correction
(one read + one write, in place in the donated buffer, by blocks of rows). Derivation of the factor update:
with ``X = L + Lr`` and ``F = L^-T X^-1``, ``T = I - A F A^T`` gives ``T T^T = I - A Sigma^-1 A^T`` because
``X X^T = L X^T + X L^T - A^T A`` (expand with ``A^T A = L L^T - Lr Lr^T``), so ``S' S'^T`` is the EKF
covariance ``P - P H^T Sigma^-1 H P``.

Capacity ``C`` is static; `ensure_capacity` doubles it on the Python side, so a 1000-frame run compiles each
kernel once per capacity (128, ..., 1024 with the default config: four times). The number ``K`` of one stacked
update is static too (masked rows have no effect): use few distinct ``K`` (e.g. 1 and
``filter.max_observations_per_frame``).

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


class FilterState(eqx.Module):
    """EKF state: ``mean (C, 4)``, ``sqrt_cov (4C, 4C)`` with ``P = S S^T``, ``count ()`` int frames in use."""

    mean: jax.Array
    sqrt_cov: jax.Array
    count: jax.Array

    @property
    def capacity(self) -> int:
        return self.mean.shape[0]


def init_filter(capacity: int = 64) -> FilterState:
    """A filter holding frame 0 only: the identity, with zero covariance."""
    capacity = int(capacity)
    if capacity < 1:
        raise GapmapError(f"filter capacity must be at least 1, got {capacity}")
    mean = jnp.zeros((capacity, 4), jnp.float64).at[0].set(geometry.identity())
    return FilterState(mean, jnp.zeros((4 * capacity, 4 * capacity), jnp.float64), jnp.asarray(1, jnp.int32))


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


@partial(jax.jit, static_argnums=1)
def _grow(state: FilterState, capacity: int) -> FilterState:
    c0 = state.capacity
    mean = jnp.zeros((capacity, 4), state.mean.dtype).at[:c0].set(state.mean)
    S = jnp.zeros((4 * capacity, 4 * capacity), state.sqrt_cov.dtype).at[: 4 * c0, : 4 * c0].set(state.sqrt_cov)
    return FilterState(mean, S, state.count)


def ensure_capacity(state: FilterState, needed: int) -> FilterState:
    """``state`` with a capacity of at least ``needed`` frames (doubling, so few distinct shapes)."""
    capacity = state.capacity
    if needed <= capacity:
        return state
    while capacity < needed:
        capacity *= 2
    return _grow(state, capacity)


@partial(jax.jit, donate_argnums=0)
def _augment(state: FilterState, generic_mean: jax.Array, generic_std: jax.Array) -> FilterState:
    k = state.count
    mean = state.mean.at[k].set(generic_mean)
    block = jnp.diag(jnp.asarray(generic_std, state.sqrt_cov.dtype))
    S = lax.dynamic_update_slice(state.sqrt_cov, block, (4 * k, 4 * k))
    return FilterState(mean, S, k + 1)


def augment(state: FilterState, generic_mean, generic_std) -> FilterState:
    """Append frame ``count`` with mean ``generic_mean (4,)`` and independent std ``generic_std (4,)``.

    Grows the capacity first when the state is full (only possible outside ``jit``, where ``count`` is known).
    """
    if _is_concrete(state.count):
        state = ensure_capacity(state, int(state.count) + 1)
    return _augment(state, jnp.asarray(generic_mean, jnp.float64), jnp.asarray(generic_std, jnp.float64))


def _stacked_rows(S: jax.Array, i: jax.Array, j: jax.Array, Ji: jax.Array, Jj: jax.Array) -> jax.Array:
    """``H S (4K, 4C)`` for K observations of pairs (i, j) with Jacobian blocks ``Ji, Jj (K, 4, 4)``."""
    C4 = S.shape[0]
    Sr = S.reshape(C4 // 4, 4, C4)
    HS = jnp.einsum("kab,kbn->kan", Ji, Sr[i]) + jnp.einsum("kab,kbn->kan", Jj, Sr[j])
    return HS.reshape(-1, C4)


def _row_block(n: int, target: int = 128) -> int:
    """The largest divisor of ``n`` not above ``target`` (static block height of `_rank_update`)."""
    return next(d for d in range(min(target, n), 0, -1) if n % d == 0)


def _rank_update(S: jax.Array, U: jax.Array, V: jax.Array) -> jax.Array:
    """``S - U V`` for thin ``U (n, r)``, ``V (r, n)``, in place on a donated ``S``.

    Why blocked: ``S - U @ V`` materialises the full product (an extra write and read of a 128 MB matrix at
    1000 frames) and a chain of fused outer products vectorises badly; a loop over blocks of 128 rows, each
    a small GEMM plus subtract that stays in cache, runs at about one read + one write of S here
    (benchmarks/bench_ekf.py). The loop has static bounds, so it stays reverse-differentiable.
    """
    bs = _row_block(S.shape[0])

    def body(b, S):
        rows = lax.dynamic_slice_in_dim(S, b * bs, bs, 0)
        u = lax.dynamic_slice_in_dim(U, b * bs, bs, 0)
        return lax.dynamic_update_slice_in_dim(S, rows - u @ V, b * bs, 0)

    return lax.fori_loop(0, S.shape[0] // bs, body, S)


def update(state: FilterState, i, j, z, R, mask, iterations: int = 2) -> FilterState:
    """One stacked update with K relative observations ``z_k = relative(x_i[k], x_j[k]) + v_k``.

    ``i, j (K,)`` int frame indices (``< count``), ``z (K, 4)`` observed ``iHj`` parameters, ``R (K, 4, 4)``
    their noise covariances (positive definite where ``mask``), ``mask (K,)`` bool: rows with ``False`` have no
    effect. The angle innovation is wrapped (`geometry.difference`); the updated angles are wrapped.

    ``iterations`` (static, default 2): 1 is the plain EKF. More relinearise at the updated mean (iterated EKF,
    Gauss-Newton on the same prior; each extra iteration costs one more read pass over S). Why it matters:
    a frame just augmented with generic values has its translation at the generic mean, so the Jacobian with
    respect to the OTHER frame's angle has a lever arm of that frame's distance from the origin, and a plain
    EKF update then moves the old frame's angle and inflates the new frame's covariance: on a simulated
    1000-frame run the plain EKF drifted by > 1000 px within 120 frames, 2 iterations stayed within ~15 px
    (``filter.iterations`` in the config).

    Inputs are normalised (int32 / float64 / bool arrays) before the jit-compiled kernel, so lists, numpy
    and jax arrays share one compilation per ``(capacity, K, iterations)``. Donates ``state``. Works under
    ``jit``/``grad``.
    """
    args = (state, jnp.asarray(i, jnp.int32).reshape(-1), jnp.asarray(j, jnp.int32).reshape(-1),
            jnp.asarray(z, jnp.float64).reshape(-1, 4), jnp.asarray(R, jnp.float64).reshape(-1, 4, 4),
            jnp.asarray(mask, bool).reshape(-1))
    # Under a transformation (grad for noise tuning) the primal state is a residual of the backward pass,
    # so it must not be donated.
    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(args))
    return (_update_traced if traced else _update)(*args, int(iterations))


def _update_kernel(state: FilterState, i, j, z, R, mask, iterations: int) -> FilterState:
    S, x0 = state.sqrt_cov, state.mean
    K = z.shape[0]
    m = mask[:, None, None]
    R = jnp.where(m, R, jnp.eye(4, dtype=x0.dtype))  # masked rows: a harmless unit noise, zero H and innovation
    Lr = (jnp.eye(K, dtype=x0.dtype)[:, None, :, None] * jnp.linalg.cholesky(R)[:, :, None, :]).reshape(4 * K, 4 * K)
    x = x0
    for _ in range(max(int(iterations), 1)):
        xi, xj = x[i], x[j]
        Ji, Jj = geometry.relative_jacobians(xi, xj)
        Ji, Jj = jnp.where(m, Ji, 0.0), jnp.where(m, Jj, 0.0)
        # iterated-EKF innovation z - h(x) - H (x0 - x); the last term is zero on the first pass
        dx = geometry.difference(x0, x)
        y = (geometry.difference(z, geometry.relative(xi, xj))
             - jnp.einsum("kab,kb->ka", Ji, dx[i]) - jnp.einsum("kab,kb->ka", Jj, dx[j]))
        y = jnp.where(mask[:, None], y, 0.0).reshape(-1)
        At = _stacked_rows(S, i, j, Ji, Jj)  # (4K, 4C) = H S = A^T
        L = jnp.linalg.cholesky(At @ At.T + Lr @ Lr.T)  # Sigma = H P H^T + R
        SA = S @ At.T  # (4C, 4K) = P H^T: a read pass over S
        x = x0 + (SA @ jax.scipy.linalg.cho_solve((L, True), y)).reshape(x0.shape)
        x = x.at[:, 1].set(geometry.wrap_angle(x[:, 1]))
    # F A^T = L^-T (L + Lr)^-1 A^T, by two triangular solves on the thin (4K, 4C) block.
    FAt = jax.scipy.linalg.solve_triangular(L, jax.scipy.linalg.solve_triangular(L + Lr, At, lower=True),
                                            lower=True, trans="T")
    return FilterState(x, _rank_update(S, SA, FAt), state.count)


_update = jax.jit(_update_kernel, donate_argnums=0, static_argnums=6)
_update_traced = jax.jit(_update_kernel, static_argnums=6)


def virtual_update(state: FilterState, i, j, virtual_std, iterations: int = 2) -> FilterState:
    """A virtual link between frames ``i`` and ``j``: an identity observation with std ``virtual_std (4,)``."""
    R = jnp.diag(jnp.asarray(virtual_std, jnp.float64) ** 2)[None]
    z = geometry.identity()[None]
    return update(state, jnp.asarray([i]), jnp.asarray([j]), z, R, jnp.asarray([True]), iterations)


def _marginals(S: jax.Array) -> jax.Array:
    """``(C, 4, 4)`` diagonal blocks of ``S S^T``: one pass over S, 16 frames (64 rows) at a time.

    Why this form: a batched-matmul einsum was ~3x slower, and one broadcast-multiply-reduce over the whole
    matrix ~2x slower than this loop whose blocks stay in cache (benchmarks/bench_ekf.py).
    """
    C = S.shape[0] // 4
    bs = _row_block(C, 16)

    def body(b, out):
        rows = lax.dynamic_slice_in_dim(S, 4 * bs * b, 4 * bs, 0).reshape(bs, 4, 4 * C)
        return lax.dynamic_update_slice_in_dim(out, (rows[:, :, None, :] * rows[:, None, :, :]).sum(-1), bs * b, 0)

    return lax.fori_loop(0, C // bs, body, jnp.zeros((C, 4, 4), S.dtype))


@jax.jit
def marginal_covs(state: FilterState) -> jax.Array:
    """``(C, 4, 4)`` the marginal covariance of every frame (zero for frame 0 and unused slots)."""
    return _marginals(state.sqrt_cov)


def _blocks_with(state: FilterState, k) -> tuple[jax.Array, jax.Array]:
    """Marginals ``P_mm (C, 4, 4)`` and cross blocks ``P_mk (C, 4, 4)`` with frame k: two passes over S."""
    S = state.sqrt_cov
    C = state.capacity
    Sk = lax.dynamic_slice_in_dim(S, 4 * k, 4, 0)  # (4, 4C)
    cross = (S @ Sk.T).reshape(C, 4, 4)
    return _marginals(S), cross


def _innovation_covs(state: FilterState, k, others, R) -> jax.Array:
    x = state.mean
    marg, cross = _blocks_with(state, k)
    Ji, Jk = geometry.relative_jacobians(x[others], jnp.broadcast_to(x[k], (others.shape[0], 4)))
    Pii, Pik, Pkk = marg[others], cross[others], marg[k]
    HPH = (Ji @ Pii @ jnp.swapaxes(Ji, -1, -2) + Jk @ Pkk @ jnp.swapaxes(Jk, -1, -2)
           + Ji @ Pik @ jnp.swapaxes(Jk, -1, -2) + Jk @ jnp.swapaxes(Pik, -1, -2) @ jnp.swapaxes(Ji, -1, -2))
    return HPH + R


@jax.jit
def innovation_covs(state: FilterState, k, others, R) -> jax.Array:
    """``(M, 4, 4)`` innovation covariances ``S_m = H P H^T + R`` of the pairs ``(others[m], k)``.

    ``k`` int, ``others (M,)`` int, ``R (4, 4)`` one shared observation noise.
    """
    return _innovation_covs(state, k, jnp.asarray(others, jnp.int32), jnp.asarray(R, state.mean.dtype))


@jax.jit
def mutual_information(state: FilterState, k, others, R) -> jax.Array:
    """``(M,)`` observation mutual information ``0.5 ln(|S_m| |R^-1|)`` of the pairs ``(others[m], k)``."""
    R = jnp.asarray(R, state.mean.dtype)
    Sm = _innovation_covs(state, k, jnp.asarray(others, jnp.int32), R)

    def logdet(M):  # SPD: twice the log-diagonal of the Cholesky factor
        return 2.0 * jnp.sum(jnp.log(jnp.diagonal(jnp.linalg.cholesky(M), axis1=-2, axis2=-1)), -1)

    return 0.5 * (logdet(Sm) - logdet(R))


@jax.jit
def centre_mahalanobis(state: FilterState, k, width, height) -> jax.Array:
    """``(C,)`` squared Mahalanobis distance between the mosaic position of frame k's centre and every frame's.

    The joint covariance of the two centres (cross terms included) comes from first-order propagation. Entry
    k is 0; unused slots (``>= count``) are ``inf``. A tiny jitter (1e-9 px^2) keeps pairs of exactly known
    frames (frame 0 with itself) finite.
    """
    C = state.capacity
    x = state.mean
    c = geometry.centre(width, height)
    marg, cross = _blocks_with(state, k)

    def centre_of(p):
        return geometry.transform_points(p, c[None])[0]

    pos = jax.vmap(centre_of)(x)  # (C, 2)
    J = jax.vmap(jax.jacfwd(centre_of))(x)  # (C, 2, 4)
    Jk = J[k]
    d = pos - pos[k]
    JkT = Jk.T
    cov = (J @ marg @ jnp.swapaxes(J, -1, -2) + (Jk @ marg[k] @ JkT)[None]
           - J @ cross @ JkT - Jk @ jnp.swapaxes(cross, -1, -2) @ jnp.swapaxes(J, -1, -2))
    a, b, c2 = cov[:, 0, 0] + 1e-9, cov[:, 0, 1], cov[:, 1, 1] + 1e-9
    # closed-form 2x2 quadratic form d^T cov^-1 d (a batched LAPACK solve cost more than the pass over S)
    d2 = (c2 * d[:, 0] ** 2 - 2.0 * b * d[:, 0] * d[:, 1] + a * d[:, 1] ** 2) / (a * c2 - b * b)
    idx = jnp.arange(C)
    return jnp.where(idx == k, 0.0, jnp.where(idx < state.count, d2, jnp.inf))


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


def set_trajectory(state: FilterState, mean, cov, jitter: float = 1e-12) -> FilterState:
    """Replace the ``n`` frames' mean ``(n, 4)`` and joint covariance ``(4n, 4n)`` (after a correction).

    ``n`` may be at most the capacity; slots ``>= n`` become unused and ``count = n``. The covariance may be
    semi-definite (frame 0, held frames): see `psd_sqrt`.
    """
    mean = np.asarray(mean, np.float64)
    cov = np.asarray(cov, np.float64)
    n = mean.shape[0]
    if mean.shape != (n, 4) or cov.shape != (4 * n, 4 * n):
        raise GapmapError(f"set_trajectory expects mean (n, 4) and cov (4n, 4n), got {mean.shape} and {cov.shape}")
    state = ensure_capacity(state, n)
    C = state.capacity
    m = np.zeros((C, 4))
    m[:n] = mean
    m[:n, 1] = np.asarray(geometry.wrap_angle(m[:n, 1]))
    P = np.zeros((4 * C, 4 * C))
    P[: 4 * n, : 4 * n] = cov
    return FilterState(jnp.asarray(m), psd_sqrt(jnp.asarray(P), jitter=float(jitter)), jnp.asarray(n, jnp.int32))
