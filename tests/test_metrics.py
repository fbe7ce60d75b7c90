"""The paper's errors on hand-computed cases."""

import gapmap  # noqa: F401  (before jax)
import jax.numpy as jnp
import numpy as np
import pytest

from gapmap import InputError
from gapmap.evaluation import centre_error, mosaic_frame_error, overlapping_pairs, symmetric_transfer_error
from gapmap.geometry import compose, grid_points, relative, transform_points

W, H = 256, 192


def test_centre_error_hand_case_and_alignment():
    truth = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 100.0, 0.0], [1.0, 0.0, 200.0, 0.0]])
    est = truth.copy()
    est[2, 3] += 3.0  # frame 2 three px too low
    e = centre_error(est, truth, W, H)
    assert e == pytest.approx({"mean": 1.0, "std": np.sqrt(2.0), "max": 3.0})
    # A global similarity of the whole estimate is removed by aligning frame 0 ...
    g = jnp.asarray([1.3, 0.4, -50.0, 20.0])
    moved = np.asarray(compose(g[None], jnp.asarray(truth)))
    assert centre_error(moved, truth, W, H)["max"] < 1e-9
    # ... and not without it.
    assert centre_error(moved, truth, W, H, align=False)["max"] > 10.0


def test_symmetric_transfer_error_hand_cases():
    est = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 10.0, 0.0]])  # 0H1 = translation by (10, 0)
    pairs = np.array([[0, 1]])
    exact = symmetric_transfer_error(est, pairs, [np.array([[10.0, 0.0]])], [np.array([[0.0, 0.0]])])
    assert exact == pytest.approx({"mean": 0.0, "std": 0.0, "max": 0.0})
    # x_i off by (3, 4): both transfer distances are 5.
    e = symmetric_transfer_error(est, pairs, [np.array([[13.0, 4.0]])], [np.array([[0.0, 0.0]])])
    assert e == pytest.approx({"mean": 5.0, "std": 0.0, "max": 5.0})
    # Scale 2 (0H1 doubles): x_j = (1, 0) -> (2, 0) vs x_i = (2, 1): 1; back: (1, 0.5) vs (1, 0): 0.5.
    est2 = np.array([[1.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]])
    e2 = symmetric_transfer_error(est2, pairs, [np.array([[2.0, 1.0]])], [np.array([[1.0, 0.0]])])
    assert e2 == pytest.approx({"mean": 0.75, "std": 0.25, "max": 1.0})
    # Invariant to the global frame (Eq. 4's property).
    g = jnp.asarray([0.7, -1.0, 33.0, -8.0])
    e3 = symmetric_transfer_error(np.asarray(compose(g[None], jnp.asarray(est2))), pairs,
                                  [np.array([[2.0, 1.0]])], [np.array([[1.0, 0.0]])])
    assert e3 == pytest.approx(e2)


def test_symmetric_transfer_error_many_pairs_matches_geometry():
    rng = np.random.default_rng(0)
    est = np.column_stack([1 + 0.1 * rng.standard_normal(6), rng.uniform(-3, 3, 6), rng.normal(0, 100, (6, 2))])
    pairs = np.array([[0, 1], [2, 5], [4, 3]])
    pi, pj = rng.uniform(0, 255, (3, 5, 2)), rng.uniform(0, 255, (3, 5, 2))
    # Reference through gapmap.geometry (batched: one call per function).
    p = relative(jnp.asarray(est[pairs[:, 0]]), jnp.asarray(est[pairs[:, 1]]))
    q = relative(jnp.asarray(est[pairs[:, 1]]), jnp.asarray(est[pairs[:, 0]]))
    d = np.concatenate([
        np.linalg.norm(np.asarray(transform_points(p, jnp.asarray(pj))) - pi, axis=-1).ravel(),
        np.linalg.norm(np.asarray(transform_points(q, jnp.asarray(pi))) - pj, axis=-1).ravel(),
    ])
    e = symmetric_transfer_error(est, pairs, list(pi), list(pj))
    assert e == pytest.approx({"mean": np.mean(d), "std": np.std(d), "max": np.max(d)})
    # Ragged correspondence counts are fine; mismatched ones are an input error.
    e2 = symmetric_transfer_error(est, pairs, [pi[0][:2], pi[1], pi[2][:1]], [pj[0][:2], pj[1], pj[2][:1]])
    assert e2["max"] <= e["max"]
    with pytest.raises(InputError):
        symmetric_transfer_error(est, pairs, list(pi[:2]), list(pj))
    with pytest.raises(InputError):
        symmetric_transfer_error(est, pairs, [pi[0][:2], pi[1], pi[2]], list(pj))


def test_mosaic_frame_error_hand_case():
    truth = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 128.0, 0.0], [1.0, 0.0, 5000.0, 0.0]])
    pairs = overlapping_pairs(truth, W, H)
    np.testing.assert_array_equal(pairs, [[0, 1]])  # frame 2 overlaps nobody
    est = truth.copy()
    est[1, 2] += 2.0  # frame 1 two px too far right: every correspondence is 2 px off on the mosaic
    assert mosaic_frame_error(est, truth, W, H) == pytest.approx({"mean": 2.0, "std": 0.0, "max": 2.0})
    assert mosaic_frame_error(truth, truth, W, H)["max"] < 1e-12
    # Scaling effect (the paper's caveat): a rotation of frame 1 by a small angle about its origin moves far
    # points more than near ones, so the error is not uniform.
    est[1] = [1.0, 0.01, 128.0, 0.0]
    e = mosaic_frame_error(est, truth, W, H)
    assert e["std"] > 0 and e["max"] == pytest.approx(0.01 * np.hypot(127.0, 191.0), rel=1e-3)


def test_overlapping_pairs_matches_brute_force():
    rng = np.random.default_rng(1)
    n = 40
    truth = np.column_stack([rng.uniform(0.8, 1.2, n), rng.uniform(-3, 3, n), rng.uniform(-600, 600, (n, 2))])
    got = {tuple(p) for p in overlapping_pairs(truth, W, H, grid=6)}
    g = grid_points(W, H, 6)
    kk, mm = np.triu_indices(n, 1)
    want = set()
    for a, b in ((kk, mm), (mm, kk)):  # reference through gapmap.geometry, all pairs at once
        q = np.asarray(transform_points(relative(jnp.asarray(truth[a]), jnp.asarray(truth[b])), g))
        hit = np.any((q[..., 0] >= 0) & (q[..., 0] <= W - 1) & (q[..., 1] >= 0) & (q[..., 1] <= H - 1), -1)
        want |= {(int(k), int(m)) for k, m in zip(kk[hit], mm[hit])}
    assert got == want and len(want) > 5


def test_alignment_per_component_and_rebase():
    from gapmap.evaluation import align_components, align_first, rebase
    from gapmap.geometry import host

    rng = np.random.default_rng(4)
    truth = np.column_stack([np.exp(rng.normal(0, 0.1, 7)), rng.uniform(-3, 3, 7), rng.normal(0, 200, (7, 2))])
    comps = np.array([0, 0, 0, 1, 1, 2, 2])
    # each component moved by its own similarity: aligned part by part, the estimate is the truth again
    moves = np.array([[1.2, 0.3, 40.0, -7.0], [0.8, -1.1, -90.0, 15.0], [1.0, 2.5, 5.0, 300.0]])
    est = host.compose(moves[comps], truth)
    np.testing.assert_allclose(host.to_matrix(align_components(est, truth, comps)), host.to_matrix(truth), atol=1e-9)
    # one component: the same as aligning the first frames
    one = host.compose(moves[0], truth)
    np.testing.assert_allclose(align_components(one, truth, np.zeros(7)), align_first(one, truth), atol=1e-12)
    assert centre_error(align_components(est, truth, np.zeros(7)), truth, W, H, align=False)["max"] > 10.0
    # rebase: frame k becomes the identity, relative motions are kept
    r = rebase(truth, 3)
    np.testing.assert_allclose(r[3], host.identity(), atol=1e-12)
    np.testing.assert_allclose(host.to_matrix(host.relative(r[1], r[5])),
                               host.to_matrix(host.relative(truth[1], truth[5])), atol=1e-9)
