"""Issue 15's mis-set (pixel noise 10x too small AND robust scale 10x too large) is no mis-set of the weighted
correction: a common factor k^2 of every pair's covariance divides every whitened squared norm by k^2, and the
Cauchy cost at (k, c) is k^-2 times the cost at (1, k c), so the corrected trajectory depends on k c only.
A robust scale too large ALONE moves it: the wrong links count again (here 100x: the 40 px wrong links lie ~80
pair stds off, so a scale of 30 still down-weights them). Host solver, small problem: fast."""

from __future__ import annotations

import gapmap  # noqa: F401  (before jax)
import jax.numpy as jnp
import numpy as np
import pytest

from gapmap.estimator import correct_trajectory
from gapmap.geometry import corners, transform_points
from problems import H, W, heterogeneous, two_wrong_loops


def _problem(seed=12):
    """Pairs with different noise (few / many inliers) and two wrong loop links claiming their usual precision."""
    return heterogeneous(seed=seed, wrong=two_wrong_loops)


def _rms(est, truth):
    c = corners(W, H)
    d = np.asarray(transform_points(jnp.asarray(est), c) - transform_points(jnp.asarray(truth), c))
    return float(np.sqrt(np.mean(np.sum(d**2, -1))))


def test_pixel_noise_and_robust_scale_enter_the_weighted_correction_through_their_product():
    truth, pairs, z, init, cov = _problem()

    def solve(k, c):
        return correct_trajectory(init, pairs, z, W, H, cost="weighted", pair_cov=k**2 * cov, robust_loss="cauchy",
                                  robust_scale=c, covariance=False)

    default, misset, loose = solve(1.0, 3.0), solve(0.1, 30.0), solve(1.0, 300.0)
    assert default.converged and misset.converged and loose.converged
    np.testing.assert_allclose(misset.params, default.params, rtol=0, atol=1e-7)  # the mis-sets cancel
    assert misset.cost == pytest.approx(100.0 * default.cost, rel=1e-6)  # k^-2 times the same cost
    e_default, e_loose = _rms(default.params, truth), _rms(loose.params, truth)
    assert e_loose > 5.0 * e_default, (e_default, e_loose)  # the scale alone lets the wrong links pull
