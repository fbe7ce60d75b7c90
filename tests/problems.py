"""Pose-graph problems shared by the correction and tuning tests (`gapmap.simulate.lawnmower_problem` on 256x192
frames, with per-pair noise)."""

from __future__ import annotations

import numpy as np

from gapmap.simulate import lawnmower_problem

W, H = 256, 192
WRONG_LINK = np.array([0.02, 0.1, 40.0, -30.0])  # what a wrong link adds to its pair's true z


def heterogeneous(n_legs=2, per_leg=8, seed=11, wrong=(), virtual_every=5):
    """``(truth, pairs, z, init, cov (M, 4, 4))``: a lawnmower problem whose pairs have different noise
    (``C_m = f_m diag(base^2)``, ``f_m`` log-uniform in [0.05, 20]: few or many inliers), ``z`` drawn from it;
    ``wrong``: pair indices given `WRONG_LINK` (a wrong link that claims its usual precision), or a function of
    ``pairs`` that picks them (`two_wrong_loops`)."""
    truth, pairs, z, init = lawnmower_problem(width=W, height=H, n_legs=n_legs, per_leg=per_leg, noise=(0, 0, 0, 0),
                                              virtual_every=virtual_every, seed=seed)
    rng = np.random.default_rng(seed)
    base = np.array([0.002, 0.002, 0.5, 0.5])
    f = np.exp(rng.uniform(np.log(0.05), np.log(20.0), len(pairs)))
    cov = f[:, None, None] * np.diag(base**2)[None]
    z = z + np.sqrt(f)[:, None] * base * rng.standard_normal(z.shape)
    for m in (wrong(pairs) if callable(wrong) else wrong):
        z[m] = z[m] + WRONG_LINK
    return truth, pairs, z, init, cov


def two_wrong_loops(pairs):
    """Indices of two loop pairs (the second and the middle one) to make wrong links of."""
    loops = np.flatnonzero(pairs[:, 1] - pairs[:, 0] > 1)
    return loops[[1, len(loops) // 2]]
