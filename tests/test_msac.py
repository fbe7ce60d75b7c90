"""MSAC similarity, least-squares refit and first-order covariance (synthetic correspondences, seeded)."""

import numpy as np
import pytest
from scipy.stats import chi2

import gapmap  # noqa: F401
from gapmap.features import fit_similarity_lstsq, fit_similarity_msac, similarity_covariance


def _apply(p, pts):
    s, t, tx, ty = p
    R = s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return pts @ R.T + np.array([tx, ty])


def _err(est, true):
    e = np.asarray(est) - np.asarray(true)
    e[1] = (e[1] + np.pi) % (2 * np.pi) - np.pi
    return e


def _scene(rng, n=80, outlier_frac=0.0, sigma=0.0, p=None):
    p = np.array([1.08, 0.3, 25.0, -14.0]) if p is None else p
    pj = rng.uniform([0, 0], [256, 192], (n, 2))
    pi = _apply(p, pj)
    n_out = int(outlier_frac * n)
    pi[:n_out] = rng.uniform([0, 0], [256, 192], (n_out, 2))
    pi = pi + rng.normal(0, sigma, pi.shape)
    pj = pj + rng.normal(0, sigma, pj.shape)
    return p, pi, pj, np.arange(n) >= n_out


def test_lstsq_exact_and_direction():
    rng = np.random.default_rng(1)
    p, pi, pj, _ = _scene(rng)
    est = fit_similarity_lstsq(pi, pj)
    np.testing.assert_allclose(est, p, atol=1e-9)
    # x_i = H x_j: swapping the roles gives the inverse, not the same motion
    inv = fit_similarity_lstsq(pj, pi)
    np.testing.assert_allclose(_apply(inv, _apply(p, pj)), pj, atol=1e-8)
    assert np.all(np.isnan(fit_similarity_lstsq(np.ones((3, 2)), np.ones((3, 2)))))


def test_msac_rejects_outliers_and_finds_inliers():
    rng = np.random.default_rng(2)
    p, pi, pj, inl = _scene(rng, n=120, outlier_frac=0.5, sigma=0.3)
    est, mask = fit_similarity_msac(pi, pj, threshold=2.0, iterations=500, rng=np.random.default_rng(0))
    assert np.abs(_err(est, p)[2:]).max() < 0.5 and abs(est[0] - p[0]) < 0.01 and abs(_err(est, p)[1]) < 0.01
    assert mask[inl].mean() > 0.95 and not mask[~inl].any()


def test_msac_deterministic_for_seed_and_degenerate_inputs():
    rng = np.random.default_rng(3)
    _, pi, pj, _ = _scene(rng, n=60, outlier_frac=0.6, sigma=0.5)
    a = fit_similarity_msac(pi, pj, 2.0, 200, 7)
    b = fit_similarity_msac(pi, pj, 2.0, 200, np.random.default_rng(7))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    p, m = fit_similarity_msac(pi[:1], pj[:1], 2.0, 100, 0)
    assert np.all(np.isnan(p)) and m.shape == (1,) and not m.any()
    p, m = fit_similarity_msac(np.ones((5, 2)), np.ones((5, 2)), 2.0, 100, 0)  # all samples degenerate
    assert np.all(np.isnan(p)) and not m.any()


def _lstsq_jacobian(pi, pj, eps=1e-6):
    """Central finite differences of the LS fit w.r.t. all 4K point coordinates -> (4, 4K)."""
    x = np.concatenate([pi.ravel(), pj.ravel()])
    K = len(pi)
    cols = []
    for k in range(x.size):
        d = np.zeros_like(x)
        d[k] = eps
        f = [fit_similarity_lstsq((x + s * d)[: 2 * K].reshape(K, 2), (x + s * d)[2 * K:].reshape(K, 2))
             for s in (1, -1)]
        cols.append(_err(f[0], f[1]) / (2 * eps))
    return np.stack(cols, 1)


def test_covariance_matches_finite_difference_propagation():
    rng = np.random.default_rng(4)
    p, pi, pj, _ = _scene(rng, n=25, sigma=0.0, p=np.array([0.9, -1.2, 40.0, 5.0]))
    sigma = 0.7
    J = _lstsq_jacobian(pi, pj)
    np.testing.assert_allclose(similarity_covariance(pi, pj, p, sigma), sigma**2 * J @ J.T, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("robust", [False, True])
def test_covariance_is_consistent_nees(robust):
    """NEES over seeded trials: mean ~ 4 (4 dof) and ~95 % below the chi2_4 95 % quantile."""
    rng = np.random.default_rng(5)
    sigma, nees = 0.8, []
    for trial in range(400):
        p_true = np.array([rng.uniform(0.8, 1.25), rng.uniform(-np.pi, np.pi), *rng.uniform(-60, 60, 2)])
        p, pi, pj, _ = _scene(rng, n=40, outlier_frac=0.3 if robust else 0.0, sigma=sigma, p=p_true)
        if robust:
            est, mask = fit_similarity_msac(pi, pj, 3.0 * sigma * 2.0, 300, trial)
        else:
            est, mask = fit_similarity_lstsq(pi, pj), np.ones(len(pi), bool)
        P = similarity_covariance(pi[mask], pj[mask], est, sigma)
        e = _err(est, p)
        nees.append(e @ np.linalg.solve(P, e))
    nees = np.array(nees)
    assert 3.5 < nees.mean() < 4.5
    assert 0.91 < np.mean(nees < chi2.ppf(0.95, 4)) < 0.985


def _numpy_hypotheses(pi, pj, a, b, t2):
    """The vectorised numpy scoring the kernel replaces (the direct reference): the non-degenerate hypotheses'
    ``A``, ``T`` and truncated costs ``sum min(r^2, t^2)``, or None when every sample is degenerate."""
    zi, zj = pi[:, 0] + 1j * pi[:, 1], pj[:, 0] + 1j * pj[:, 1]
    dj = zj[a] - zj[b]
    ok = np.abs(dj) > 1e-9
    if not ok.any():
        return None
    a, b, dj = a[ok], b[ok], dj[ok]
    A = (zi[a] - zi[b]) / dj
    T = zi[a] - A * zj[a]
    r2 = np.abs(zi[None, :] - (A[:, None] * zj[None, :] + T[:, None])) ** 2
    return A, T, np.minimum(r2, t2).sum(axis=1)


def _close(x, y, tol):
    """``|x - y| <= tol``, infinities of one sign and NaNs equal."""
    return (np.abs(x - y) <= tol) | (x == y) | (np.isnan(x) & np.isnan(y))


@pytest.mark.parametrize("seed", range(6))
def test_hypothesis_kernel_picks_numpys_best(seed):
    """`_best_hypothesis` picks numpy's lowest-cost hypothesis (its pairwise sums above 128 points included),
    degenerate samples skipped, NaN and inf points by numpy's rules (a NaN cost wins, the first one, as
    `np.argmin`). The two round differently (numpy's complex loops differ per CPU: FMA or not), so hypotheses
    whose costs tie to round-off may go either way: the pick must be one of those, its inlier mask numpy's except
    for points whose squared residual ties ``t^2`` to round-off."""
    from gapmap.features._msac import _best_hypothesis, _pairwise_sum
    rng = np.random.default_rng(seed)
    t2 = 4.0
    for K in (2, 5, 17, 128, 129, 300):
        p, pi, pj, _ = _scene(rng, n=K, outlier_frac=0.5, sigma=0.5, p=np.array([1.3, 2.0, -30.0, 12.0]))
        pj[: K // 3] = pj[0]  # degenerate pairs among the samples
        if K == 17:
            pi[5] = np.nan  # every cost NaN: the first hypothesis, as np.argmin
        if K == 129:
            pi[7, 0] = np.inf  # NaN costs where point 7 is a sample, a truncated inf residual elsewhere
        a = rng.integers(0, K, 400)
        b = (a + rng.integers(1, K, 400)) % K if K > 1 else a
        with np.errstate(invalid="ignore"):
            ref = _numpy_hypotheses(pi, pj, a, b, t2)
        out = _best_hypothesis(pi, pj, a, b, t2)
        x = np.abs(rng.normal(size=K)) * 10.0 ** rng.uniform(-6, 6, K)
        # non-negative terms: any summation order is within (K - 1) eps of the sum
        assert _pairwise_sum(x, K) == pytest.approx(x.sum(), rel=K * 2.0**-52)
        n = rng.integers(0, 2**40, K).astype(np.float64)  # integers: every term counted, exactly
        assert _pairwise_sum(n, K) == n.sum() == float(n.astype(np.int64).sum())
        found, Ar, Ai, Tr, Ti, mask = out
        assert found == (ref is not None)
        assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(out, _best_hypothesis(pi, pj, a, b, t2)))
        if not found:
            continue
        A, T, cost = ref
        # round-off of A (a quotient of exact differences) is a few ulp; of T and the residuals, a few ulp of
        # the coordinates' scale; a cost sums K terms of that: bounds 1e3 times over what two CPUs give
        xy = np.concatenate([pi, pj])
        scale = np.abs(xy[np.isfinite(xy)]).max()
        if np.isnan(cost).any():
            tied = np.arange(len(cost)) == np.flatnonzero(np.isnan(cost))[0]  # a position, not a rounding
        else:
            tied = cost <= cost.min() + 1e-12 * K * t2
        with np.errstate(invalid="ignore"):
            tol_A = 1e-12 * np.where(np.isfinite(A), np.abs(A), 1.0)
            same = (_close(A.real, Ar, tol_A) & _close(A.imag, Ai, tol_A)
                    & _close(T.real, Tr, 1e-12 * scale) & _close(T.imag, Ti, 1e-12 * scale))
        assert same[tied].any(), (K, Ar, Ai, Tr, Ti)
        zi, zj = pi[:, 0] + 1j * pi[:, 1], pj[:, 0] + 1j * pj[:, 1]
        with np.errstate(invalid="ignore"):
            r2 = np.abs(zi - (complex(Ar, Ai) * zj + complex(Tr, Ti))) ** 2  # numpy's residuals of the pick
        firm = ~(np.abs(r2 - t2) <= 1e-9 * t2)
        assert np.array_equal(mask[firm], (r2 < t2)[firm])
    found, *_ = _best_hypothesis(np.ones((4, 2)), np.ones((4, 2)), np.array([0, 1]), np.array([1, 2]), 4.0)
    assert not found


def _numpy_lstsq(pts_i, pts_j):
    """The complex-numpy least squares `fit_similarity_lstsq`'s kernel replaces (the direct reference)."""
    zi, zj = pts_i[:, 0] + 1j * pts_i[:, 1], pts_j[:, 0] + 1j * pts_j[:, 1]
    ci, cj = zi.mean(), zj.mean()
    dj = zj - cj
    den = np.sum(np.abs(dj) ** 2)
    if not np.isfinite(den) or den <= 0.0:
        return np.full(4, np.nan)
    A = np.sum(np.conj(dj) * (zi - ci)) / den
    T = ci - A * cj
    return np.array([np.abs(A), np.angle(A), T.real, T.imag])


def test_lstsq_kernel_is_the_numpy_fit_to_round_off():
    """The complex-numpy fit (numpy's pairwise complex sums across its block and halving sizes), to round-off:
    numpy's complex loops round per CPU (FMA or not), so the two agree to a few ulp of the sums, not bit for bit.
    The same input twice gives the same bits."""
    rng = np.random.default_rng(11)
    eps = np.finfo(float).eps
    for K in list(range(2, 70)) + [127, 128, 129, 200, 255, 256, 257, 300, 513]:
        p, pi, pj, _ = _scene(rng, n=K, outlier_frac=0.2, sigma=0.7, p=np.array([0.8, -2.5, 100.0, -3.0]))
        got = fit_similarity_lstsq(pi, pj)
        # sums of K products: round-off within a few K eps of |A| (s, theta) and of the coordinates' scale
        # (tx, ty: T = c_i - A c_j cancels terms of that size); numpy with and without FMA differ by <= 5 ulp of
        # s and 100 ulp of ty (~3) here, a tenth of this bound; a wrong term or weight is off by far more
        scale = np.abs(np.concatenate([pi, pj])).max()
        tol = 16 * K * eps * np.array([1, 1, scale, scale])
        ref = _numpy_lstsq(pi, pj)
        assert np.all(np.abs(got - ref) <= tol), (K, got - ref)
        np.testing.assert_array_equal(fit_similarity_lstsq(pi, pj), got)
