"""The per-pair matching path's numba kernels against the numpy forms they replaced (direct references, written
out here): to a stated round-off bound where floats are compared (numba and numpy round per CPU: FMA contraction,
SIMD loops, BLAS kernels), exactly where the output is integers decided with a margin."""

import gapmap  # noqa: F401  (float64 before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gapmap import geometry
from gapmap.features import predict_pair
from gapmap.geometry import host

_JACFWD = {name: jax.jit(jax.jacfwd(getattr(geometry, name), argnums=(0, 1))) for name in ("relative", "compose")}


def _predict_pair_jax(x_c, x_r, P_cc, P_cr, P_rr, z_rk, R_rk):
    """The first-order propagation written out with numpy products and ``jax.jacfwd`` Jacobians of the JAX group
    (an independent reference)."""
    Jc, Jr = (np.asarray(J) for J in _JACFWD["relative"](jnp.asarray(x_c), jnp.asarray(x_r)))
    z_cr = host.relative(x_c, x_r)
    P_rel = Jc @ P_cc @ Jc.T + Jr @ P_rr @ Jr.T + Jc @ P_cr @ Jr.T + Jr @ P_cr.T @ Jc.T
    A, B = (np.asarray(J) for J in _JACFWD["compose"](jnp.asarray(z_cr), jnp.asarray(z_rk)))
    P = A @ P_rel @ A.T + B @ R_rk @ B.T
    return 0.5 * (P + P.T)


def _pose(rng):
    return np.array([rng.uniform(0.7, 1.4), rng.uniform(-np.pi, np.pi), *rng.normal(0, 300, 2)])


@pytest.mark.parametrize("seed", range(4))
def test_predict_pair_is_the_first_order_propagation(seed):
    """The mean is ``compose(relative(x_c, x_r), z_rk)`` (the same host kernels: the same bits), the covariance the
    propagation through the JAX group's ``jacfwd`` Jacobians to round-off (entries to 1e-9 of
    ``sqrt(P_ii P_jj)``: two compilers, products summed in other orders), angles near +-pi too."""
    rng = np.random.default_rng(seed)
    for trial in range(50):
        x_c, x_r, z_rk = _pose(rng), _pose(rng), _pose(rng)
        if trial % 5 == 0:
            x_c[1], x_r[1] = np.pi - 1e-7, -np.pi + 1e-7
        L = rng.normal(size=(8, 8)) * np.array([1e-3, 1e-3, 1, 1] * 2)
        P = L @ L.T
        R = np.diag(rng.uniform(1e-6, 1e-2, 4))
        z, Pz = predict_pair(x_c, x_r, P[:4, :4], P[:4, 4:], P[4:, 4:], z_rk, R)
        np.testing.assert_array_equal(z, host.compose(host.relative(x_c, x_r), z_rk))
        ref = _predict_pair_jax(x_c, x_r, P[:4, :4], P[:4, 4:], P[4:, 4:], z_rk, R)
        d = np.sqrt(np.diag(ref))
        assert np.all(np.abs(Pz - ref) <= 1e-9 * np.outer(d, d)), np.abs(Pz - ref) / np.outer(d, d)
        np.testing.assert_array_equal(Pz, Pz.T)
        again = predict_pair(x_c, x_r, P[:4, :4], P[:4, 4:], P[4:, 4:], z_rk, R)  # deterministic: same bits
        np.testing.assert_array_equal(again[0], z)
        np.testing.assert_array_equal(again[1], Pz)


def _guided_matches_numpy(fi, fj, params, radius, max_distance, ratio=0.9):
    """The cKDTree + lexsort form of `guided_matches`."""
    from scipy.spatial import cKDTree

    from gapmap.features._guided import descriptor_distances
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    gates = cKDTree(fi.keypoints).query_ball_point(host.transform_points(params, fj.keypoints), r=float(radius))
    jj = np.repeat(np.arange(len(fj)), [len(g) for g in gates])
    if jj.size == 0:
        return empty
    ii = np.fromiter((i for g in gates for i in g), np.int64, count=jj.size)
    d = descriptor_distances(fi.descriptors[ii], fj.descriptors[jj], fi.binary)
    order = np.lexsort((d, jj))
    jj, ii, d = jj[order], ii[order], d[order]
    first = np.flatnonzero(np.r_[True, jj[1:] != jj[:-1]])
    has_second = np.r_[first[1:], jj.size] - first > 1
    d2 = np.where(has_second, d[np.minimum(first + 1, jj.size - 1)], np.inf)
    keep = first[(d[first] <= max_distance) & (d[first] < ratio * d2)]
    ii, jj, d = ii[keep], jj[keep], d[keep]
    if ii.size == 0:
        return empty
    o = np.lexsort((d, ii))
    uniq = o[np.r_[True, ii[o][1:] != ii[o][:-1]]]
    uniq.sort()
    return ii[uniq], jj[uniq]


@pytest.mark.parametrize("binary", [True, False])
def test_guided_matches_is_the_kdtree_form(binary):
    """The same matches, in the same order, as cKDTree gates + lexsort selection: random keypoints on a lattice
    (ties in distance, duplicated keypoints) and coarse descriptors (ties in descriptor distance)."""
    from gapmap.features import Features
    from gapmap.features._guided import guided_matches
    rng = np.random.default_rng(3 + binary)
    for trial in range(40):
        ni, nj = int(rng.integers(1, 300)), int(rng.integers(1, 300))
        kp_i = rng.uniform(0, 256, (ni, 2)) if trial % 2 else rng.integers(0, 64, (ni, 2)) * 4.0
        kp_j = rng.uniform(0, 256, (nj, 2)) if trial % 2 else rng.integers(0, 64, (nj, 2)) * 4.0
        if binary:
            di, dj = (rng.integers(0, 4, (n, 32)).astype(np.uint8) for n in (ni, nj))
        else:
            di, dj = (rng.integers(0, 3, (n, 16)).astype(np.float32) for n in (ni, nj))
        fi, fj = (Features(k, d, binary, (256, 256), 1.0) for k, d in ((kp_i, di), (kp_j, dj)))
        params = np.array([1.0, 0.0, 4.0, -8.0]) if trial % 2 == 0 else np.array([1.05, 0.1, 10.0, -5.0])
        for radius, max_d, ratio in ((8.0, np.inf, 0.8), (4.0, 6.0, 0.9), (30.0, 3.0, 1.0), (0.0, np.inf, 0.9)):
            got = guided_matches(fi, fj, params, radius, max_d, ratio)
            ref = _guided_matches_numpy(fi, fj, params, radius, max_d, ratio)
            np.testing.assert_array_equal(got[0], ref[0])
            np.testing.assert_array_equal(got[1], ref[1])
            assert got[0].dtype == got[1].dtype == np.int64


def _similarity_covariance_numpy(pi, pj, params, sigma):
    s, t = float(params[0]), float(params[1])
    x, y = pj[:, 0], pj[:, 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    M = np.concatenate([np.stack([x, -y, one, zero], 1), np.stack([y, x, zero, one], 1)], 0)
    cov_q = sigma**2 * (1.0 + s**2) * np.linalg.inv(M.T @ M)
    a, b = s * np.cos(t), s * np.sin(t)
    J = np.eye(4)
    J[0, :2] = [a / s, b / s]
    J[1, :2] = [-b / s**2, a / s**2]
    cov = J @ cov_q @ J.T
    return 0.5 * (cov + cov.T)


def _scaled_error(a, b):
    d = np.sqrt(np.diag(b))
    return np.max(np.abs(a - b) / np.outer(d, d))


def test_similarity_covariance_closed_form_is_the_normal_equations():
    """The closed form equals sigma^2 (1 + s^2) J (M^T M)^-1 J^T to round-off (relative to each entry's scale,
    sqrt(C_ii C_jj)): narrow strips, far-off centres, many points; singular sets give all-inf."""
    from gapmap.features import similarity_covariance
    from gapmap.features._covariance import corner_variance
    rng = np.random.default_rng(7)
    for trial in range(300):
        K = int(rng.integers(2, 400))
        lo = rng.uniform(-500, 500, 2)
        pj = lo + rng.uniform(0, 1, (K, 2)) * rng.uniform([1, 1], [300, 300]) ** rng.uniform(0.2, 1, 2)
        params = np.array([rng.uniform(0.5, 2.0), rng.uniform(-np.pi, np.pi), *rng.normal(0, 50, 2)])
        pi = host.transform_points(params, pj)
        got, ref = similarity_covariance(pi, pj, params, 0.7), _similarity_covariance_numpy(pi, pj, params, 0.7)
        assert np.array_equal(got, got.T) and _scaled_error(got, ref) < 1e-9
        J = np.stack([np.array([[c * px - sn * py, params[0] * (-sn * px - c * py), 1, 0],
                                [sn * px + c * py, params[0] * (c * px - sn * py), 0, 1]])
                      for c, sn in [(np.cos(params[1]), np.sin(params[1]))]
                      for px, py in ((0, 0), (255, 0), (255, 191), (0, 191))])
        ref_var = max(np.linalg.eigvalsh(J @ ref @ np.swapaxes(J, 1, 2)).max(), 0.0)
        assert corner_variance(params, got, (256, 192)) == pytest.approx(ref_var, rel=1e-9)
    assert np.all(np.isinf(similarity_covariance(np.ones((5, 2)), np.ones((5, 2)), np.array([1.0, 0, 0, 0]), 1.0)))
    assert np.all(np.isinf(similarity_covariance(np.ones((1, 2)), np.ones((1, 2)), np.array([1.0, 0, 0, 0]), 1.0)))
    assert corner_variance(np.array([1.0, 0, 0, 0]), np.zeros((4, 4)), (256, 192)) == 0.0


def test_spread_extent_is_numpys():
    """finish_pair's spread check: the bounding-box diagonal and the frame diagonal as np.hypot gives them, to
    libm's hypot error (< 1 ulp each; numba's and numpy's may be different libms)."""
    from gapmap.features._pair import _extent
    rng = np.random.default_rng(2)
    for trial in range(500):
        K = int(rng.integers(1, 300))
        pts = rng.uniform(0, 10 ** rng.uniform(0, 4), (K, 2))
        w, h = int(rng.integers(1, 4000)), int(rng.integers(1, 4000))
        got = _extent(pts, float(w), float(h))
        want = (float(np.hypot(*(pts.max(0) - pts.min(0)))), float(np.hypot(w, h)))
        np.testing.assert_array_max_ulp(np.array(got), np.array(want), maxulp=2)
    pts[0, 1] = np.nan
    assert np.isnan(_extent(pts, 1.0, 1.0)[0])
