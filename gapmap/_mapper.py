"""The online mapper (Elibol et al. 2016, Sec. 4, Fig. 1 and its 13-step outline), one frame at a time.

``OnlineMapper(cfg, cache=None)``; ``add_frame(image, name) -> FrameReport`` runs steps 2-12 of the outline for
one new frame; ``finish()`` runs the final correction. At any moment: ``trajectory() (N, 4)`` (``H_i`` of every
frame, INTERFACE.md, ORIGINAL px), ``std() (N, 4)``, ``covariance() (4N, 4N)``, ``components() (N,)``,
``pairs`` (every attempt and link), ``report()`` (the paper's counts, timings), ``events`` (the replay log).

One frame k >= 1 (the paper's variables Flag, Switch, Empty):

1. Switch = 0, Empty = 1; augment the state with the generic values (``[filter] generic_mean/std``), inside
   the program of the frame's first update (see below).
2. Match (k-1, k). Success: the link joins this frame's list of observations; ``overlap`` = fraction of frame k
   inside frame k-1. Failure: an immediate EKF virtual update (identity, ``virtual_std``), Flag += 1,
   overlap = 0, Switch = 1, Empty = 0.
3. If overlap < ``search.overlap_threshold``: candidates are the earlier frames whose visual similarity
   (`DescriptorBank` ratio-test counts) reaches ``similarity_min_matches`` (the best
   ``similarity_max_candidates``); when Flag == 0 they must also pass the spatial gate (Mahalanobis distance
   between frame centres, `estimator.centre_mahalanobis`). More than ``subset_size`` are ranked by observation
   mutual information with one shared R (``omi_R_std``) and the top ``subset_size`` are matched. A candidate
   the fast front-end fails on is tried again (issue 11): within frame k's piece, inside the gates of the
   filter's prediction of the pair (``loop.prior_guided``, `features.match_pair_prior`); across pieces, with the
   loop path's stronger features (``loop.second_chance``, at most ``loop.max_second_chances`` a frame). Any
   success: Empty = 1 and, if Switch == 1, Flag -= 1 (once for the frame).
4. If Empty == 1: frame k's mean is set to its linearisation point ``x_a (+) z_ak`` (a = k-1 when the
   consecutive match succeeded, else its best loop match; event ``"recentre"``), then ONE stacked EKF update
   with every successful observation of the frame, each with its first-order covariance (`PairResult.cov`),
   ``filter.iterations`` passes (1: from the recentred point the iterated update gains nothing). Then if Flag >= 1 and the real links connect every frame
   (`LinkGraph.is_connected`; frames that no real link reaches at all, e.g. a blurred frame nothing matched,
   do not block it, see `_correctable`): correct the trajectory (`correct_trajectory` over every real pair,
   frame 0 fixed, such isolated frames held), put it into the filter (`set_trajectory`), drop the virtual
   links inside frame 0's component, Flag = 0.

``finish()``: a final correction over every real pair; frames of an unconnected survey keep one fixed frame
per connected component (its first), so every part stays internally consistent, and the virtual links
between components stay (they are the only thing placing one part relative to another).

Why the search in step 3 uses frame k-1 when the consecutive match succeeded: the paper updates the filter
once, after the search (step 11), so during the search frame k still has its generic values. Frame k is then
``x_{k-1} (+) z`` with a small z noise, so the innovation covariance of a pair (c, k) is that of (c, k-1) plus a
small term: the mutual-information ranking is computed for (c, k-1), and the spatial gate is the Mahalanobis
gate around frame k-1's centre with the overlap radius widened by the centre displacement of z. After a failed
consecutive match, frame k has been virtually updated already and is used itself (with Flag >= 1 only the
similarity search runs anyway). The search scores only the visually similar candidates (at most
``similarity_max_candidates``): their covariance blocks come from their rows of the square-root factor
(`estimator.pair_blocks`, O(M C)), never from a pass over it.

Per-frame cost and compilations (benchmarks/bench_mapper.py): each frame is ONE update program
(`estimator.update` with ``append``: the augmentation runs inside the program of the frame's first update, so
there is no augmentation program), two when a failed consecutive match is followed by loop matches. The
filter capacity doubles (`estimator.ensure_capacity`); an update with a single link (consecutive or virtual)
has 1 row and every other update K = ``max(filter.max_observations_per_frame, subset_size + 1)`` rows with a
mask (masked rows cost full flops, so the lone-link case gets its own size); the search (blocks, mutual
information and gate) is one program (`_search_kernel`) whose M is always ``similarity_max_candidates``;
host-side arrays go to the device by ``jax.device_put`` (``jnp.asarray`` of a numpy array compiles a program
per shape in this jax). Per filter capacity that is 3 programs (two update sizes, the search), plus the
correction's per-pair kernel once per pair capacity; `compile_log` names every compilation
(``report()["jit_compilations_by_function"]``).

Event log (``mapper.events``, a list of dicts in order; what `gapmap tune` replays; arrays are numpy):

- ``{"type": "init", "frame": 0, "capacity": C}``: frame 0 is the identity with zero covariance.
- ``{"type": "augment", "frame": k, "mean": (4,), "std": (4,)}``: frame k appended with the generic values.
- ``{"type": "update", "frame": k, "i": [..], "j": [..], "z": (K, 4), "cov": (K, 4, 4), "points_i": [(n, 2)..],
  "points_j": [(n, 2)..], "virtual": [bool..], "kind": ["consecutive"|"loop"|"virtual", ..]}``: ONE update call
  with K observations ``z[m] = params(iHj)`` (maps frame j into frame i) and noise covariances ``cov[m]``.
  Real rows carry their inlier correspondences (``points_i ~ iHj points_j``, ORIGINAL px; ``cov`` is their
  first-order propagation with ``matching.pixel_noise_std_proc_px / scale``, ``"pixel_std"`` in the event);
  a virtual row has ``z`` the identity, ``cov = diag(virtual_std^2)``, empty points.
- ``{"type": "recentre", "frame": k, "mean": (4,), "from": c}``: before the stacked update of frame k, its
  mean was set to ``x_c (+) z_ck`` (c = k-1, or its best loop match when the consecutive match failed).
- ``{"type": "correction", "frame": k, "pairs": (M, 2), "z": (M, 4), "fixed": [..], "final": bool,
  "removed_virtual": [[i, j]..], "cost": float, "initial_cost": float, "steps": int, "converged": bool}``: the
  filter state was replaced by the corrected trajectory and its first-order covariance
  (``correction.corner_noise_px``). ``removed_virtual`` lists the virtual links inside a component; those that
  touch a frame no real link reaches (``report()["isolated_frames"]``) stay open, as they alone place it.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import numpy as np

from ._cache import CachedFrontEnd, FrameFeatures, MatchCache
from ._compile_log import compilations, compile_log
from ._config import Config
from ._errors import ConfigError, InputError
from . import estimator as est
from .features import DescriptorBank
from .features import predict_pair
from .features._types import failed_pair
from .geometry._host import canonical_np, compose_np
from ._records import FrameReport, MapResult, PairRow, percentiles_ms


STAGES = ("extract", "match_consecutive", "similarity", "search", "match_loops", "update", "correction")

def _vec(cfg: Config, section: str, key: str) -> np.ndarray:
    v = np.asarray(cfg[section][key], np.float64)
    if v.shape != (4,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"{section}.{key} must be 4 finite numbers, got {cfg[section][key]!r}")
    return v


def _centres(params: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``(n, 2)`` mosaic position of the point ``c (2,)`` of every frame ``params (n, 4)`` (numpy)."""
    s, t, tx, ty = params.T
    return np.stack([s * (np.cos(t) * c[0] - np.sin(t) * c[1]) + tx,
                     s * (np.sin(t) * c[0] + np.cos(t) * c[1]) + ty], -1)


_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def _psd_chol(P: np.ndarray) -> np.ndarray:
    """``(4, 4)`` a square root ``L L^T = P`` of a symmetric PSD ``P`` (Cholesky; eigen-root if singular)."""
    P = 0.5 * (P + P.T)
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(P)
        return V * np.sqrt(np.clip(w, 0.0, None))[None, :]


def _hold_cov(cov: np.ndarray, held: list[int], marg: dict | None) -> np.ndarray:
    """The corrected ``cov (4n, 4n)`` with each held frame's diagonal block set to its filter marginal."""
    if not held:
        return cov
    cov = np.array(cov, copy=True)
    for f in held:
        cov[4 * f : 4 * f + 4, 4 * f : 4 * f + 4] = marg[f]
    return cov


def _hold_sqrt(S: np.ndarray, held: list[int], marg: dict | None) -> np.ndarray | None:
    """The corrected factor ``S (4n, 4n)`` with each held frame's diagonal block the Cholesky factor of its
    filter marginal, or None when a held frame's columns are in use (then the block would add cross terms).

    A held frame does not move in the correction, so its rows of ``S`` are zero; with its columns zero too,
    the block adds exactly its marginal to ``S S^T`` and nothing else.
    """
    if not held:
        return S
    S = np.array(S, copy=True)
    for f in held:
        if np.any(S[:, 4 * f : 4 * f + 4]) or np.any(S[4 * f : 4 * f + 4]):
            return None
        S[4 * f : 4 * f + 4, 4 * f : 4 * f + 4] = _psd_chol(marg[f])
    return S


def bank_view(f, max_descriptors: int):
    """The frame's strongest ``max_descriptors`` descriptors (all when 0; features are strongest first), what the
    visual similarity sees (``search.similarity_max_descriptors``): its cost is the product of the query's and
    each bank frame's descriptor counts."""
    if max_descriptors <= 0 or len(f) <= max_descriptors:
        return f
    m = max_descriptors
    return dataclasses.replace(f, keypoints=f.keypoints[:m], descriptors=f.descriptors[:m])


def similar_frames(sims: np.ndarray, k: int, max_candidates: int, min_matches: int) -> list[int]:
    """The visually similar earlier frames of frame k, best first: of ``sims (>= k,)`` (`DescriptorBank` counts),
    the best ``max_candidates`` among frames ``0 .. k-2`` (k-1 is the consecutive pair, attempted already) with at
    least ``min_matches`` matches."""
    sims = np.asarray(sims)[:k].copy()
    sims[k - 1] = -1
    order = np.argsort(-sims, kind="stable")
    return [int(c) for c in order[:max_candidates] if sims[c] >= min_matches]


@jax.jit
def _search_kernel(state: est.FilterState, ref, others, R, width, height):
    """``(PairBlocks, mi (M,), d2 (M,))`` of the pairs ``(others[m], ref)``: the covariance blocks gathered from
    their rows of S (no pass over the factor), the observation mutual information with the shared ``R`` and
    the squared Mahalanobis distance between the frame centres. One program per capacity (M is always
    ``similarity_max_candidates``); it also serves the marginals of held frames and of the outputs."""
    blocks = est.pair_blocks(state, ref, others)
    return (blocks, est.mutual_information_from_blocks(blocks, R),
            est.centre_mahalanobis_from_blocks(blocks, width, height))


class OnlineMapper:
    """The paper's online mapper. ``cache``: a `MatchCache` (or a directory) for front-end results.

    ``seed`` seeds MSAC per pair (deterministic: reruns and resumes give the same result).
    ``forbid_pairs``: frame-index pairs ``(i, j)`` (either order, indices in the order frames are fed) whose
    match attempts fail without being tried, as if the images did not match (the paper's Table 2 removes
    consecutive links this way); a forbidden consecutive pair gets a virtual link like any failure.
    """

    def __init__(self, cfg: Config, cache: MatchCache | str | None = None, seed: int = 0,
                 forbid_pairs=()):
        if cache is not None and not isinstance(cache, MatchCache):
            cache = MatchCache(cache)
        self.cfg = cfg
        s, f = cfg["search"], cfg["filter"]
        self._thr = float(s["overlap_threshold"])
        self._n_subset = int(s["subset_size"])
        self._min_sim = int(s["similarity_min_matches"])
        self._sim_ratio = float(s["similarity_ratio"])
        self._max_cand = int(s["similarity_max_candidates"])
        self._sim_desc = int(s.get("similarity_max_descriptors", 0))
        self._chi2 = float(s["spatial_chi2"])
        self._radius_frac = float(s["spatial_radius_frac"])
        if self._n_subset < 0 or self._max_cand < 1 or self._chi2 <= 0 or self._radius_frac < 0:
            raise ConfigError("search: subset_size >= 0, similarity_max_candidates >= 1, spatial_chi2 > 0 and "
                              "spatial_radius_frac >= 0 are required")
        self._R_omi = np.diag(_vec(cfg, "search", "omi_R_std") ** 2)
        self._gen_mean = _vec(cfg, "filter", "generic_mean")
        self._gen_std = _vec(cfg, "filter", "generic_std")
        self._virtual_std = _vec(cfg, "filter", "virtual_std")
        if np.any(self._gen_std <= 0) or np.any(self._virtual_std <= 0) or np.any(np.diag(self._R_omi) <= 0):
            raise ConfigError("filter.generic_std, filter.virtual_std and search.omi_R_std must be positive")
        self._K = max(int(f["max_observations_per_frame"]), self._n_subset + 1)
        self._iterations = int(f["iterations"])
        if self._iterations < 1:
            raise ConfigError(f"filter.iterations must be at least 1, got {f['iterations']!r}")
        self.frontend = CachedFrontEnd(cfg, cache, seed=seed)
        lp = cfg.get("loop", {})
        self._max_second = int(lp.get("max_second_chances", 0)) if lp.get("second_chance", False) else 0
        self._prior_guided = bool(lp.get("prior_guided", False))
        self.seed = int(seed)
        self.forbid_pairs: frozenset[tuple[int, int]] = frozenset(
            (min(int(a), int(b)), max(int(a), int(b))) for a, b in forbid_pairs)
        self._capacity0 = max(int(f["initial_capacity"]), 2)
        self._reset()

    def _reset(self) -> None:
        self.state = est.init_filter(self._capacity0)
        self.graph = est.LinkGraph()
        self.bank = DescriptorBank(self._capacity0)
        self.frames: list[FrameFeatures] = []
        self.names: list[str] = []
        self.image_size: tuple[int, int] | None = None
        self._links: list[tuple[int, int, np.ndarray]] = []   # real links (i, j, z = params(iHj))
        self._degree: list[int] = []                           # real links per frame
        self.pairs: list[PairRow] = []
        self.events: list[dict] = [{"type": "init", "frame": 0, "capacity": self._capacity0}]
        self.flag = 0
        self.counts = dict(successfully_matched_pairs=0, unsuccessful_attempts=0, virtual_links_added=0,
                           virtual_links_removed=0, corrections=0, consecutive_matched=0, consecutive_failed=0,
                           loop_matched=0, loop_failed=0, second_chance_attempts=0, second_chance_matched=0,
                           prior_guided_attempts=0, prior_guided_matched=0)
        self.timings = {s: 0.0 for s in STAGES}
        self.latencies: list[float] = []
        self._compiles = 0
        self.compile_counts: dict[str, int] = {}  # XLA compilations inside this mapper, per function
        self.finished = False

    # ---------------------------------------------------------------------------------------- the loop
    @property
    def n(self) -> int:
        return len(self.frames)

    def add_frame(self, image: np.ndarray, name: str | None = None) -> FrameReport:
        """Map one new frame (any dtype, grey or BGR); raises `InputError` for an unusable frame, in which case
        the mapper is left exactly as before."""
        t_start = time.perf_counter()
        c0 = compilations()
        k = self.n
        name = f"frame_{k:06d}" if name is None else str(name)
        img = np.asarray(image)
        if img.ndim < 2 or img.size == 0:
            raise InputError(f"frame {name}: not an image (array of shape {img.shape})")
        size = (int(img.shape[1]), int(img.shape[0]))
        if self.image_size is not None and size != self.image_size:
            raise InputError(f"frame {name}: size {size[0]}x{size[1]} differs from the survey's "
                             f"{self.image_size[0]}x{self.image_size[1]}")
        if self.finished:
            raise InputError("the mapper was finished; start a new one to map more frames")
        tm = {s: 0.0 for s in STAGES}
        t = time.perf_counter()
        ff = self.frontend.features(name, img)  # may raise InputError: nothing has changed yet
        tm["extract"] = time.perf_counter() - t
        self.image_size = size
        if k == 0:
            self._append(ff)
            return self._finish_frame(FrameReport(0, name, "first", 1.0, 0, 0, 0, self.flag, False, 0.0, tm),
                                      t_start, c0)

        # steps 2-3: Switch, Empty; augmentation with generic values. The filter appends frame k in the program
        # of its first update (`_filter_update`): one kernel per frame, and no augmentation program per capacity.
        # Until then frame k is not in the filter, which is what the search around frame k-1 sees anyway.
        switch, empty = 0, 1
        self.events.append({"type": "augment", "frame": k, "mean": self._gen_mean.copy(),
                            "std": self._gen_std.copy()})

        # steps 4-8: match against the previous frame
        t = time.perf_counter()
        res = self._match(k - 1, k, ff)
        tm["match_consecutive"] = time.perf_counter() - t
        obs: list[tuple[int, int, object, str]] = []
        if res.success:
            self._record_match(k - 1, k, "consecutive", res)
            obs.append((k - 1, k, res, "consecutive"))
            overlap = float(res.overlap)
            consecutive = "matched"
        else:
            self._record_failure(k - 1, k, "consecutive")
            t = time.perf_counter()
            # frame k enters the filter here, at the generic values, placed by its virtual link
            self._filter_update([(k - 1, k, _IDENTITY, np.diag(self._virtual_std ** 2))], append=self._gen_mean)
            tm["update"] += time.perf_counter() - t
            self.graph.add_link(k - 1, k, virtual=True)
            self.pairs.append(PairRow(k - 1, k, "virtual", "failed", 0))
            self.counts["virtual_links_added"] += 1
            self.events.append({"type": "update", "frame": k, "i": [k - 1], "j": [k],
                                "z": np.array([[1.0, 0.0, 0.0, 0.0]]),
                                "cov": np.diag(self._virtual_std ** 2)[None], "points_i": [np.zeros((0, 2))],
                                "points_j": [np.zeros((0, 2))], "virtual": [True], "kind": ["virtual"]})
            self.flag += 1
            overlap, switch, empty = 0.0, 1, 0
            consecutive = "failed"

        # step 9: non-consecutive overlapping pairs
        n_cand = n_att = n_loop = 0
        if overlap < self._thr and self._n_subset > 0 and k >= 2:
            t = time.perf_counter()
            sims = self.bank.similarity(self._bank_view(ff.features), self._sim_ratio)
            tm["similarity"] = time.perf_counter() - t
            t = time.perf_counter()
            chosen, n_cand, priors = self._candidates(k, sims, res if res.success else None)
            tm["search"] = time.perf_counter() - t
            t = time.perf_counter()
            second = 0
            for c in chosen:
                r = self._match(c, k, ff)
                if not r.success and c in priors and self.graph.connected(c, k):
                    # within a piece: the filter predicts the pair; match inside the prediction's gates
                    r = self._match(c, k, ff, prior=predict_pair(*priors[c]))
                    self.counts["prior_guided_attempts"] += 1
                    self.counts["prior_guided_matched"] += int(r.success)
                if (not r.success and second < self._max_second and self._degree[c] > 0
                        and not self.graph.connected(c, k)):
                    # the loop path: a second chance, with stronger features, for a pair that would join
                    # two pieces of the map (a bridge across a gap; within a piece the prior above serves).
                    # Not to a frame nothing has matched (blurred, textureless): it is no bridge.
                    second += 1
                    r = self._match(c, k, ff, strong=True)
                    self.counts["second_chance_attempts"] += 1
                    self.counts["second_chance_matched"] += int(r.success)
                n_att += 1
                if r.success:
                    self._record_match(c, k, "loop", r)
                    obs.append((c, k, r, "loop"))
                    n_loop += 1
                    empty = 1
                    if switch == 1:  # a real link for the frame whose consecutive match failed
                        self.flag -= 1
                        switch = 0
                else:
                    self._record_failure(c, k, "loop")
            tm["match_loops"] = time.perf_counter() - t

        # step 11: one stacked update; correction when the real links connect everything
        corrected = False
        if empty == 1 and obs:
            t = time.perf_counter()
            self._stacked_update(k, obs, self._recentre(k, obs, consecutive == "matched"))
            tm["update"] += time.perf_counter() - t
            if self.flag >= 1 and self._correctable(k + 1):
                t = time.perf_counter()
                self._correct(k, final=False)
                tm["correction"] = time.perf_counter() - t
                corrected = True
        self._append(ff)
        report = FrameReport(k, name, consecutive, overlap, n_cand, n_att, n_loop, self.flag, corrected, 0.0, tm)
        return self._finish_frame(report, t_start, c0)

    def _match(self, i: int, k: int, ff: FrameFeatures, strong: bool = False, prior=None):
        """The front-end's match of frame ``i`` (mapped) with the new frame ``k`` (``ff``): ``params = iHk``;
        ``strong``: through the loop path (`CachedFrontEnd.match_strong`); ``prior = (z, P)``: inside the gates of
        that prediction (`CachedFrontEnd.match_prior`)."""
        if (min(i, k), max(i, k)) in self.forbid_pairs:
            return failed_pair("pair forbidden (forbid_pairs)")
        if prior is not None:
            return self.frontend.match_prior(self.frames[i], ff, *prior)
        if strong:
            return self.frontend.match_strong(self.frames[i], ff)
        return self.frontend.match(self.frames[i], ff)

    def _append(self, ff: FrameFeatures) -> None:
        self.frames.append(ff)
        self.names.append(ff.name)
        self._degree += [0] * (len(self.frames) - len(self._degree))
        self.bank.add(self._bank_view(ff.features))

    def _bank_view(self, f):
        return bank_view(f, self._sim_desc)

    def _finish_frame(self, report: FrameReport, t_start: float, c0: int) -> FrameReport:
        for s, v in report.timings.items():
            self.timings[s] += v
        report.latency_s = time.perf_counter() - t_start
        self.latencies.append(report.latency_s)
        self._count_compiles(c0)
        return report

    def _count_compiles(self, c0: int) -> None:
        """Attribute the compilations since ``c0`` (`compilations`) to this mapper, per function."""
        new = compile_log(c0)
        self._compiles += len(new)
        for fun, _ in new:
            self.compile_counts[fun] = self.compile_counts.get(fun, 0) + 1

    def _record_match(self, i: int, j: int, kind: str, r) -> None:
        self.pairs.append(PairRow(i, j, kind, "matched", int(r.inliers)))
        self.graph.add_link(i, j)
        self._degree += [0] * (max(i, j) + 1 - len(self._degree))
        self._degree[i] += 1
        self._degree[j] += 1
        self._links.append((i, j, np.asarray(r.params, np.float64)))
        self.counts["successfully_matched_pairs"] += 1
        self.counts[f"{'consecutive' if kind == 'consecutive' else 'loop'}_matched"] += 1

    def _record_failure(self, i: int, j: int, kind: str) -> None:
        self.pairs.append(PairRow(i, j, kind, "failed", 0))
        self.counts["unsuccessful_attempts"] += 1
        self.counts[f"{'consecutive' if kind == 'consecutive' else 'loop'}_failed"] += 1

    def _candidates(self, k: int, sims: np.ndarray, consecutive) -> tuple[list[int], int, dict]:
        """Frames to attempt with frame k (best first), how many candidates the search produced, and (when the
        spatial gate ran and ``loop.prior_guided``) the arguments of `predict_pair` per candidate."""
        cand = similar_frames(sims, k, self._max_cand, self._min_sim)
        if not cand:
            return [], 0, {}
        # the reference frame for the gate and the ranking: k-1 while frame k is not in the filter yet
        ref = k - 1 if consecutive is not None else k
        gate = self.flag == 0 and consecutive is not None
        if not gate and len(cand) <= self._n_subset:
            return cand, len(cand), {}
        others = np.zeros(self._max_cand, np.int32)  # padded with frame 0 (static M: one program)
        others[: len(cand)] = cand
        w, h = self.image_size
        blocks, mi, d2 = jax.device_get(_search_kernel(self.state, ref, others, self._R_omi, float(w), float(h)))
        mi, d2 = mi[: len(cand)], d2[: len(cand)]
        priors = {}
        if gate and self._prior_guided:
            # the filter's prediction of each pair (c, k) through frame k-1 and the consecutive link
            z, R = np.asarray(consecutive.params, np.float64), 0.5 * (consecutive.cov + consecutive.cov.T)
            priors = {c: (blocks.xi[m], blocks.xk, blocks.Pii[m], blocks.Pik[m], blocks.Pkk, z, R)
                      for m, c in enumerate(cand)}
        if gate:
            ok = self._spatial_gate(k, cand, np.asarray(consecutive.params, np.float64), d2)
            cand, mi = [c for c, o in zip(cand, ok) if o], mi[ok]
        if len(cand) > self._n_subset:
            order = np.argsort(-mi, kind="stable")
            return [cand[o] for o in order[: self._n_subset]], len(cand), priors
        return cand, len(cand), priors

    def _spatial_gate(self, k: int, cand: list[int], z: np.ndarray, d2: np.ndarray) -> np.ndarray:
        """``(len(cand),)`` bool: candidates whose centre may lie within one frame extent of frame k's
        (Mahalanobis gate; ``d2`` the squared distances of the candidates' centres to frame k-1's)."""
        w, h = self.image_size
        means = np.asarray(self.state.mean)
        c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        idx = np.asarray(cand)
        cen = _centres(means[idx], c)
        prev = _centres(means[k - 1 : k], c)[0]
        step = float(np.linalg.norm(_centres(compose_np(means[k - 1], z)[None], c)[0] - prev))
        diag = float(np.hypot(w, h))
        radius = self._radius_frac * diag * 0.5 * (means[idx, 0] + means[k - 1, 0]) + step
        d = np.linalg.norm(cen - prev, axis=1)
        # Mahalanobis distance of the displacement shortened by the radius (it scales linearly along d)
        excess = np.maximum(d - radius, 0.0)
        m = np.sqrt(np.maximum(d2, 0.0))
        return (excess == 0.0) | (excess * m <= np.sqrt(self._chi2) * np.maximum(d, 1e-12))

    def _recentre(self, k: int, obs: list, consecutive: bool) -> np.ndarray | None:
        """Frame k's linearisation point ``x_a (+) z_ak`` for its stacked update: its mean before the update.

        ``a`` is k-1 when the consecutive match succeeded, else the best loop match (frame k is then placed
        only by its virtual link, far off after a jump or in a shuffled survey). The augmentation stays
        generic (the paper); under the generic (or virtual) covariance the prior mean is immaterial, but the
        point the observations are linearised at is not: from here one EKF iteration is as good as the
        iterated update (``filter.iterations``) and costs one pass over the factor less.

        Returns the point when frame k is not in the filter yet (it is appended there by the update), else
        writes it into the filter's mean and returns None.
        """
        a, _, r, _ = obs[0] if consecutive else max(obs, key=lambda o: o[2].inliers)
        mean = np.array(self.state.mean)
        pred = compose_np(mean[a], r.params)
        self.events.append({"type": "recentre", "frame": k, "mean": pred, "from": int(a)})
        if int(self.state.count) <= k:
            return pred
        # numpy + device_put: an eager jax scatter (or jnp.asarray, which stages the array through a
        # per-shape program in this jax) would compile once per capacity
        mean[k] = pred
        self.state = est.FilterState(jax.device_put(mean), self.state.sqrt_cov, self.state.count)
        return None

    def _filter_update(self, rows: list[tuple[int, int, np.ndarray, np.ndarray]],
                       append: np.ndarray | None = None) -> None:
        """One stacked EKF update with ``rows = [(i, j, z (4,), R (4, 4) symmetric), ...]`` padded to K masked rows;
        ``append`` (the new frame's prior mean, with ``filter.generic_std``) appends the frame first.

        Two static sizes: a lone observation (a consecutive or virtual link) costs one memory-bound pass;
        K masked rows cost K times the flops, so K is used only when loop matches join the update. With or
        without ``append`` it is the same program: two compilations per capacity. Inputs are numpy (no eager
        jax op on the host side).
        """
        K = 1 if len(rows) <= 1 else self._K
        rows = rows[:K]  # cannot be longer (K >= 1 + subset_size); guard the static shape anyway
        i = np.zeros(K, np.int32)
        j = np.zeros(K, np.int32)
        z = np.tile(_IDENTITY, (K, 1))
        R = np.tile(np.eye(4), (K, 1, 1))
        mask = np.zeros(K, bool)
        for m, (a, b, zz, RR) in enumerate(rows):
            i[m], j[m], z[m], R[m], mask[m] = a, b, zz, RR, True
        add = None if append is None else (np.asarray(append, np.float64), self._gen_std)
        self.state = est.update(self.state, i, j, z, R, mask, iterations=self._iterations, append=add)
        jax.block_until_ready(self.state.mean)

    def _stacked_update(self, k: int, obs: list, append: np.ndarray | None) -> None:
        obs = obs[: self._K]
        n = len(obs)
        i = [int(o[0]) for o in obs]
        j = [int(o[1]) for o in obs]
        z = np.array([o[2].params for o in obs], np.float64).reshape(n, 4)
        R = np.array([o[2].cov for o in obs], np.float64).reshape(n, 4, 4)
        R = 0.5 * (R + np.swapaxes(R, 1, 2))  # first-order covariances, symmetric up to round-off
        self._filter_update(list(zip(i, j, z, R)), append)
        pixel_std = float(self.cfg["matching"]["pixel_noise_std_proc_px"]) / float(self.frames[0].features.scale)
        self.events.append({"type": "update", "frame": k, "i": i, "j": j, "z": z, "cov": R,
                            "points_i": [o[2].points_i for o in obs],
                            "points_j": [o[2].points_j for o in obs], "virtual": [False] * n,
                            "kind": [o[3] for o in obs], "pixel_std": pixel_std})

    def _correctable(self, n: int) -> bool:
        """Whether every frame that has a real link is reachable from frame 0 through real links alone.

        The paper's "topology connected" test (`LinkGraph.is_connected`), except that frames no real link
        reaches at all (a blurred or textureless frame that nothing could match) do not block it: such a
        frame can never be placed by a correction, and would otherwise stop every correction of the run.
        """
        if self.graph.is_connected(n):
            return True
        comps = self.graph.components(n)
        linked = np.asarray(self._degree[:n]) > 0
        return bool(np.all(comps[linked] == 0))

    def _correct(self, k: int, final: bool) -> None:
        """Correct the trajectory over every real pair; fixed: the first frame of every component.

        Frames outside frame 0's component keep their filter mean; their covariance block is the filter's
        marginal of the component's first frame (held), plus, within a component (final correction of an
        unconnected survey), the corrected covariance relative to that first frame. Virtual links inside a
        component are dropped; those between components stay (they alone place one part against another).
        """
        n = self.n if final else k + 1
        comps = self.graph.components(n)
        fixed = [int(f) for f in np.unique(comps, return_index=True)[1]]
        pairs = np.array([(a, b) for a, b, _ in self._links], np.int64).reshape(-1, 2)
        z = np.array([zz for _, _, zz in self._links], np.float64).reshape(-1, 4)
        init = np.asarray(self.state.mean)[:n]
        c = self.cfg["correction"]
        w, h = self.image_size
        kw = dict(fixed=fixed, solver=c["solver"], max_steps=int(c["max_steps"]), rtol=float(c["rtol"]),
                  atol=float(c["atol"]), corner_noise_px=float(c["corner_noise_px"]))
        held = fixed[1:]
        marg = dict(zip(held, self._filter_marginals(held))) if held else None
        # the factor straight from the solver: no re-factoring of a dense (semi-definite) 4n x 4n matrix
        res = est.correct_trajectory(init, pairs, z, float(w), float(h), sqrt_covariance=True, **kw)
        S = np.asarray(res.sqrt_cov, np.float64)
        if not (np.all(np.isfinite(res.params)) and np.all(np.isfinite(S))):
            return  # keep the filter's estimate rather than a broken correction
        Sh = _hold_sqrt(S, held, marg)
        if Sh is not None:
            self.state = est.set_trajectory(self.state, res.params, sqrt_cov=Sh)
        else:
            self.state = est.set_trajectory(self.state, res.params, _hold_cov(S @ S.T, held, marg))
        virtual = self.graph.virtual_links
        self.graph.remove_virtual_links()
        for a, b in virtual:
            if comps[a] != comps[b]:
                self.graph.add_link(a, b, virtual=True)
        removed = [[a, b] for a, b in virtual if comps[a] == comps[b]]
        self.counts["virtual_links_removed"] += len(removed)
        self.counts["corrections"] += 1
        self.flag = 0
        self.events.append({"type": "correction", "frame": k, "pairs": pairs, "z": z, "fixed": fixed,
                            "final": final, "removed_virtual": removed, "cost": float(res.cost),
                            "initial_cost": float(res.initial_cost), "steps": int(res.steps),
                            "converged": bool(res.converged)})

    def finish(self) -> None:
        """The final correction (paper: once more when the acquisition is complete). Idempotent."""
        if self.finished:
            return
        t = time.perf_counter()
        c0 = compilations()
        if self.n >= 2 and self._links:
            self._correct(self.n - 1, final=True)
        self.timings["correction"] += time.perf_counter() - t
        self._finish_time = time.perf_counter() - t
        self._count_compiles(c0)
        self.finished = True

    # ------------------------------------------------------------------------------------------ queries
    def trajectory(self) -> np.ndarray:
        """``(N, 4)`` ``[s, theta, tx, ty]`` of ``H_i`` (frame i -> mosaic frame = frame 0), ORIGINAL px."""
        return canonical_np(np.asarray(self.state.mean)[: self.n]) if self.n else np.zeros((0, 4))

    def _filter_marginals(self, frames) -> np.ndarray:
        """``(len(frames), 4, 4)`` the filter's marginal blocks of ``frames``, through the search program already
        compiled for this capacity (their rows of the factor, ``similarity_max_candidates`` at a time) rather
        than a separate kernel."""
        frames = np.asarray(frames, np.int32).reshape(-1)
        M = self._max_cand
        out = np.zeros((len(frames), 4, 4))
        w, h = self.image_size or (1, 1)
        for a in range(0, len(frames), M):
            chunk = np.zeros(M, np.int32)
            chunk[: len(frames[a : a + M])] = frames[a : a + M]
            blocks = _search_kernel(self.state, 0, chunk, self._R_omi, float(w), float(h))[0]
            out[a : a + M] = np.asarray(blocks.Pii)[: len(frames[a : a + M])]
        return out

    def marginals(self) -> np.ndarray:
        """``(N, 4, 4)`` marginal covariance of every frame."""
        if not self.n:
            return np.zeros((0, 4, 4))
        marg = self._filter_marginals(np.arange(self.n))
        neg = np.asarray(self.state.mean)[: self.n, 0] < 0  # in the canonical s > 0 form, d s flips sign
        marg[neg, 0, 1:] *= -1.0
        marg[neg, 1:, 0] *= -1.0
        return marg

    def std(self) -> np.ndarray:
        """``(N, 4)`` standard deviations of ``[s, theta, tx, ty]``."""
        return np.sqrt(np.maximum(np.diagonal(self.marginals(), axis1=1, axis2=2), 0.0))

    def covariance(self) -> np.ndarray:
        """``(4N, 4N)`` joint covariance, frame-major."""
        return np.asarray(est.covariance(self.state)) if self.n else np.zeros((0, 0))

    def isolated_frames(self) -> np.ndarray:
        """``(I,)`` frames without any real link (frame 0 too when nothing matched it), in increasing order."""
        if self.n < 2:
            return np.zeros(0, np.int64)
        return np.flatnonzero(np.asarray(self._degree[: self.n]) == 0).astype(np.int64)

    def components(self) -> np.ndarray:
        """``(N,)`` connected-component id of every frame through real links (frame 0's is 0)."""
        return self.graph.components(self.n) if self.n else np.zeros(0, np.int64)

    def unattached(self, comps: np.ndarray | None = None) -> list[dict]:
        """Every piece of the map but frame 0's, with why it is apart: ``{"frames": [first, last], "size",
        "attempts": match attempts between its frames and other pieces (all failed), "why"}``.

        ``why``: ``"isolated frame: nothing matched it"`` (a single frame without real links: blurred,
        textureless), ``"no frame of another piece was a candidate"`` (the visual-similarity search never
        listed one), else ``"every attempt to join another piece failed"``.
        """
        comps = self.components() if comps is None else comps
        if len(comps) == 0 or comps.max() == 0:
            return []
        tried = np.zeros(comps.max() + 1, np.int64)
        for row in self.pairs:
            if row.kind != "virtual" and comps[row.i] != comps[row.j]:
                tried[comps[row.i]] += 1
                tried[comps[row.j]] += 1
        out = []
        for c in range(1, comps.max() + 1):
            members = np.flatnonzero(comps == c)
            if len(members) == 1 and self._degree[int(members[0])] == 0:
                why = "isolated frame: nothing matched it"
            elif tried[c] == 0:
                why = "no frame of another piece was a candidate"
            else:
                why = "every attempt to join another piece failed"
            out.append({"frames": [int(members[0]), int(members[-1])], "size": int(len(members)),
                        "attempts": int(tried[c]), "why": why})
        return out

    def report(self) -> dict:
        """The paper's counts plus timings (s), per-frame latency percentiles (ms) and compilations."""
        comps = self.components()
        sizes = np.bincount(comps).tolist() if len(comps) else []
        fe = self.frontend.cache
        return {
            "frames": self.n,
            **self.counts,
            "virtual_links_open": self.graph.n_virtual,
            # frames no real link reaches (blurred, textureless): placed by their virtual links alone, they are
            # components of their own; their virtual links stay open (never counted as removed)
            "isolated_frames": self.isolated_frames().tolist(),
            "runtime_s": float(sum(self.latencies) + getattr(self, "_finish_time", 0.0)),
            "stage_timings_s": {s: float(v) for s, v in self.timings.items()},
            "latency_ms": percentiles_ms(self.latencies),
            "jit_compilations": int(self._compiles),
            "jit_compilations_by_function": dict(sorted(self.compile_counts.items(), key=lambda kv: -kv[1])),
            "components": len(sizes),
            "component_sizes": sizes,
            "connected": len(sizes) <= 1,
            "unattached": self.unattached(comps),
            "image_size": list(self.image_size) if self.image_size else None,
            "cache": None if fe is None else {"hits": fe.hits, "misses": fe.misses, "dir": str(fe.directory)},
        }

    def result(self) -> MapResult:
        marg = self.marginals()
        std = np.sqrt(np.maximum(np.diagonal(marg, axis1=1, axis2=2), 0.0))
        return MapResult(list(self.names), self.trajectory(), std, marg, self.components(), list(self.pairs),
                         tuple(self.image_size or (0, 0)), self.report())

    # ------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Everything needed to continue exactly where the mapper is (numpy / Python values, picklable).

        A snapshot: nothing in it is shared with objects the mapper mutates later, so it may be pickled in
        another thread while mapping goes on (`gapmap._run` writes checkpoints in the background).
        """
        n = self.n
        st = self.state
        return {
            "version": 1, "n": n, "capacity": int(st.capacity), "count": int(st.count),
            "mean": np.asarray(st.mean)[: max(n, 1)].copy(),
            "sqrt_cov": np.asarray(st.sqrt_cov)[: 4 * max(n, 1), : 4 * max(n, 1)].copy(),
            "frames": list(self.frames), "degree": list(self._degree), "image_size": self.image_size, "links": list(self._links),
            "graph": copy.deepcopy(self.graph), "pairs": list(self.pairs), "events": list(self.events), "flag": self.flag,
            "counts": dict(self.counts), "timings": dict(self.timings), "latencies": list(self.latencies),
            "compiles": self._compiles, "compile_counts": dict(self.compile_counts), "finished": self.finished,
            "finish_time": getattr(self, "_finish_time", 0.0),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore `state_dict` output (unused filter slots are zero by construction, so this is exact)."""
        self._reset()
        C, n = int(d["capacity"]), int(d["n"])
        mean = np.zeros((C, 4))
        S = np.zeros((4 * C, 4 * C))
        m = d["mean"].shape[0]
        mean[:m] = d["mean"]
        S[: 4 * m, : 4 * m] = d["sqrt_cov"]
        self.state = est.FilterState(jax.device_put(mean), jax.device_put(S),
                                     jax.device_put(np.asarray(int(d["count"]), np.int32)))
        for ff in d["frames"]:
            self._append(ff)
        self._degree = list(d["degree"])  # _append's zeros replaced by the saved link counts
        assert len(self.frames) == n
        self.image_size = d["image_size"]
        self._links = list(d["links"])
        self.graph = d["graph"]
        self.pairs = list(d["pairs"])
        self.events = list(d["events"])
        self.flag = int(d["flag"])
        self.counts = {**self.counts, **d["counts"]}  # a checkpoint from before a counter existed: it starts at 0
        self.timings = dict(d["timings"])
        self.latencies = list(d["latencies"])
        self._compiles = int(d["compiles"])
        self.compile_counts = dict(d.get("compile_counts", {}))
        self.finished = bool(d["finished"])
        self._finish_time = float(d.get("finish_time", 0.0))
