"""The square-root EKF against a plain covariance EKF (Joseph form) and brute-force definitions."""

import gapmap  # noqa: F401  (float64 before jax)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gapmap._compile_log import compilations
from gapmap import estimator as E
from gapmap import geometry as _G


class G:
    """The geometry functions used by the reference filter, jit-compiled (eager dispatch is slow)."""

    relative_jacobians = staticmethod(jax.jit(_G.relative_jacobians))
    relative = staticmethod(jax.jit(_G.relative))
    difference = staticmethod(jax.jit(_G.difference))
    wrap_angle = staticmethod(jax.jit(_G.wrap_angle))
    transform_points = staticmethod(_G.transform_points)
    identity = staticmethod(_G.identity)

GENERIC_MEAN = np.array([1.0, 0.0, 0.0, 0.0])
GENERIC_STD = np.array([0.5, 1.0, 200.0, 200.0])
VIRTUAL_STD = np.array([0.3, 0.5, 300.0, 300.0])
CAP, K = 16, 3  # one capacity and one stacked size for most tests: each new shape is a ~2 s compilation


class ReferenceEKF:
    """Plain covariance EKF, update equations only, Joseph form, dense H: the definition the filter must meet."""

    def __init__(self):
        self.x = np.array([1.0, 0.0, 0.0, 0.0])
        self.P = np.zeros((4, 4))

    def augment(self, mean, std):
        self.x = np.concatenate([self.x, mean])
        n = self.P.shape[0]
        P = np.zeros((n + 4, n + 4))
        P[:n, :n] = self.P
        P[n:, n:] = np.diag(np.asarray(std) ** 2)
        self.P = P

    def update(self, i, j, z, R, mask, iterations=1):
        """Stacked update; ``iterations > 1``: iterated EKF (relinearise at the new mean, same prior)."""
        rows = [k for k in range(len(i)) if mask[k]]
        if not rows:
            return
        n = self.x.size
        x0 = self.x.copy()
        xl = x0.copy()
        for _ in range(iterations):
            H = np.zeros((4 * len(rows), n))
            y = np.zeros(4 * len(rows))
            Rb = np.zeros((4 * len(rows), 4 * len(rows)))
            X = xl.reshape(-1, 4)
            for r, k in enumerate(rows):
                Ji, Jj = (np.asarray(a) for a in G.relative_jacobians(jnp.asarray(X[i[k]]), jnp.asarray(X[j[k]])))
                H[4 * r:4 * r + 4, 4 * i[k]:4 * i[k] + 4] += Ji
                H[4 * r:4 * r + 4, 4 * j[k]:4 * j[k] + 4] += Jj
                y[4 * r:4 * r + 4] = np.asarray(G.difference(jnp.asarray(z[k]), G.relative(X[i[k]], X[j[k]])))
                Rb[4 * r:4 * r + 4, 4 * r:4 * r + 4] = R[k]
            d0 = x0 - xl
            d0[1::4] = np.asarray(G.wrap_angle(d0[1::4]))
            Sg = H @ self.P @ H.T + Rb
            Kg = self.P @ H.T @ np.linalg.inv(Sg)
            xl = x0 + Kg @ (y - H @ d0)
            xl[1::4] = np.asarray(G.wrap_angle(xl[1::4]))
        self.x = xl
        IKH = np.eye(n) - Kg @ H
        self.P = IKH @ self.P @ IKH.T + Kg @ Rb @ Kg.T


def _random_obs(rng, X_true, n, K):
    i = rng.integers(0, n - 1, size=K)
    j = np.full(K, n - 1)
    j[1:] = rng.integers(0, n, size=K - 1)
    i = np.where(i == j, (j + 1) % n, i)
    z = np.stack([np.asarray(G.relative(X_true[a], X_true[b])) for a, b in zip(i, j)])
    sd = np.array([0.01, 0.01, 2.0, 2.0])
    z = z + rng.standard_normal((K, 4)) * sd
    A = rng.standard_normal((K, 4, 4)) * 0.3
    R = np.einsum("kab,kcb->kac", A, A) * sd[None, :, None] * sd[None, None, :] + np.eye(4) * sd ** 2
    mask = rng.random(K) < 0.7
    return i, j, z, R, mask


def _true_trajectory(rng, n):
    X = np.zeros((n, 4))
    X[:, 0] = 1.0 + 0.05 * rng.standard_normal(n)
    X[:, 1] = rng.uniform(-np.pi, np.pi, n)
    X[:, 2:] = rng.uniform(-300, 300, (n, 2))
    X[0] = [1, 0, 0, 0]
    return X


def _check(state, ref, rtol=1e-7):
    n = int(state.count)
    assert n == ref.x.size // 4
    np.testing.assert_allclose(np.asarray(state.mean[:n]).reshape(-1), ref.x, rtol=0, atol=1e-7 * (1 + np.abs(ref.x)).max())
    P = np.asarray(E.covariance(state))
    scale = np.sqrt(np.outer(np.diag(ref.P), np.diag(ref.P))) + 1e-300
    assert np.all(np.abs(P - ref.P) <= rtol * scale + 1e-12), np.max(np.abs(P - ref.P) / (scale + 1e-12))
    # symmetric PSD by construction (S S^T), and the unused slots stay empty
    assert np.all(np.linalg.eigvalsh(ref.P + 0.0) > -1e-8 * np.abs(ref.P).max())
    assert np.all(np.asarray(state.sqrt_cov[4 * n:]) == 0) and np.all(np.asarray(state.sqrt_cov[:, 4 * n:]) == 0)


@pytest.mark.parametrize("seed,values,iterations", [(0, "test", 1), (1, "config", 1), (2, "config", 2)])
def test_sqrt_filter_matches_joseph_reference(seed, values, iterations):
    """Random augmentations, stacked real updates with masks, virtual updates; "config" uses the shipped
    generic/virtual std (1e4 px generic translation against ~2 px observations: badly conditioned)."""
    rng = np.random.default_rng(seed)
    X_true = _true_trajectory(rng, 12)
    gen_std, virt_std = GENERIC_STD, VIRTUAL_STD
    if values == "config":
        f = gapmap.default_config()["filter"]
        gen_std, virt_std = np.asarray(f["generic_std"]), np.asarray(f["virtual_std"])
    state, ref = E.init_filter(CAP), ReferenceEKF()
    for n in range(2, 13):
        state = E.augment(state, GENERIC_MEAN, gen_std)
        ref.augment(GENERIC_MEAN, gen_std)
        if rng.random() < 0.3:  # a failed consecutive match: a virtual link
            state = E.virtual_update(state, n - 2, n - 1, virt_std, iterations)
            ref.update([n - 2], [n - 1], [G.identity()], [np.diag(virt_std ** 2)], [True], iterations)
        else:
            i, j, z, R, mask = _random_obs(rng, X_true, n, K)
            mask[0] = True
            state = E.update(state, i, j, z, R, mask, iterations)
            ref.update(i, j, z, R, mask, iterations)
        # the shipped values condition Sigma to ~1e8 (1e4 px generic std against 2 px noise): the dense
        # reference itself loses ~8 digits there, so compare to 1e-6 of the scale instead of 1e-7
        _check(state, ref, rtol=1e-7 if values == "test" else 1e-6)
    assert state.capacity == CAP


def _copy(state):
    return jax.tree_util.tree_map(jnp.copy, state)  # update donates its input


def test_masked_rows_have_no_effect():
    rng = np.random.default_rng(3)
    X_true = _true_trajectory(rng, 5)
    state = E.init_filter(CAP)
    for _ in range(4):
        state = E.augment(state, GENERIC_MEAN, GENERIC_STD)
    i, j, z, R, mask = _random_obs(rng, X_true, 5, K)
    mask[:] = [True, False, True]
    bad_z, bad_R = z.copy(), R.copy()
    bad_z[~mask], bad_R[~mask] = 1e6, -1.0  # garbage (even an indefinite R) in masked rows
    a = E.update(_copy(state), i, j, bad_z, bad_R, mask)
    b = E.update(_copy(state), i, j, z, R, mask)
    ref = ReferenceEKF()
    for _ in range(4):
        ref.augment(GENERIC_MEAN, GENERIC_STD)
    ref.update(i, j, z, R, mask, 2)  # E.update iterates twice by default
    np.testing.assert_allclose(np.asarray(a.mean), np.asarray(b.mean), atol=1e-9)
    np.testing.assert_allclose(E.covariance(a), E.covariance(b), atol=1e-9)
    _check(a, ref)
    none = E.update(_copy(state), i, j, z, R, np.zeros(K, bool))
    np.testing.assert_array_equal(np.asarray(none.mean), np.asarray(state.mean))
    np.testing.assert_allclose(np.asarray(none.sqrt_cov), np.asarray(state.sqrt_cov), atol=0)


def test_angle_innovation_is_wrapped():
    state = E.augment(E.init_filter(CAP), [1.0, np.pi - 0.01, 0.0, 0.0], [0.1, 0.1, 10.0, 10.0])
    z = np.array([[1.0, -np.pi + 0.01, 0.0, 0.0]])  # 0.02 rad away across the cut
    state = E.update(state, [0], [1], z, np.diag([1e-2, 1e-2, 1.0, 1.0])[None] ** 2, [True])
    th = float(state.mean[1, 1])
    assert abs(abs(th) - np.pi) < 0.011 and -np.pi < th <= np.pi


def test_iterated_update_keeps_a_fresh_frame_from_corrupting_the_old_one():
    """Frame 1 lies far from the origin with a well-known pose; frame 2 is augmented at the generic mean. A plain
    EKF linearises at the generic translation (a 2000 px lever arm on frame 1's angle) and inflates frame 2's
    covariance (and later, through the wrong cross terms, the old frames' poses)."""
    out = {}
    for iterations in (1, 2):
        state = E.init_filter(CAP)
        state = E.augment(state, [1.0, 0.2, 2000.0, 0.0], [0.01, 0.01, 5.0, 5.0])
        state = E.augment(state, GENERIC_MEAN, [1.0, 3.14159, 1e4, 1e4])
        z = np.array([[1.0, 0.0, 30.0, 0.0]])
        out[iterations] = E.update(state, [1], [2], z, np.diag([1e-4, 1e-4, 4.0, 4.0])[None], [True], iterations)
    std = {it: float(np.sqrt(E.covariance(st)[10, 10])) for it, st in out.items()}
    # frame 2's x std: about sqrt(5^2 + 2^2) px plus 0.01 rad x 30 px, not 0.01 rad x 2000 px
    assert std[2] < 6.0 and std[1] > 15.0, std


def _filled_state(rng, n=7, capacity=CAP):
    X_true = _true_trajectory(rng, n)
    state = E.init_filter(capacity)
    for m in range(2, n + 1):
        state = E.augment(state, GENERIC_MEAN, GENERIC_STD)
        i, j, z, R, mask = _random_obs(rng, X_true, m, K)
        mask[0] = True
        state = E.update(state, i, j, z, R, mask)
    return state


def test_mutual_information_and_innovation_covs_brute_force():
    rng = np.random.default_rng(5)
    state = _filled_state(rng)
    n, k = int(state.count), 6
    P = np.asarray(E.covariance(state))
    X = np.asarray(state.mean)
    R = np.diag([1e-4, 1e-4, 4.0, 4.0])
    others = np.array([0, 1, 3, 5, 2])
    blocks = E.pair_blocks(state, k, others)
    Sm = np.asarray(E.innovation_covs_from_blocks(blocks, R))
    mi = np.asarray(E.mutual_information_from_blocks(blocks, R))
    for m, o in enumerate(others):
        H = np.zeros((4, 4 * n))
        Ji, Jk = G.relative_jacobians(jnp.asarray(X[o]), jnp.asarray(X[k]))
        H[:, 4 * o:4 * o + 4] += np.asarray(Ji)
        H[:, 4 * k:4 * k + 4] += np.asarray(Jk)
        S_ref = H @ P @ H.T + R
        np.testing.assert_allclose(Sm[m], S_ref, rtol=1e-9, atol=1e-12)
        assert mi[m] == pytest.approx(0.5 * np.log(np.linalg.det(S_ref) * np.linalg.det(np.linalg.inv(R))), rel=1e-9)
    assert np.all(mi > 0)


def test_centre_mahalanobis_brute_force():
    rng = np.random.default_rng(6)
    state = _filled_state(rng)
    n, k, w, h = int(state.count), 4, 320.0, 240.0
    P = np.asarray(E.covariance(state))
    X = np.asarray(state.mean)
    others = np.array([m for m in range(n) if m != k])
    d2 = np.full(n, 0.0)
    d2[others] = np.asarray(E.centre_mahalanobis_from_blocks(E.pair_blocks(state, k, others), w, h))
    c = np.array([(w - 1) / 2, (h - 1) / 2])

    def centre(p):
        return G.transform_points(p, jnp.asarray(c)[None])[0]

    jac = jax.jit(jax.jacfwd(centre))
    for m in range(n):
        if m == k:
            assert d2[m] == 0.0
            continue
        # d = c_m - c_k as a function of the full state; its covariance J P J^T
        J = np.zeros((2, 4 * n))
        J[:, 4 * m:4 * m + 4] += np.asarray(jac(jnp.asarray(X[m])))
        J[:, 4 * k:4 * k + 4] -= np.asarray(jac(jnp.asarray(X[k])))
        d = np.asarray(centre(X[m])) - np.asarray(centre(X[k]))
        ref = d @ np.linalg.solve(J @ P @ J.T, d)
        assert d2[m] == pytest.approx(ref, rel=1e-6)


def test_set_trajectory_semidefinite_and_roundtrip():
    rng = np.random.default_rng(8)
    n = 5
    B = rng.standard_normal((4 * n, 4 * n - 6)) * np.tile([0.01, 0.02, 3.0, 3.0], n)[:, None]
    P = B @ B.T
    P[:4, :] = 0.0
    P[:, :4] = 0.0  # frame 0 fixed; the rest rank deficient
    mean = _true_trajectory(rng, n)
    mean[2, 1] = 4.0  # wraps
    grown = E.set_trajectory(E.init_filter(2), mean, P)
    assert grown.capacity == 8 and int(grown.count) == n
    np.testing.assert_allclose(E.covariance(grown), P, atol=1e-9 * np.abs(P).max())
    state = E.set_trajectory(E.init_filter(CAP), mean, P)
    assert state.capacity == CAP and int(state.count) == n
    np.testing.assert_allclose(np.asarray(E.covariance(state)), P, atol=1e-9 * np.abs(P).max())
    assert float(state.mean[2, 1]) == pytest.approx(4.0 - 2 * np.pi)
    # the filter goes on from there
    state = E.augment(state, GENERIC_MEAN, GENERIC_STD)
    state = E.update(state, [n - 1], [n], [G.relative(mean[n - 1], mean[n - 1])], np.eye(4)[None] * 1e-2, [True])
    assert int(state.count) == n + 1 and np.all(np.isfinite(np.asarray(state.sqrt_cov)))


def test_psd_sqrt_falls_back_on_indefinite_noise():
    rng = np.random.default_rng(9)
    V = np.linalg.qr(rng.standard_normal((6, 6)))[0]
    w = np.array([1.0, 0.5, 0.2, 1e-3, 0.0, -1e-14])  # semidefinite up to round-off
    P = (V * w) @ V.T
    S = np.asarray(E.psd_sqrt(jnp.asarray(P)))
    assert np.all(np.isfinite(S))
    np.testing.assert_allclose(S @ S.T, P, atol=1e-9)


def test_no_recompilation_within_a_capacity():
    rng = np.random.default_rng(10)
    X_true = _true_trajectory(rng, CAP)
    state = E.init_filter(4)
    seen = set()
    for n in range(2, CAP + 1):
        i, j, z, R, mask = _random_obs(rng, X_true, n, K)
        # mixed argument types (lists, numpy int64, jax int32) must not cause compilations either
        args = (list(i), j.astype(np.int64), jax.device_put(z), R.tolist(), list(mask)) if n % 2 else (i, j, z, R, mask)
        before = compilations()
        cap = state.capacity
        state = E.augment(state, GENERIC_MEAN, GENERIC_STD)
        state = E.update(state, *args)
        grown = state.capacity != cap
        new = compilations() - before  # the augment and update programs (and no eager op in between)
        if not grown and state.capacity in seen:
            assert new == 0, (n, state.capacity, new)
        assert new <= 2
        seen.add(state.capacity)
    assert seen == {4, 8, 16}


def test_update_is_differentiable_in_the_noise():
    """Gradient-based tuning of noise covariances needs d(mean)/d(R) through the filter."""
    state = E.augment(E.init_filter(CAP), GENERIC_MEAN, GENERIC_STD)
    z = jnp.asarray([[1.1, 0.1, 20.0, -10.0]])

    def loss(log_sd):
        R = jnp.diag(jnp.exp(2 * log_sd))[None]
        st = E.update(_copy(state), jnp.asarray([0]), jnp.asarray([1]), z, R, jnp.asarray([True]))  # donates
        return jnp.sum(st.mean[1, 2:])

    g = jax.grad(loss)(jnp.log(jnp.asarray([0.01, 0.01, 50.0, 50.0])))
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)[2:]).max() > 0


def _joseph_run(iterations, n=6, seed=12):
    rng = np.random.default_rng(seed)
    X_true = _true_trajectory(rng, n)
    state, ref = E.init_filter(CAP), ReferenceEKF()
    for m in range(2, n + 1):
        state = E.augment(state, GENERIC_MEAN, GENERIC_STD)
        ref.augment(GENERIC_MEAN, GENERIC_STD)
        i, j, z, R, mask = _random_obs(rng, X_true, m, K)
        mask[0] = True
        state = E.update(state, i, j, z, R, mask, iterations)
        ref.update(i, j, z, R, mask, iterations)
    return state, ref


@pytest.mark.parametrize("iterations", [1, 3])
def test_fused_update_matches_joseph_for_any_iterations(iterations):
    """The one-pass update (linearisation points from the gathered rows) is the iterated EKF exactly."""
    state, ref = _joseph_run(iterations)
    _check(state, ref)


def test_virtual_update_through_the_stacked_kernel():
    """``rows=K`` pads a virtual link to the stacked size: same result, no compilation of its own."""
    state = _filled_state(np.random.default_rng(13))
    n = int(state.count)
    a = E.virtual_update(_copy(state), n - 2, n - 1, VIRTUAL_STD)
    E.update(_copy(state), np.zeros(K, int), np.ones(K, int), np.tile(G.identity(), (K, 1)),
             np.tile(np.eye(4), (K, 1, 1)), np.zeros(K, bool))  # the stacked K kernel exists
    c = _copy(state)
    before = compilations()
    b = E.virtual_update(c, n - 2, n - 1, VIRTUAL_STD, rows=K)
    assert compilations() == before
    np.testing.assert_allclose(np.asarray(b.mean), np.asarray(a.mean), atol=1e-9)
    np.testing.assert_allclose(E.covariance(b), E.covariance(a), rtol=1e-9, atol=1e-9)


def test_online_sequence_compiles_only_per_capacity():
    """augment + stacked update + virtual update (same K) + search stats + MI + centre distances: nothing
    compiles within a capacity once warm, and growing the capacity (numpy padding) compiles nothing itself."""
    rng = np.random.default_rng(14)
    X_true = _true_trajectory(rng, 24)
    R = np.diag([1e-4, 1e-4, 4.0, 4.0])
    state = E.init_filter(8)
    per_frame = []
    for n in range(2, 25):
        c0, cap = compilations(), state.capacity
        state = E.ensure_capacity(state, n, growth=4)
        grown = state.capacity != cap
        assert compilations() == c0  # the numpy padding compiles nothing
        state = E.augment(state, GENERIC_MEAN, GENERIC_STD, growth=4)
        blocks = E.pair_blocks(state, n - 2, np.arange(K) % (n - 1))
        E.mutual_information_from_blocks(blocks, R)
        E.centre_mahalanobis_from_blocks(blocks, 256.0, 192.0)
        if n % 3 == 0:
            state = E.virtual_update(state, n - 2, n - 1, VIRTUAL_STD, rows=K)
        else:
            i, j, z, Rk, mask = _random_obs(rng, X_true, n, K)
            state = E.update(state, i, j, z, Rk, mask)
        per_frame.append((state.capacity, grown, compilations() - c0))
    assert {c for c, _, _ in per_frame} == {8, 32}
    for c in (8, 32):  # warm after the first two frames of a capacity (update / virtual update order)
        steady = [d for cc, g, d in per_frame if cc == c][3:]
        assert steady and all(d == 0 for d in steady), per_frame


def test_set_trajectory_from_a_square_root_with_held_frames():
    """``sqrt_cov`` is taken as it is; a 4x4 block on the diagonal for a held frame (zero columns elsewhere)
    gives exactly that marginal and zero cross terms."""
    rng = np.random.default_rng(15)
    n = 6
    B = np.triu(rng.standard_normal((4 * n, 4 * n))) * np.tile([0.01, 0.02, 3.0, 3.0], n)[:, None]
    B[:4], B[:, :4] = 0.0, 0.0  # frame 0 fixed
    B[12:16], B[:, 12:16] = 0.0, 0.0  # frame 3 held by the correction
    held = np.linalg.cholesky(np.diag([1e-4, 1e-4, 9.0, 4.0]) + 1e-5)
    B[12:16, 12:16] = held
    mean = _true_trajectory(rng, n)
    mean[2, 1] = -4.0  # wraps
    state = E.set_trajectory(E.init_filter(4), mean, sqrt_cov=B)
    assert state.capacity == 8 and int(state.count) == n
    np.testing.assert_array_equal(np.asarray(state.sqrt_cov)[: 4 * n, : 4 * n], B)
    P = E.covariance(state)
    np.testing.assert_allclose(P, B @ B.T, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(P[12:16, 12:16], held @ held.T, rtol=1e-13)
    assert np.all(P[12:16, :12] == 0) and np.all(P[12:16, 16:] == 0)
    assert float(state.mean[2, 1]) == pytest.approx(-4.0 + 2 * np.pi)
    with pytest.raises(gapmap.GapmapError):
        E.set_trajectory(E.init_filter(4), mean, B @ B.T, sqrt_cov=B)
    with pytest.raises(gapmap.GapmapError):
        E.set_trajectory(E.init_filter(4), mean, sqrt_cov=B[:-1])


def test_update_with_append_is_augment_then_update():
    """``update(..., append=(mean, std))`` appends frame ``count`` inside the update program: the same state as
    `augment` followed by `update`, including when the append grows a full filter."""
    rng = np.random.default_rng(21)
    X_true = _true_trajectory(rng, 6)
    base = E.init_filter(4)
    for m in range(2, 5):  # 4 frames: the filter is full, so the append below must grow it
        base = E.augment(base, GENERIC_MEAN, GENERIC_STD)
        i, j, z, R, mask = _random_obs(rng, X_true, m, K)
        mask[0] = True
        base = E.update(base, i, j, z, R, mask, iterations=1)
    assert int(base.count) == base.capacity == 4
    prior = np.array([1.02, 0.1, 40.0, -15.0])
    i, j, z, R, mask = _random_obs(rng, X_true, 5, K)
    i[0], j[0], mask[0] = 3, 4, True  # an observation of the appended frame
    a = E.update(E.augment(_copy(base), prior, GENERIC_STD), i, j, z, R, mask, iterations=1)
    b = E.update(_copy(base), i, j, z, R, mask, iterations=1, append=(prior, GENERIC_STD))
    assert int(b.count) == 5 and b.capacity == a.capacity == 8
    np.testing.assert_allclose(np.asarray(b.mean), np.asarray(a.mean), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(E.covariance(b), E.covariance(a), rtol=1e-10, atol=1e-10)
    # without append the count stays and nothing is written past it
    c = E.update(_copy(a), i, j, z, R, mask, iterations=1)
    assert int(c.count) == 5 and np.all(np.asarray(c.mean)[5:] == 0) and np.all(np.asarray(c.sqrt_cov)[20:] == 0)


def test_pair_blocks_gather_the_joint_covariance():
    """`pair_blocks` (rows of S only) against the dense covariance; the MI and centre distances from them are
    checked against brute force above."""
    rng = np.random.default_rng(22)
    state = _filled_state(rng)
    n, ref, w, h = int(state.count), 5, 320.0, 240.0
    P = np.asarray(E.covariance(state))
    others = np.array([0, 1, 3, 6, 2, 4])
    b = E.pair_blocks(state, ref, others)
    for m, o in enumerate(others):
        np.testing.assert_allclose(b.Pii[m], P[4 * o:4 * o + 4, 4 * o:4 * o + 4], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(b.Pik[m], P[4 * o:4 * o + 4, 4 * ref:4 * ref + 4], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(b.Pkk, P[4 * ref:4 * ref + 4, 4 * ref:4 * ref + 4], rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(b.xi, np.asarray(state.mean)[others])
    assert np.all(np.asarray(b.Pii[0]) == 0)  # frame 0 is exact
    assert n == 7
