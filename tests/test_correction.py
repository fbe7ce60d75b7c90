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
from problems import heterogeneous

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
    """Corrections of 20 to 24 frames share one padded capacity: after the first, XLA compiles nothing more (every
    compilation of the process, jit programs and eager ops alike, in gapmap's compile log: what
    ``report()["jit_compilations"]`` counts)."""
    from gapmap._compile_log import compilations, compile_log

    truth, pairs, z, init = lawnmower(n_legs=2, per_leg=12, seed=7)
    sel = {n: (pairs < n).all(1) for n in (20, 21, 22, 24)}
    assert len({(C.capacity(n), C.capacity(s.sum())) for n, s in sel.items()}) == 1  # one capacity for them all
    C.linearise.clear_cache()  # so the first correction compiles, whatever ran before: the log is seen to count
    c0 = compilations()
    for n, s in sel.items():
        correct_trajectory(init[:n], pairs[s], z[s], W, H, covariance=False)
        if n == 20:
            assert any("linearise" in name for name, _ in compile_log(c0))
            c1 = compilations()
    assert compile_log(c1) == [], "a correction recompiled within its capacity"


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


# ------------------------------------------------------------------------------ the weighted, robust cost (issue 15)
def test_weighted_cost_solvers_agree_and_paper_ignores_pair_cov():
    truth, pairs, z, init, cov = heterogeneous(n_legs=1, per_leg=8)
    kw = dict(cost="weighted", pair_cov=cov, robust_loss="cauchy", robust_scale=3.0, covariance=False)
    a = correct_trajectory(init, pairs, z, W, H, solver="sparse", **kw)
    b = correct_trajectory(init, pairs, z, W, H, solver="optimistix", **kw)
    assert a.converged and b.converged
    assert b.cost == pytest.approx(a.cost, rel=1e-6)
    np.testing.assert_allclose(b.params[:, [0, 1]], a.params[:, [0, 1]], atol=1e-7)
    np.testing.assert_allclose(b.params[:, 2:], a.params[:, 2:], atol=1e-4)
    assert a.pair_weights.shape == (len(pairs),) and np.all((a.pair_weights > 0) & (a.pair_weights <= 1))
    p = correct_trajectory(init, pairs, z, W, H, covariance=False)
    q = correct_trajectory(init, pairs, z, W, H, pair_cov=cov * 7.0, covariance=False)  # paper: pair_cov unused
    np.testing.assert_array_equal(p.params, q.params)
    assert p.pair_weights is None
    with pytest.raises(ConfigError):
        correct_trajectory(init, pairs, z, W, H, cost="weighted", pair_cov=cov, robust_loss="tukey")
    with pytest.raises(GapmapError):
        correct_trajectory(init, pairs, z, W, H, cost="weighted")  # no pair_cov


def test_weighted_robust_cost_beats_the_paper_cost_where_match_quality_varies():
    """Noise that differs by pair and two wrong links: the weighted Cauchy cost is more accurate, and it
    down-weights exactly the wrong links."""
    truth, pairs, z, init, cov = heterogeneous(seed=12)
    loops = np.flatnonzero(pairs[:, 1] - pairs[:, 0] > 1)
    wrong = loops[[1, len(loops) // 2]]
    truth, pairs, z, init, cov = heterogeneous(seed=12, wrong=wrong)
    paper = correct_trajectory(init, pairs, z, W, H, covariance=False)
    white = correct_trajectory(init, pairs, z, W, H, cost="weighted", pair_cov=cov, robust_loss="none",
                               covariance=False)
    robust = correct_trajectory(init, pairs, z, W, H, cost="weighted", pair_cov=cov, robust_loss="cauchy",
                                robust_scale=3.0, covariance=False)
    e_paper, e_white, e_robust = (rms_corner(r.params, truth) for r in (paper, white, robust))
    assert e_robust < 0.3 * e_paper and e_robust < 0.3 * e_white, (e_paper, e_white, e_robust)
    assert np.all(robust.pair_weights[wrong] < 0.01)
    others = np.setdiff1d(np.arange(len(pairs)), wrong)
    assert np.median(robust.pair_weights[others]) > 0.5


def test_weighted_covariance_is_the_inverse_irls_normal_matrix():
    """First-order at the optimum with the IRLS weights: ``(sum w_m (W_m J_m)^T (W_m J_m))^-1`` (dense reference)."""
    _, pairs, _, _, _ = heterogeneous(n_legs=1, per_leg=7, seed=13)
    bad = int(np.flatnonzero(pairs[:, 1] - pairs[:, 0] > 1)[0])  # a loop link: the others can outvote it
    truth, pairs, z, init, cov = heterogeneous(n_legs=1, per_leg=7, seed=13, wrong=(bad,))
    res = correct_trajectory(init, pairs, z, W, H, cost="weighted", pair_cov=cov, robust_loss="huber",
                             robust_scale=2.0)
    n = len(init)
    Wm = np.asarray(C.whitening(jnp.asarray(z), jnp.asarray(cov), corners(W, H)))

    def r(free):
        p = jnp.asarray(res.params).at[1:].set(free.reshape(n - 1, 4))
        res16 = C.all_residuals(p, jnp.asarray(pairs), jnp.asarray(z), jnp.ones(len(pairs)), corners(W, H))
        return jnp.einsum("mab,mb->ma", Wm, res16)

    y = jnp.asarray(res.params[1:]).ravel()
    J = np.asarray(jax.jacfwd(r)(y))  # (M, 4, 4(n-1))
    s = np.sum(np.asarray(r(y)) ** 2, -1)
    w = np.asarray(C.robust_weight(jnp.asarray(s), "huber", 2.0))
    np.testing.assert_allclose(w, res.pair_weights, rtol=1e-6)
    assert w[bad] < 0.5  # the wrong link is down-weighted, and its information with it
    ref = np.linalg.inv(np.einsum("m,mai,maj->ij", w, J, J))
    np.testing.assert_allclose(res.cov[4:, 4:], ref, rtol=1e-6, atol=1e-12 * np.abs(ref).max())


def test_gradient_through_the_weighted_robust_correction():
    """d/d(log sigma) and d/d(log robust scale) of a loss of the corrected trajectory (implicit adjoint of the
    weighted Cauchy cost) against central differences of the forward solve."""
    _, pairs, _, _, _ = heterogeneous(n_legs=1, per_leg=6, seed=14)
    bad = int(np.flatnonzero(pairs[:, 1] - pairs[:, 0] > 1)[0])
    truth, pairs, z, init, cov = heterogeneous(n_legs=1, per_leg=6, seed=14, wrong=(bad,))
    target = jnp.asarray(truth)

    def loss_of(params):
        return jnp.sum((params[:, 2:] - target[:, 2:]) ** 2) + 1e4 * jnp.sum((params[:, :2] - target[:, :2]) ** 2)

    # scale 3 with the wrong link's s ~ 1e3-1e5: in Cauchy's tail, where the scale matters
    def f(log_sigma, log_scale):
        return loss_of(corrected_params(init, pairs, z, W, H, cost="weighted", pair_cov=jnp.exp(2 * log_sigma) * cov,
                                        robust_loss="cauchy", robust_scale=jnp.exp(log_scale), rtol=1e-12, atol=1e-12))

    # One compiled program gives the gradient and, at the shifted points, the values for the differences (as
    # tests/test_tune.py): op by op, the forward stages and their adjoint compiled separately took ~3x longer.
    value_and_grad = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))
    x0 = (0.3, np.log(3.0))
    _, g = value_and_grad(*x0)
    assert np.all(np.isfinite(g))

    # Differences of the forward solve itself (tight tolerances): the sparse solver's IRLS stage stops on a cost
    # criterion (`SparseLM.cost_rtol`) along the flat directions of a down-weighted link, so its endpoint is too
    # coarse for differences at h = 1e-3 (measured: -230 against 0.13).
    def fd_loss(log_sigma, log_scale):
        return float(value_and_grad(log_sigma, log_scale)[0])

    h = 1e-3
    fd = [(fd_loss(x0[0] + h, x0[1]) - fd_loss(x0[0] - h, x0[1])) / (2 * h),
          (fd_loss(x0[0], x0[1] + h) - fd_loss(x0[0], x0[1] - h)) / (2 * h)]
    print(f"gradient check: AD {float(g[0]):.9g}, {float(g[1]):.9g}; FD {fd[0]:.9g}, {fd[1]:.9g}")
    for ad, d in zip(g, fd):
        assert abs(d) > 1e-6  # the noise model moves the corrected map: the check can fail
        assert float(ad) == pytest.approx(d, rel=1e-3, abs=1e-8)
    # sigma and the robust scale enter only through their product (the threshold in px): equal gradients in logs
    assert float(g[0]) == pytest.approx(float(g[1]), rel=1e-5)
