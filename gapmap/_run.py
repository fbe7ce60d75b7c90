"""The driver: `run_mapping` maps a `FrameSource` with the `OnlineMapper` and writes the outputs of INTERFACE.md.

Output folder ``OUT``: ``trajectory.csv`` (``frame, filename, s, theta, tx, ty``, then ``time_s`` for a video,
then ``std_s, std_theta, std_tx, std_ty, component``), ``pairs.csv``, ``report.json``, ``mosaic.png``,
``trajectory.png``, ``events.npz`` (the mapper's replay log, `gapmap._checkpoint`), ``cache/`` (the match cache,
unless ``--cache-dir``) and ``checkpoint/``.

Frame numbers in the files: the mapper numbers its states 0..N-1 in the order it mapped them (``events.npz``
keeps those); the driver keeps each state's input frame (`gapmap.io.Frame.index`, its place among ALL frames of
the input, and ``time_s``) and writes that: ``trajectory.csv``'s ``frame``, ``pairs.csv``'s ``i`` and ``j`` and
``report.json``'s pieces (``unattached``) are input frame indices, so with ``--every``, a range or skipped frames
they still line up with the input and its truth (`input_frames`).

Crash safety: every ``run.checkpoint_every`` mapped frames (later when the last checkpoint is still being written
or the checkpoints would take more than ``CHECKPOINT_SHARE`` of the time; and on SIGINT / SIGTERM, and at the end) the mapper
state is written to ``OUT/checkpoint/mapper.npz`` (data only, `gapmap._checkpoint`) and the partial tables are rewritten, each by a temporary file
and an atomic rename, so a killed run (``kill -9`` too) leaves the last checkpoint and consistent tables
(``report.json``: ``"complete": false``). Signals are deferred to the next safe point (`gapmap._interrupt`): a frame
boundary (a checkpoint never holds a half-mapped frame), before the final correction (the same, every frame saved),
before the mosaic and before ``events.npz`` (the last checkpoint is kept); once the final tables are being written
the run finishes them. ``resume=True`` reloads the checkpoint, checks that the input and
settings are the same, skips the frames already mapped and continues: the mapper is deterministic, so the result
equals an uninterrupted run's. ``"complete": true`` only when every selected frame is in the map or listed in
``skipped_frames`` with its reason.

The output folder follows `gapmap._outdir` (manifest, lock; ``--resume`` only into a gapmap run of the same
input and settings, ``--force`` only over files gapmap wrote; the match cache in ``OUT/cache`` is kept, it is
valid for any run with the same front-end settings). Settings (`gapmap._schema.validate`), input and the output
folder are checked before anything is written; a run that fails before its first checkpoint leaves the folder as
it found it. Write failures are one line (``cannot write PATH: reason``) and keep the last checkpoint.

Test hook stages (`gapmap._interrupt.pause_point`): ``start`` (the CLI, before the command), ``frame`` (a frame
mapped, before its boundary's signal check), ``replace:NAME`` (a data file's temporary file written, before its
rename: ``mapper.npz`` is the checkpoint, written in a thread during the frames), ``finish`` (before the final
correction), ``mosaic``, ``tile`` (each mosaic tile: the rendering stops at the next), ``events``, then
``write:NAME`` before each of ``trajectory.csv``, ``pairs.csv``, ``report.json`` and the final ``checkpoint``.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from ._cache import MatchCache
from ._checkpoint import (CHECKPOINT, EVENTS, LEGACY_FILES, legacy_files, read_checkpoint, write_checkpoint,
                          write_events)
from ._config import Config
from ._errors import ConfigError, GapmapError, InputError
from ._interrupt import Interrupted, deferred_signals, pause_point, stoppable
from ._compile_log import compilations
from ._mapper import OnlineMapper
from ._records import MapResult
from ._outdir import OutputFolder, note, temporaries, writing
from ._schema import validate
from ._survey_checks import check_frame_size, check_survey_memory  # noqa: F401  (API)
from .io import open_frames, render_mosaic, render_trajectory, write_json, write_pairs, write_trajectory

OUTPUT_FILES = ("trajectory.csv", "pairs.csv", "report.json", "mosaic.png", "mosaic.pgw", "seams.png", "flatfield.png",
                "trajectory.png", EVENTS, "metrics.json",
                # the tiled full-resolution mosaic (mosaic.tiled): pyramidal TIFF + world file, Deep Zoom + viewer
                "mosaic.tif", "mosaic.tfw", "mosaic.dzi", "mosaic_files", "mosaic.html")
# what `--force` may remove (the match cache stays: still valid), the pickles of an older gapmap included
RUN_FILES = (*OUTPUT_FILES, CHECKPOINT.as_posix(), *LEGACY_FILES)
# what a run claims in its folder's manifest (`gapmap._outdir.OutputFolder.claim`) before writing it
_TABLES = (CHECKPOINT.as_posix(), "trajectory.csv", "pairs.csv", "report.json", "metrics.json")
_PICTURES = ("mosaic.png", "mosaic.pgw", "seams.png", "flatfield.png", "trajectory.png",
             "mosaic.tif", "mosaic.tfw", "mosaic.dzi", "mosaic_files", "mosaic.html")
# at most this share of a run's time goes to background checkpoints (`_Progress.due`)
CHECKPOINT_SHARE = 0.1
_CHECKPOINT_VERSION = 2  # 2: the mapped frames' input indices and times ("frames")


def enable_jit_cache(cfg: Config) -> Path | None:
    """Point JAX's persistent compilation cache at ``run.jit_cache_dir`` (when ``run.jit_cache``)."""
    if not cfg["run"]["jit_cache"]:
        return None
    d = cfg["run"]["jit_cache_dir"] or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "gapmap", "jax")
    try:
        Path(d).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable cache only costs compile time
    import jax

    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return Path(d)


_warn = note  # a warning reaches stderr under --quiet too (it is not progress)


def prepare_out_dir(out_dir: str | Path, resume: bool = False, force: bool = False, kind: str = "folder",
                    settings: dict | None = None) -> Path:
    """Check and create ``out_dir`` for a command that writes several runs into it (``demo``): the rules of
    `gapmap._outdir.OutputFolder` (fresh, or ``force`` on a folder gapmap wrote), its lock released at once."""
    folder = OutputFolder(out_dir, kind, settings or {}, OUTPUT_FILES, resume=resume, force=force)
    folder.release()
    return folder.path


class _BackgroundWriter:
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


def render_outputs(out: Path, source, result: MapResult, cfg: Config, quiet: bool = False,
                   title: str | None = None) -> dict:
    """``mosaic.png`` (frames re-read from ``source``) and ``trajectory.png``; returns the mosaic info."""
    index = {name: k for k, name in enumerate(result.names)}

    def frames():
        for fr in source:
            k = index.get(fr.name)
            if k is not None:
                yield k, fr.image

    m = cfg["mosaic"]
    info = render_mosaic(out / "mosaic.png", result.params, result.image_size, frames(), config=m)
    if info["warning"]:  # a warning, not progress: --quiet does not hide it
        _warn(info["warning"])
    render_trajectory(out / "trajectory.png", result.params, result.image_size, result.pairs, result.marginals,
                      result.components, title=title)
    return info


def _input_digest(source) -> str | None:
    """Names and sizes of the selected files (or the video's): a changed input is another run's input."""
    import hashlib

    paths = getattr(source, "files", None) or ([source.video] if getattr(source, "video", None) else [])
    try:
        listing = [(Path(p).name, Path(p).stat().st_size) for p in paths]
    except OSError:
        return None
    return hashlib.sha256(json.dumps(listing).encode()).hexdigest()[:16] if listing else None


def _calibration_setting(source) -> dict:
    """The lens calibration of the settings, only when there is one (a run without keeps its manifest as it was)."""
    cal = getattr(source, "calibration", None)
    return {} if cal is None else {"calibration": cal.to_dict()}


def _topic_setting(source) -> dict:
    """A ROS bag's image topic (another topic of the same bag is another run's input)."""
    topic = getattr(source, "topic", None)
    return {} if topic is None else {"topic": topic}


def _settings(input, cfg: Config, seed: int, every: int, start, end, source=None) -> dict:
    return {"input": str(Path(os.fspath(input)).resolve()) if Path(os.fspath(input)).exists() else str(input),
            "input_digest": None if source is None else _input_digest(source),
            # every section that changes the result (run.* and mosaic.* do not: a resume may change them)
            "config": json.loads(json.dumps({k: v for k, v in cfg.items() if k not in ("run", "mosaic")})),
            "seed": int(seed), "every": int(every),
            "start": None if start is None else str(start), "end": None if end is None else str(end),
            } | _calibration_setting(source) | _topic_setting(source)


def _progress(total: int | None, initial: int, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=quiet, unit="frame", file=sys.stderr, dynamic_ncols=True,
                desc="mapping", leave=True)


def run_mapping(input, out_dir, cfg: Config, *, cache_dir=None, seed: int = 0, resume: bool = False,
                force: bool = False, quiet: bool = True, every: int = 1, start=None, end=None,
                render: bool = True, stop_after: int | None = None, calibration=None, topic: str | None = None,
                camera_info: str | bool | None = None) -> dict:
    """Map ``input`` (folder, glob, video or ROS bag) online into ``out_dir``; returns the report (``report.json``).

    ``calibration``: a `gapmap.io.Calibration` or its file: every frame is undistorted as it is read (INTERFACE.md,
    Geometry); the manifest records it, so ``resume`` with another calibration is refused. ``topic`` /
    ``camera_info``: a ROS bag's image topic and CameraInfo topic (`gapmap.io.open_frames`; the camera_info's
    calibration serves when no ``calibration`` is given).

    ``cache_dir``: the match cache (default ``out_dir/cache``; ``run.cache = false`` disables it).
    ``stop_after``: map at most this many new frames, checkpoint and return (``"complete": false``), for
    tests of ``resume`` and for mapping a long survey in sessions.

    Order: settings, input and output folder are checked before anything is written (`gapmap._outdir`);
    SIGINT / SIGTERM stop at the next safe point (module docstring: a frame boundary or the final correction with a
    checkpoint, the mosaic or ``events.npz`` with the last one kept), then raise `Interrupted`; a write failure is
    one `GapmapError` line and keeps the last checkpoint.
    """
    t_wall = time.perf_counter()
    validate(cfg)
    every_n = int(cfg["run"]["checkpoint_every"])
    source = open_frames(input, every=every, start=start, end=end,  # bad input fails before OUT is touched
                         calibration=calibration, topic=topic, camera_info=camera_info)
    check_frame_size(source)
    try:
        check_survey_memory(len(source), cfg)
    except TypeError:  # a video that does not say how many frames it has
        pass
    settings = _settings(input, cfg, seed, every, start, end, source)
    if resume and not (Path(out_dir) / CHECKPOINT).is_file() and legacy_files(Path(out_dir)):
        raise InputError(f"--resume: {out_dir} holds a checkpoint of an older gapmap ({legacy_files(Path(out_dir))[0]}, "
                         "a format this version never opens); use --force to start over")
    own_cache = cache_dir is None and cfg["run"]["cache"]
    if own_cache and (Path(out_dir) / "cache").is_symlink():  # the cache would be written outside the folder
        raise InputError(f"{Path(out_dir) / 'cache'} is a symbolic link: the match cache is written only inside "
                         "the output folder; remove the link, or name the cache with --cache-dir")
    folder = OutputFolder(out_dir, "run", settings, RUN_FILES, resume=resume, force=force, claims=True,
                          keep=("cache",) if own_cache else ())
    out = folder.path
    try:
        with deferred_signals() as signals, writing(str(out)), ExitStack() as closing:
            rep = _map(source, folder, closing, cfg, settings, signals, cache_dir=cache_dir, seed=seed,
                       resume=resume, quiet=quiet, render=render, stop_after=stop_after, every_n=every_n,
                       t_wall=t_wall)
            folder.settle()  # the manifest names what this run wrote, no more
            return rep
    except BaseException:
        if not (out / CHECKPOINT).is_file():
            folder.restore()  # nothing mapped: the folder (a --force run's predecessor too) goes back as it was
        raise
    finally:
        folder.release()


def _remove_stale_temporaries(out: Path) -> None:
    """The temporary files of a killed run's atomic writes (``.NAME.tmpPID``, ``.STEM.tmp.png``): the folder is
    locked by this run, so nothing is writing them."""
    for name in RUN_FILES:
        p = out / name
        for tmp in temporaries(p):
            if tmp.is_file():
                tmp.unlink()


def _load_checkpoint(out: Path, settings: dict) -> dict | None:
    """The checkpoint in ``out`` (after `OutputFolder` has checked the folder's manifest and settings)."""
    path = out / CHECKPOINT
    if not path.is_file():
        return None
    try:
        ckpt = read_checkpoint(path)  # data only, its shapes checked (`gapmap._checkpoint`)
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
    return ckpt


class _Progress:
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
        self.consumed = 0  # frames consumed before this session (from the checkpoint)
        self.writer = _BackgroundWriter()
        self._c0 = compilations()
        self._next_at = 0.0  # perf_counter time before which no background checkpoint starts (`due`)

    def restore(self, ckpt: dict) -> None:
        try:
            self.mapper.load_state_dict(ckpt["mapper"])
        except (KeyError, TypeError, ValueError, IndexError, AssertionError) as e:  # checked, yet inconsistent
            raise InputError(f"the checkpoint {self.path} does not fit this mapper ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else '-'}); "
                             "use --force to start over") from None
        self.consumed, self.prior_wall = int(ckpt["consumed"]), float(ckpt["wall_s"])
        self.rejected[:] = list(ckpt["rejected"])
        self.seen[:] = list(ckpt["seen"])
        self.frames[:] = [(int(k), t) for k, t in ckpt["frames"]]
        self._c0 = compilations()

    def report(self, complete: bool) -> dict:
        rep = renumber_pieces(self.mapper.report(), np.asarray([k for k, _ in self.frames], np.int64))
        skipped = [{"name": n, "reason": r} for n, r in list(self.source.skipped) + self.rejected]
        rep.update(complete=complete, method="proposed", input=self.settings["input"], skipped_frames=skipped,
                   camera=self.source.camera,
                   wall_s=self.prior_wall + time.perf_counter() - self.t_wall,
                   jit_compilations_process=compilations() - self._c0)
        return rep

    def _record(self, complete: bool) -> dict:
        return {"version": _CHECKPOINT_VERSION, "settings": self.settings, "consumed": len(self.seen),
                "seen": list(self.seen), "rejected": list(self.rejected), "frames": list(self.frames),
                "complete": complete,
                "mapper": self.mapper.state_dict(), "wall_s": self.prior_wall + time.perf_counter() - self.t_wall}

    def checkpoint(self, complete: bool) -> None:
        self.writer.wait()
        write_checkpoint(self.path, self._record(complete))

    def due(self) -> bool:
        """Whether a background checkpoint may start now: the last one is written and the mapping since it has
        taken at least ``1 / CHECKPOINT_SHARE - 1`` times what it cost. A checkpoint grows with the survey (the
        features of every frame: ~90 MiB at 1000 frames) while ``run.checkpoint_every`` counts frames; without
        this bound the writer of a long dive never rested, and the loop waited for it at every due frame."""
        return not self.writer.busy() and time.perf_counter() >= self._next_at

    def in_background(self) -> None:
        """Checkpoint, then the partial tables (in that order: tables never run ahead of the checkpoint)."""
        t0 = time.perf_counter()
        record, result, rep = self._record(False), self.mapper.result(), self.report(False)
        out, frames, snapshot_s = self.out, list(self.frames), time.perf_counter() - t0

        def job():
            t = time.perf_counter()
            write_checkpoint(self.path, record)
            write_outputs(out, result, rep, frames)
            cost = snapshot_s + time.perf_counter() - t
            self._next_at = time.perf_counter() + cost * (1.0 / CHECKPOINT_SHARE - 1.0)

        self._next_at = float("inf")  # until the job has measured itself
        self.writer.submit(job)

    def stop_here(self) -> dict:
        """A consistent stop between frames: checkpoint and partial tables, synchronously."""
        self.writer.wait()
        if self.mapper.n:
            self.checkpoint(False)
            write_outputs(self.out, self.mapper.result(), self.report(False), self.frames)
        return self.report(False)


def _map(source, folder: OutputFolder, closing: ExitStack, cfg: Config, settings: dict, signals, *, cache_dir,
         seed, resume, quiet, render, stop_after, every_n, t_wall) -> dict:
    """The body of `run_mapping` once the folder is ours (locked, manifest written); ``closing`` closes the match
    cache when the run ends (its write-ahead log merged: the folder does not change after gapmap exits). Every
    file is claimed in the manifest before it is written (`OutputFolder.claim`)."""
    out = folder.path
    _remove_stale_temporaries(out)
    ckpt = _load_checkpoint(out, settings) if resume else None
    if ckpt is not None and ckpt.get("complete") and _report_complete(out):
        if not quiet:
            print(f"gapmap: the run in {out} is already complete", file=sys.stderr)
        with open(out / "report.json") as f:
            return json.load(f)
    enable_jit_cache(cfg)
    cache = None
    if cfg["run"]["cache"]:
        cache = MatchCache(cache_dir if cache_dir is not None else out / "cache")
        closing.callback(cache.close)
    try:
        total = len(source)
    except TypeError:
        total = None
    mapper = OnlineMapper(cfg, cache=cache, seed=seed, expected_frames=total)
    folder.claim(*_TABLES)
    progress = _Progress(out, settings, mapper, source, t_wall)
    if ckpt is not None:
        progress.restore(ckpt)
    done, seen, rejected, mapped = progress.consumed, progress.seen, progress.rejected, progress.frames
    bar = _progress(total, done, quiet)

    def stop_here() -> dict:
        bar.close()
        return progress.stop_here()

    warned = 0  # source.skipped entries already warned about

    def warn_skipped() -> None:
        nonlocal warned
        for name, reason in source.skipped[warned:]:
            _warn(f"skipped frame {name}: {reason}")
        warned = len(source.skipped)

    consumed = 0
    new = 0  # frames mapped in this session
    try:
        for fr in source:
            warn_skipped()
            consumed += 1
            if consumed <= done:  # mapped before the checkpoint
                if fr.name != seen[consumed - 1]:
                    raise InputError(f"--resume: frame {fr.name} is not where the checkpoint expects it; the input "
                                     "changed (use --force to start over)")
                continue
            try:
                r = mapper.add_frame(fr.image, fr.name)
            except InputError as e:
                rejected.append((fr.name, str(e)))
                _warn(f"skipped frame {fr.name}: {e}")
                r = None
            seen.append(fr.name)  # after the frame: a checkpoint never counts a frame it does not hold
            bar.update(1)
            if r is not None:
                mapped.append((int(fr.index), fr.time_s))
                new += 1
                if not quiet:
                    bar.set_postfix(flag=r.flag, pairs=mapper.counts["successfully_matched_pairs"],
                                    ms=f"{r.latency_s * 1e3:.0f}", refresh=False)
            pause_point("frame")
            if signals.requested is not None:
                stop_here()
                if mapper.n:
                    print(f"gapmap: interrupted; progress saved in {out} (continue with --resume)", file=sys.stderr)
                raise Interrupted(signals.requested, saved=True, told=bool(mapper.n))
            if stop_after is not None and new >= stop_after:
                return stop_here()
            if r is not None and mapper.n % every_n == 0 and progress.due():
                progress.in_background()
        warn_skipped()
    except Interrupted as e:
        if not e.saved:  # a second signal mid-frame: the mapper may be half-updated, the last checkpoint is not
            bar.close()
            progress.writer.wait()
            print(f"gapmap: stopped; the last checkpoint in {out} is kept (continue with --resume)", file=sys.stderr)
            e.told = True
        raise
    except BaseException:
        progress.writer.join()  # no write lands after the error (the folder may be restored next)
        raise
    bar.close()
    progress.writer.wait()
    if mapper.n == 0:
        first = (list(source.skipped) + rejected)[:1]
        raise InputError("no frame could be mapped" + (f" ({first[0][0]}: {first[0][1]})" if first else ""))

    def stop_point(stage: str) -> None:
        """A safe point after the last frame: a signal recorded since stops the run here."""
        pause_point(stage)
        if signals.requested is None:
            return
        saved = stage == "finish"  # before the final correction the mapper still is a frame boundary's
        if saved:
            progress.stop_here()
        print(f"gapmap: interrupted; {'progress saved' if saved else 'the last checkpoint is kept'} in {out} "
              "(continue with --resume)", file=sys.stderr)
        raise Interrupted(signals.requested, saved=saved, told=True)

    stop_point("finish")
    mapper.finish()
    result = mapper.result()
    # complete = every selected frame is in the map or listed as skipped with its reason
    accounted = len(result.names) + len(rejected) == len(seen) and (total is None or len(seen) + len(source.skipped) == total)
    if not accounted:
        _warn(f"{len(seen) + len(source.skipped)} frames read, {len(result.names)} mapped and "
              f"{len(rejected) + len(source.skipped)} skipped: the run is not complete")
    rep = progress.report(accounted)
    if render:
        stop_point("mosaic")
        folder.claim(*_PICTURES)
        t = time.perf_counter()
        try:
            with stoppable():  # a signal stops the rendering at its next tile or frame
                info = render_outputs(out, source, result, cfg, quiet=quiet)
        except Interrupted as e:
            print(f"gapmap: interrupted; the last checkpoint is kept in {out} (continue with --resume)", file=sys.stderr)
            raise Interrupted(e.signum, told=True) from None
        rep["render_s"] = time.perf_counter() - t
        rep["mosaic"] = info["report"]  # size, scale, warning, origin, world_file (= mosaic.pgw), method, ...
    stop_point("events")
    folder.claim(EVENTS)
    write_events(out / EVENTS, mapper.events)
    # from here the run finishes (a signal waits for the end): report.json says complete only once every table is there
    write_outputs(out, result, rep, mapped, before=lambda name: pause_point(f"write:{name}"))
    pause_point("write:checkpoint")
    progress.checkpoint(accounted)
    return rep


def _report_complete(out: Path) -> bool:
    try:
        return bool(json.loads((out / "report.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False
