"""The residuals of a trajectory correction: the paper's 4-corner symmetric transfer error and its whitening.

For a pair ``(i, j)`` with observed ``z = params(iHj)`` and the trajectory's ``h = relative(p_i, p_j)``, 16
residuals in px (`pair_residuals`): the 4 corners of frame j mapped into frame i by ``z`` minus by ``h`` (8),
then the 4 corners of frame i mapped into frame j by ``inv(z)`` minus by ``inv(h)`` (8).

Whitening (the ``"weighted"`` cost, `whitening`): the observation noise ``z ~ N(z_true, C)`` (``C = pair_cov``, the
first-order covariance the pair's own correspondences give) reaches the residuals through ``J_z = dr/dz (16, 4)``
(the Jacobian of the corner transfer: constant per pair, it does not depend on the trajectory), so
``cov(r) = J_z C J_z^T``, of rank 4. It is made full-rank by the pair's mean corner variance,
``Sigma = J_z C J_z^T + sigma_c^2 I`` with ``sigma_c^2 = trace(J_z C J_z^T) / 16``, and whitens the 16 residuals:
``W = L^-1``, ``Sigma = L L^T``. Why not the pseudo-inverse (``|W r|^2 = r^T (J_z C J_z^T)^+ r``, exactly the
pair's Mahalanobis distance to first order): it projects the corner errors on the tangent space at ``z``, and a
frame turned by ~pi (a chained start over identity links) then reads as a scale error with no gradient in the
angle, so LM stalls far from the optimum. With the floor the metric's condition number is bounded (~5-20: the
range eigenvalues are ~4 sigma_c^2), so far from the optimum the cost behaves like the paper's, and near it like
the pair's Mahalanobis distance deflated by ~20 % (``E|W r|^2 ~ 3`` for a correct link), whatever the pair's
overlap, inlier count or spread.

Robust losses ``rho(s)`` of a pair's squared whitened norm ``s = |W r|^2`` (`robust_rho`, `robust_weight`), with
scale ``c`` (in whitened std units, i.e. multiples of the pair's own noise; a correct link has ``s ~ 3``): ``"none"``: ``s``; ``"huber"``:
``s`` for ``s <= c^2``, ``2 c sqrt(s) - c^2`` beyond; ``"cauchy"``: ``c^2 log(1 + s / c^2)``. All have
``rho(s) ~ s`` near 0, so a correct link counts as in the least squares.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..._schema import choices
from ...geometry import inverse, relative, transform_points

LOSSES = choices("correction.robust_loss")


def pair_residuals(p_i: jax.Array, p_j: jax.Array, z: jax.Array, pts: jax.Array) -> jax.Array:
    """``(16,)`` symmetric transfer residuals (px) of one pair; ``pts (4, 2)`` are the frame corners."""
    r_ij = transform_points(z, pts) - transform_points(relative(p_i, p_j), pts)  # corners of j, in frame i
    r_ji = transform_points(inverse(z), pts) - transform_points(relative(p_j, p_i), pts)  # corners of i, in j
    return jnp.concatenate([r_ij.reshape(-1), r_ji.reshape(-1)])


def pair_fn(x8: jax.Array, z: jax.Array, pts: jax.Array) -> jax.Array:
    """`pair_residuals` of the stacked ``x8 = [p_i, p_j] (8,)``."""
    return pair_residuals(x8[:4], x8[4:], z, pts)


def all_residuals(params: jax.Array, pairs: jax.Array, z: jax.Array, sqrt_w: jax.Array, pts: jax.Array):
    """``(M, 16)`` weighted residuals for every pair (``sqrt_w (M,)``: square roots of the pair weights)."""
    x8 = jnp.concatenate([params[pairs[:, 0]], params[pairs[:, 1]]], -1)
    return jax.vmap(pair_fn, in_axes=(0, 0, None))(x8, z, pts) * sqrt_w[:, None]


def _whitening_one(z: jax.Array, C: jax.Array, pts: jax.Array) -> jax.Array:
    x8 = jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], z.dtype)  # dr/dz does not depend on the trajectory
    Jz = jax.jacfwd(lambda zz: pair_fn(x8, zz, pts))(z)  # (16, 4)
    cov = Jz @ (0.5 * (C + C.T)) @ Jz.T
    cov = cov + (jnp.trace(cov) / cov.shape[0]) * jnp.eye(cov.shape[0], dtype=cov.dtype)
    L = jnp.linalg.cholesky(0.5 * (cov + cov.T))
    return jax.scipy.linalg.solve_triangular(L, jnp.eye(L.shape[0], dtype=L.dtype), lower=True)


@jax.jit
def whitening(z: jax.Array, pair_cov: jax.Array, pts: jax.Array) -> jax.Array:
    """``(M, 16, 16)`` the whitening ``W = L^-1`` of each pair's 16 corner residuals (module docstring);
    ``z (M, 4)``, ``pair_cov (M, 4, 4)`` positive definite. Differentiable in ``pair_cov``."""
    return jax.vmap(_whitening_one, in_axes=(0, 0, None))(z, pair_cov, pts)


def robust_rho(s: jax.Array, loss: str, scale) -> jax.Array:
    """``rho(s)`` of squared whitened norms ``s >= 0`` (module docstring); ``loss`` static."""
    if loss == "none":
        return s
    c2 = jnp.asarray(scale) ** 2
    if loss == "huber":
        root = jnp.sqrt(jnp.maximum(s, c2))  # safe: the branch is used only where s > c^2
        return jnp.where(s <= c2, s, 2.0 * jnp.sqrt(c2) * root - c2)
    if loss == "cauchy":
        return c2 * jnp.log1p(s / c2)
    raise ValueError(f"unknown robust loss {loss!r}")


def robust_weight(s: jax.Array, loss: str, scale) -> jax.Array:
    """``rho'(s)``: the IRLS weight of a pair (1 for ``"none"`` and inside Huber's threshold)."""
    if loss == "none":
        return jnp.ones_like(s)
    c2 = jnp.asarray(scale) ** 2
    if loss == "huber":
        return jnp.where(s <= c2, 1.0, jnp.sqrt(c2) / jnp.sqrt(jnp.maximum(s, c2)))
    if loss == "cauchy":
        return 1.0 / (1.0 + s / c2)
    raise ValueError(f"unknown robust loss {loss!r}")


def robust_ratio(s: jax.Array, loss: str, scale) -> jax.Array:
    """``rho(s) / s`` (1 at ``s = 0``): the factor whose square root turns ``r`` into a residual of squared norm
    ``rho(s)`` (what a plain least-squares solver minimises, `optimistix` path). Smooth at 0."""
    if loss == "none":
        return jnp.ones_like(s)
    c2 = jnp.asarray(scale) ** 2
    small = s < 1e-12 * c2
    ss = jnp.where(small, 1.0, s)
    if loss == "huber":
        return jnp.where(s <= c2, 1.0, robust_rho(ss, loss, scale) / ss)
    return jnp.where(small, 1.0 - 0.5 * s / c2, robust_rho(ss, loss, scale) / ss)
