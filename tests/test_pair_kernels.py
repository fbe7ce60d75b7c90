"""The per-pair matching path's numba kernels against the numpy forms they replaced (direct references, written
out here): bit for bit where the kernel rounds as numpy did, to round-off where it says so."""

import numpy as np
import pytest

import gapmap  # noqa: F401
from gapmap.features import predict_pair
from gapmap.geometry import host


def _fd_jacobian(fn, x, eps):
    E = np.diag(eps)
    F = fn(np.concatenate([x + E, x - E]))
    return (host.difference(F[:4], F[4:]) / (2 * eps[:, None])).T


def _predict_pair_numpy(x_c, x_r, P_cc, P_cr, P_rr, z_rk, R_rk):
    eps = np.array([1e-6, 1e-6, 1e-4, 1e-4])
    z_cr = host.relative(x_c, x_r)
    Jc = _fd_jacobian(lambda v: host.relative(v, x_r), x_c, eps)
    Jr = _fd_jacobian(lambda v: host.relative(x_c, v), x_r, eps)
    P_rel = Jc @ P_cc @ Jc.T + Jr @ P_rr @ Jr.T + Jc @ P_cr @ Jr.T + Jr @ P_cr.T @ Jc.T
    A = _fd_jacobian(lambda v: host.compose(v, z_rk), z_cr, eps)
    B = _fd_jacobian(lambda v: host.compose(z_cr, v), z_rk, eps)
    P = A @ P_rel @ A.T + B @ R_rk @ B.T
    return host.compose(z_cr, z_rk), 0.5 * (P + P.T)


def _pose(rng):
    return np.array([rng.uniform(0.7, 1.4), rng.uniform(-np.pi, np.pi), *rng.normal(0, 300, 2)])


@pytest.mark.parametrize("seed", range(4))
def test_predict_pair_is_the_numpy_propagation(seed):
    """Same mean and covariance, bit for bit, as the numpy finite-difference propagation (angles near +-pi too)."""
    rng = np.random.default_rng(seed)
    for trial in range(50):
        x_c, x_r, z_rk = _pose(rng), _pose(rng), _pose(rng)
        if trial % 5 == 0:
            x_c[1], x_r[1] = np.pi - 1e-7, -np.pi + 1e-7
        L = rng.normal(size=(8, 8)) * np.array([1e-3, 1e-3, 1, 1] * 2)
        P = L @ L.T
        R = np.diag(rng.uniform(1e-6, 1e-2, 4))
        got = predict_pair(x_c, x_r, P[:4, :4], P[:4, 4:], P[4:, 4:], z_rk, R)
        ref = _predict_pair_numpy(x_c, x_r, P[:4, :4], P[:4, 4:], P[4:, 4:], z_rk, R)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
