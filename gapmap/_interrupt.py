"""Interrupts that never leave a half-mapped frame: SIGINT / SIGTERM are deferred to the next safe point.

Why: a ``KeyboardInterrupt`` raised inside ``OnlineMapper.add_frame`` leaves the mapper half-updated (the frame
appended, its loop updates not); checkpointing that state lost the frame on ``--resume`` and changed the map
(issue 12). Inside `deferred_signals` the first SIGINT or SIGTERM only records itself; the driver polls
``requested`` at its safe points (between frames, and after the last one before each long stage: `gapmap._run`),
saves what is consistent and raises `Interrupted`. A second signal raises
`Interrupted` at once (an impatient user): the driver then saves nothing, the last checkpoint on disk is
consistent and ``--resume`` continues from it, as after ``kill -9``.

The handlers never raise inside a garbage-collector callback or a finalizer (JAX's ``_xla_gc_callback`` runs at
every collection): an exception raised there is printed as "Exception ignored" and lost, and the run went on to
exit 0. A signal that lands there is sent again a moment later, so it reaches ordinary code; one raised where
Python drops exceptions in other ways (a weakref callback) reaches ``sys.unraisablehook``, which sends it again. `immediate_signals`
(the CLI's whole command) turns SIGINT / SIGTERM into `Interrupted` that way before the driver installs its
deferred handlers; `stoppable` marks a stage that may stop anywhere (rendering: the last checkpoint is complete),
where `poll` raises `Interrupted` for a recorded signal.

`pause_point` is a test hook (inert unless ``GAPMAP_TEST_PAUSE_AT`` is set): it holds the run at a named stage
until a signal is recorded, so a test can signal or ``SIGKILL`` a real ``gapmap run`` at exactly that stage.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from typing import Iterator

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """The run stopped on a signal (``signum``); the CLI exits 128 + signum."""

    def __init__(self, signum: int = signal.SIGINT, saved: bool = False, told: bool = False) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum, self.saved = signum, saved
        self.told = told  # the driver has said what it kept (the CLI then prints nothing more)


RESEND_S = 0.05  # a signal that landed in a callback is sent again after this


def _in_callback(frame) -> bool:
    """Whether ``frame`` (where a signal handler interrupted the main thread) runs inside a garbage-collector
    callback or a finalizer, where an exception is printed and dropped."""
    codes = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        if frame.f_code in codes or frame.f_code.co_name in ("__del__", "_xla_gc_callback"):
            return True
        frame = frame.f_back
    return False


def _resend(signum: int) -> None:
    """Send ``signum`` to this process again shortly (from a timer thread: the main thread has left the callback)."""
    t = threading.Timer(RESEND_S, os.kill, (os.getpid(), signum))
    t.daemon = True
    t.start()


class SignalState:
    """What `deferred_signals` yields: ``requested`` is the first signal's number, or None.

    ``deferred``: the first signal only records itself (`deferred_signals`), a second raises `Interrupted`; else
    the first raises (`immediate_signals`). ``stoppable``: the depth of `stoppable` blocks, where `poll` raises."""

    def __init__(self, deferred: bool = True) -> None:
        self.requested: int | None = None
        self.deferred = deferred
        self.stoppable = 0

    def handler(self, signum, frame) -> None:
        if self.deferred and self.requested is None:
            self.requested = signum
            return
        if _in_callback(frame):  # raising here would be lost: raise it again outside
            _resend(signum)
            return
        self.requested = self.requested or signum
        raise Interrupted(signum)


_ACTIVE: list[SignalState] = []  # the states of the `deferred_signals` blocks running, innermost last
_REACHED: dict[str, int] = {}  # pause_point: how often each stage was reached in this process
PAUSE_TIMEOUT_S = 300.0


@contextmanager
def immediate_signals() -> Iterator[SignalState]:
    """SIGINT / SIGTERM raise `Interrupted` while the block runs, never inside a callback (module docstring)."""
    with _handled(SignalState(deferred=False)) as state:
        yield state


@contextmanager
def deferred_signals() -> Iterator[SignalState]:
    """Defer SIGINT / SIGTERM while the block runs (main thread only; elsewhere signals cannot be caught)."""
    with _handled(SignalState(deferred=True)) as state:
        yield state


@contextmanager
def stoppable() -> Iterator[None]:
    """A stage that may stop at any `poll` (nothing half-written is kept: rendering once the tables are saved)."""
    state = _ACTIVE[-1] if _ACTIVE else None
    if state is not None:
        state.stoppable += 1
    try:
        yield
    finally:
        if state is not None:
            state.stoppable -= 1


def poll() -> None:
    """A safe point inside a long stage: raise `Interrupted` when a signal was recorded and the stage is
    `stoppable` (elsewhere the driver's own safe points handle it)."""
    state = _ACTIVE[-1] if _ACTIVE else None
    if state is not None and state.stoppable and state.requested is not None:
        raise Interrupted(state.requested)


@contextmanager
def _handled(state: SignalState) -> Iterator[SignalState]:
    if threading.current_thread() is not threading.main_thread():
        yield state
        return
    previous = {s: signal.getsignal(s) for s in _SIGNALS}
    for s in _SIGNALS:
        signal.signal(s, state.handler)
    _ACTIVE.append(state)
    hook = sys.unraisablehook

    def unraisable(u) -> None:  # raised where Python drops exceptions (a weakref callback, ...): send it again
        if isinstance(u.exc_value, Interrupted):
            _resend(u.exc_value.signum)
        else:
            hook(u)

    sys.unraisablehook = unraisable
    try:
        yield state
    finally:
        sys.unraisablehook = hook
        _ACTIVE.remove(state)
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def pause_point(stage: str) -> None:
    """A test hook, inert unless ``GAPMAP_TEST_PAUSE_AT=STAGE[@N]``: the N-th time (default the first) this process
    reaches ``stage``, print ``gapmap-test: paused at STAGE@N`` on stderr and wait there (any thread) until the run's
    `deferred_signals` records a signal, or ``PAUSE_TIMEOUT_S``. A test waits for the line, then sends SIGINT /
    SIGTERM (the run goes on to its next safe point and stops there) or SIGKILL (the process dies at the stage).
    The stages are `gapmap._run`'s (its module docstring)."""
    want = os.environ.get("GAPMAP_TEST_PAUSE_AT")
    if not want:
        return
    n = _REACHED[stage] = _REACHED.get(stage, 0) + 1
    name, _, nth = want.rpartition("@") if "@" in want else (want, "", "1")
    if name != stage or n != int(nth):
        return
    print(f"gapmap-test: paused at {stage}@{n}", file=sys.stderr, flush=True)
    state, t0 = (_ACTIVE or [None])[-1], time.monotonic()
    while (state is None or state.requested is None) and time.monotonic() - t0 < PAUSE_TIMEOUT_S:
        time.sleep(0.005)  # the handler runs in the main thread between these sleeps (or after this one's)
