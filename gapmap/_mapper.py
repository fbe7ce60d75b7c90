"""The online mapper (Elibol et al. 2016, Sec. 4, Fig. 1 and its 13-step outline), one frame at a time.

``OnlineMapper(cfg, cache=None)``; ``add_frame(image, name) -> FrameReport`` runs the outline for one new frame;
``finish()`` runs the final correction. At any moment: ``trajectory() (N, 4)`` (``H_i`` of every frame,
INTERFACE.md, ORIGINAL px), ``std() (N, 4)``, ``covariance() (4N, 4N)``, ``components() (N,)``, ``pairs`` (every
attempt and link), ``report()`` (the paper's counts, timings), ``events`` (the replay log).

`OnlineMapper.add_frame` reads as the steps of one frame k >= 1 (the paper's variables Flag, Switch, Empty), each
one call into a module of its own:

1. Features (`CachedFrontEnd.features`); an unusable frame raises `InputError` with nothing changed.
2. The deferred bridges due at frame k (`Bridges.integrate`, `gapmap._bridges`, ``loop.defer_frames`` = m > 0):
   second chances that frame k-m asked of the worker thread. A success that still joins two pieces first moves
   the piece not holding frame 0 rigidly to where the link puts it (`move_piece`), then one single-row update;
   Switch as if inline; then the correction check and the loop searches of the frames of that piece that waited
   for it (they keep their visual similarity and search only then, as they would have after an inline bridge).
   Deterministic: the schedule never depends on the worker's speed.
3. Augmentation with the generic values (``[filter] generic_mean/std``), inside the program of the frame's first
   update (event ``Augment``).
4. Match (k-1, k) (`_mapper_steps.consecutive_step`). Success: the link joins this frame's observations;
   ``overlap`` = fraction of frame k inside frame k-1. Failure: an immediate EKF virtual update (identity,
   ``virtual_std``), Flag += 1, overlap = 0, Switch = 1.
5. If overlap < ``search.overlap_threshold``, the loop search (`_loop.loop_step`): candidates are the earlier
   frames whose visual similarity (ratio-test counts, `features.make_similarity_index`: exhaustive, or an inverted
   file past ``search.index_exhaustive_below`` frames) reaches ``similarity_min_matches`` (the best
   ``similarity_max_candidates``); when Flag == 0 they must also pass the spatial gate (Mahalanobis distance
   between frame centres, `estimator.spatial_gate`). More than ``subset_size`` are ranked by observation mutual
   information with one shared R (``omi_R_std``) and the top ``subset_size`` are matched. A candidate the fast
   front-end fails on is tried again: within frame k's piece, inside the gates of the filter's prediction of the
   pair (``loop.prior_guided``, `features.match_pair_prior`); across pieces, with the loop path's stronger
   features (``loop.second_chance``, at most ``loop.max_second_chances`` a frame), inline or (m > 0) in the
   worker, integrated at frame k+m (step 2). While a bridge of frame k's piece is in flight, frame k's search
   waits for it (`Bridges.wait`). Any loop match with Switch == 1: Flag -= 1 (once for the frame).
6. If anything matched (Empty == 1; `_mapper_steps.update_step`): frame k's mean is set to its linearisation point
   ``x_a (+) z_ak`` (a = k-1 when the consecutive match succeeded, else its best loop match; event
   ``"recentre"``), then ONE stacked EKF update with every successful observation of the frame, each with its
   first-order covariance (`PairResult.cov`), ``filter.iterations`` passes.
7. The correction check (`_online_correction.maybe_correct`): if Flag >= 1 and the real links connect every frame
   (`LinkGraph.is_connected`; frames that no real link reaches at all, e.g. a blurred frame nothing matched, do
   not block it), correct the trajectory (`correct_trajectory` over every real pair, frame 0 fixed, such isolated
   frames held), put it into the filter (`set_trajectory`), drop the virtual links inside frame 0's component,
   Flag = 0. When every open virtual link touches such an isolated frame (``correction.skip_isolated``), they move
   no linked frame: Flag = 0 without a correction.
8. Bookkeeping: frame k joins the map and the similarity bank; the second chances it handed to the worker are
   due at frame k+m (`Bridges.ask`); timings, latency and compilations.

``finish()``: the bridges still in flight, then a final correction over every real pair; frames of an unconnected
survey keep one fixed frame per connected component (its first), so every part stays internally consistent, and
the virtual links between components stay (they are the only thing placing one part relative to another).

Why the search in step 5 uses frame k-1 when the consecutive match succeeded: the paper updates the filter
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
information and gate) is one program whose M is always ``similarity_max_candidates``; host-side arrays go to the
device by ``jax.device_put`` (`estimator.DenseEKF`). Per filter capacity that is 3 programs (two update sizes, the
search), plus the correction's per-pair kernel once per pair capacity; `compile_log` names every compilation
(``report()["jit_compilations_by_function"]``).

Event log (``mapper.events``, what `gapmap tune` replays): typed events in order, `gapmap._events` (``Init``,
``Augment``, ``Recentre``, ``Update`` with its `estimator.Observations` and correspondences, ``Correction``).
``Correction.removed_virtual`` lists the virtual links inside a component; those that touch a frame no real link
reaches (``report()["isolated_frames"]``) stay open, as they alone place it.

The estimator is a back-end (`estimator.Backend`, ``filter.backend``): the mapper only appends, updates, asks
for the covariance blocks of candidate pairs and for corrections; `estimator.DenseEKF` is the paper's.
"""

from __future__ import annotations

import functools
import os
import threading
import time
from collections.abc import Mapping

import numpy as np

from . import _mapper_report, _mapper_state
from . import estimator as est
from ._bridges import Bridges
from ._cache import CachedFrontEnd, FrameFeatures, MatchCache
from ._compile_log import compilations, compile_log
from ._config import Config
from ._errors import ConfigError
from ._events import Augment, Init
from ._loop import bank_view, loop_step, similar_frames  # noqa: F401  (similar_frames: imported from here)
from ._mapper_params import MapperParams
from ._mapper_report import piece_frames  # noqa: F401  (imported from here by the commands)
from ._mapper_steps import STAGES, Link, Observed, checked_frame, consecutive_step, update_step
from ._online_correction import correct, maybe_correct
from ._records import FrameReport, MapResult, PairRow
from ._updates import Publisher, Subscription
from .features import make_similarity_index
from .geometry import host

_SECTIONS = ("frontend", "matching", "search", "loop", "filter", "correction")  # what the mapper reads


def _locked(method):
    """Run ``method`` holding the mapper's lock (`OnlineMapper`: thread safety)."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return wrapper


def _checked_arguments(cfg, cache, seed, forbid_pairs, expected_frames) -> None:
    """One `ConfigError` line naming what is wrong with the constructor's arguments (a traceback from deep inside
    the mapper, ``KeyError: 'filter'``, said nothing)."""
    from ._schema import SCHEMA, validate

    if not isinstance(cfg, Mapping):
        raise ConfigError(f"OnlineMapper needs a config (gapmap.load_config()), got {type(cfg).__name__}")
    keys = [k for k in SCHEMA if k.split(".")[0] in _SECTIONS]
    missing = [k for k in keys if not isinstance(cfg.get(k.split(".")[0]), Mapping) or k.split(".", 1)[1]
               not in cfg[k.split(".")[0]]]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise ConfigError(f"OnlineMapper: the config lacks {missing[0]}{more} (start from gapmap.load_config())")
    validate({s: dict(cfg[s]) for s in _SECTIONS}, keys)
    if cache is not None and not isinstance(cache, (MatchCache, str, os.PathLike)):
        raise ConfigError(f"OnlineMapper: cache must be a MatchCache or a folder, got {type(cache).__name__}")
    for what, v in (("seed", seed), ("expected_frames", expected_frames)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0):
            raise ConfigError(f"OnlineMapper: {what} must be a whole number >= 0, got {v!r}")
    try:
        bad = [p for p in forbid_pairs if len(p) != 2 or not all(isinstance(v, (int, np.integer)) for v in p)]
    except TypeError:
        bad = [forbid_pairs]
    if bad:
        raise ConfigError(f"OnlineMapper: forbid_pairs must be pairs of frame indices, got {bad[0]!r}")


class OnlineMapper:
    """The paper's online mapper: `add_frame` runs the steps of one frame (module docstring), `finish` the final
    correction; the queries answer at any moment. ``cache``: a `MatchCache` (or a directory) for front-end results.

    ``seed`` seeds MSAC per pair (deterministic: reruns and resumes give the same result).
    ``forbid_pairs``: frame-index pairs ``(i, j)`` (either order, indices in the order frames are fed) whose
    match attempts fail without being tried, as if the images did not match (the paper's Table 2 removes
    consecutive links this way); a forbidden consecutive pair gets a virtual link like any failure.
    ``expected_frames``: the survey's length when known, for ``filter.backend = "auto"``.
    Settings are read once into ``params`` (`MapperParams`; `gapmap._schema` has checked their ranges); wrong
    arguments (``OnlineMapper({})``, ``OnlineMapper(None)``, a setting of the wrong type) are one `ConfigError`.

    Thread safety: every method that changes or reads the map holds one re-entrant lock, so frames may be added
    from several threads (they are mapped one at a time, in the order the lock is taken: the map's order is then
    the order of arrival) and a query from another thread (`trajectory`, `result`, `state_dict`, ...) sees the
    state between two frames, never a frame half-mapped (it waits for the frame in progress). The lock costs
    about a microsecond per call (benchmarks/results/fuzz.md); attributes read directly (``names``, ``pairs``)
    are not guarded.
    """

    def __init__(self, cfg: Config, cache: MatchCache | str | None = None, seed: int = 0,
                 forbid_pairs=(), expected_frames: int | None = None):
        _checked_arguments(cfg, cache, seed, forbid_pairs, expected_frames)
        self._lock = threading.RLock()
        if cache is not None and not isinstance(cache, MatchCache):
            cache = MatchCache(cache)
        self.cfg = cfg
        self.params = MapperParams.from_config(cfg)
        self.backend_name = est.choose_backend(cfg["filter"], expected_frames)
        self.frontend = CachedFrontEnd(cfg, cache, seed=seed)
        self.bridges = Bridges(self.params.defer)  # the deferred second chances and their worker thread
        self.seed = int(seed)
        self.updates = Publisher()  # map updates for live displays (`subscribe`); costs nothing unsubscribed
        self.forbid_pairs: frozenset[tuple[int, int]] = frozenset(
            (min(int(a), int(b)), max(int(a), int(b))) for a, b in forbid_pairs)
        self._reset()

    def _reset(self) -> None:
        p = self.params
        self.bridges.reset()
        self.estimator: est.Backend = est.make_backend(
            self.backend_name, self.cfg["filter"], capacity=p.capacity0, generic_std=p.generic_std,
            iterations=p.iterations, max_rows=p.K, search_rows=p.max_candidates)
        self.graph = est.LinkGraph()
        self.bank = make_similarity_index(self.cfg, p.capacity0)  # exhaustive, or an index for long surveys
        self.frames: list[FrameFeatures] = []
        self.names: list[str] = []
        self.image_size: tuple[int, int] | None = None
        self._links: list[Link] = []                          # real links, in the order they were made
        self._degree: list[int] = []                           # real links per frame
        self.pairs: list[PairRow] = []
        self.events: list = [Init(0, p.capacity0, self.backend_name,
                                   int(getattr(self.estimator, "active_frames", 0)))]
        self.flag = 0
        self._last_correction = 0
        self.counts = dict(successfully_matched_pairs=0, unsuccessful_attempts=0, virtual_links_added=0,
                           virtual_links_removed=0, corrections=0, consecutive_matched=0, consecutive_failed=0,
                           loop_matched=0, loop_failed=0, second_chance_attempts=0, second_chance_matched=0,
                           prior_guided_attempts=0, prior_guided_matched=0, corrections_skipped_isolated=0)
        self.timings = {s: 0.0 for s in STAGES}
        self.latencies: list[float] = []
        self.update_times: list[float] = []  # the update stage per frame, s (this process's frames: not checkpointed)
        self.bridge_waits: list[float] = []  # s the mapper waited for the bridge worker, per integrated bridge
        self._compiles = 0
        self.compile_counts: dict[str, int] = {}  # XLA compilations inside this mapper, per function
        self.finished = False
        self._finish_time = 0.0

    # ---------------------------------------------------------------------------------------- the loop
    @property
    def n(self) -> int:
        return len(self.frames)

    @_locked
    def add_frame(self, image: np.ndarray, name: str | None = None) -> FrameReport:
        """Map one new frame (any dtype, grey or BGR); raises `InputError` for an unusable frame, in which case
        the mapper is left exactly as before."""
        t_frame = time.time()
        with self.bridges.cores():  # one numba thread fewer while the bridge worker holds a core
            report = self._add_frame(image, name)
        self.updates.frame(self, report, image, t_frame)  # hands a snapshot to the subscribers, never waits
        return report

    def subscribe(self, preview_px: int = 0, callback=None) -> Subscription:
        """Map updates (`gapmap._updates.MapUpdate`) after every frame and after `finish`: iterate the returned
        `Subscription` (or ``get(timeout)``), or pass ``callback(update)``, called on a thread of its own. The
        mapping thread never waits for a reader: a reader that falls behind gets the newest state with what
        changed meanwhile merged in. ``preview_px`` > 0: each update carries the new frame at most that many px
        on a side (``previews``). ``close()`` the subscription to stop. A mapper that already holds frames (a resumed
        run) first gives the map as it stands (``frame`` -1, every frame in ``new_frames``; no previews: the
        mapper keeps no images). Subscribe from the mapping thread (or between frames)."""
        return self.updates.subscribe(preview_px, callback, mapper=self)

    def _add_frame(self, image: np.ndarray, name: str | None) -> FrameReport:
        t_start, c0, tm = time.perf_counter(), compilations(), {s: 0.0 for s in STAGES}
        k = self.n
        name, img, size = checked_frame(self, image, name)
        ff = self._features(name, img, tm)                                      # 1. features
        self.image_size = size
        bridged = self.bridges.integrate(self, tm, due=k)                       # 2. the bridges due now
        if k == 0:
            self._append(ff)
            return self._finish_frame(FrameReport(0, name, "first", 1.0, 0, 0, 0, self.flag, False, 0.0, tm),
                                      t_start, c0)
        self.events.append(Augment(k, self.params.generic_mean.copy(), self.params.generic_std.copy()))  # 3.
        consecutive, overlap = consecutive_step(self, k, ff, tm)                # 4. consecutive match / virtual
        loops, n_cand, n_att, asked = loop_step(self, k, ff, consecutive, overlap, tm)  # 5. loop search
        if consecutive is None and loops:
            self.flag -= 1  # the frame whose consecutive match failed has a real link after all (Switch)
        obs = ([Observed(k - 1, k, consecutive, "consecutive")] if consecutive is not None else []) + loops
        corrected = (update_step(self, k, obs, consecutive is not None, tm)    # 6. the stacked EKF update
                     and maybe_correct(self, k, tm))                            # 7. the correction check
        self._append(ff)                                                        # 8. bookkeeping
        for c in asked:  # after this frame's own correction, if any (it resets Flag: see PendingBridge)
            self.bridges.ask(c, k, k + self.params.defer, consecutive is None and not loops,
                             self.counts["corrections"])
        report = FrameReport(k, name, "matched" if consecutive is not None else "failed", overlap, n_cand,
                             n_att, len(loops), self.flag, corrected or bridged, 0.0, tm)
        return self._finish_frame(report, t_start, c0)

    def _features(self, name: str, img: np.ndarray, tm: dict) -> FrameFeatures:
        t = time.perf_counter()
        ff = self.frontend.features(name, img)  # may raise InputError: nothing has changed yet
        tm["extract"] = time.perf_counter() - t
        return ff

    def _append(self, ff: FrameFeatures) -> None:
        self.frames.append(ff)
        self.names.append(ff.name)
        self._degree += [0] * (len(self.frames) - len(self._degree))
        self.bank.add(bank_view(ff.features, self.params.max_descriptors))

    def _finish_frame(self, report: FrameReport, t_start: float, c0: int) -> FrameReport:
        for s, v in report.timings.items():
            self.timings[s] += v
        report.latency_s = time.perf_counter() - t_start
        self.latencies.append(report.latency_s)
        self.update_times.append(report.timings.get("update", 0.0))
        self._count_compiles(c0)
        return report

    def _count_compiles(self, c0: int) -> None:
        """Attribute the compilations since ``c0`` (`compilations`) to this mapper, per function."""
        new = compile_log(c0)
        self._compiles += len(new)
        for fun, _ in new:
            self.compile_counts[fun] = self.compile_counts.get(fun, 0) + 1

    @_locked
    def finish(self) -> None:
        """The bridges still in flight, then the final correction (paper: once more when the acquisition is
        complete). Idempotent."""
        if self.finished:
            return
        t0 = time.perf_counter()
        c0 = compilations()
        tm = {s: 0.0 for s in STAGES}
        while self.bridges.pending:  # a late search may ask once more (its bridge failed): integrated here too
            self.bridges.integrate(self, tm, due=None)
        self.bridges.close()
        for s, v in tm.items():
            self.timings[s] += v
        t = time.perf_counter()
        if self.n >= 2 and self._links:
            correct(self, self.n - 1, final=True)
        self.timings["correction"] += time.perf_counter() - t
        self._finish_time = time.perf_counter() - t0
        self._count_compiles(c0)
        self.finished = True
        self.updates.finished(self)

    # ------------------------------------------------------------------------------------------ queries
    @_locked
    def trajectory(self) -> np.ndarray:
        """``(N, 4)`` ``[s, theta, tx, ty]`` of ``H_i`` (frame i -> mosaic frame = frame 0), ORIGINAL px."""
        return host.canonical(self.estimator.means()[: self.n]) if self.n else np.zeros((0, 4))

    @_locked
    def marginals(self, frames=None) -> np.ndarray:
        """``(N, 4, 4)`` marginal covariance of every frame (or of ``frames``) in the canonical ``s > 0`` form."""
        frames = np.arange(self.n) if frames is None else np.asarray(frames, np.int64).reshape(-1)
        if not len(frames):
            return np.zeros((0, 4, 4))
        marg = self.estimator.marginals(frames)
        neg = self.estimator.means()[frames, 0] < 0  # in the canonical s > 0 form, d s flips sign
        marg[neg, 0, 1:] *= -1.0
        marg[neg, 1:, 0] *= -1.0
        return marg

    @_locked
    def std(self) -> np.ndarray:
        """``(N, 4)`` standard deviations of ``[s, theta, tx, ty]``."""
        return np.sqrt(np.maximum(np.diagonal(self.marginals(), axis1=1, axis2=2), 0.0))

    @_locked
    def covariance(self) -> np.ndarray:
        """``(4N, 4N)`` joint covariance, frame-major."""
        return self.estimator.covariance()[: 4 * self.n, : 4 * self.n] if self.n else np.zeros((0, 0))

    @_locked
    def isolated_frames(self) -> np.ndarray:
        """``(I,)`` frames without any real link (frame 0 too when nothing matched it), in increasing order."""
        if self.n < 2:
            return np.zeros(0, np.int64)
        return np.flatnonzero(np.asarray(self._degree[: self.n]) == 0).astype(np.int64)

    @_locked
    def components(self) -> np.ndarray:
        """``(N,)`` connected-component id of every frame through real links (frame 0's is 0)."""
        return self.graph.components(self.n) if self.n else np.zeros(0, np.int64)

    @_locked
    def unattached(self, comps: np.ndarray | None = None) -> list[dict]:
        """Every piece of the map but frame 0's, with why it is apart: ``{"frames": [first, last], "size",
        "members": every frame of it (a piece need not be a run: frames 29 and 31 without 30), "attempts": match
        attempts between its frames and other pieces (all failed), "why"}``; `piece_frames` says which frames.

        ``why``: ``"isolated frame: nothing matched it"`` (a single frame without real links: blurred,
        textureless), ``"no frame of another piece was a candidate"`` (the visual-similarity search never
        listed one), else ``"every attempt to join another piece failed"``.
        """
        comps = self.components() if comps is None else comps
        return _mapper_report.unattached(comps, self.pairs, self._degree)

    @_locked
    def report(self) -> dict:
        """The paper's counts plus timings (s), per-frame latency percentiles (ms) and compilations."""
        return _mapper_report.report(self)

    @_locked
    def result(self) -> MapResult:
        marg = self.marginals()
        std = np.sqrt(np.maximum(np.diagonal(marg, axis1=1, axis2=2), 0.0))
        return MapResult(list(self.names), self.trajectory(), std, marg, self.components(), list(self.pairs),
                         tuple(self.image_size or (0, 0)), self.report())

    # ------------------------------------------------------------------------------------- checkpoints
    @_locked
    def state_dict(self) -> dict:
        """Everything needed to continue exactly where the mapper is (numpy / Python values), a snapshot that may
        be written in another thread while mapping goes on (`gapmap._mapper_state`)."""
        return _mapper_state.state_dict(self)

    @_locked
    def load_state_dict(self, d: dict) -> None:
        """Restore `state_dict` output, checked first (`gapmap._mapper_state.check_state`): anything else is one
        `InputError` line and the mapper is left as it was."""
        _mapper_state.load_state_dict(self, d)
