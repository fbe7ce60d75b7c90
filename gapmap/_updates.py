"""Map updates: what changed after each frame, handed to whoever draws the map (`OnlineMapper.subscribe`).

The mapper publishes one `MapUpdate` after every frame and one (``final``) after `OnlineMapper.finish`. Publishing
runs on the mapping thread and never waits for a reader: with no subscriber it returns at once; with one it takes
a snapshot (poses ``(N, 4)``, components, the pair rows since the last update, the new frame's covariance, a
preview of the frame when asked) and puts it in each subscriber's mailbox. A mailbox holds ONE pending update:
a newer one is merged into it (``moved``, ``new_frames``, ``new_pairs`` and ``previews`` accumulate, the rest is
the newest), so a slow reader skips stale states but never loses a frame, a link or a preview, and memory stays
bounded by one update per subscriber.

Indices are the mapper's state indices 0..N-1 (the order frames were mapped; `gapmap.run_mapping` maps them to
input frame indices in its tables).

Uncertainty: the marginal covariance of every frame changes a little with every update, but reading all of them
costs a pass over the filter per ~10 frames (`OnlineMapper.marginals`), so at most every ``COV_EVERY_S`` (and after
a correction) an update refreshes one program call's worth: the frames that have none yet, frames that moved,
then the others in turn; the final update refreshes all. ``centre_cov``
holds the refreshed rows (``centre_cov_frames``); a reader keeps its previous values for the others.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np

# a frame "moved" when one of its corners moved more than this (ORIGINAL px) since the previous update
MOVED_PX = 0.5
# covariances are refreshed at most this often (s) between corrections: a refresh is one filter program call,
# a few ms the mapping thread would otherwise pay every frame
COV_EVERY_S = 0.5
_MAX_RAW = 32    # frames a mailbox keeps unshrunk; past this the mapping thread shrinks them itself


class _Raw:
    """A frame as given to the mapper, not yet shrunk to a preview (the reader's thread does that in `get`)."""

    __slots__ = ("image",)

    def __init__(self, image):
        self.image = image


@dataclass(frozen=True)
class MapUpdate:
    """One state of the map, and what changed since the previous update its reader received.

    ``frame``/``name``: the newest frame (``-1``/None in a final update with no new frame); ``frames``: N mapped;
    ``poses (N, 4)`` ``[s, theta, tx, ty]`` of every ``H_i`` (INTERFACE.md, ORIGINAL px); ``components (N,)``
    piece id per frame (frame 0's is 0), ``pieces`` the size of each piece by id; ``centre_cov (F, 2, 2)`` the
    frame-centre covariance (mosaic px^2) of the frames ``centre_cov_frames (F,)``; ``moved (M,)`` frames whose
    pose changed since the previous update (a correction, a piece moved by a bridge); ``new_frames``; ``new_pairs``
    (`gapmap._records.PairRow`: ``i, j, kind, status, inliers``); ``virtual_open``: the virtual links still open
    ``[(i, j)]``; ``previews {frame: (h, w, 3) uint8}`` (when the subscriber asked for them); ``counters``: the
    mapper's counts, ``flag``; ``latency_s`` of the newest frame, ``t_frame`` (``time.time()`` when it reached
    the mapper), ``t_published``; ``image_size (w, h)``; ``final``: after `OnlineMapper.finish`; ``coalesced``:
    updates merged into this one because the reader was busy.
    """

    frame: int
    name: str | None
    frames: int
    poses: np.ndarray
    components: np.ndarray
    pieces: list[int]
    centre_cov: np.ndarray
    centre_cov_frames: np.ndarray
    moved: np.ndarray
    new_frames: np.ndarray
    new_pairs: list
    virtual_open: list[tuple[int, int]]
    counters: dict
    flag: int
    corrected: bool
    latency_s: float
    t_frame: float
    t_published: float
    image_size: tuple[int, int]
    final: bool = False
    previews: dict = field(default_factory=dict)
    coalesced: int = 0

    def merged_after(self, older: MapUpdate) -> MapUpdate:
        """This update as if ``older`` (not yet read) had been read with it: what accumulates, accumulated."""
        cov_frames = np.union1d(older.centre_cov_frames, self.centre_cov_frames)
        cov = np.zeros((len(cov_frames), 2, 2))
        cov[np.searchsorted(cov_frames, older.centre_cov_frames)] = older.centre_cov
        cov[np.searchsorted(cov_frames, self.centre_cov_frames)] = self.centre_cov
        return replace(self, moved=np.union1d(older.moved, self.moved),
                       new_frames=np.union1d(older.new_frames, self.new_frames),
                       new_pairs=older.new_pairs + self.new_pairs, previews={**older.previews, **self.previews},
                       centre_cov=cov, centre_cov_frames=cov_frames, corrected=older.corrected or self.corrected,
                       coalesced=older.coalesced + self.coalesced + 1)


def moved_frames(old: np.ndarray, new: np.ndarray, image_size: tuple[int, int], tol: float = MOVED_PX) -> np.ndarray:
    """``(M,)`` frames among the first ``len(old)`` whose footprint corners moved more than ``tol`` px (a bound:
    translation plus the corner radius times the scale and angle change)."""
    n = min(len(old), len(new))
    if n == 0:
        return np.zeros(0, np.int64)
    r = 0.5 * float(np.hypot(*image_size))
    d = np.abs(new[:n] - old[:n])
    bound = np.hypot(d[:, 2], d[:, 3]) + r * (d[:, 0] + np.abs(new[:n, 0]) * d[:, 1])
    return np.flatnonzero(bound > tol).astype(np.int64)


def preview(image: np.ndarray, max_side: int) -> np.ndarray:
    """``image`` as BGR uint8 no longer than ``max_side`` on either side (area interpolation)."""
    import cv2

    from .io import to_uint8

    img = to_uint8(np.asarray(image))
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    h, w = img.shape[:2]
    f = min(1.0, max_side / max(h, w))
    if f < 1.0:
        img = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img)


class Subscription:
    """A reader's mailbox of `MapUpdate`s (`OnlineMapper.subscribe`): ``get(timeout)``, iteration (ends after the
    final update or `close`), or a ``callback`` called on a thread of its own (never on the mapping thread)."""

    def __init__(self, publisher: Publisher, preview_px: int = 0, callback: Callable | None = None):
        self.preview_px = int(preview_px)
        self._publisher = publisher
        self._cond = threading.Condition()
        self._pending: MapUpdate | None = None
        self._closed = False
        self._done = False  # the final update was read
        self.received = 0   # updates offered (merged ones included)
        self.delivered = 0
        self._thread = None
        self.error: BaseException | None = None
        if callback is not None:
            self._thread = threading.Thread(target=self._pump, args=(callback,), name="gapmap-updates", daemon=True)
            self._thread.start()

    def offer(self, update: MapUpdate) -> None:
        """Called by the mapping thread: never waits for the reader."""
        with self._cond:
            if self._closed:
                return
            self.received += 1
            self._pending = update if self._pending is None else update.merged_after(self._pending)
            if len(self._pending.previews) > _MAX_RAW:  # a reader far behind: bound the memory it holds
                self._pending = replace(self._pending, previews=self._shrunk(self._pending.previews))
            self._cond.notify_all()

    def get(self, timeout: float | None = None) -> MapUpdate | None:
        """The pending update (merged), waiting up to ``timeout`` s for one; None on timeout or when closed."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._pending is not None or self._closed, timeout):
                return None
            u, self._pending = self._pending, None
            if u is not None:
                self.delivered += 1
                self._done = self._done or u.final
        return replace(u, previews=self._shrunk(u.previews)) if u is not None and u.previews else u

    def _shrunk(self, previews: dict) -> dict:
        return {k: preview(v.image, self.preview_px) if isinstance(v, _Raw) else v for k, v in previews.items()}

    def __iter__(self) -> Iterator[MapUpdate]:
        while not self._done:
            u = self.get()
            if u is None:
                return
            yield u

    def close(self) -> None:
        """Stop receiving (the mapper forgets this subscription); a callback thread ends after its current call."""
        self._publisher.unsubscribe(self)
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def join(self, timeout: float | None = None) -> None:
        """Wait for the callback thread to have handled the final update (or `close`)."""
        if self._thread is not None:
            self._thread.join(timeout)

    def _pump(self, callback: Callable) -> None:
        for u in self:
            try:
                callback(u)
            except BaseException as e:  # noqa: BLE001 - a reader's failure must not stop the mapping
                self.error = e
                self.close()
                return


class Publisher:
    """The mapper's side (`OnlineMapper.updates`): `frame` after each frame, `finished` after the final correction.

    ``publish_s``: seconds each publication took on the mapping thread (for the benchmark)."""

    def __init__(self):
        self._subs: list[Subscription] = []
        self._lock = threading.Lock()
        self._poses = np.zeros((0, 4))
        self._npairs = 0
        self._nframes = 0
        self._cursor = 0  # the next frame whose covariance is refreshed in turn
        self._cov_at = 0.0  # perf_counter time of the next covariance refresh
        self._cov_upto = 0  # frames below this have had a covariance
        self.publish_s: list[float] = []

    def subscribe(self, preview_px: int = 0, callback: Callable | None = None, mapper=None) -> Subscription:
        """A new `Subscription`; ``mapper``: when it already holds frames (a resumed run, `OnlineMapper.load_state_dict`),
        the subscription starts with the map as it stands (`current`)."""
        sub = Subscription(self, preview_px, callback)
        if mapper is not None and mapper.n:
            first = self.current(mapper)
            sub.offer(first)
            # what the next update says is new starts here (any earlier subscriber got the same map at its start)
            self._poses, self._npairs, self._nframes = first.poses, len(first.new_pairs), first.frames
            self._cov_upto = max(self._cov_upto, first.frames)
        with self._lock:
            self._subs.append(sub)
        return sub

    def current(self, mapper) -> MapUpdate:
        """The whole map as one update (``frame`` -1): every frame new, every pair, every frame's covariance; no
        previews (the mapper keeps no images)."""
        n = mapper.n
        return self._update(mapper, -1, None, False, 0.0, time.time(), np.arange(n, dtype=np.int64),
                            np.zeros(0, np.int64), np.arange(n, dtype=np.int64), list(mapper.pairs), final=False)

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def frame(self, mapper, report, image: np.ndarray | None, t_frame: float) -> None:
        """Publish the state after ``report`` (a `FrameReport`); ``image``: the frame as given to the mapper (kept by
        reference until the reader shrinks it to its ``preview_px``: the caller must not write into it)."""
        if not self._subs:
            return
        t0 = time.perf_counter()
        self._publish(mapper, report.index, report.name, bool(report.corrected), float(report.latency_s), t_frame,
                      image, final=False)
        self.publish_s.append(time.perf_counter() - t0)

    def _cov_frames(self, n: int, rows: int, new_frames: np.ndarray, moved: np.ndarray) -> np.ndarray:
        """The frames whose covariance this update refreshes: one program call's worth (``rows``, the estimator's
        ``search_rows``): frames without one yet, then the moved ones, then the others in turn."""
        take = list(new_frames[:rows]) + [int(k) for k in moved[: rows - min(len(new_frames), rows)]]
        while len(take) < min(rows, n):
            self._cursor = self._cursor % n
            take.append(self._cursor)
            self._cursor += 1
        return np.unique(np.asarray(take, np.int64))

    def finished(self, mapper) -> None:
        """Publish the final state (after `OnlineMapper.finish`)."""
        if self._subs:
            self._publish(mapper, -1, None, True, 0.0, time.time(), None, final=True)

    def _publish(self, mapper, k: int, name, corrected: bool, latency_s: float, t_frame: float, image,
                 final: bool) -> None:
        n = mapper.n
        poses = mapper.trajectory()
        size = tuple(mapper.image_size or (0, 0))
        comps = mapper.components()
        moved = moved_frames(self._poses, poses, size) if n else np.zeros(0, np.int64)
        new_frames = np.arange(self._nframes, n, dtype=np.int64)
        now = time.perf_counter()
        if final:
            cov_frames = np.arange(n, dtype=np.int64)
        elif now >= self._cov_at or corrected:  # one program call (~5 ms), at most every COV_EVERY_S
            rows = int(getattr(mapper.estimator, "search_rows", 10) or 10)
            fresh = np.arange(self._cov_upto, min(n, self._cov_upto + rows), dtype=np.int64)
            cov_frames = self._cov_frames(n, rows, fresh, moved)
            self._cov_at, self._cov_upto = now + COV_EVERY_S, self._cov_upto + len(fresh)
        else:
            cov_frames = np.zeros(0, np.int64)
        base = self._update(mapper, k, name, corrected, latency_s, t_frame, cov_frames, moved, new_frames,
                            list(mapper.pairs[self._npairs:]), final, poses, comps)
        self._poses, self._npairs, self._nframes = poses, len(mapper.pairs), n
        for sub in list(self._subs):
            sub.offer(replace(base, previews={k: _Raw(image)} if sub.preview_px > 0 and image is not None else {}))

    @staticmethod
    def _update(mapper, k: int, name, corrected: bool, latency_s: float, t_frame: float, cov_frames, moved,
                new_frames, pairs: list, final: bool, poses=None, comps=None) -> MapUpdate:
        """The `MapUpdate` of the mapper's state (its covariances read for ``cov_frames``)."""
        from .io._render import centre_covariances

        n = mapper.n
        poses = mapper.trajectory() if poses is None else poses
        comps = mapper.components() if comps is None else comps
        size = tuple(mapper.image_size or (0, 0))
        marg = mapper.marginals(cov_frames) if len(cov_frames) else np.zeros((0, 4, 4))
        cov = centre_covariances(poses[cov_frames], marg, size) if len(cov_frames) else np.zeros((0, 2, 2))
        return MapUpdate(
            frame=int(k), name=name, frames=n, poses=poses, components=comps,
            pieces=np.bincount(comps).tolist() if n else [], centre_cov=cov, centre_cov_frames=cov_frames,
            moved=moved, new_frames=new_frames, new_pairs=pairs, virtual_open=list(mapper.graph.virtual_links),
            counters=dict(mapper.counts), flag=int(mapper.flag), corrected=corrected, latency_s=latency_s,
            t_frame=float(t_frame), t_published=time.time(), image_size=(int(size[0]), int(size[1])), final=final)
