"""The paper's comparison methods that see the whole survey at once (Elibol et al. 2016, Sec. 5.2).

- **AGA** (all-against-all): every frame pair ``i < j`` is matched with the same front-end as the online
  mapper (features once per frame, `CachedFrontEnd` + `MatchCache`, the pairs spread over worker processes),
  then ONE global minimisation of the symmetric transfer error on the 4 corners of every successful pair
  (`estimator.correct_trajectory`). The paper's reference trajectory. No prefilter: every pair is tried.
- **Offline** (the paper's ref. [7], a similarity-matrix topology estimator): the visual-similarity matrix of all
  frames first (`DescriptorBank` ratio-test counts, the paper's Fig. 6), then matching guided by it:
  (1) a spanning tree grown Kruskal-style over the similarity graph, pairs tried in decreasing similarity and
  only between frames not yet joined, a failed pair dropped from the graph (a maximum-similarity spanning tree
  of the pairs that match); (2) the trajectory chained through that tree and minimised; (3) every pair the
  current trajectory predicts to overlap is tried, in decreasing similarity, and the trajectory minimised
  again (``offline.refine_rounds`` times). Our reading of [7]: its EKF-based ranking of candidate pairs is
  replaced by the similarity ranking plus predicted overlap; the final minimisation is the same as AGA's.

Both start the minimisation from a trajectory chained through a spanning tree of the matched pairs (the
maximum-inlier tree: the most reliable links first). A frame set with several connected components keeps
every part internally aligned: the first frame of each part is held, and placed where its time-predecessor is
(an identity link, as the paper does for ITI), exactly like the online mapper's virtual links.

Outputs: a `gapmap._mapper.MapResult`, written like ``gapmap run`` writes its own, plus
``correspondences.npz`` (every matched pair's inlier correspondences: what ``gapmap eval --aga`` scores
a trajectory on) and, for the offline method, ``similarity.png`` / ``similarity.npy``.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from ._cache import CachedFrontEnd, FrameFeatures, MatchCache
from ._config import Config
from ._errors import ConfigError, InputError
from .estimator import LinkGraph
from .features import DescriptorBank, PairResult
from .evaluation import CORRESPONDENCES, save_correspondences
from .geometry import compose, inverse, overlap_fraction, relative

try:
    from .estimator import correct_trajectory
except ImportError:  # not exported by the curated estimator __init__ yet
    from .estimator._correction import correct_trajectory

METHODS = ("aga", "offline")


# ------------------------------------------------------------------------------------------- the pairs
@dataclass
class PairSet:
    """Every attempted pair and its outcome, in attempt order.

    ``pairs (M, 2)`` int ``(i, j)``, ``i < j``; ``success (M,)`` bool; ``params (M, 4)`` ``params(iHj)``
    (identity when failed); ``inliers (M,)`` int; ``points_i`` / ``points_j``: M arrays ``(K_m, 2)`` of inlier
    correspondences (``points_i ~ iHj points_j``, ORIGINAL px; empty when failed).
    """

    pairs: np.ndarray
    success: np.ndarray
    params: np.ndarray
    inliers: np.ndarray
    points_i: list
    points_j: list

    @staticmethod
    def empty() -> "PairSet":
        return PairSet(np.zeros((0, 2), np.int64), np.zeros(0, bool), np.zeros((0, 4)), np.zeros(0, np.int64),
                       [], [])

    def extend(self, pairs: np.ndarray, results: list[PairResult]) -> "PairSet":
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        return PairSet(
            np.concatenate([self.pairs, pairs]),
            np.concatenate([self.success, np.array([r.success for r in results], bool)]),
            np.concatenate([self.params, np.array([r.params for r in results], np.float64).reshape(-1, 4)]),
            np.concatenate([self.inliers, np.array([r.inliers for r in results], np.int64)]),
            self.points_i + [np.asarray(r.points_i, np.float64).reshape(-1, 2) for r in results],
            self.points_j + [np.asarray(r.points_j, np.float64).reshape(-1, 2) for r in results],
        )

    @property
    def matched(self) -> np.ndarray:
        """``(M_ok, 2)`` the successful pairs."""
        return self.pairs[self.success]

    def without(self, forbid: set[tuple[int, int]]) -> "PairSet":
        """The same attempts with the pairs in ``forbid`` (``(i, j)``, ``i < j``) turned into failures (the
        experiments' "removed links": their correspondences are discarded)."""
        drop = np.array([(int(a), int(b)) in forbid for a, b in self.pairs], bool)
        ok = self.success & ~drop
        params = np.where(ok[:, None], self.params, np.array([1.0, 0.0, 0.0, 0.0]))
        empty = np.zeros((0, 2))
        return PairSet(self.pairs, ok, params, np.where(ok, self.inliers, 0),
                       [p if o else empty for p, o in zip(self.points_i, ok)],
                       [p if o else empty for p, o in zip(self.points_j, ok)])


def all_pairs(n: int) -> np.ndarray:
    """``(n (n-1) / 2, 2)`` every pair ``i < j`` of ``n`` frames, row-major (``(0,1), (0,2), ...``)."""
    i, j = np.triu_indices(int(n), 1)
    return np.stack([i, j], 1).astype(np.int64)


# ------------------------------------------------------------------------ parallel matching of pairs
_WORKER: dict = {}


def _worker_init(cfg: Config, cache_dir: str | None, seed: int, frames: list[FrameFeatures]) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core per worker: the pool is the parallelism
    cache = MatchCache(cache_dir) if cache_dir else None
    _WORKER["fe"] = CachedFrontEnd(cfg, cache, seed=seed)
    _WORKER["frames"] = frames


def _worker_match(chunk: np.ndarray) -> list[PairResult]:
    fe, frames = _WORKER["fe"], _WORKER["frames"]
    return [fe.match(frames[int(i)], frames[int(j)]) for i, j in chunk]


def match_pairs(frontend: CachedFrontEnd, frames: list[FrameFeatures], pairs: np.ndarray, workers: int = 2,
                chunk: int = 256, pool: cf.Executor | None = None) -> list[PairResult]:
    """`PairResult` of every pair ``(i, j)`` of ``pairs (M, 2)`` (``params = iHj``), in order.

    ``workers > 1`` spreads chunks of ``chunk`` pairs over that many processes (spawned: jax does not survive a
    fork), each with its own connection to the same match cache; results are identical to the serial path
    (every pair has its own MSAC seed). ``pool``: an executor from `matching_pool` to reuse (no start-up cost).
    """
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return []
    if pool is None and (workers <= 1 or len(pairs) < 2 * chunk):
        return [frontend.match(frames[int(i)], frames[int(j)]) for i, j in pairs]
    chunks = [pairs[s:s + chunk] for s in range(0, len(pairs), chunk)]
    own = pool is None
    pool = pool or matching_pool(frontend, frames, workers)
    try:
        out: list[PairResult] = []
        for res in pool.map(_worker_match, chunks):
            out.extend(res)
        return out
    finally:
        if own:
            pool.shutdown()


def matching_pool(frontend: CachedFrontEnd, frames: list[FrameFeatures], workers: int) -> cf.ProcessPoolExecutor:
    """A process pool whose workers hold ``frames`` and a front-end like ``frontend`` (same cache, same seed)."""
    cache_dir = None if frontend.cache is None else str(frontend.cache.directory)
    return cf.ProcessPoolExecutor(max_workers=max(1, int(workers)), mp_context=mp.get_context("spawn"),
                                  initializer=_worker_init,
                                  initargs=(frontend.cfg, cache_dir, frontend.seed, list(frames)))


# -------------------------------------------------------------------------------- similarity matrix
def similarity_matrix(frames: list[FrameFeatures], ratio: float) -> np.ndarray:
    """``(N, N)`` int: entry ``(i, j)`` = ratio-test matches of frame i's descriptors against frame j's (the
    paper's Fig. 6, no outlier rejection), symmetrised by the smaller of the two directions; diagonal 0."""
    bank = DescriptorBank(max(len(frames), 1))
    for f in frames:
        bank.add(f.features)
    S = np.stack([bank.similarity(f.features, ratio) for f in frames]) if frames else np.zeros((0, 0), np.int64)
    S = np.minimum(S, S.T)
    np.fill_diagonal(S, 0)
    return S.astype(np.int64)


def plot_similarity_matrix(S: np.ndarray, path: str | Path, title: str | None = None) -> None:
    """Write the similarity matrix as an image (frames on both axes, colour = matched descriptors)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(S)
    fig, ax = plt.subplots(figsize=(6.4, 5.4), dpi=150)
    im = ax.imshow(S, cmap="viridis", interpolation="nearest", origin="upper", extent=(-0.5, n - 0.5, n - 0.5, -0.5))
    fig.colorbar(im, ax=ax, label="matched descriptors (ratio test)")
    ax.set_xlabel("frame")
    ax.set_ylabel("frame")
    ax.set_title(title or f"Initial similarity matrix, {n} frames (max {int(S.max()) if n else 0})")
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)


# ------------------------------------------------------------------------------- initial trajectory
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


# --------------------------------------------------------------------------------------- the methods
def _predicted_overlap(params: np.ndarray, pairs: np.ndarray, width: float, height: float, grid: int,
                       block: int = 65536) -> np.ndarray:
    """``(M,)`` fraction of frame j inside frame i predicted by the trajectory ``params (N, 4)``."""
    out = np.zeros(len(pairs))
    P = jnp.asarray(params)
    for s in range(0, len(pairs), block):
        pr = pairs[s:s + block]
        out[s:s + len(pr)] = np.asarray(overlap_fraction(relative(P[pr[:, 0]], P[pr[:, 1]]), width, height, grid))
    return out


def aga_pairs(frontend: CachedFrontEnd, frames: list[FrameFeatures], workers: int, chunk: int,
              cfg: Config | None = None) -> PairSet:
    """All-against-all: every pair ``i < j`` matched; then, with the loop path on (``loop.second_chance``), the
    failed pairs between pieces get its second chance (`bridge_pieces`), as the online mapper gives them."""
    pairs = all_pairs(len(frames))
    ps = PairSet.empty().extend(pairs, match_pairs(frontend, frames, pairs, workers, chunk))
    if frontend.loop_cfg is not None and cfg is not None:
        ps = bridge_pieces(frontend, frames, ps, cfg)
    return ps


def bridge_pieces(frontend: CachedFrontEnd, frames: list[FrameFeatures], ps: PairSet, cfg: Config) -> PairSet:
    """The loop path's second chance for the failed pairs of ``ps`` that join two pieces of its matched pairs,
    most visually similar first (`similarity_matrix`, ``search.similarity_ratio``; pairs below
    ``search.similarity_min_matches`` are not tried), never with a frame nothing matched; a pair whose frames a
    bridge found meanwhile has joined is skipped. Successes replace the failures in place."""
    n = len(frames)
    graph = LinkGraph()
    degree = np.zeros(n, np.int64)
    for a, b in ps.matched:
        graph.add_link(int(a), int(b))
        degree[a] += 1
        degree[b] += 1
    failed = np.flatnonzero(~ps.success)
    cross = [m for m in failed if not graph.connected(ps.pairs[m, 0], ps.pairs[m, 1])
             and degree[ps.pairs[m, 0]] > 0 and degree[ps.pairs[m, 1]] > 0]
    if not cross:
        return ps
    S = similarity_matrix(frames, float(cfg["search"]["similarity_ratio"]))
    sims = np.array([S[ps.pairs[m, 0], ps.pairs[m, 1]] for m in cross])
    order = np.argsort(-sims, kind="stable")
    out = PairSet(ps.pairs, ps.success.copy(), ps.params.copy(), ps.inliers.copy(), list(ps.points_i),
                  list(ps.points_j))
    for o in order:
        if sims[o] < int(cfg["search"]["similarity_min_matches"]):
            break
        m = cross[o]
        a, b = int(ps.pairs[m, 0]), int(ps.pairs[m, 1])
        if graph.connected(a, b):
            continue
        r = frontend.match_strong(frames[a], frames[b])
        if r.success:
            graph.add_link(a, b)
            out.success[m], out.params[m], out.inliers[m] = True, r.params, r.inliers
            out.points_i[m] = np.asarray(r.points_i, np.float64).reshape(-1, 2)
            out.points_j[m] = np.asarray(r.points_j, np.float64).reshape(-1, 2)
    return out


def offline_pairs(frontend: CachedFrontEnd, frames: list[FrameFeatures], S: np.ndarray, cfg: Config,
                  workers: int, chunk: int) -> tuple[PairSet, dict]:
    """The similarity-matrix method's matching (see the module docstring); returns the attempts and stats."""
    o = cfg["offline"]
    n = len(frames)
    w, h = frames[0].features.image_size
    min_sim = int(o["similarity_min_matches"])
    grid = int(cfg["search"]["overlap_grid"])
    done: set[tuple[int, int]] = set()
    ps = PairSet.empty()

    # (1) Kruskal over the similarity graph: the best remaining pair between two unjoined parts is tried
    cand = all_pairs(n)
    sims = S[cand[:, 0], cand[:, 1]]
    keep = sims >= min_sim
    cand, sims = cand[keep], sims[keep]
    order = np.argsort(-sims, kind="stable")
    graph = LinkGraph()

    joined = 1
    tree_attempts = 0
    for m in order:
        if joined == n:
            break
        a, b = int(cand[m, 0]), int(cand[m, 1])
        if graph.connected(a, b):
            continue
        r = frontend.match(frames[a], frames[b])
        if not r.success and frontend.loop_cfg is not None:
            r = frontend.match_strong(frames[a], frames[b])  # a pair between two parts: the loop path's chance
        tree_attempts += 1
        done.add((a, b))
        ps = ps.extend(np.array([[a, b]]), [r])
        if r.success:
            graph.add_link(a, b)
            joined += 1

    # (2)-(3) align, then every pair the trajectory predicts to overlap, best similarity first
    rounds = []
    for _ in range(int(o["refine_rounds"])):
        ok = ps.success
        al = global_alignment(n, ps.pairs[ok], ps.params[ok], w, h, cfg, ps.inliers[ok], covariance=False)
        todo = all_pairs(n)
        todo = todo[[(int(a), int(b)) not in done for a, b in todo]] if done else todo
        pred = _predicted_overlap(al.params, todo, w, h, grid)
        todo = todo[pred >= float(o["min_predicted_overlap"])]
        todo = todo[np.argsort(-S[todo[:, 0], todo[:, 1]], kind="stable")]
        done.update((int(a), int(b)) for a, b in todo)
        res = match_pairs(frontend, frames, todo, workers, chunk)
        ps = ps.extend(todo, res)
        rounds.append({"attempted": int(len(todo)), "matched": int(sum(r.success for r in res))})
        if len(todo) == 0:
            break
    return ps, {"tree_attempts": tree_attempts, "tree_edges": joined - 1, "rounds": rounds}


# --------------------------------------------------------------------------------- whole survey runs
def extract_frames(source, frontend: CachedFrontEnd) -> tuple[list[FrameFeatures], tuple[int, int], list]:
    """Features of every frame of a `FrameSource` (or any iterable of ``(index, name, image)``), in order:
    ``(frames, image_size (w, h), skipped [(name, reason)])``."""
    frames: list[FrameFeatures] = []
    size = None
    own: list = []
    for fr in source:
        img = np.asarray(fr.image)
        s = (int(img.shape[1]), int(img.shape[0]))
        if size is not None and s != size:
            own.append((fr.name, f"size {s[0]}x{s[1]} differs from {size[0]}x{size[1]}"))
            continue
        try:
            frames.append(frontend.features(fr.name, img))
        except InputError as e:
            own.append((fr.name, str(e)))
            continue
        size = s
    skipped = [tuple(x) for x in getattr(source, "skipped", [])] + own  # the source fills its list as it reads
    if len(frames) < 2:
        raise InputError(f"need at least 2 readable frames, got {len(frames)}")
    return frames, size, skipped


def _settings(cfg: Config, workers: int | None) -> tuple[int, int]:
    if "offline" not in cfg:
        raise ConfigError("the config has no [offline] section (use gapmap/data/default.toml as a base)")
    o = cfg["offline"]
    w = int(o["workers"] if workers is None else workers)
    chunk = int(o["chunk_pairs"])
    if w < 1 or chunk < 1:
        raise ConfigError(f"offline.workers and offline.chunk_pairs must be >= 1, got {w} and {chunk}")
    return w, chunk


def map_result(method: str, frames: list[FrameFeatures], size: tuple[int, int], ps: PairSet, al: Alignment,
               report: dict):
    """The `MapResult` of a batch method (what ``gapmap run``'s writers take)."""
    from ._records import MapResult, PairRow

    n = len(frames)
    rows = [PairRow(int(a), int(b), "consecutive" if b == a + 1 else "loop", "matched" if ok else "failed",
                    int(k)) for (a, b), ok, k in zip(ps.pairs, ps.success, ps.inliers)]
    marg = std = None
    if al.cov is not None and np.all(np.isfinite(al.cov)):
        idx = 4 * np.arange(n)[:, None] + np.arange(4)
        marg = al.cov[idx[:, :, None], idx[:, None, :]]
        std = np.sqrt(np.maximum(np.diagonal(marg, axis1=1, axis2=2), 0.0))
    sizes = np.bincount(al.components).tolist()
    rep = {"method": method, "frames": n, "successfully_matched_pairs": int(ps.success.sum()),
           "unsuccessful_attempts": int((~ps.success).sum()), "virtual_links_added": 0,
           "virtual_links_removed": 0, "corrections": 1, **report, "components": len(sizes),
           "component_sizes": sizes, "connected": len(sizes) <= 1, "image_size": list(size),
           "correction": {"cost": al.cost, "initial_cost": al.initial_cost, "steps": al.steps,
                          "converged": al.converged, "fixed": al.roots}}
    return MapResult([f.name for f in frames], al.params, std, marg, al.components, rows, tuple(size), rep)


def batch_map(method: str, source, cfg: Config, cache: MatchCache | str | None = None, workers: int | None = None,
              seed: int = 0, similarity: np.ndarray | None = None):
    """Run ``method`` (``"aga"`` | ``"offline"``) on a `FrameSource`: ``(MapResult, PairSet, extras)``.

    ``extras``: ``{"similarity": (N, N)}`` for the offline method. The report carries the run times
    (``extract_s``, ``similarity_s``, ``match_s``, ``alignment_s``, ``runtime_s``) and the pool size.
    """
    if method not in METHODS:
        raise ConfigError(f"unknown batch method {method!r} (choose from {', '.join(METHODS)})")
    workers, chunk = _settings(cfg, workers)
    if cache is not None and not isinstance(cache, MatchCache):
        cache = MatchCache(cache)
    t0 = time.perf_counter()
    fe = CachedFrontEnd(cfg, cache, seed=seed)
    frames, size, skipped = extract_frames(source, fe)
    t_extract = time.perf_counter() - t0
    t = time.perf_counter()
    extras: dict = {}
    stats: dict = {}
    t_sim = 0.0
    if method == "aga":
        ps = aga_pairs(fe, frames, workers, chunk, cfg)
    else:
        S = similarity_matrix(frames, float(cfg["matching"]["ratio"])) if similarity is None else similarity
        t_sim = time.perf_counter() - t
        extras["similarity"] = S
        ps, stats = offline_pairs(fe, frames, S, cfg, workers, chunk)
    t_match = time.perf_counter() - t - t_sim
    ok = ps.success
    al = global_alignment(len(frames), ps.pairs[ok], ps.params[ok], size[0], size[1], cfg, ps.inliers[ok])
    report = {"runtime_s": time.perf_counter() - t0, "extract_s": t_extract, "similarity_s": t_sim,
              "match_s": t_match, "alignment_s": al.runtime_s, "workers": workers, "pairs_attempted": len(ps.pairs),
              "skipped_frames": [list(s) for s in skipped], **({"offline": stats} if stats else {}),
              "cache": None if cache is None else {"hits": cache.hits, "misses": cache.misses,
                                                    "dir": str(cache.directory)}}
    return map_result(method, frames, size, ps, al, report), ps, extras


# ------------------------------------------------------------------------------------ command drivers
def run_batch(method: str, input, out_dir, cfg: Config, *, cache_dir=None, seed: int = 0, force: bool = False,
              quiet: bool = True, every: int = 1, start=None, end=None, render: bool = True,
              workers: int | None = None) -> dict:
    """``gapmap baseline aga|offline``: run the method on ``input`` and write what ``gapmap run`` writes
    (through `gapmap._run`'s writers) plus ``correspondences.npz`` and, for offline, ``similarity.png`` /
    ``similarity.npy``. Returns the report (also ``report.json``)."""
    from ._outdir import OutputFolder, writing
    from ._run import OUTPUT_FILES, _settings as run_settings, check_frame_size
    from ._schema import validate
    from .io import open_frames

    t_wall = time.perf_counter()
    validate(cfg)
    source = open_frames(input, every=every, start=start, end=end)  # bad input fails before OUT is touched
    check_frame_size(source)
    _settings(cfg, workers)
    files = (*OUTPUT_FILES, CORRESPONDENCES, "similarity.npy", "similarity.png")
    folder = OutputFolder(out_dir, f"baseline:{method}", run_settings(input, cfg, seed, every, start, end, source), files,
                          force=force)
    try:
        with writing(str(folder.path)):
            return _run_batch(method, source, folder.path, cfg, cache_dir=cache_dir, seed=seed, quiet=quiet,
                              input=input, render=render, workers=workers, t_wall=t_wall)
    except BaseException:
        folder.restore()  # no checkpoint: a failed run leaves a fresh folder as it was
        raise
    finally:
        folder.release()


def _run_batch(method, source, out: Path, cfg: Config, *, cache_dir, seed, quiet, input, render, workers,
               t_wall) -> dict:
    from ._run import enable_jit_cache

    enable_jit_cache(cfg)
    cache = MatchCache(cache_dir if cache_dir is not None else out / "cache") if cfg["run"]["cache"] else None
    try:
        return _batch_outputs(method, source, out, cfg, cache, seed=seed, quiet=quiet, input=input, render=render,
                              workers=workers, t_wall=t_wall)
    finally:
        if cache is not None:
            cache.close()  # the write-ahead log merged: the folder does not change after gapmap exits


def _batch_outputs(method, source, out: Path, cfg: Config, cache, *, seed, quiet, input, render, workers,
                   t_wall) -> dict:
    from ._run import render_outputs, write_outputs

    result, ps, extras = batch_map(method, source, cfg, cache=cache, workers=workers, seed=seed)
    rep = dict(result.report)
    rep.update(complete=True, method=method, input=str(input),
               skipped_frames=[{"name": n, "reason": r} for n, r in rep.pop("skipped_frames", [])])
    save_correspondences(out / CORRESPONDENCES, result.names, ps, result.image_size)
    if "similarity" in extras:
        np.save(out / "similarity.npy", extras["similarity"])
        if render:
            plot_similarity_matrix(extras["similarity"], out / "similarity.png")
    if render:
        t = time.perf_counter()
        info = render_outputs(out, source, result, cfg, quiet=quiet, title=f"{method}: {len(result.names)} frames")
        rep["render_s"] = time.perf_counter() - t
        rep["mosaic"] = {"size": list(info["size"]), "scale": info["scale"], "warning": info["warning"]}
    rep["wall_s"] = time.perf_counter() - t_wall
    write_outputs(out, result, rep)
    return rep
