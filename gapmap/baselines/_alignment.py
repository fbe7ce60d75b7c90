"""The whole-survey methods' global alignment: a trajectory chained through the maximum-weight spanning forest of
the matched pairs (Kruskal, the most reliable links first), then ONE minimisation of the 4-corner symmetric
transfer error over every pair (paper Eq. 4, `estimator.correct_trajectory`).

A frame set with several connected components keeps every part internally aligned: the first frame of each part
is held, and placed where its time-predecessor is (an identity link, as the paper does for ITI), exactly like
the online mapper's virtual links.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from .._config import Config
from ..estimator import correct_trajectory
from ..geometry import compose, inverse

_compose = jax.jit(compose)
_inverse = jax.jit(inverse)


def chain_trajectory(n: int, pairs: np.ndarray, z: np.ndarray, weights: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Chain relative motions through a spanning forest: ``(init (n, 4), components (n,), roots)``.

    ``pairs (M, 2)`` with ``z[m] = params(iHj)``; ``weights (M,)`` > 0 (e.g. inliers): the forest maximises
    their sum (the most reliable links carry the chain). ``roots``: the lowest frame of each component, in
    increasing order; frame 0's component is held at the identity, any other root is placed on its
    time-predecessor (an identity link). Component ids are ordered like the roots (frame 0's is 0).
    """
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1, 4)
    w = np.ones(len(pairs)) if weights is None else np.asarray(weights, np.float64)
    init = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (n, 1))
    if n == 0:
        return init, np.zeros(0, np.int64), []
    # keep the strongest observation per unordered pair; a maximum-weight tree = a minimum tree on 1/w
    best: dict[tuple[int, int], int] = {}
    for m, (a, b) in enumerate(pairs):
        key = (min(a, b), max(a, b))
        if a != b and (key not in best or w[m] > w[best[key]]):
            best[key] = m
    idx = np.array(sorted(best.values()), np.int64)
    rel = {}  # (parent, child) -> params(parent H child)
    if len(idx):
        zz = z[idx]
        inv = np.asarray(_inverse(jnp.asarray(zz)))
        for m, (a, b) in enumerate(pairs[idx]):
            rel[(int(a), int(b))] = zz[m]
            rel[(int(b), int(a))] = inv[m]
        lo, hi = np.minimum(pairs[idx, 0], pairs[idx, 1]), np.maximum(pairs[idx, 0], pairs[idx, 1])
        G = sp.coo_matrix((1.0 / (1.0 + w[idx]), (lo, hi)), shape=(n, n)).tocsr()
        T = minimum_spanning_tree(G)
        T = T + T.T
    else:
        T = sp.csr_matrix((n, n))
    ncomp, labels = connected_components(T, directed=False)
    roots = sorted(int(np.flatnonzero(labels == c)[0]) for c in range(ncomp))
    comp = np.empty(n, np.int64)
    for c, r in enumerate(roots):
        comp[labels == labels[r]] = c
    for r in roots:
        if r > 0:
            init[r] = init[r - 1]  # components are placed in root order, so r-1 is already placed
        order, pred = breadth_first_order(T, r, directed=False, return_predecessors=True)
        depth = np.zeros(n, np.int64)
        for v in order[1:]:
            depth[v] = depth[pred[v]] + 1
        for d in range(1, int(depth[order].max()) + 1 if len(order) > 1 else 1):
            level = order[depth[order] == d]
            parents = pred[level]
            R = np.array([rel[(int(p), int(c))] for p, c in zip(parents, level)])
            init[level] = np.asarray(_compose(jnp.asarray(init[parents]), jnp.asarray(R)))
    return init, comp, roots


@dataclass
class Alignment:
    """A globally aligned trajectory: ``params (N, 4)``, ``cov (4N, 4N)`` or None, ``components (N,)``,
    ``roots`` (held frames), ``cost`` / ``initial_cost`` (px^2), ``steps``, ``converged``, ``runtime_s``."""

    params: np.ndarray
    cov: np.ndarray | None
    components: np.ndarray
    roots: list[int]
    cost: float
    initial_cost: float
    steps: int
    converged: bool
    runtime_s: float


def global_alignment(n: int, pairs: np.ndarray, z: np.ndarray, width: float, height: float, cfg: Config,
                     weights: np.ndarray | None = None, covariance: bool = True) -> Alignment:
    """Chain through the maximum-``weights`` spanning forest, then minimise the 4-corner symmetric transfer
    error over every pair (paper Eq. 4), the first frame of every component held (``[correction]`` settings)."""
    t = time.perf_counter()
    init, comp, roots = chain_trajectory(n, pairs, z, weights)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(pairs) == 0 or n < 2:
        return Alignment(init, np.zeros((4 * n, 4 * n)) if covariance else None, comp, roots, 0.0, 0.0, 0, True,
                         time.perf_counter() - t)
    c = cfg["correction"]
    res = correct_trajectory(init, pairs, np.asarray(z, np.float64).reshape(-1, 4), float(width), float(height),
                             fixed=roots, solver=c["solver"], max_steps=int(c["max_steps"]), rtol=float(c["rtol"]),
                             atol=float(c["atol"]), corner_noise_px=float(c["corner_noise_px"]),
                             covariance=covariance)
    return Alignment(res.params, res.cov, comp, roots, float(res.cost), float(res.initial_cost), int(res.steps),
                     bool(res.converged), time.perf_counter() - t)
