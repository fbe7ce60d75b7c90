"""`ActiveSetEKF` against `DenseEKF` on one small lawnmower sequence (loops, a virtual link, a correction).

With an active set holding every frame the two are the same EKF (covariance form here, square-root form there):
means, marginals, search blocks, mutual information and centre distances agree to round-off (tolerances are
relative to the entries' scale: translations are ~1e2-1e3 px, covariances up to 1e8 px^2 for the generic
prior). With a small active set the evicted frames' kept marginals bound the dense ones from above.
"""

from __future__ import annotations

import numpy as np
import pytest

import gapmap  # noqa: F401  (float64, XLA flags)
from gapmap.estimator import DenseEKF, Observations, _ekf
from gapmap.estimator._active import ActiveSetEKF
from gapmap.estimator._backend import CorrectionProblem
from gapmap.estimator._blocks import centre_d2, mutual_information
from gapmap.geometry import host, relative_jacobians

W, H = 256.0, 192.0
GEN_STD = np.array([1.0, np.pi, 1e4, 1e4])
VIRT_STD = np.array([0.3, 0.5, 300.0, 300.0])
R_OBS = np.diag([0.003, 0.003, 1.0, 1.0]) ** 2


def _sequence(n=60, track=15, seed=0):
    """A list of per-frame steps ``(k, append_mean, first_rows, search_ref, others, later_rows, correct)``."""
    rng = np.random.default_rng(seed)
    truth = np.zeros((n, 4))
    for k in range(n):
        t, p = divmod(k, track)
        x = p * 60.0 if t % 2 == 0 else (track - 1 - p) * 60.0
        truth[k] = [1.0 + 0.02 * np.sin(k), 0.05 * np.sin(0.3 * k), x, t * 55.0]
    truth = host.relative(truth[0], truth)  # frame 0 the identity

    def noisy(i, j):
        return host.relative(truth[i], truth[j]) + rng.multivariate_normal(np.zeros(4), R_OBS)

    steps, virtual_at = [], {22, 23}
    flag = 0
    for k in range(1, n):
        loops = [o for o in range(k - 2) if np.hypot(*(truth[o, 2:] - truth[k, 2:])) < 75.0][:4]
        others = sorted(set(loops) | set(rng.choice(k, size=min(k, 4), replace=False).tolist()))[:10]
        if k in virtual_at:
            first = [(k - 1, k, np.array([1.0, 0, 0, 0]), np.diag(VIRT_STD**2))]
            flag += 1
            later = [(o, k, noisy(o, k), R_OBS) for o in loops]
            steps.append((k, None, first, k, others, later, False))
            continue
        z = noisy(k - 1, k)
        rows = [(k - 1, k, z, R_OBS)] + [(o, k, noisy(o, k), R_OBS) for o in loops]
        corr = bool(flag and loops)
        if corr:
            flag = 0
        steps.append((k, z, rows, k - 1, others, [], corr))
    return steps, truth


def transform_points_np_batch(x, c):
    """``(N, 2)`` the mosaic position of the frame point ``c`` under each ``H(x[n])``."""
    return x[:, 2:] + x[:, :1] * np.column_stack([np.cos(x[:, 1]) * c[0] - np.sin(x[:, 1]) * c[1],
                                                  np.sin(x[:, 1]) * c[0] + np.cos(x[:, 1]) * c[1]])


def _obs(rows):
    return Observations.of([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], [r[3] for r in rows])


def _run(backends, steps, check=None):
    """Drive ``backends`` through ``steps`` in the mapper's order; returns the real links ``(pairs, z, cov)``."""
    pairs, zs, covs, virtual = [], [], [], []
    R_omi = np.diag([0.01, 0.01, 2.0, 2.0]) ** 2
    for k, zc, first, ref, others, later, corr in steps:
        if zc is None:  # failed consecutive match: the virtual link appends frame k, then the search around k
            for b in backends:
                b.update(_obs(first), append=np.array([1.0, 0.0, 0.0, 0.0]))
            virtual.append([k - 1, k])
        res = [b.search(ref, others, R_omi, W, H) for b in backends]
        if check:
            check(k, res, backends)
        rows = later if zc is None else first
        for b in backends:
            if rows:  # frame k recentred at x_{k-1} (+) z, as the mapper does
                b.update(_obs(rows), append=None if zc is None else host.compose(b.means()[k - 1], zc))
        for r in rows:
            pairs.append(r[:2]), zs.append(r[2]), covs.append(r[3])
        if corr:
            prob = CorrectionProblem(k + 1, np.array(pairs), np.array(zs), np.array(covs), [0], virtual, W, H, {})
            for b in backends:
                b.correct(prob)
            virtual = []
    return pairs, zs, covs


def _close(a, b, scale, rtol=1e-7):
    assert np.max(np.abs(np.asarray(a) - np.asarray(b))) <= rtol * scale + 1e-12


@pytest.fixture(scope="module")
def steps():
    return _sequence()[0]


def test_host_search_blocks_match_jax():
    rng = np.random.default_rng(3)
    xi = np.column_stack([rng.uniform(0.8, 1.2, 7), rng.uniform(-3, 3, 7), rng.normal(0, 300, (7, 2))])
    xk = np.array([1.1, 0.4, 120.0, -40.0])
    Ji, Jj = host.relative_jacobians(xi, np.broadcast_to(xk, xi.shape))
    Ja, Jb = relative_jacobians(xi, np.broadcast_to(xk, xi.shape))
    np.testing.assert_allclose(Ji, np.asarray(Ja), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Jj, np.asarray(Jb), rtol=1e-12, atol=1e-12)
    A = rng.normal(size=(32, 32)) * np.tile([0.01, 0.01, 10.0, 10.0], 8)
    P = A.T @ A + np.eye(32) * 1e-3
    Pii = np.stack([P[4 * m : 4 * m + 4, 4 * m : 4 * m + 4] for m in range(7)])
    Pik = np.stack([P[4 * m : 4 * m + 4, 28:32] for m in range(7)])
    Pkk = P[28:32, 28:32]
    R = np.diag([0.01, 0.01, 2.0, 2.0]) ** 2
    blocks = _ekf.PairBlocks(Pii, Pik, Pkk, xi, xk)
    np.testing.assert_allclose(mutual_information(Pii, Pik, Pkk, xi, xk, R),
                               np.asarray(_ekf.mutual_information_from_blocks(blocks, R)), rtol=1e-10)
    np.testing.assert_allclose(centre_d2(Pii, Pik, Pkk, xi, xk, W, H),
                               np.asarray(_ekf.centre_mahalanobis_from_blocks(blocks, W, H)), rtol=1e-9)


def test_matches_dense_ekf_when_everything_is_active(steps):
    dense = DenseEKF(64, GEN_STD)
    act = ActiveSetEKF(8, GEN_STD, active_frames=128)
    worst = {"x": 0.0, "P": 0.0, "mi": 0.0, "d2": 0.0}

    def check(k, res, backends):
        d, a = res
        sc = np.max(np.abs(d.Pkk)) + 1.0
        worst["P"] = max(worst["P"], np.max(np.abs(d.Pii - a.Pii)) / (np.max(np.abs(d.Pii)) + 1),
                         np.max(np.abs(d.Pik - a.Pik)) / sc, np.max(np.abs(d.Pkk - a.Pkk)) / sc)
        worst["mi"] = max(worst["mi"], np.max(np.abs(d.mi - a.mi)))
        worst["d2"] = max(worst["d2"], np.max(np.abs(d.d2 - a.d2) / (1 + np.abs(d.d2))))
        worst["x"] = max(worst["x"], np.max(np.abs(d.xi - a.xi)))

    # the correction differs (the dense one is the corner STE over every pair): compare only up to it
    first_corr = next(m for m, s in enumerate(steps) if s[6])
    _run([dense, act], steps[:first_corr], check)
    # covariance form: appending at 1e8 px^2 then updating to ~1 px^2 cancels ~8 digits (1e-8 relative)
    assert worst["x"] < 1e-6 and worst["P"] < 1e-7 and worst["mi"] < 1e-7 and worst["d2"] < 1e-6, worst
    n = act.count
    _close(act.means(), dense.means(), 1e3)
    # absolute round-off: ~1e-14 of the generic prior's 1e8 px^2 that each new frame's block cancels from
    _close(act.marginals(np.arange(n)), dense.marginals(np.arange(n)), 1e8, rtol=1e-14)
    _close(act.covariance(), dense.covariance(), 1e8, rtol=1e-14)
    assert np.all(act.means()[0] == [1, 0, 0, 0]) and np.all(act.marginals([0]) == 0)


def test_correction_equals_dense_when_everything_is_active(steps):
    """Nothing evicted: the bounded correction is the same `correct_trajectory` over every pair (frame 0 held)."""
    dense = DenseEKF(64, GEN_STD)
    act = ActiveSetEKF(8, GEN_STD, active_frames=128)
    first_corr = next(m for m, s in enumerate(steps) if s[6])
    _run([dense, act], steps[: first_corr + 1])
    assert act.corrections == 1
    n = act.count
    _close(act.means(), dense.means(), 1e3, rtol=1e-9)
    Md, Ma = dense.marginals(np.arange(n)), act.marginals(np.arange(n))
    _close(Ma, Md, np.abs(Md).max(), rtol=1e-8)
    # and the search after it
    res = [b.search(n - 1, np.arange(1, n - 2), np.diag([0.01, 0.01, 2.0, 2.0]) ** 2, W, H) for b in (dense, act)]
    _close(res[1].mi, res[0].mi, 1.0, rtol=1e-7)
    _close(res[1].Pik, res[0].Pik, np.abs(res[0].Pik).max(), rtol=1e-8)


def test_small_active_set_is_conservative(steps):
    dense = DenseEKF(64, GEN_STD)
    act = ActiveSetEKF(4, GEN_STD, active_frames=20)
    first_corr = next(m for m, s in enumerate(steps) if s[6])
    _run([dense, act], steps[:first_corr])
    assert act.evictions > 0
    n = act.count
    Md, Ma = dense.marginals(np.arange(n)), act.marginals(np.arange(n))
    for f in range(1, n):
        if act._slot[f] < 0:  # evicted: the kept marginal bounds the dense one (up to round-off)
            ev = np.linalg.eigvalsh(Ma[f] - Md[f])
            assert ev.min() >= -1e-6 * np.abs(Md[f]).max(), (f, ev)


def test_state_dict_round_trip(steps):
    act = ActiveSetEKF(4, GEN_STD, active_frames=20)
    _run([act], steps[:30])
    d = act.state_dict()
    other = ActiveSetEKF(4, GEN_STD, active_frames=20)
    other.load_state_dict(d)
    rest = steps[30:40]
    _run([act], rest)
    _run([other], rest)
    assert np.array_equal(act.means(), other.means())
    assert np.array_equal(act.marginals(np.arange(act.count)), other.marginals(np.arange(other.count)))
    d2 = act.state_dict()
    d["x"][:] = 0.0  # the snapshot is unshared
    assert not np.array_equal(d["x"], d2["x"][: len(d["x"])])


def test_covariance_refuses_a_huge_output():
    act = ActiveSetEKF(4, GEN_STD, covariance_frames=3)
    for k in range(1, 5):
        act.update(_obs([(k - 1, k, np.array([1.0, 0, 10.0, 0]), R_OBS)]), append=np.array([1.0, 0, 10.0 * k, 0]))
    with pytest.raises(gapmap.GapmapError, match="covariance_frames"):
        act.covariance()


def test_tiny_active_set_readmits_and_corrects(steps):
    """Links to evicted frames re-admit them (uncorrelated, at their kept marginal); a search block of an evicted
    frame is its kept marginal with no cross-covariance; the bounded correction holds the frames outside A and
    stays close to the dense EKF's trajectory."""
    dense = DenseEKF(64, GEN_STD)
    act = ActiveSetEKF(4, GEN_STD, active_frames=8)
    _run([dense, act], steps)
    assert act.readmissions > 0 and act.corrections >= 1
    ev = [f for f in range(1, act.count) if act._slot[f] < 0]
    r = act.search(act.count - 1, ev[:3], np.eye(4), W, H)
    assert np.all(r.Pik == 0) and np.array_equal(r.Pii, act._marg[ev[:3]])
    assert np.all(np.isfinite(r.mi)) and np.all(np.isfinite(r.d2))
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    gap = transform_points_np_batch(act.means(), c) - transform_points_np_batch(dense.means(), c)
    assert np.max(np.hypot(*gap.T)) < 20.0  # px, on a ~900 x 200 px survey (measured 7.8)


def test_config_options():
    assert ActiveSetEKF.config_options({"active_frames": 100}) == {"active_frames": 100}
    assert ActiveSetEKF(8, GEN_STD, **ActiveSetEKF.config_options({})).active_frames == 384


def test_deferred_downdates_change_only_round_off(steps):
    """``pending_rank`` defers the covariance downdates (P - U U^T); applying each at once gives the same EKF."""
    a, b = ActiveSetEKF(4, GEN_STD, active_frames=20, pending_rank=64), ActiveSetEKF(4, GEN_STD, active_frames=20)
    _run([a, b], steps)
    _close(a.means(), b.means(), 1e3, rtol=1e-9)
    _close(a.marginals(np.arange(a.count)), b.marginals(np.arange(b.count)), 1e8, rtol=1e-14)
