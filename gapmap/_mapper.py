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
   (ratio-test counts, `features.make_similarity_index`: exhaustive, or an inverted file past
   ``search.index_exhaustive_below`` frames) reaches ``similarity_min_matches`` (the best
   ``similarity_max_candidates``); when Flag == 0 they must also pass the spatial gate (Mahalanobis distance
   between frame centres, `estimator.spatial_gate`). More than ``subset_size`` are ranked by observation
   mutual information with one shared R (``omi_R_std``) and the top ``subset_size`` are matched. A candidate
   the fast front-end fails on is tried again (issue 11): within frame k's piece, inside the gates of the
   filter's prediction of the pair (``loop.prior_guided``, `features.match_pair_prior`); across pieces, with the
   loop path's stronger features (``loop.second_chance``, at most ``loop.max_second_chances`` a frame). Any
   success: Empty = 1 and, if Switch == 1, Flag -= 1 (once for the frame).
   The second chance runs off the frame's critical path (``loop.defer_frames`` = m > 0, `gapmap._bridges`): in
   a worker thread, integrated when frame k+m arrives (after its features, before its augmentation): if it still
   joins two pieces, the piece not holding frame 0 (frame k's, else the mapped frame's) first moves rigidly to
   where the link puts it (the recentre below, for a piece), then a single-row update; Switch as if inline. Frames of frame k's piece that come meanwhile keep
   their visual similarity and search for loops only then (`_late_loop_steps`), as they would have after an
   inline bridge. Deterministic: the schedule never depends on the worker's speed.
4. If Empty == 1: frame k's mean is set to its linearisation point ``x_a (+) z_ak`` (a = k-1 when the
   consecutive match succeeded, else its best loop match; event ``"recentre"``), then ONE stacked EKF update
   with every successful observation of the frame, each with its first-order covariance (`PairResult.cov`),
   ``filter.iterations`` passes (1: from the recentred point the iterated update gains nothing). Then if Flag >= 1 and the real links connect every frame
   (`LinkGraph.is_connected`; frames that no real link reaches at all, e.g. a blurred frame nothing matched,
   do not block it, see `_correctable`): correct the trajectory (`correct_trajectory` over every real pair,
   frame 0 fixed, such isolated frames held), put it into the filter (`set_trajectory`), drop the virtual
   links inside frame 0's component, Flag = 0. When every open virtual link touches such an isolated frame
   (``correction.skip_isolated``, default), they move no linked frame: Flag = 0 without a correction.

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
host-side arrays go to the device by ``jax.device_put`` (`estimator.DenseEKF`). Per filter capacity that is 3 programs (two update sizes, the search), plus the
correction's per-pair kernel once per pair capacity; `compile_log` names every compilation
(``report()["jit_compilations_by_function"]``).

Event log (``mapper.events``, what `gapmap tune` replays): typed events in order, `gapmap._events` (``Init``,
``Augment``, ``Recentre``, ``Update`` with its `estimator.Observations` and correspondences, ``Correction``).
``Correction.removed_virtual`` lists the virtual links inside a component; those that touch a frame no real link
reaches (``report()["isolated_frames"]``) stay open, as they alone place it.

The estimator is a back-end (`estimator.Backend`, ``filter.backend``): the mapper only appends, updates, asks
for the covariance blocks of candidate pairs and for corrections; `estimator.DenseEKF` is the paper's.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from typing import NamedTuple

import numba
import numpy as np

from . import estimator as est
from ._bridges import BridgeWorker, PendingBridge
from ._cache import CachedFrontEnd, FrameFeatures, MatchCache
from ._compile_log import compilations, compile_log
from ._config import Config
from ._errors import ConfigError, InputError
from ._events import Augment, Correction, Init, Recentre, Update
from ._records import FrameReport, MapResult, PairRow, percentiles_ms
from .estimator import Observations
from .features import make_similarity_index, predict_pair
from .features._types import failed_pair
from .geometry import host

STAGES = ("extract", "match_consecutive", "similarity", "search", "match_loops", "update", "correction")
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def _vec(cfg: Config, section: str, key: str) -> np.ndarray:
    v = np.asarray(cfg[section][key], np.float64)
    if v.shape != (4,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"{section}.{key} must be 4 finite numbers, got {cfg[section][key]!r}")
    return v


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


class _Link(NamedTuple):
    """A real link: ``z = params(iHj)`` and its noise covariance ``R`` as the estimator used it."""

    i: int
    j: int
    z: np.ndarray
    R: np.ndarray


class _Observed(NamedTuple):
    """A successful match of frame k this frame: the pair, the front-end's result, its kind."""

    i: int
    j: int
    pair: object      # features.PairResult
    kind: str         # "consecutive" | "loop"


class _Waiting(NamedTuple):
    """A frame whose loop search waits for a bridge of its piece (`OnlineMapper._loop_step`): its visual
    similarity ``sims`` and its consecutive match (a `features.PairResult`)."""

    frame: int
    sims: np.ndarray
    consecutive: object


def piece_frames(piece: dict, most: int = 8) -> str:
    """The frames of an `OnlineMapper.unattached` piece in words: ``"29-31"`` for a run of frames, else the
    frames themselves (``"29, 31"``; the first ``most`` then ``", ..."``): ``first-last`` alone would read as a
    run where the piece skips frames (a report of 29 and 31 was read as 29-31 with frame 30 apart)."""
    a, b = piece["frames"]
    members = piece.get("members")
    if members is None or len(members) == b - a + 1:
        return f"{a}-{b}" if a != b else f"{a}"
    return ", ".join(str(k) for k in members[:most]) + (", ..." if len(members) > most else "")


class OnlineMapper:
    """The paper's online mapper. ``cache``: a `MatchCache` (or a directory) for front-end results.

    ``seed`` seeds MSAC per pair (deterministic: reruns and resumes give the same result).
    ``forbid_pairs``: frame-index pairs ``(i, j)`` (either order, indices in the order frames are fed) whose
    match attempts fail without being tried, as if the images did not match (the paper's Table 2 removes
    consecutive links this way); a forbidden consecutive pair gets a virtual link like any failure.
    ``expected_frames``: the survey's length when known, for ``filter.backend = "auto"``.
    """

    def __init__(self, cfg: Config, cache: MatchCache | str | None = None, seed: int = 0,
                 forbid_pairs=(), expected_frames: int | None = None):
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
        # the real observations' noise R = D C D (C: the front-end's first-order covariance): what the replay tunes
        self._obs_scale = _vec(cfg, "tune", "observation_scale") if "tune" in cfg else np.ones(4)
        if np.any(self._obs_scale <= 0):
            raise ConfigError("tune.observation_scale must be positive")
        self._K = max(int(f["max_observations_per_frame"]), self._n_subset + 1)
        self._iterations = int(f["iterations"])
        if self._iterations < 1:
            raise ConfigError(f"filter.iterations must be at least 1, got {f['iterations']!r}")
        self.backend_name = est.choose_backend(f, expected_frames)
        self.frontend = CachedFrontEnd(cfg, cache, seed=seed)
        lp = cfg.get("loop", {})
        self._max_second = int(lp.get("max_second_chances", 0)) if lp.get("second_chance", False) else 0
        self._defer = int(lp.get("defer_frames", 0))  # 0: second chances inline (gapmap._bridges)
        if self._defer < 0:
            raise ConfigError(f"loop.defer_frames must be >= 0, got {lp['defer_frames']!r}")
        self._worker = BridgeWorker()
        self._prior_guided = bool(lp.get("prior_guided", False))
        self._skip_isolated = bool(cfg.get("correction", {}).get("skip_isolated", False))
        self._refresh_frames = int(cfg.get("correction", {}).get("refresh_frames", 0))
        self._last_correction = 0
        self.seed = int(seed)
        self.forbid_pairs: frozenset[tuple[int, int]] = frozenset(
            (min(int(a), int(b)), max(int(a), int(b))) for a, b in forbid_pairs)
        self._capacity0 = max(int(f["initial_capacity"]), 2)
        self._reset()

    def _reset(self) -> None:
        self._worker.close()
        self._pending: list[PendingBridge] = []  # second chances in the worker, integrated at their due frame
        self._waiting: dict[tuple[int, int], list[_Waiting]] = {}  # bridge -> frames whose search awaits it
        self.estimator: est.Backend = est.make_backend(
            self.backend_name, self.cfg["filter"], capacity=self._capacity0, generic_std=self._gen_std,
            iterations=self._iterations, max_rows=self._K, search_rows=self._max_cand)
        self.graph = est.LinkGraph()
        self.bank = make_similarity_index(self.cfg, self._capacity0)  # exhaustive, or an index for long surveys
        self.frames: list[FrameFeatures] = []
        self.names: list[str] = []
        self.image_size: tuple[int, int] | None = None
        self._links: list[_Link] = []                          # real links, in the order they were made
        self._degree: list[int] = []                           # real links per frame
        self.pairs: list[PairRow] = []
        self.events: list = [Init(0, self._capacity0)]
        self.flag = 0
        self.counts = dict(successfully_matched_pairs=0, unsuccessful_attempts=0, virtual_links_added=0,
                           virtual_links_removed=0, corrections=0, consecutive_matched=0, consecutive_failed=0,
                           loop_matched=0, loop_failed=0, second_chance_attempts=0, second_chance_matched=0,
                           prior_guided_attempts=0, prior_guided_matched=0, corrections_skipped_isolated=0)
        self.timings = {s: 0.0 for s in STAGES}
        self.latencies: list[float] = []
        self.bridge_waits: list[float] = []  # s the mapper waited for the bridge worker, per integrated bridge
        self._compiles = 0
        self.compile_counts: dict[str, int] = {}  # XLA compilations inside this mapper, per function
        self.finished = False
        self._finish_time = 0.0

    # ---------------------------------------------------------------------------------------- the loop
    @property
    def n(self) -> int:
        return len(self.frames)

    def add_frame(self, image: np.ndarray, name: str | None = None) -> FrameReport:
        """Map one new frame (any dtype, grey or BGR); raises `InputError` for an unusable frame, in which case
        the mapper is left exactly as before."""
        threads = numba.get_num_threads()
        if self._worker.busy():  # the bridge worker holds a core: a kernel on every core would wait for it
            numba.set_num_threads(max(threads - 1, 1))  # this thread's parallel kernels only (thread-local)
        try:
            return self._add_frame(image, name)
        finally:
            numba.set_num_threads(threads)

    def _add_frame(self, image: np.ndarray, name: str | None) -> FrameReport:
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
        bridged = self._integrate_pending(tm, due=k)
        if k == 0:
            self._append(ff)
            return self._finish_frame(FrameReport(0, name, "first", 1.0, 0, 0, 0, self.flag, False, 0.0, tm),
                                      t_start, c0)
        # the augmentation with generic values: the estimator appends frame k with its first update (one
        # program per frame); until then frame k is not in it, which is what the search around k-1 sees anyway
        self.events.append(Augment(k, self._gen_mean.copy(), self._gen_std.copy()))
        consecutive, overlap = self._consecutive_step(k, ff, tm)
        loops, n_cand, n_att, asked = [], 0, 0, []
        if overlap < self._thr and self._n_subset > 0 and k >= 2:
            loops, n_cand, n_att, asked = self._loop_step(k, ff, consecutive, tm)
        if consecutive is None and loops:
            self.flag -= 1  # the frame whose consecutive match failed has a real link after all (Switch)
        obs = ([_Observed(k - 1, k, consecutive, "consecutive")] if consecutive is not None else []) + loops
        corrected = self._integrate_step(k, obs, consecutive is not None, tm)
        self._append(ff)
        for c in asked:  # after this frame's own correction, if any (it resets Flag: see PendingBridge)
            self._pending.append(PendingBridge(c, k, k + self._defer, consecutive is None and not loops,
                                               self.counts["corrections"]))
        report = FrameReport(k, name, "matched" if consecutive is not None else "failed", overlap, n_cand,
                             n_att, len(loops), self.flag, corrected or bridged, 0.0, tm)
        return self._finish_frame(report, t_start, c0)

    def _consecutive_step(self, k: int, ff: FrameFeatures, tm: dict):
        """Steps 4-8: match (k-1, k). Returns ``(PairResult or None, overlap)``; a failure places frame k by a
        virtual link at once (it enters the estimator there, at the generic values) and raises Flag."""
        t = time.perf_counter()
        res = self._match(k - 1, k, ff)
        tm["match_consecutive"] += time.perf_counter() - t
        if res.success:
            self._record_match(k - 1, k, "consecutive", res)
            return res, float(res.overlap)
        self._record_failure(k - 1, k, "consecutive")
        t = time.perf_counter()
        virtual = Observations.of([k - 1], [k], _IDENTITY[None], np.diag(self._virtual_std ** 2)[None])
        self.estimator.update(virtual, append=self._gen_mean)
        tm["update"] += time.perf_counter() - t
        self.graph.add_link(k - 1, k, virtual=True)
        self.pairs.append(PairRow(k - 1, k, "virtual", "failed", 0))
        self.counts["virtual_links_added"] += 1
        self.events.append(Update(k, virtual, ["virtual"], [np.zeros((0, 2))], [np.zeros((0, 2))]))
        self.flag += 1
        return None, 0.0

    def _loop_step(self, k: int, ff: FrameFeatures, consecutive,
                   tm: dict) -> tuple[list[_Observed], int, int, list[int]]:
        """Step 9: the non-consecutive overlapping pairs. Returns the successful matches, how many candidates
        the search produced, how many were attempted (<= subset_size) and the candidates whose second chance
        was handed to the worker (``loop.defer_frames``; their outcome is integrated later).

        While a bridge of frame k's own piece is in flight (a jump's first frame asked it; frame k is linked to
        that frame), the search waits for its outcome: the pieces, Flag and so the spatial gate and the
        prior-guided matches depend on it. Frame k's visual similarity (which does not) is kept, the rest runs
        when the bridge is integrated (`_late_loop_steps`), as it would have run had the bridge been inline."""
        t = time.perf_counter()
        sims = self.bank.similarity(self._bank_view(ff.features), self._sim_ratio)
        tm["similarity"] += time.perf_counter() - t
        held = self._bridge_of_piece(k)
        if held is not None:
            self._waiting.setdefault((held.i, held.k), []).append(_Waiting(k, np.asarray(sims), consecutive))
            return [], 0, 0, []
        return self._search_and_match(k, ff, sims, consecutive, tm)

    def _bridge_of_piece(self, k: int) -> PendingBridge | None:
        """A bridge in flight asked by a frame of frame k's piece (real links), or None."""
        return next((p for p in self._pending if self.graph.connected(p.k, k)), None)

    def _search_and_match(self, k: int, ff: FrameFeatures, sims: np.ndarray, consecutive,
                          tm: dict) -> tuple[list[_Observed], int, int, list[int]]:
        """The candidates of frame k (`_candidates`) and their matches: the fast path, then within a piece the
        prior-guided match, across pieces the loop path's second chance (inline, or asked of the worker unless
        a bridge of the piece is in flight: a late search, `_late_loop_steps`, then records the failure)."""
        t = time.perf_counter()
        chosen, n_cand, priors = self._candidates(k, sims, consecutive)
        tm["search"] += time.perf_counter() - t
        t = time.perf_counter()
        loops, second, asked = [], 0, []
        for c in chosen:
            r = self._match(c, k, ff)
            if not r.success and c in priors and self.graph.connected(c, k):
                # within a piece: the filter predicts the pair; match inside the prediction's gates
                r = self._match(c, k, ff, prior=predict_pair(*priors[c]))
                self.counts["prior_guided_attempts"] += 1
                self.counts["prior_guided_matched"] += int(r.success)
            if (not r.success and second < self._max_second and self._degree[c] > 0
                    and not self.graph.connected(c, k)):
                # the loop path: a second chance, with stronger features, for a pair that would join two
                # pieces of the map (a bridge across a gap; within a piece the prior above serves).
                # Not to a frame nothing has matched (blurred, textureless): it is no bridge.
                if not self._defer:
                    second += 1
                    r = self._match(c, k, ff, strong=True)
                    self.counts["second_chance_attempts"] += 1
                    self.counts["second_chance_matched"] += int(r.success)
                elif (c, k) not in self.forbid_pairs and self._bridge_of_piece(k) is None:
                    second += 1  # off the critical path (gapmap._bridges)
                    self._worker.submit((c, k), self.frontend.match_strong, self.frames[c], ff)
                    self.counts["second_chance_attempts"] += 1
                    asked.append(c)
                    continue  # its outcome is recorded when it is integrated
            if r.success:
                self._record_match(c, k, "loop", r)
                loops.append(_Observed(c, k, r, "loop"))
            else:
                self._record_failure(c, k, "loop")
        tm["match_loops"] += time.perf_counter() - t
        return loops, n_cand, len(chosen), asked

    def _integrate_step(self, k: int, obs: list[_Observed], consecutive: bool, tm: dict) -> bool:
        """Step 11: one stacked update with every successful observation of frame k (recentred first), then the
        correction when virtual links are open and the real links connect everything. Returns whether it
        corrected."""
        if not obs:
            return False
        t = time.perf_counter()
        self._stacked_update(k, obs, self._recentre(k, obs, consecutive))
        tm["update"] += time.perf_counter() - t
        return self._maybe_correct(k, tm)

    def _maybe_correct(self, k: int, tm: dict) -> bool:
        """The correction after an update of the first k+1 frames, when virtual links are open and the real links
        connect everything (`_correctable`). Returns whether it corrected."""
        if self.flag >= 1 and self._correctable(k + 1):
            if (self._skip_isolated and self._open_virtual_isolated()
                    and k - self._last_correction < self._refresh_frames):
                self.flag = 0  # nothing to correct: the open virtual links only place frames no real link reaches
                self.counts["corrections_skipped_isolated"] += 1
                return False
            t = time.perf_counter()
            self._correct(k, final=False)
            tm["correction"] += time.perf_counter() - t
            return True
        return False

    # ------------------------------------------------------------------------------ deferred bridges
    def _integrate_pending(self, tm: dict, due: int | None) -> bool:
        """Integrate the second chances due when frame ``due`` arrives (every pending one when None: the end of
        the survey). Each success is a loop link of its frame k: if it still joins two pieces, the piece not
        holding frame 0 first moves rigidly to where the link puts it (`_move_piece`), then one single-row update.
        Then the correction check, the searches that waited for it (`_late_loop_steps`) and the check again, as
        inline. Returns whether a correction ran."""
        now = [p for p in self._pending if due is None or p.due <= due]
        if not now:
            return False
        self._pending = [p for p in self._pending if p not in now]
        corrected = False
        for p in now:
            t = time.perf_counter()
            r = self._worker.result((p.i, p.k), self.frontend.match_strong, self.frames[p.i], self.frames[p.k])
            self.bridge_waits.append(time.perf_counter() - t)
            tm["match_loops"] += self.bridge_waits[-1]  # the wait for the worker, if any
            self.counts["second_chance_matched"] += int(r.success)
            if r.success:
                t = time.perf_counter()
                moved = self._move_piece(p.i, p.k, np.asarray(r.params, np.float64))
                self._record_match(p.i, p.k, "loop", r)
                self._stacked_update(self.n, [_Observed(p.i, p.k, r, "loop")], None)  # as frame n: before it comes
                tm["update"] += time.perf_counter() - t
                if p.switch and moved and self.counts["corrections"] == p.corrections:
                    self.flag = max(self.flag - 1, 0)  # frame k's virtual link resolved, as inline (Switch)
            else:
                self._record_failure(p.i, p.k, "loop")
            # as inline: the bridge's own correction check (or Flag's reset, correction.skip_isolated) comes before
            # the later frames search (their spatial gate needs Flag == 0), and each of them checks after its matches
            corrected |= self._maybe_correct(self.n - 1, tm)
            waiting = self._waiting.pop((p.i, p.k), [])
            if waiting:
                self._late_loop_steps(waiting, tm)
                corrected |= self._maybe_correct(self.n - 1, tm)
        return corrected

    def _late_loop_steps(self, waiting: list[_Waiting], tm: dict) -> None:
        """The searches of the frames that waited for a bridge of their piece (`_loop_step`), in their order, now
        that its outcome is known: candidates from their kept similarity, matches (`_search_and_match`), and one
        update of every match (frames already placed by their consecutive links: no recentre)."""
        found = []
        for w in waiting:
            loops, _, _, asked = self._search_and_match(w.frame, self.frames[w.frame], w.sims, w.consecutive, tm)
            found += loops
            for c in asked:  # the bridge failed and this frame asks its own (due defer_frames from now)
                self._pending.append(PendingBridge(c, w.frame, self.n + self._defer, False, self.counts["corrections"]))
        t = time.perf_counter()
        for a in range(0, len(found), self._K):
            self._stacked_update(self.n, found[a: a + self._K], None)
        tm["update"] += time.perf_counter() - t

    def _move_piece(self, i: int, k: int, z: np.ndarray) -> bool:
        """Before the bridge ``(i, k)`` (``z = iHk``) is integrated: move the piece that does not hold frame 0
        (frame k's, else frame i's) rigidly so that the link holds at its mean (frame k at ``x_i (+) z``, or frame i
        at ``x_k (+) z^-1``), the point it is linearised at (`_recentre` moves a new frame alone). Valid because only
        virtual links (identity, ``virtual_std``) place that piece against the rest: its prior mean is immaterial,
        its internal relative poses are kept exactly. The frames moved are the run ``first..last`` of the piece's
        frames, the ones between that no real link reaches (a blurred frame, placed by its virtual links alone) going
        with them (what a replay can name, event ``Recentre`` with ``piece``); when a frame of another piece lies in
        between, nothing moves: the link is an ordinary update and the correction that follows places the piece."""
        if self.graph.connected(i, k):
            return False
        moving, anchor, z_am = (k, i, z) if not self.graph.connected(0, k) else (i, k, host.inverse(z))
        if self.graph.connected(0, moving):
            return False
        comps = self.graph.components(self.n)
        piece = np.flatnonzero(comps == comps[moving])
        first, last = int(piece[0]), int(piece[-1])
        span = comps[first: last + 1]
        if not np.all((span == comps[moving]) | (np.asarray(self._degree[first: last + 1]) == 0)):
            return False
        means = self.estimator.means()
        target = host.compose(means[anchor], z_am)
        shift = host.compose(target, host.inverse(means[moving]))
        for f in range(first, last + 1):
            self.estimator.set_mean(f, target if f == moving else host.compose(shift, means[f]))
        self.events.append(Recentre(moving, target, int(anchor), (first, last)))
        return True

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

    def _noise(self, r) -> np.ndarray:
        """``(4, 4)`` the noise of a real observation as the estimator uses it: ``D C D`` of the front-end's
        first-order covariance ``C`` (symmetric up to round-off, symmetrised), ``D = diag(observation_scale)``."""
        C = np.asarray(r.cov, np.float64)
        d = self._obs_scale
        return 0.5 * (C + C.T) * d[:, None] * d[None, :]

    def _record_match(self, i: int, j: int, kind: str, r) -> None:
        self.pairs.append(PairRow(i, j, kind, "matched", int(r.inliers)))
        self.graph.add_link(i, j)
        self._degree += [0] * (max(i, j) + 1 - len(self._degree))
        self._degree[i] += 1
        self._degree[j] += 1
        self._links.append(_Link(i, j, np.asarray(r.params, np.float64), self._noise(r)))
        self.counts["successfully_matched_pairs"] += 1
        self.counts[f"{'consecutive' if kind == 'consecutive' else 'loop'}_matched"] += 1

    def _record_failure(self, i: int, j: int, kind: str) -> None:
        self.pairs.append(PairRow(i, j, kind, "failed", 0))
        self.counts["unsuccessful_attempts"] += 1
        self.counts[f"{'consecutive' if kind == 'consecutive' else 'loop'}_failed"] += 1

    # ------------------------------------------------------------------------------------ the search
    def _candidates(self, k: int, sims: np.ndarray, consecutive) -> tuple[list[int], int, dict]:
        """Frames to attempt with frame k (best first), how many candidates the search produced, and (when the
        spatial gate ran and ``loop.prior_guided``) the arguments of `predict_pair` per candidate."""
        cand = similar_frames(sims, k, self._max_cand, self._min_sim)
        if not cand:
            return [], 0, {}
        # the reference frame for the gate and the ranking: k-1 while frame k is not in the estimator yet
        ref = k - 1 if consecutive is not None else k
        gate = self.flag == 0 and consecutive is not None
        if not gate and len(cand) <= self._n_subset:
            return cand, len(cand), {}
        w, h = self.image_size
        sr = self.estimator.search(ref, cand, self._R_omi, float(w), float(h))
        mi = sr.mi
        priors = {}
        if gate and self._prior_guided:
            # the filter's prediction of each pair (c, k) through frame k-1 and the consecutive link
            z, R = np.asarray(consecutive.params, np.float64), 0.5 * (consecutive.cov + consecutive.cov.T)
            priors = {c: (sr.xi[m], sr.xk, sr.Pii[m], sr.Pik[m], sr.Pkk, z, R) for m, c in enumerate(cand)}
        if gate:
            ok = est.spatial_gate(sr.xi, sr.xk, np.asarray(consecutive.params, np.float64), sr.d2, float(w),
                                  float(h), self._radius_frac, self._chi2)
            cand, mi = [c for c, o in zip(cand, ok) if o], mi[ok]
        if len(cand) > self._n_subset:
            order = np.argsort(-mi, kind="stable")
            return [cand[o] for o in order[: self._n_subset]], len(cand), priors
        return cand, len(cand), priors

    # -------------------------------------------------------------------------------------- integrate
    def _recentre(self, k: int, obs: list[_Observed], consecutive: bool) -> np.ndarray | None:
        """Frame k's linearisation point ``x_a (+) z_ak`` for its stacked update: its mean before the update.

        ``a`` is k-1 when the consecutive match succeeded, else the best loop match (frame k is then placed
        only by its virtual link, far off after a jump or in a shuffled survey). The augmentation stays
        generic (the paper); under the generic (or virtual) covariance the prior mean is immaterial, but the
        point the observations are linearised at is not: from here one EKF iteration is as good as the
        iterated update (``filter.iterations``) and costs one pass over the factor less.

        Returns the point when frame k is not in the estimator yet (it is appended by the update), else moves
        frame k there and returns None.
        """
        o = obs[0] if consecutive else max(obs, key=lambda o: o.pair.inliers)
        means = self.estimator.means()
        pred = host.compose(means[o.i], o.pair.params)
        self.events.append(Recentre(k, pred, int(o.i)))
        if self.estimator.count <= k:
            return pred
        self.estimator.set_mean(k, pred)
        return None

    def _stacked_update(self, k: int, obs: list[_Observed], append: np.ndarray | None) -> None:
        obs = obs[: self._K]  # cannot be longer (K >= 1 + subset_size); guard the static shape anyway
        batch = Observations.of([o.i for o in obs], [o.j for o in obs], [o.pair.params for o in obs],
                                [self._noise(o.pair) for o in obs])
        self.estimator.update(batch, append=append)
        pixel_std = float(self.cfg["matching"]["pixel_noise_std_proc_px"]) / float(self.frames[0].features.scale)
        self.events.append(Update(k, batch, [o.kind for o in obs], [o.pair.points_i for o in obs],
                                  [o.pair.points_j for o in obs], pixel_std, self._obs_scale.copy()))

    def _open_virtual_isolated(self) -> bool:
        """Whether every open virtual link has an end that no real link reaches (a blurred or textureless frame
        between two frames that other links place): such links distort no linked frame, a correction would
        leave the linked frames where the filter has them (``correction.skip_isolated``)."""
        return all(self._degree[a] == 0 or self._degree[b] == 0 for a, b in self.graph.virtual_links)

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

        Frames outside frame 0's component keep their estimate relative to their component's first frame, which
        keeps its place and uncertainty (`estimator.DenseEKF.correct`). Virtual links inside a component are
        dropped; those between components stay (they alone place one part against another).
        """
        n = self.n if final else k + 1
        comps = self.graph.components(n)
        fixed = [int(f) for f in np.unique(comps, return_index=True)[1]]
        pairs = np.array([(ln.i, ln.j) for ln in self._links], np.int64).reshape(-1, 2)
        z = np.array([ln.z for ln in self._links], np.float64).reshape(-1, 4)
        pair_cov = np.array([ln.R for ln in self._links], np.float64).reshape(-1, 4, 4)
        virtual = self.graph.virtual_links
        removed = [[a, b] for a, b in virtual if comps[a] == comps[b]]
        w, h = self.image_size
        problem = est.CorrectionProblem(n, pairs, z, pair_cov, fixed, removed, float(w), float(h),
                                        est.correction_options(self.cfg))
        out = self.estimator.correct(problem)
        if out is None:
            return  # the estimator kept its estimate rather than a broken correction
        if final and not self.estimator.exact_correction:
            # a bounded correction online; the paper's over every pair once the survey is complete (its means;
            # the marginals stay the estimator's: a dense 4n x 4n covariance is what long surveys cannot hold)
            full = est.correct_trajectory(self.estimator.means()[:n], pairs, z, float(w), float(h), fixed=fixed,
                                          pair_cov=pair_cov, covariance=False, **problem.options)
            if np.all(np.isfinite(full.params)):
                self.estimator.set_trajectory(full.params)
                out = est.CorrectionOutcome(float(full.cost), out.initial_cost, out.steps + int(full.steps),
                                            bool(full.converged))
        self.graph.remove_virtual_links()
        for a, b in virtual:
            if comps[a] != comps[b]:
                self.graph.add_link(a, b, virtual=True)
        self.counts["virtual_links_removed"] += len(removed)
        self.counts["corrections"] += 1
        self._last_correction = k
        self.flag = 0
        self.events.append(Correction(k, pairs, z, pair_cov, fixed, final, removed, out.cost, out.initial_cost,
                                      out.steps, out.converged))

    def finish(self) -> None:
        """The final correction (paper: once more when the acquisition is complete). Idempotent."""
        if self.finished:
            return
        t0 = time.perf_counter()
        c0 = compilations()
        tm = {s: 0.0 for s in STAGES}
        while self._pending:  # a late search may ask once more (its bridge failed): integrated here too
            self._integrate_pending(tm, due=None)
        self._worker.close()
        for s, v in tm.items():
            self.timings[s] += v
        t = time.perf_counter()
        if self.n >= 2 and self._links:
            self._correct(self.n - 1, final=True)
        self.timings["correction"] += time.perf_counter() - t
        self._finish_time = time.perf_counter() - t0
        self._count_compiles(c0)
        self.finished = True

    # ------------------------------------------------------------------------------------------ queries
    def trajectory(self) -> np.ndarray:
        """``(N, 4)`` ``[s, theta, tx, ty]`` of ``H_i`` (frame i -> mosaic frame = frame 0), ORIGINAL px."""
        return host.canonical(self.estimator.means()[: self.n]) if self.n else np.zeros((0, 4))

    def marginals(self) -> np.ndarray:
        """``(N, 4, 4)`` marginal covariance of every frame (of the canonical ``s > 0`` form)."""
        if not self.n:
            return np.zeros((0, 4, 4))
        marg = self.estimator.marginals(np.arange(self.n))
        neg = self.estimator.means()[: self.n, 0] < 0  # in the canonical s > 0 form, d s flips sign
        marg[neg, 0, 1:] *= -1.0
        marg[neg, 1:, 0] *= -1.0
        return marg

    def std(self) -> np.ndarray:
        """``(N, 4)`` standard deviations of ``[s, theta, tx, ty]``."""
        return np.sqrt(np.maximum(np.diagonal(self.marginals(), axis1=1, axis2=2), 0.0))

    def covariance(self) -> np.ndarray:
        """``(4N, 4N)`` joint covariance, frame-major."""
        return self.estimator.covariance()[: 4 * self.n, : 4 * self.n] if self.n else np.zeros((0, 0))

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
        "members": every frame of it (a piece need not be a run: frames 29 and 31 without 30), "attempts": match
        attempts between its frames and other pieces (all failed), "why"}``; `piece_frames` says which frames.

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
                        "members": members.tolist(), "attempts": int(tried[c]), "why": why})
        return out

    def report(self) -> dict:
        """The paper's counts plus timings (s), per-frame latency percentiles (ms) and compilations."""
        comps = self.components()
        sizes = np.bincount(comps).tolist() if len(comps) else []
        fe = self.frontend.cache
        return {
            "frames": self.n,
            "backend": self.backend_name,
            **self.counts,
            "virtual_links_open": self.graph.n_virtual,
            # frames no real link reaches (blurred, textureless): placed by their virtual links alone, they are
            # components of their own; their virtual links stay open (never counted as removed)
            "isolated_frames": self.isolated_frames().tolist(),
            "runtime_s": float(sum(self.latencies) + self._finish_time),
            "stage_timings_s": {s: float(v) for s, v in self.timings.items()},
            "latency_ms": percentiles_ms(self.latencies),
            # the waits for the bridge worker at the due frames (loop.defer_frames): all near 0 when it keeps up
            "bridge_wait_ms": percentiles_ms(self.bridge_waits),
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
        return {
            "version": 2, "n": self.n, "backend": self.backend_name, "estimator": self.estimator.state_dict(),
            "frames": list(self.frames), "degree": list(self._degree), "image_size": self.image_size,
            "links": list(self._links), "graph": copy.deepcopy(self.graph), "pairs": list(self.pairs),
            "events": list(self.events), "flag": self.flag, "counts": dict(self.counts),
            "timings": dict(self.timings), "latencies": list(self.latencies), "compiles": self._compiles,
            "bridge_waits": list(self.bridge_waits),
            "compile_counts": dict(self.compile_counts), "finished": self.finished,
            "finish_time": self._finish_time, "last_correction": self._last_correction,
            "pending": list(self._pending), "waiting": {b: list(v) for b, v in self._waiting.items()},
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore `state_dict` output (also version 1, written before the estimator back-ends)."""
        if d.get("backend", "dense_ekf") != self.backend_name:
            raise InputError(f"the checkpoint was mapped with filter.backend = {d.get('backend')!r}, this run "
                             f"uses {self.backend_name!r}")
        self._reset()
        self.estimator.load_state_dict(d["estimator"] if "estimator" in d else d)
        for ff in d["frames"]:
            self._append(ff)
        self._degree = list(d["degree"])  # _append's zeros replaced by the saved link counts
        assert len(self.frames) == int(d["n"])
        self.image_size = d["image_size"]
        # version 1 kept (i, j, z) and its events as dicts: links get the noise of their update event
        self._links = [ln if isinstance(ln, _Link) else _Link(*ln, np.eye(4)) for ln in d["links"]]
        self.graph = d["graph"]
        self.pairs = list(d["pairs"])
        self.events = list(d["events"])
        self.flag = int(d["flag"])
        self._last_correction = int(d.get("last_correction", 0))
        self.counts = {**self.counts, **d["counts"]}  # a checkpoint from before a counter existed: it starts at 0
        self.timings = dict(d["timings"])
        self.latencies = list(d["latencies"])
        self.bridge_waits = list(d.get("bridge_waits", []))
        self._compiles = int(d["compiles"])
        self.compile_counts = dict(d.get("compile_counts", {}))
        self.finished = bool(d["finished"])
        self._finish_time = float(d.get("finish_time", 0.0))
        self._pending = list(d.get("pending", []))
        self._waiting = {b: list(v) for b, v in d.get("waiting", {}).items()}
        for p in self._pending:  # the worker's jobs are not state: ask again (same result, the match is pure)
            self._worker.submit((p.i, p.k), self.frontend.match_strong, self.frames[p.i], self.frames[p.k])
