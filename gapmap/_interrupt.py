"""Interrupts that never leave a half-mapped frame: SIGINT / SIGTERM are deferred to a frame boundary.

Why: a ``KeyboardInterrupt`` raised inside ``OnlineMapper.add_frame`` leaves the mapper half-updated (the frame
appended, its loop updates not); checkpointing that state lost the frame on ``--resume`` and changed the map
(issue 12). Inside `deferred_signals` the first SIGINT or SIGTERM only records itself; the driver polls
``requested`` between frames, checkpoints a consistent state and raises `Interrupted`. A second signal raises
`Interrupted` at once (an impatient user): the driver then saves nothing, the last checkpoint on disk is
consistent and ``--resume`` continues from it, as after ``kill -9``.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """The run stopped on a signal (``signum``); the CLI exits 128 + signum."""

    def __init__(self, signum: int = signal.SIGINT, saved: bool = False) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum, self.saved = signum, saved


class SignalState:
    """What `deferred_signals` yields: ``requested`` is the first signal's number, or None."""

    def __init__(self) -> None:
        self.requested: int | None = None

    def handler(self, signum, _frame) -> None:
        if self.requested is not None:
            raise Interrupted(signum)
        self.requested = signum


@contextmanager
def deferred_signals() -> Iterator[SignalState]:
    """Defer SIGINT / SIGTERM while the block runs (main thread only; elsewhere signals cannot be caught)."""
    state = SignalState()
    if threading.current_thread() is not threading.main_thread():
        yield state
        return
    previous = {s: signal.getsignal(s) for s in _SIGNALS}
    for s in _SIGNALS:
        signal.signal(s, state.handler)
    try:
        yield state
    finally:
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
