"""The loop path off the frame's critical path: second chances matched in a worker thread (``loop.defer_frames``).

Why: a second chance (the loop path's SIFT features of both frames, their matching and the photometric
refinement, `CachedFrontEnd.match_strong`) costs 40-70 ms on this 2-core machine, twice a typical frame; done
inline it was most of the frames over 50 ms of a rough survey (issue 14). SLAM systems run loop closing beside
tracking for the same reason.

Deterministic all the same: frame k asks, the match runs in the worker (a pure function of the two frames), and
its outcome is integrated when frame ``k + defer_frames`` arrives (or by ``finish``), waiting there if the
worker is not done. So the map never depends on the worker's speed, a cache hit or a resume; only the latency
does. A frame asks none while a bridge of its own piece is in flight (after a jump the segment's first frame
asks; the frames after it, linked to it, wait for that outcome instead of asking the same again), so the worker
keeps up on a survey whose jumps are apart; where every frame is a piece of its own (a shuffled survey) every
frame asks, and the mapper waits for the worker as it would have waited inline.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable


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
