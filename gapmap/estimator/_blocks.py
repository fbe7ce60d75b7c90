"""Host (numpy) forms of the candidate-search math of `_search.py`, for host-side back-ends (`ActiveSetEKF`).

Same conventions and results as the JAX functions (tested equal to round-off): ``mutual_information`` is
`_search.mutual_information_from_blocks`, ``centre_d2`` is `_search.centre_mahalanobis_from_blocks`; the pair
Jacobians are `geometry.host.relative_jacobians`. Not jit: a host back-end would otherwise pay a dispatch and a
device round trip per call, and a compilation per new M.
"""

from __future__ import annotations

import numpy as np

from ..geometry import host


def innovation_covs(Pii, Pik, Pkk, xi, xk, R) -> np.ndarray:
    """``(M, 4, 4)`` ``H P H^T + R`` of the pairs ``(i_m, k)`` (`_search.innovation_covs_from_blocks`)."""
    Ji, Jk = host.relative_jacobians(xi, np.broadcast_to(xk, np.shape(xi)))
    JiT, JkT = np.swapaxes(Ji, -1, -2), np.swapaxes(Jk, -1, -2)
    return (Ji @ Pii @ JiT + Jk @ Pkk @ JkT + Ji @ Pik @ JkT + Jk @ np.swapaxes(Pik, -1, -2) @ JiT) + R


def _logdet_spd(M: np.ndarray) -> np.ndarray:
    return 2.0 * np.sum(np.log(np.diagonal(np.linalg.cholesky(M), axis1=-2, axis2=-1)), -1)


def mutual_information(Pii, Pik, Pkk, xi, xk, R) -> np.ndarray:
    """``(M,)`` observation mutual information ``0.5 ln(|S_m| |R^-1|)`` (`_search.mutual_information_from_blocks`)."""
    R = np.asarray(R, np.float64)
    return 0.5 * (_logdet_spd(innovation_covs(Pii, Pik, Pkk, xi, xk, R)) - _logdet_spd(R))


def _centre_and_jacobian(p: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mosaic position ``(..., 2)`` of the frame point ``c (2,)`` under ``H(p)`` and its Jacobian ``(..., 2, 4)``."""
    s, t = p[..., 0], p[..., 1]
    co, si = np.cos(t), np.sin(t)
    rx, ry = co * c[0] - si * c[1], si * c[0] + co * c[1]  # R(t) c
    pos = np.stack([s * rx + p[..., 2], s * ry + p[..., 3]], -1)
    J = np.zeros(p.shape[:-1] + (2, 4))
    J[..., 0, 0], J[..., 1, 0] = rx, ry
    J[..., 0, 1], J[..., 1, 1] = -s * ry, s * rx
    J[..., 0, 2], J[..., 1, 3] = 1.0, 1.0
    return pos, J


def centre_d2(Pii, Pik, Pkk, xi, xk, width: float, height: float) -> np.ndarray:
    """``(M,)`` squared Mahalanobis distance between the centres of frames ``i_m`` and ``k``
    (`_search.centre_mahalanobis_from_blocks`, the same 1e-9 px^2 jitter and closed-form 2x2 quadratic form)."""
    c = np.array([(width - 1.0) / 2.0, (height - 1.0) / 2.0])
    pos, J = _centre_and_jacobian(np.asarray(xi, np.float64), c)
    pos_k, Jk = _centre_and_jacobian(np.asarray(xk, np.float64), c)
    d = pos - pos_k
    JT, JkT = np.swapaxes(J, -1, -2), Jk.T
    cov = (J @ Pii @ JT + (Jk @ Pkk @ JkT)[None] - J @ Pik @ JkT - Jk @ np.swapaxes(Pik, -1, -2) @ JT)
    a, b, c2 = cov[:, 0, 0] + 1e-9, cov[:, 0, 1], cov[:, 1, 1] + 1e-9
    return (c2 * d[:, 0] ** 2 - 2.0 * b * d[:, 0] * d[:, 1] + a * d[:, 1] ** 2) / (a * c2 - b * b)
