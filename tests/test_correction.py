"""Trajectory correction (symmetric transfer error on 4 corners): recovery, solvers, gauge, covariance, grad."""

import gapmap  # noqa: F401  (before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gapmap import ConfigError, GapmapError
from gapmap.estimator import correct_trajectory, corrected_params
from gapmap.estimator import correction as C
from gapmap.geometry import corners, transform_points
from gapmap.simulate import lawnmower_problem

W, H = 256, 192


def lawnmower(**kw):
    """`gapmap.simulate.lawnmower_problem` on 256x192 frames: truth, every pair overlapping >= 20 %, noisy z,
    the chained start (every ``virtual_every``-th consecutive link an identity, that pair dropped)."""
    return lawnmower_problem(width=W, height=H, **kw)


def rms_corner(est, truth):
    c = corners(W, H)
    d = np.asarray(transform_points(jnp.asarray(est), c) - transform_points(jnp.asarray(truth), c))
    return float(np.sqrt(np.mean(np.sum(d**2, -1))))


def test_exact_observations_recover_truth_from_a_broken_start():
    truth, pairs, z, init = lawnmower(noise=(0, 0, 0, 0), virtual_every=7)
    assert rms_corner(init, truth) > 30.0
    res = correct_trajectory(init, pairs, z, W, H, covariance=False)
    assert res.converged
    assert rms_corner(res.params, truth) < 1e-6
    assert res.cost < 1e-12


def test_noisy_relative_motions():
    truth, pairs, z, init = lawnmower()
    res = correct_trajectory(init, pairs, z, W, H, covariance=False)
    assert res.converged and res.steps < 100
    hist = np.asarray(res.history)
    assert hist[0] == pytest.approx(res.initial_cost) and hist[-1] == pytest.approx(res.cost)
    assert np.all(np.diff(hist) <= 1e-9 * hist[:-1])  # accepted steps only ever decrease the cost
    assert res.grad_norm < 1e-4 * max(res.initial_cost, 1.0)
    err0, err = rms_corner(init, truth), rms_corner(res.params, truth)
    assert err < 3.0 and err < 0.5 * err0
    assert np.all(np.abs(res.params[:, 1]) <= np.pi)  # theta wrapped (legs at heading ~pi)


def test_trajectory_broken_by_identity_links():
    truth, pairs, z, init = lawnmower(virtual_every=5, seed=1)
    err0 = rms_corner(init, truth)
    res = correct_trajectory(init, pairs, z, W, H, covariance=False)
    err = rms_corner(res.params, truth)
    assert res.converged
    assert err0 > 50.0 and err < 2.0 and err < 0.03 * err0


def test_solvers_reach_the_same_optimum():
    truth, pairs, z, init = lawnmower(n_legs=1, per_leg=6, virtual_every=4, seed=2)
    a = correct_trajectory(init, pairs, z, W, H, solver="sparse", covariance=False)
    b = correct_trajectory(init, pairs, z, W, H, solver="optimistix", covariance=False)
    assert a.converged and b.converged
    assert b.cost == pytest.approx(a.cost, rel=1e-6)
    np.testing.assert_allclose(b.params[:, [0, 1]], a.params[:, [0, 1]], atol=1e-7)
    np.testing.assert_allclose(b.params[:, 2:], a.params[:, 2:], atol=1e-4)


def test_fixed_frames_stay_and_have_zero_covariance():
    truth, pairs, z, init = lawnmower(seed=3)
    res = correct_trajectory(init, pairs, z, W, H, fixed=(0, 7))
    np.testing.assert_array_equal(res.params[[0, 7]], init[[0, 7]])
    for f in (0, 7):
        assert np.all(res.cov[4 * f : 4 * f + 4] == 0) and np.all(res.cov[:, 4 * f : 4 * f + 4] == 0)
    assert not np.allclose(res.params[3], init[3])


def test_covariance_is_the_inverse_normal_matrix():
    truth, pairs, z, init = lawnmower(n_legs=2, per_leg=6, seed=4)
    noise = 0.7
    res = correct_trajectory(init, pairs, z, W, H, corner_noise_px=noise)
    cov = res.cov
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > -1e-12 * np.abs(cov).max()
    # Independent reference: the dense Jacobian of all residuals w.r.t. the free frames at the optimum.
    n = len(init)

    def r(free):
        p = jnp.asarray(res.params).at[1:].set(free.reshape(n - 1, 4))
        return C.all_residuals(p, jnp.asarray(pairs), jnp.asarray(z), jnp.ones(len(pairs)), corners(W, H)).ravel()

    J = np.asarray(jax.jit(jax.jacfwd(r))(jnp.asarray(res.params[1:]).ravel()))
    ref = noise**2 * np.linalg.inv(J.T @ J)
    np.testing.assert_allclose(cov[4:, 4:], ref, rtol=1e-6, atol=1e-12 * np.abs(ref).max())
    assert np.all(cov[:4] == 0)


def test_unconnected_survey_keeps_its_gauge():
    t1, p1, z1, i1 = lawnmower(n_legs=1, per_leg=8, seed=5)
    t2, p2, z2, i2 = lawnmower(n_legs=1, per_leg=8, seed=6)
    shift = np.array([0.0, 0.0, 5000.0, 0.0])
    init = np.concatenate([i1, i2 + shift])
    pairs = np.concatenate([p1, p2 + 8])
    res = correct_trajectory(init, pairs, np.concatenate([z1, z2]), W, H, fixed=(0, 8), covariance=False)
    assert res.converged
    np.testing.assert_array_equal(res.params[8], init[8])
    with pytest.raises(GapmapError, match="no fixed frame"):
        correct_trajectory(init, pairs, np.concatenate([z1, z2]), W, H, fixed=(0,))


def test_bad_arguments():
    truth, pairs, z, init = lawnmower()
    with pytest.raises(ConfigError):
        correct_trajectory(init, pairs, z, W, H, solver="dense")
    with pytest.raises(GapmapError):
        correct_trajectory(init, pairs, z[:-1], W, H)
    with pytest.raises(GapmapError):
        correct_trajectory(init, np.array([[0, 9]]), z[:1], W, H)


def test_no_recompilation_within_a_capacity():
    truth, pairs, z, init = lawnmower(n_legs=2, per_leg=12, seed=7)
    correct_trajectory(init[:20], pairs[(pairs < 20).all(1)], z[(pairs < 20).all(1)], W, H, covariance=False)
    before = C.linearise._cache_size()
    for n in (21, 22, 24):  # same capacities (64 frames, 64/128 pairs): no new compilation
        sel = (pairs < n).all(1)
        if C.capacity(sel.sum()) != C.capacity(((pairs < 20).all(1)).sum()):
            continue
        correct_trajectory(init[:n], pairs[sel], z[sel], W, H, covariance=False)
    assert C.linearise._cache_size() == before


def test_gradient_through_the_optimistix_solve():
    """jax.grad of a loss of the corrected trajectory w.r.t. z and w.r.t. per-pair weights (implicit adjoint),
    against central finite differences of the (independent) sparse solver."""
    truth, pairs, z, init = lawnmower(n_legs=1, per_leg=6, seed=8)
    target = jnp.asarray(truth)

    def loss_of(params):
        return jnp.sum((params[:, 2:] - target[:, 2:]) ** 2) + 1e4 * jnp.sum((params[:, :2] - target[:, :2]) ** 2)

    weights = np.linspace(0.5, 2.0, len(pairs))
    g_z, g_w = jax.grad(lambda zz, ww: loss_of(corrected_params(init, pairs, zz, W, H, weights=ww)), argnums=(0, 1))(
        jnp.asarray(z), jnp.asarray(weights))
    assert np.all(np.isfinite(g_z)) and np.all(np.isfinite(g_w))

    def fd_loss(zz, ww):
        res = correct_trajectory(init, pairs, zz, W, H, weights=ww, rtol=1e-14, atol=1e-14, covariance=False)
        return float(loss_of(jnp.asarray(res.params)))

    for m, comp, eps in ((0, 2, 1e-3), (len(pairs) // 2, 1, 1e-6)):
        dz = np.zeros_like(z)
        dz[m, comp] = eps
        fd = (fd_loss(z + dz, weights) - fd_loss(z - dz, weights)) / (2 * eps)
        assert g_z[m, comp] == pytest.approx(fd, rel=2e-3, abs=1e-6 * max(1.0, abs(fd)))
    m, eps = 1, 1e-5
    dw = np.zeros_like(weights)
    dw[m] = eps
    fd = (fd_loss(z, weights + dw) - fd_loss(z, weights - dw)) / (2 * eps)
    assert g_w[m] == pytest.approx(fd, rel=2e-3, abs=1e-6 * max(1.0, abs(fd)))


def test_sqrt_covariance_squares_to_the_covariance():
    truth, pairs, z, init = lawnmower(n_legs=2, per_leg=8, seed=9)
    fixed = (0, 5)
    a = correct_trajectory(init, pairs, z, W, H, fixed=fixed, corner_noise_px=0.8)
    b = correct_trajectory(init, pairs, z, W, H, fixed=fixed, corner_noise_px=0.8, sqrt_covariance=True)
    assert b.cov is None and a.sqrt_cov is None
    np.testing.assert_array_equal(a.params, b.params)
    S = b.sqrt_cov
    assert S.shape == a.cov.shape
    np.testing.assert_allclose(S @ S.T, a.cov, rtol=1e-9, atol=1e-12 * np.abs(a.cov).max())
    for f in fixed:
        assert np.all(S[4 * f : 4 * f + 4] == 0) and np.all(S[:, 4 * f : 4 * f + 4] == 0)
    assert correct_trajectory(init, pairs, z, W, H, covariance=False, sqrt_covariance=True).sqrt_cov is None


def test_sqrt_covariance_into_the_filter_with_a_held_frame():
    """The mapper's use: the correction's square root, a held frame's filter marginal put on the diagonal."""
    from gapmap import estimator as E

    truth, pairs, z, init = lawnmower(n_legs=1, per_leg=10, seed=10)
    res = correct_trajectory(init, pairs, z, W, H, fixed=(0, 4), sqrt_covariance=True)
    S = res.sqrt_cov.copy()
    marg = np.diag([1e-4, 2e-4, 16.0, 9.0])
    S[16:20, 16:20] = np.linalg.cholesky(marg)
    state = E.set_trajectory(E.init_filter(16), res.params, sqrt_cov=S)
    P = E.covariance(state)
    np.testing.assert_allclose(P[16:20, 16:20], marg, rtol=1e-12)
    assert np.all(P[16:20, :16] == 0) and np.all(P[16:20, 20:] == 0)
    free = np.r_[4:16, 20:40]
    ref = res.sqrt_cov @ res.sqrt_cov.T
    np.testing.assert_allclose(P[np.ix_(free, free)], ref[np.ix_(free, free)], rtol=1e-10,
                               atol=1e-12 * np.abs(ref).max())
