"""The loop path off the frame's critical path: second chances matched in a worker thread (``loop.defer_frames``).

Why: a second chance (the loop path's SIFT features of both frames, their matching and the photometric
refinement, `CachedFrontEnd.match_strong`) costs 40-70 ms on this 2-core machine, twice a typical frame; done
inline it was most of the frames over 50 ms of a rough survey. SLAM systems run loop closing beside
tracking for the same reason.

Deterministic all the same: frame k asks, the match runs in the worker (a pure function of the two frames), and
its outcome is integrated when frame ``k + defer_frames`` arrives (or by ``finish``), waiting there if the
worker is not done. So the map never depends on the worker's speed, a cache hit or a resume; only the latency
does. A frame asks none while a bridge of its own piece is in flight (after a jump the segment's first frame
asks; the frames after it, linked to it, wait for that outcome instead of asking the same again), so the worker
keeps up on a survey whose jumps are apart; where every frame is a piece of its own (a shuffled survey) every
frame asks, and the mapper waits for the worker as it would have waited inline.

`Bridges` is all of it for the mapper: ``submit`` a second chance to the worker, ``ask`` its integration at a due
frame, ``wait`` a frame's search for a bridge of its piece, ``integrate`` what is due (the piece moved first,
`move_piece`, then the update, the correction check and the searches that waited), ``cores`` (one numba thread
fewer while the worker holds a core), ``state_dict`` (the records; the worker's jobs are asked again on load).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, NamedTuple

import numba
import numpy as np

from ._events import Recentre
from ._loop import search_and_match
from ._mapper_steps import Observed, record_failure, record_match, stacked_update
from ._online_correction import maybe_correct
from .geometry import host


@dataclasses.dataclass(frozen=True)
class PendingBridge:
    """A second chance of the pair ``(i, k)`` (``i`` mapped, ``k`` the frame that asked), integrated when frame
    ``due`` arrives. ``switch``: frame k's consecutive match failed and nothing else linked it when it asked (the
    bridge then resolves its virtual link, as a loop match of frame k itself would: Flag -= 1), unless a
    correction ran since (``corrections``: how many had run when it was asked; a correction resets Flag)."""

    i: int
    k: int
    due: int
    switch: bool
    corrections: int


class BridgeWorker:
    """One worker thread, started on first use; jobs keyed by their pair. Not part of a mapper's state: a
    checkpoint holds the `PendingBridge` records and a resumed mapper submits them again."""

    def __init__(self) -> None:
        self._pool: ThreadPoolExecutor | None = None
        self._jobs: dict[tuple[int, int], Future] = {}

    def submit(self, key: tuple[int, int], fn: Callable, *args) -> None:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gapmap-bridge")
        self._jobs[key] = self._pool.submit(fn, *args)

    def busy(self) -> bool:
        """Whether a job is running or queued."""
        return any(not job.done() for job in self._jobs.values())

    def result(self, key: tuple[int, int], fn: Callable, *args):
        """The job's result (waits for it; re-raises its exception); ``fn(*args)`` here when it was never submitted."""
        job = self._jobs.pop(key, None)
        return fn(*args) if job is None else job.result()

    def close(self) -> None:
        """Drop every job (a running one finishes in its thread, unobserved) and stop the thread."""
        self._jobs.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


class Waiting(NamedTuple):
    """A frame whose loop search waits for a bridge of its piece (`Bridges.wait`): its visual similarity ``sims``
    and its consecutive match (a `features.PairResult`)."""

    frame: int
    sims: np.ndarray
    consecutive: object


class Bridges:
    """The deferred bridges of one mapper (``loop.defer_frames`` = ``defer``): the `PendingBridge` records, the
    frames waiting for them, and the worker that matches them."""

    def __init__(self, defer: int) -> None:
        self.defer = defer
        self._worker = BridgeWorker()
        self.reset()

    def reset(self) -> None:
        """No bridge, no waiting frame; the worker's jobs dropped."""
        self._worker.close()
        self.pending: list[PendingBridge] = []  # second chances in the worker, integrated at their due frame
        self.waiting: dict[tuple[int, int], list[Waiting]] = {}  # bridge -> frames whose search awaits it

    @contextlib.contextmanager
    def cores(self):
        """While the worker is busy it holds a core: this thread's numba kernels (thread-local) run on one thread
        fewer, else a kernel on every core would wait for it."""
        threads = numba.get_num_threads()
        if self._worker.busy():
            numba.set_num_threads(max(threads - 1, 1))
        try:
            yield
        finally:
            numba.set_num_threads(threads)

    def of_piece(self, graph, k: int) -> PendingBridge | None:
        """A bridge in flight asked by a frame of frame k's piece (real links of ``graph``), or None."""
        return next((p for p in self.pending if graph.connected(p.k, k)), None)

    def submit(self, i: int, k: int, match_strong: Callable, fi, fk) -> None:
        """Start the second chance ``match_strong(fi, fk)`` of the pair ``(i, k)`` in the worker."""
        self._worker.submit((i, k), match_strong, fi, fk)

    def ask(self, i: int, k: int, due: int, switch: bool, corrections: int) -> None:
        """Integrate the submitted pair ``(i, k)`` when frame ``due`` arrives (`PendingBridge`)."""
        self.pending.append(PendingBridge(i, k, due, switch, corrections))

    def wait(self, graph, k: int, sims: np.ndarray, consecutive) -> bool:
        """When a bridge of frame k's piece is in flight, keep frame k's search for its outcome (`integrate`) and
        return True; else False."""
        held = self.of_piece(graph, k)
        if held is None:
            return False
        self.waiting.setdefault((held.i, held.k), []).append(Waiting(k, np.asarray(sims), consecutive))
        return True

    def integrate(self, m, tm: dict, due: int | None) -> bool:
        """Integrate into the mapper ``m`` the second chances due when frame ``due`` arrives (every pending one
        when None: the end of the survey). Each success is a loop link of its frame k: if it still joins two
        pieces, the piece not holding frame 0 first moves rigidly to where the link puts it (`move_piece`), then
        one single-row update. Then the correction check, the searches that waited for it (`late_searches`) and
        the check again, as inline. Returns whether a correction ran."""
        now = [p for p in self.pending if due is None or p.due <= due]
        if not now:
            return False
        self.pending = [p for p in self.pending if p not in now]
        corrected = False
        for p in now:
            t = time.perf_counter()
            r = self._worker.result((p.i, p.k), m.frontend.match_strong, m.frames[p.i], m.frames[p.k])
            m.bridge_waits.append(time.perf_counter() - t)
            tm["match_loops"] += m.bridge_waits[-1]  # the wait for the worker, if any
            m.counts["second_chance_matched"] += int(r.success)
            if r.success:
                t = time.perf_counter()
                moved = move_piece(m, p.i, p.k, np.asarray(r.params, np.float64))
                record_match(m, p.i, p.k, "loop", r)
                stacked_update(m, m.n, [Observed(p.i, p.k, r, "loop")], None)  # as frame n: before it comes
                tm["update"] += time.perf_counter() - t
                if p.switch and moved and m.counts["corrections"] == p.corrections:
                    m.flag = max(m.flag - 1, 0)  # frame k's virtual link resolved, as inline (Switch)
            else:
                record_failure(m, p.i, p.k, "loop")
            # as inline: the bridge's own correction check (or Flag's reset, correction.skip_isolated) comes before
            # the later frames search (their spatial gate needs Flag == 0), and each of them checks after its matches
            corrected |= maybe_correct(m, m.n - 1, tm)
            waiting = self.waiting.pop((p.i, p.k), [])
            if waiting:
                self.late_searches(m, waiting, tm)
                corrected |= maybe_correct(m, m.n - 1, tm)
        return corrected

    def late_searches(self, m, waiting: list[Waiting], tm: dict) -> None:
        """The searches of the frames that waited for a bridge of their piece (`wait`), in their order, now that
        its outcome is known: candidates from their kept similarity, matches (`gapmap._loop.search_and_match`),
        and one update of every match (frames already placed by their consecutive links: no recentre)."""
        found = []
        for w in waiting:
            loops, _, _, asked = search_and_match(m, w.frame, m.frames[w.frame], w.sims, w.consecutive, tm)
            found += loops
            for c in asked:  # the bridge failed and this frame asks its own (due defer_frames from now)
                self.ask(c, w.frame, m.n + self.defer, False, m.counts["corrections"])
        t = time.perf_counter()
        K = m.params.K
        for a in range(0, len(found), K):
            stacked_update(m, m.n, found[a: a + K], None)
        tm["update"] += time.perf_counter() - t

    def close(self) -> None:
        """Stop the worker (the records stay)."""
        self._worker.close()

    def state_dict(self) -> dict:
        return {"pending": list(self.pending), "waiting": {b: list(v) for b, v in self.waiting.items()}}

    def load_state_dict(self, d: dict, match_strong: Callable, frames: list) -> None:
        """Restore `state_dict` output; the worker's jobs are not state: asked again (same result, the match is
        pure)."""
        self.pending = list(d.get("pending", []))
        self.waiting = {b: list(v) for b, v in d.get("waiting", {}).items()}
        for p in self.pending:
            self._worker.submit((p.i, p.k), match_strong, frames[p.i], frames[p.k])


def move_piece(m, i: int, k: int, z: np.ndarray) -> bool:
    """Before the bridge ``(i, k)`` (``z = iHk``) is integrated into the mapper ``m``: move the piece that does not
    hold frame 0 (frame k's, else frame i's) rigidly so that the link holds at its mean (frame k at ``x_i (+) z``,
    or frame i at ``x_k (+) z^-1``), the point it is linearised at (`gapmap._mapper_steps.recentre` moves a new
    frame alone). Valid because only virtual links (identity, ``virtual_std``) place that piece against the rest:
    its prior mean is immaterial, its internal relative poses are kept exactly. The frames moved are the run
    ``first..last`` of the piece's frames, the ones between that no real link reaches (a blurred frame, placed by
    its virtual links alone) going with them (what a replay can name, event ``Recentre`` with ``piece``); when a
    frame of another piece lies in between, nothing moves: the link is an ordinary update and the correction that
    follows places the piece. Returns whether it moved."""
    if m.graph.connected(i, k):
        return False
    moving, anchor, z_am = (k, i, z) if not m.graph.connected(0, k) else (i, k, host.inverse(z))
    if m.graph.connected(0, moving):
        return False
    comps = m.graph.components(m.n)
    piece = np.flatnonzero(comps == comps[moving])
    first, last = int(piece[0]), int(piece[-1])
    span = comps[first: last + 1]
    if not np.all((span == comps[moving]) | (np.asarray(m._degree[first: last + 1]) == 0)):
        return False
    means = m.estimator.means()
    target = host.compose(means[anchor], z_am)
    shift = host.compose(target, host.inverse(means[moving]))
    for f in range(first, last + 1):
        m.estimator.set_mean(f, target if f == moving else host.compose(shift, means[f]))
    m.events.append(Recentre(moving, target, int(anchor), (first, last)))
    return True
