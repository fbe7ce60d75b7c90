"""`ActiveSetSqrtEKF` (the active set in square-root form, `_ekf.update` on the device) against the numpy
`ActiveSetEKF`: the same filter, so the same means, marginals, joint covariance and search results to round-off,
with evictions, re-admissions, QR compactions and bounded corrections on the way; no recompilation once warm."""

from __future__ import annotations

import numpy as np
import pytest

import gapmap  # noqa: F401  (float64, XLA flags)
from gapmap._compile_log import compilations
from gapmap.estimator import DenseEKF, make_backend
from gapmap.estimator._active import ActiveSetEKF
from gapmap.estimator._active_sqrt import ActiveSetSqrtEKF

from test_sparse_backend import GEN_STD, W, H, _obs, _run, _sequence, R_OBS


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.fixture(scope="module")
def steps():
    return _sequence()[0]


@pytest.mark.parametrize("active, spare", [(128, 32), (8, 2), (20, 1)])
def test_same_filter_as_the_numpy_active_set(steps, active, spare):
    """Every step: the search results agree to 1e-7 relative (the covariance form's round-off: it is as far from
    `DenseEKF` there, measured 5e-8 with the 1e8 px^2 generic prior); at the end the means and the whole covariance
    (the active joint blocks, the evicted frames' kept marginals) agree to 1e-8 relative."""
    np_, jx = ActiveSetEKF(4, GEN_STD, active_frames=active), ActiveSetSqrtEKF(4, GEN_STD, active_frames=active,
                                                                               spare=spare)
    worst = [0.0]

    def check(k, res, backends):
        a, b = res
        for f in ("Pii", "Pik", "Pkk", "xi", "mi"):
            worst[0] = max(worst[0], _rel(getattr(b, f), getattr(a, f)))

    _run([np_, jx], steps, check)
    assert (jx.evictions, jx.readmissions, jx.corrections) == (np_.evictions, np_.readmissions, np_.corrections)
    if active < 60:
        assert jx.evictions > 0 and jx.readmissions > 0 and jx.compactions > 0
    assert worst[0] < 1e-7
    assert _rel(jx.means(), np_.means()) < 1e-8
    assert _rel(jx.covariance(), np_.covariance()) < 1e-8
    n = jx.count
    assert _rel(jx.marginals(np.arange(n)), np_.marginals(np.arange(n))) < 1e-8
    assert np.array_equal(jx.active, np_.active)


def test_holding_every_frame_it_is_the_dense_ekf(steps):
    """An active set holding every frame: the dense square-root EKF's means and covariance to round-off."""
    d, jx = DenseEKF(64, GEN_STD), ActiveSetSqrtEKF(4, GEN_STD, active_frames=64)
    first_corr = next(m for m, s in enumerate(steps) if s[6])
    _run([d, jx], steps[:first_corr])
    assert _rel(jx.means(), d.means()) < 1e-10
    assert _rel(jx.covariance(), d.covariance()) < 1e-10


def test_state_dict_round_trip(steps):
    a = ActiveSetSqrtEKF(4, GEN_STD, active_frames=8, spare=2)
    _run([a], steps[:30])
    b = ActiveSetSqrtEKF(4, GEN_STD, active_frames=8, spare=2)
    b.load_state_dict(a.state_dict())
    _run([a], steps[30:45])
    _run([b], steps[30:45])
    assert np.array_equal(a.means(), b.means())
    assert np.array_equal(a.marginals(np.arange(a.count)), b.marginals(np.arange(b.count)))


def test_no_compilation_once_warm():
    """Fixed shapes: after the first frames (both update sizes, a compaction, an eviction) nothing compiles."""
    a = ActiveSetSqrtEKF(4, GEN_STD, active_frames=6, spare=1, max_rows=3)
    R = np.diag([0.01, 0.01, 2.0, 2.0]) ** 2

    def frame(k):
        a.update(_obs([(k - 1, k, np.array([1.0, 0, 10.0, 0]), R_OBS)]), append=np.array([1.0, 0, 10.0 * k, 0]))
        if k > 3:
            a.update(_obs([(k - 3, k, np.array([1.0, 0, 30.0, 0]), R_OBS), (1, k, np.array([1.0, 0, 10.0 * (k - 1), 0]), R_OBS)]))
        a.search(k, np.arange(max(k - 4, 0), k), R, W, H)
        a.marginals(np.arange(k + 1))

    for k in range(1, 12):
        frame(k)
    assert a.evictions and a.compactions and a.readmissions
    c0 = compilations()
    for k in range(12, 30):
        frame(k)
    assert compilations() == c0


def test_chosen_by_the_backend_setting():
    b = make_backend("active_sqrt", {"active_frames": 16}, capacity=8, generic_std=GEN_STD)
    assert isinstance(b, ActiveSetSqrtEKF) and b.active_frames == 16


def test_compaction_keeps_the_covariance_and_its_gradient():
    """The QR compaction of the rows in use: the same ``S S^T``, the columns past them zero, and a finite
    derivative (a QR of every row, zero rows included, has none: the replay differentiates through it)."""
    import jax
    import jax.numpy as jnp

    from gapmap.estimator._active_sqrt import compact_factor

    S0 = np.random.default_rng(0).normal(size=(12, 16))
    S0[4:8] = 0.0  # a free slot
    order = jnp.asarray(np.r_[0:4, 8:12, 4:8], jnp.int32)
    S1 = np.asarray(compact_factor(jnp.asarray(S0), order, 8))
    assert _rel(S1 @ S1.T, S0 @ S0.T) < 1e-14 and not np.any(S1[:, 8:]) and not np.any(S1[4:8])

    def f(a):
        S = compact_factor(jnp.asarray(S0) * a, order, 8)
        return jnp.sum((S @ S.T) ** 2)

    fd = (float(f(1.3 + 1e-6)) - float(f(1.3 - 1e-6))) / 2e-6
    assert abs(float(jax.grad(f)(1.3)) - fd) <= 1e-6 * abs(fd)
