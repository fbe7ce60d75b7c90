"""Pose-graph problems without images: a lawnmower trajectory, its overlapping pairs, noisy relative
observations and a chained start (numpy, no jax), for the correction's tests and benchmarks.

Frames are ``width x height``; the state convention is INTERFACE.md's (``H_i`` maps frame i into the mosaic
frame, frame 0 the identity); a relative observation ``z = params(inv(H_i) H_j)`` maps frame j into frame i.
"""

from __future__ import annotations

import numpy as np

from ..geometry import host


def lawnmower_problem(n_legs: int = 3, per_leg: int = 16, *, noise=(0.002, 0.002, 0.5, 0.5),
                      virtual_every: int = 0, max_pairs: int | None = None, min_overlap: float = 0.2,
                      width: int = 256, height: int = 192, seed: int = 0):
    """``(truth (N, 4), pairs (M, 2), z (M, 4), init (N, 4))`` with ``N = n_legs * per_leg``.

    Legs 50 px apart along track, 120 px across, the heading flipped by pi on return legs (plus 0.05 rad
    noise), a slowly varying scale. ``pairs``: every pair overlapping at least ``min_overlap`` (``i < j``), or
    the consecutive ones plus ``max_pairs`` minus those drawn at random from the rest; ``z`` their true
    relative motion plus Gaussian ``noise (4,)`` (s, theta rad, tx, ty px). ``init``: the chained start, the
    product of noisy consecutive observations with every ``virtual_every``-th one replaced by the identity
    (a failed match: that pair is not in ``pairs``).
    """
    rng = np.random.default_rng(seed)
    n = n_legs * per_leg
    k = np.arange(n)
    leg, pos = k // per_leg, k % per_leg
    x = np.where(leg % 2 == 0, pos, per_leg - 1 - pos) * 50.0
    y = leg * 120.0
    th = np.where(leg % 2 == 0, 0.0, np.pi) + 0.05 * rng.standard_normal(n)
    s = 1.0 + 0.05 * np.sin(k / 7.0)
    c = np.array([(width - 1) / 2, (height - 1) / 2])  # put each frame's centre at (x, y)
    tx = x - s * (np.cos(th) * c[0] - np.sin(th) * c[1])
    ty = y - s * (np.sin(th) * c[0] + np.cos(th) * c[1])
    Ht = np.linalg.inv(host.to_matrix(np.stack([s, th, tx, ty], -1)[0])) @ host.to_matrix(np.stack([s, th, tx, ty], -1))
    truth = host.from_matrix(Ht)  # gauge: frame 0 is the identity

    def relative(i, j):
        return host.from_matrix(np.linalg.inv(Ht[i]) @ Ht[j])

    ii, jj = np.triu_indices(n, 1)
    near = np.hypot(x[ii] - x[jj], y[ii] - y[jj]) < np.hypot(width, height) * 1.2  # cheap pre-filter
    ii, jj = ii[near], jj[near]
    ov = host.overlap_fraction(relative(ii, jj), width, height)
    ii, jj = ii[ov >= min_overlap], jj[ov >= min_overlap]
    broken = np.zeros(n - 1, bool)
    if virtual_every:
        broken = (k[:-1] % virtual_every) == virtual_every - 1
    consecutive = jj == ii + 1
    keep = ~(consecutive & broken[np.minimum(ii, n - 2)])
    if max_pairs is not None:  # every working consecutive link, then loops drawn at random
        loops = np.flatnonzero(~consecutive)
        n_loops = max(0, int(max_pairs) - int((consecutive & keep).sum()))
        pick = np.zeros(len(ii), bool)
        pick[rng.choice(loops, size=min(n_loops, len(loops)), replace=False)] = True
        keep &= consecutive | pick
    pairs = np.stack([ii[keep], jj[keep]], -1)
    z = relative(pairs[:, 0], pairs[:, 1]) + rng.standard_normal((len(pairs), 4)) * np.asarray(noise)
    zc = relative(k[:-1], k[1:]) + rng.standard_normal((n - 1, 4)) * np.asarray(noise)
    zc[broken] = [1.0, 0.0, 0.0, 0.0]
    Hs = [np.eye(3)]
    for m in host.to_matrix(zc):
        Hs.append(Hs[-1] @ m)
    return truth, pairs, z, host.from_matrix(np.stack(Hs))
