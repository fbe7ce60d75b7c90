"""The candidate search's view of the filter (Elibol et al. 2016, Sec. 4.2): covariance blocks of candidate
pairs, their observation mutual information, and the spatial gate.

The search scores a handful of visually similar frames, never all of them: `pair_blocks` gathers the joint
covariance blocks of the pairs ``(others[m], ref)`` from the ``4 (M + 1)`` rows of the square-root factor
(O(M C), no pass over it). From the blocks (any back-end can produce them, `Backend.search`):

- `innovation_covs_from_blocks`: ``S_m = H P H^T + R`` with the relative-pose Jacobians ``H`` (cross terms
  included);
- `mutual_information_from_blocks`: the observation mutual information ``I = 0.5 ln(|S_m| |R^-1|)`` with one
  shared ``R`` (the paper's ranking);
- `centre_mahalanobis_from_blocks`: the squared Mahalanobis distance between the two frames' centres in the
  mosaic (first-order propagation, cross terms included), what `spatial_gate` thresholds.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry
from ..geometry import host


def _innovation_covs_from_blocks(Pii, Pik, Pkk, xi, xk, R) -> jax.Array:
    """``(M, 4, 4)`` ``H P H^T + R`` of pairs (i_m, k) from ``P_ii, P_ik (M, 4, 4)``, ``P_kk (4, 4)``,
    means ``xi (M, 4)``, ``xk (4,)``, ``R (4, 4)``."""
    Ji, Jk = geometry.relative_jacobians(xi, jnp.broadcast_to(xk, xi.shape))
    HPH = (Ji @ Pii @ jnp.swapaxes(Ji, -1, -2) + Jk @ Pkk @ jnp.swapaxes(Jk, -1, -2)
           + Ji @ Pik @ jnp.swapaxes(Jk, -1, -2) + Jk @ jnp.swapaxes(Pik, -1, -2) @ jnp.swapaxes(Ji, -1, -2))
    return HPH + R


def _mi_from_blocks(Pii, Pik, Pkk, xi, xk, R) -> jax.Array:
    Sm = _innovation_covs_from_blocks(Pii, Pik, Pkk, xi, xk, R)

    def logdet(M):  # SPD: twice the log-diagonal of the Cholesky factor
        return 2.0 * jnp.sum(jnp.log(jnp.diagonal(jnp.linalg.cholesky(M), axis1=-2, axis2=-1)), -1)

    return 0.5 * (logdet(Sm) - logdet(R))


def _centre_d2(Pii, Pik, Pkk, xi, xk, width, height) -> jax.Array:
    """``(M,)`` squared Mahalanobis distance between the centres of frames ``i_m`` and ``k`` in the mosaic,
    from the blocks ``P_ii, P_ik (M, 4, 4)``, ``P_kk (4, 4)`` and means ``xi (M, 4)``, ``xk (4,)``."""
    c = geometry.centre(width, height)

    def centre_of(p):
        return geometry.transform_points(p, c[None])[0]

    pos, pos_k = jax.vmap(centre_of)(xi), centre_of(xk)  # (M, 2), (2,)
    J, Jk = jax.vmap(jax.jacfwd(centre_of))(xi), jax.jacfwd(centre_of)(xk)  # (M, 2, 4), (2, 4)
    d = pos - pos_k
    JkT = Jk.T
    cov = (J @ Pii @ jnp.swapaxes(J, -1, -2) + (Jk @ Pkk @ JkT)[None]
           - J @ Pik @ JkT - Jk @ jnp.swapaxes(Pik, -1, -2) @ jnp.swapaxes(J, -1, -2))
    a, b, c2 = cov[:, 0, 0] + 1e-9, cov[:, 0, 1], cov[:, 1, 1] + 1e-9
    # closed-form 2x2 quadratic form d^T cov^-1 d (a batched LAPACK solve cost more than the pass over S)
    return (c2 * d[:, 0] ** 2 - 2.0 * b * d[:, 0] * d[:, 1] + a * d[:, 1] ** 2) / (a * c2 - b * b)


class PairBlocks(eqx.Module):
    """Joint-covariance blocks of the pairs ``(others[m], ref)`` (`pair_blocks`).

    ``Pii (M, 4, 4)``: ``P_{o_m o_m}``; ``Pik (M, 4, 4)``: ``P_{o_m, ref}``; ``Pkk (4, 4)``: ``P_{ref ref}``;
    ``xi (M, 4)``, ``xk (4,)``: the means of ``others`` and ``ref``.
    """

    Pii: jax.Array
    Pik: jax.Array
    Pkk: jax.Array
    xi: jax.Array
    xk: jax.Array


def _pair_blocks(state, ref, others) -> PairBlocks:
    C4 = state.sqrt_cov.shape[0]
    Sr = state.sqrt_cov.reshape(C4 // 4, 4, C4)
    So, Sk = Sr[others], Sr[ref]  # (M, 4, 4C), (4, 4C)
    Pii = jnp.einsum("man,mbn->mab", So, So)
    Pik = jnp.einsum("man,bn->mab", So, Sk)
    return PairBlocks(Pii, Pik, Sk @ Sk.T, state.mean[others], state.mean[ref])


@jax.jit
def pair_blocks(state, ref, others) -> PairBlocks:
    """`PairBlocks` of the pairs ``(others[m], ref)`` (``ref`` int, ``others (M,)`` int ``< count``) from the
    ``4 (M + 1)`` rows of S of those frames: O(M C), no pass over the factor (what the candidate search needs:
    it scores a handful of visually similar frames, never all of them). Compiles once per (capacity, M)."""
    return _pair_blocks(state, ref, jnp.asarray(others, jnp.int32).reshape(-1))


def mutual_information_from_blocks(blocks: PairBlocks, R) -> jax.Array:
    """``(M,)`` observation mutual information ``0.5 ln(|S_m| |R^-1|)`` of the pairs of `pair_blocks`, with one
    shared ``R (4, 4)`` (traceable; jit it with its caller)."""
    b = blocks
    return _mi_from_blocks(b.Pii, b.Pik, b.Pkk, b.xi, b.xk, jnp.asarray(R, b.Pii.dtype))


def centre_mahalanobis_from_blocks(blocks: PairBlocks, width, height) -> jax.Array:
    """``(M,)`` squared Mahalanobis distance between the centres of each pair of `pair_blocks` (see
    `centre_mahalanobis`; traceable; jit it with its caller)."""
    b = blocks
    return _centre_d2(b.Pii, b.Pik, b.Pkk, b.xi, b.xk, width, height)


def innovation_covs_from_blocks(blocks: PairBlocks, R) -> jax.Array:
    """``(M, 4, 4)`` innovation covariances ``S_m = H P H^T + R`` of the pairs of `pair_blocks` with one shared
    ``R (4, 4)`` (traceable; jit it with its caller)."""
    b = blocks
    return _innovation_covs_from_blocks(b.Pii, b.Pik, b.Pkk, b.xi, b.xk, jnp.asarray(R, b.Pii.dtype))


def _centres(params: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``(n, 2)`` mosaic position of the point ``c (2,)`` of every frame ``params (n, 4)`` (numpy)."""
    s, t, tx, ty = params.T
    return np.stack([s * (np.cos(t) * c[0] - np.sin(t) * c[1]) + tx,
                     s * (np.sin(t) * c[0] + np.cos(t) * c[1]) + ty], -1)


def spatial_gate(x_cand: np.ndarray, x_prev: np.ndarray, z: np.ndarray, d2: np.ndarray, width: float,
                 height: float, radius_frac: float, chi2: float) -> np.ndarray:
    """``(M,)`` bool: candidates whose centre may lie within one frame extent of the new frame k's (numpy).

    ``x_cand (M, 4)``: the candidates' means; ``x_prev (4,)``: frame k-1's, ``z (4,)`` the consecutive link
    ``params(k-1 H k)``; ``d2 (M,)``: squared Mahalanobis distances of the candidates' centres to frame k-1's
    (`centre_mahalanobis_from_blocks`). The overlap radius is ``radius_frac`` of the frame diagonal (at the mean
    scale of the two frames) widened by the centre displacement of z; a candidate passes when the displacement
    beyond that radius is within the ``chi2`` gate (the Mahalanobis distance scales linearly along it).
    """
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    cen = _centres(x_cand, c)
    prev = _centres(x_prev[None], c)[0]
    step = float(np.linalg.norm(_centres(host.compose(x_prev, z)[None], c)[0] - prev))
    diag = float(np.hypot(width, height))
    radius = radius_frac * diag * 0.5 * (x_cand[:, 0] + x_prev[0]) + step
    d = np.linalg.norm(cen - prev, axis=1)
    excess = np.maximum(d - radius, 0.0)
    m = np.sqrt(np.maximum(d2, 0.0))
    return (excess == 0.0) | (excess * m <= np.sqrt(chi2) * np.maximum(d, 1e-12))
