"""A run's progress on disk (`gapmap._run`'s state between frames): the checkpoint (``OUT/checkpoint/``, written
in a background thread at a bounded share of the run's time) and the partial tables (``trajectory.csv``,
``pairs.csv``, ``report.json``, in input frame numbers: `input_frames`)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from ._checkpoint import CHECKPOINT, CheckpointStats, open_checkpoint, write_checkpoint
from ._compile_log import compilations, compile_cache_hits
from ._errors import ConfigError, GapmapError, InputError
from ._input_digest import recorded_digests
from ._keyframes import frame_feed
from ._mapper import OnlineMapper
from ._records import MapResult
from .io import write_json, write_pairs, write_trajectory

_COUNTED = ("frames_received", "frames_dropped")  # the input counts a checkpoint keeps (`FrameReader.counts`)
_CHECKPOINT_VERSION = 2  # 2: the mapped frames' input indices and times ("frames")


class BackgroundWriter:
    """Runs write jobs one at a time in a thread, so a checkpoint is not a latency spike in the loop.

    Why: at 1000 frames a checkpoint writes the 4n x 4n square-root factor (128 MB) and the features of
    every frame; the loop only takes the snapshot (`OnlineMapper.state_dict` copies). ``submit`` waits for
    the previous job first (never two checkpoints in flight, so they land in order); ``wait`` re-raises a
    job's exception in the caller.
    """

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def _run(self, job) -> None:
        try:
            job()
        except BaseException as e:  # noqa: BLE001 - handed to the main thread by wait()
            self._error = e

    def busy(self) -> bool:
        """A job still in flight."""
        return self._thread is not None and self._thread.is_alive()

    def submit(self, job) -> None:
        self.wait()
        self._thread = threading.Thread(target=self._run, args=(job,), name="gapmap-checkpoint")
        self._thread.start()

    def join(self) -> None:
        """Wait for the job in flight without raising (an error is already on its way up)."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            e, self._error = self._error, None
            raise e


def input_frames(result: MapResult, frames: list | None) -> tuple[np.ndarray, list | None]:
    """``(indices (N,), times [N] or None)`` of the mapped frames: ``frames`` holds ``(Frame.index, Frame.time_s)``
    per state, in map order (None: the states are the input's frames 0..N-1); ``times`` is None when no frame
    has a time (stills)."""
    n = len(result.names)
    if frames is None:
        return np.arange(n), None
    if len(frames) != n:
        raise ValueError(f"{len(frames)} input frames for {n} mapped frames")
    times = [t for _, t in frames]
    return np.asarray([k for k, _ in frames], np.int64), (times if any(t is not None for t in times) else None)


def renumber_pieces(report: dict, indices: np.ndarray) -> dict:
    """``report`` with its pieces (``unattached``: ``frames``, ``members``) in input frame indices."""
    pieces = report.get("unattached")
    if pieces:
        report["unattached"] = [p | {"frames": [int(indices[k]) for k in p["frames"]],
                                     **({"members": [int(indices[k]) for k in p["members"]]} if "members" in p else {})}
                                for p in pieces]
    return report


def write_outputs(out: Path, result: MapResult, report: dict, frames: list | None = None, before=None) -> None:
    """``trajectory.csv``, ``pairs.csv``, ``report.json`` (atomic writes); ``frames``: `input_frames`' (the input
    frame of every state): ``frame``, ``time_s`` and the pairs' ``i, j`` are written in input indices;
    ``before(name)`` is called before each file."""
    before = before or (lambda name: None)
    indices, times = input_frames(result, frames)
    extra = {}
    if times is not None:
        extra["time_s"] = [np.nan if t is None else float(t) for t in times]
    if result.std is not None:
        for k, name in enumerate(("std_s", "std_theta", "std_tx", "std_ty")):
            extra[name] = result.std[:, k]
    extra["component"] = np.asarray(result.components, np.int64)
    before("trajectory.csv")
    write_trajectory(out / "trajectory.csv", result.names, result.params, extra, frames=indices)
    before("pairs.csv")
    write_pairs(out / "pairs.csv", [r._asdict() | {"i": int(indices[r.i]), "j": int(indices[r.j])}
                                    for r in result.pairs])
    before("report.json")
    write_json(out / "report.json", report)


def load_checkpoint(out: Path, settings: dict) -> tuple[dict | None, object]:
    """The checkpoint in ``out`` (after `OutputFolder` has checked the folder's manifest and settings) and its
    `gapmap._checkpoint.ChunkLog` (the next checkpoint appends to it)."""
    path = out / CHECKPOINT
    if not path.is_file():
        return None, None
    try:
        ckpt, log = open_checkpoint(path)  # data only, its shapes checked (`gapmap._checkpoint`)
    except OSError as e:
        raise InputError(f"cannot read the checkpoint {path}: {e.strerror or e}; use --force to start over") from None
    except GapmapError as e:
        raise InputError(f"{e}; use --force to start over") from None
    if isinstance(ckpt, dict) and ckpt.get("version") != _CHECKPOINT_VERSION and ckpt.get("settings") == settings:
        raise InputError(f"--resume: the checkpoint in {out} was written by another gapmap version (checkpoint "
                         f"{ckpt.get('version')}, this gapmap writes {_CHECKPOINT_VERSION}); use --force to start over")
    if not isinstance(ckpt, dict) or ckpt.get("version") != _CHECKPOINT_VERSION or ckpt.get("settings") != settings:
        raise ConfigError(f"--resume: the run in {out} used another input or other settings; use --force to "
                          "start over, or the same options")
    return ckpt, log


class Progress:
    """A run's progress on disk: the checkpoint (``OUT/checkpoint/mapper.npz``), the partial tables and the report.

    ``seen``: names of the frames consumed (mapped or rejected), in order; ``rejected``: ``(name, reason)`` of the
    frames the mapper refused; ``frames``: ``(Frame.index, Frame.time_s)`` of every mapped frame, in map order (the
    input frame of each mapper state). A checkpoint never counts a frame it does not hold (``seen`` grows after
    the frame).
    """

    def __init__(self, out: Path, settings: dict, mapper: OnlineMapper, source, t_wall: float):
        self.out, self.path = out, out / CHECKPOINT
        self.settings, self.mapper, self.source = settings, mapper, source
        self.t_wall, self.prior_wall = t_wall, 0.0
        self.seen: list[str] = []
        self.rejected: list[tuple[str, str]] = []
        self.frames: list[tuple[int, float | None]] = []
        self.digests: list[str] = []  # `frame_digest` of every frame in ``seen`` ("" : unknown)
        self.recorded: list[str] | None = None  # the checkpoint's (`check_resumed`)
        self.consumed = 0  # frames consumed before this session (from the checkpoint)
        self.writer = BackgroundWriter()
        self.feed = frame_feed(mapper.cfg, source.kind, mapper)  # keyframes, or every frame (`gapmap._keyframes`)
        self.log, self.stats = None, CheckpointStats()  # the chunk log the next checkpoint appends to; its costs
        self._c0, self._h0 = compilations(), compile_cache_hits()
        self._next_at = 0.0  # perf_counter time before which no background checkpoint starts (`due`)
        self.share = float(mapper.cfg["run"]["checkpoint_share"])  # `due`: 1 = every due frame, waiting for the writer
        self.counts = dict  # the input's counts for the report (`FrameReader.counts`)

    def restore(self, ckpt: dict, log=None, read_s: float | None = None) -> None:
        self.log, self.stats.read_s = log, read_s
        try:
            self.mapper.load_state_dict(ckpt["mapper"])
        except GapmapError as e:  # `OnlineMapper.load_state_dict`'s own checks
            raise InputError(f"the checkpoint {self.path} does not fit this mapper ({e}); use --force to start "
                             "over") from None
        except (KeyError, TypeError, ValueError, IndexError, AssertionError) as e:  # checked, yet inconsistent
            raise InputError(f"the checkpoint {self.path} does not fit this mapper ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else '-'}); "
                             "use --force to start over") from None
        self.consumed, self.prior_wall = int(ckpt["consumed"]), float(ckpt["wall_s"])
        self.rejected[:] = list(ckpt["rejected"])
        self.seen[:] = list(ckpt["seen"])
        self.recorded = recorded_digests(ckpt)
        self.digests[:] = self.recorded or [""] * len(self.seen)
        self.frames[:] = [(int(k), t) for k, t in ckpt["frames"]]
        self.feed.load_state_dict(ckpt.get("keyframes"))
        self._c0, self._h0 = compilations(), compile_cache_hits()

    def report(self, complete: bool) -> dict:
        rep = renumber_pieces(self.mapper.report(), np.asarray([k for k, _ in self.frames], np.int64))
        skipped = [{"name": n, "reason": r} for n, r in list(self.source.skipped) + self.rejected]
        rep.update(complete=complete, method="proposed", input=self.settings["input"], skipped_frames=skipped,
                   camera=self.source.camera, decoding=getattr(self.source, "decoding", None),
                   keyframes=self.feed.summary(), checkpoints=self.stats.as_dict(),
                   wall_s=self.prior_wall + time.perf_counter() - self.t_wall,
                   jit_compilations_process=compilations() - self._c0,
                   jit_cache_loads_process=compile_cache_hits() - self._h0, **self.counts())
        return rep

    def _record(self, complete: bool) -> dict:
        return {"version": _CHECKPOINT_VERSION, "settings": self.settings, "consumed": len(self.seen),
                "seen": list(self.seen), "seen_digests": list(self.digests), "rejected": list(self.rejected),
                "frames": list(self.frames), "complete": complete, "keyframes": self.feed.state_dict(),
                "mapper": self.mapper.state_dict(), "wall_s": self.prior_wall + time.perf_counter() - self.t_wall,
                # a live input's counts, earlier sessions' included (`FrameReader.continue_after`)
                "input_counts": {k: v for k, v in self.counts().items() if k in _COUNTED}}

    def checkpoint(self, complete: bool) -> None:
        self.writer.wait()
        self.log = write_checkpoint(self.path, self._record(complete), self.log)

    def due(self) -> bool:
        """Whether a background checkpoint may start now: the last one is written and the mapping since it has
        taken at least ``1 / run.checkpoint_share - 1`` times what it cost. A checkpoint grows with the survey (the
        features of every frame: ~90 MiB at 1000 frames) while ``run.checkpoint_every`` counts frames; without
        this bound the writer of a long dive never rested, and the loop waited for it at every due frame.
        ``checkpoint_share = 1``: always (`in_background` waits for the previous one), so the checkpoints fall on
        the same frames on any machine."""
        return self.share >= 1.0 or (not self.writer.busy() and time.perf_counter() >= self._next_at)

    def in_background(self) -> None:
        """Checkpoint, then the partial tables (in that order: tables never run ahead of the checkpoint)."""
        t0 = time.perf_counter()
        record, result, rep = self._record(False), self.mapper.result(), self.report(False)
        out, frames, snapshot_s = self.out, list(self.frames), time.perf_counter() - t0

        def job():
            t = time.perf_counter()
            self.log = write_checkpoint(self.path, record, self.log)  # the items since the last one, then the head
            self.stats.add(self.log, snapshot_s)
            write_outputs(out, result, rep, frames)
            cost = snapshot_s + time.perf_counter() - t
            self._next_at = time.perf_counter() + cost * (1.0 / self.share - 1.0)

        self._next_at = float("inf")  # until the job has measured itself
        self.writer.submit(job)

    def stop_here(self) -> dict:
        """A consistent stop between frames: checkpoint and partial tables, synchronously."""
        self.writer.wait()
        if self.mapper.n:
            self.checkpoint(False)
            write_outputs(self.out, self.mapper.result(), self.report(False), self.frames)
        return self.report(False)
