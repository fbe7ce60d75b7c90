"""The driver: `run_mapping` maps a `FrameSource` with the `OnlineMapper` and writes the outputs of INTERFACE.md.

Output folder ``OUT``: ``trajectory.csv`` (``frame, filename, s, theta, tx, ty``, then ``time_s`` for a video,
then ``std_s, std_theta, std_tx, std_ty, component``), ``pairs.csv``, ``report.json``, ``mosaic.png``,
``trajectory.png``, ``events.npz`` (the mapper's replay log, `gapmap._checkpoint`), ``cache/`` (the match cache,
unless ``--cache-dir``) and ``checkpoint/``; for a camera, stream or pipeline ``frames/`` (the mapped frames, which the
input cannot give again: `gapmap.io._sources`). Frames come through a `FrameReader` (a thread decoding ahead; a live
input's drop policy).

Frame numbers in the files: the mapper numbers its states 0..N-1 in the order it mapped them (``events.npz``
keeps those); the driver keeps each state's input frame (`gapmap.io.Frame.index`, its place among ALL frames of
the input, and ``time_s``) and writes that: ``trajectory.csv``'s ``frame``, ``pairs.csv``'s ``i`` and ``j`` and
``report.json``'s pieces (``unattached``) are input frame indices, so with ``--every``, a range or skipped frames
they still line up with the input and its truth (`input_frames`). The frames reach the mapper through the run's
feed (`gapmap._keyframes`): for a video or a bag only keyframes become states, the other frames are tracked;
``seen`` and the checkpoint count the frames the feed has settled, so a resume replays the ones it still held.

Crash safety: every ``run.checkpoint_every`` input frames read (a video's tracked frames count too; later when the
last checkpoint is still being written or they would take more than ``run.checkpoint_share`` of the time; and on
SIGINT / SIGTERM, and at the end) the mapper state is written to ``OUT/checkpoint/mapper.npz`` (data only, `gapmap._checkpoint`: what was added since the last
checkpoint appended to ``checkpoint/mapper.chunks``, then the head) and the partial tables are rewritten, each by a
temporary file and an atomic rename, so a killed run (``kill -9`` too) leaves the last checkpoint and consistent tables
(``report.json``: ``"complete": false``). Signals are deferred to the next safe point (`gapmap._interrupt`): a frame
boundary (a checkpoint never holds a half-mapped frame), before the final correction (the same, every frame saved),
before the mosaic and before ``events.npz`` (the last checkpoint is kept); once the final tables are being written
the run finishes them. ``resume=True`` reloads the checkpoint, checks that the input (names and sizes, then each
re-read frame's digest: `gapmap._input_digest`) and settings are the same, skips the frames already mapped and
continues: the mapper is deterministic, so the result equals an uninterrupted run's. ``"complete": true`` only when every selected frame is in the map or listed in
``skipped_frames`` with its reason.

The output folder follows `gapmap._outdir` (manifest, lock; ``--resume`` only into a gapmap run of the same
input and settings, ``--force`` only over files gapmap wrote; the match cache in ``OUT/cache`` is kept, it is
valid for any run with the same front-end settings). Settings (`gapmap._schema.validate`), input and the output
folder are checked before anything is written; a run that fails before its first checkpoint leaves the folder as
it found it. Write failures are one line (``cannot write PATH: reason``) and keep the last checkpoint.

Test hook stages (`gapmap._interrupt.pause_point`): ``start`` (the CLI, before the command), ``frame`` (a frame
mapped, before its boundary's signal check), ``append:mapper.chunks`` (a checkpoint's chunk appended, its head not
yet written), ``replace:NAME`` (a data file's temporary file written, before its rename: ``mapper.npz`` is the
checkpoint's head, written in a thread during the frames), ``finish`` (before the final correction), ``mosaic``,
``tile`` (each mosaic tile: the rendering stops at the next), ``events``, then ``write:NAME`` before each of
``trajectory.csv``, ``pairs.csv``, ``report.json`` and the final ``checkpoint``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from ._cache import MatchCache
from ._checkpoint import CHECKPOINT, CHUNKS, EVENTS, LEGACY_FILES, legacy_files, write_events
from ._config import Config
from ._errors import InputError
from ._input_digest import MappedFrames, check_resumed, frame_digest, note_missing, pixels_digest
from ._interrupt import Interrupted, deferred_signals, pause_point, stoppable
from ._keyframes import stride_video, tracking_image
from ._mapper import OnlineMapper
from ._records import MapResult
# the progress on disk (checkpoint, partial tables); input_frames and write_outputs are API here
from ._run_progress import Progress, input_frames, load_checkpoint, write_outputs  # noqa: F401
from ._outdir import OutputFolder, note, temporaries, writing
from ._schema import validate
from ._survey_checks import check_frame_size, check_survey_memory  # noqa: F401  (API)
from .io import render_mosaic, render_trajectory
from .io._sources import RECORDED, FrameReader, live_setting, open_source

OUTPUT_FILES = ("trajectory.csv", "pairs.csv", "report.json", "mosaic.png", "mosaic.pgw", "seams.png", "flatfield.png",
                "coverage.png", "coverage.pgw", "trajectory.png", EVENTS, "metrics.json",
                # the tiled full-resolution mosaic (mosaic.tiled): pyramidal TIFF + world file, Deep Zoom + viewer
                "mosaic.tif", "mosaic.tfw", "mosaic.dzi", "mosaic_files", "mosaic.html",
                RECORDED)  # a live input's mapped frames (`gapmap.io._sources`)
# what `--force` may remove (the match cache stays: still valid), the pickles of an older gapmap included
RUN_FILES = (*OUTPUT_FILES, CHECKPOINT.as_posix(), CHUNKS.as_posix(), *LEGACY_FILES)
# what a run claims in its folder's manifest (`gapmap._outdir.OutputFolder.claim`) before writing it
_TABLES = (CHECKPOINT.as_posix(), CHUNKS.as_posix(), "trajectory.csv", "pairs.csv", "report.json", "metrics.json")
_PICTURES = ("mosaic.png", "mosaic.pgw", "seams.png", "flatfield.png", "coverage.png", "coverage.pgw", "trajectory.png",
             "mosaic.tif", "mosaic.tfw", "mosaic.dzi", "mosaic_files", "mosaic.html")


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
    if jax.default_backend() == "cpu":  # XLA's GPU caches put their paths in the key: a moved cache would miss
        jax.config.update("jax_persistent_cache_enable_xla_caches", "")
    return Path(d)


_warn = note  # a warning reaches stderr under --quiet too (it is not progress)


def prepare_out_dir(out_dir: str | Path, resume: bool = False, force: bool = False, kind: str = "folder",
                    settings: dict | None = None) -> Path:
    """Check and create ``out_dir`` for a command that writes several runs into it (``demo``): the rules of
    `gapmap._outdir.OutputFolder` (fresh, or ``force`` on a folder gapmap wrote), its lock released at once."""
    folder = OutputFolder(out_dir, kind, settings or {}, OUTPUT_FILES, resume=resume, force=force)
    folder.release()
    return folder.path


def render_outputs(out: Path, source, result: MapResult, cfg: Config, quiet: bool = False,
                   title: str | None = None, digests: dict | None = None, kept=None) -> dict:
    """``mosaic.png`` (frames re-read from ``source``; ``digests``: name -> `frame_digest` as mapped, a frame that
    no longer matches is not drawn; ``kept``: a `FrameSpool` of frames kept while mapping, `FrameReader.replay`
    leaves them out of ``source``) and ``trajectory.png``; returns the mosaic info, ``missing``: the mapped frames
    not drawn (`gapmap._input_digest.MappedFrames`)."""
    frames = MappedFrames(source, result.names, digests, kept=() if kept is None else kept.names.values())
    m = cfg["mosaic"]
    info = render_mosaic(out / "mosaic.png", result.params, result.image_size, iter(frames), config=m, kept=kept)
    info["missing"] = frames.missing()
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
            # every section that changes the result (run.*, mosaic.* and a live input's live.* do not: a resume
            # may change them)
            "config": json.loads(json.dumps({k: v for k, v in cfg.items() if k not in ("run", "mosaic", "live")})),
            "seed": int(seed), "every": int(every),
            "start": None if start is None else str(start), "end": None if end is None else str(end),
            } | _calibration_setting(source) | _topic_setting(source) | live_setting(source)


def _progress(total: int | None, initial: int, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=quiet, unit="frame", file=sys.stderr, dynamic_ncols=True,
                desc="mapping", leave=True)


def run_mapping(input, out_dir, cfg: Config, *, cache_dir=None, seed: int = 0, resume: bool = False,
                force: bool = False, quiet: bool = True, every: int = 1, start=None, end=None,
                render: bool = True, stop_after: int | None = None, calibration=None, topic: str | None = None,
                camera_info: str | bool | None = None, watch=None, follow: bool = False,
                realtime: bool = False) -> dict:
    """Map ``input`` (folder, glob, video or ROS bag) online into ``out_dir``; returns the report (``report.json``).

    ``calibration``: a `gapmap.io.Calibration` or its file: every frame is undistorted as it is read (INTERFACE.md,
    Geometry); the manifest records it, so ``resume`` with another calibration is refused. ``topic`` /
    ``camera_info``: a ROS bag's image topic and CameraInfo topic (`gapmap.io.open_frames`; the camera_info's
    calibration serves when no ``calibration`` is given). ``follow``, ``realtime``: a folder still being written
    into, a video read at its frame rate; a camera, stream or pipeline is named by ``input`` (`gapmap.io._sources`:
    a live input ends on its own, or on SIGINT / SIGTERM with the final correction and every output; ``resume``
    keeps the map and goes on with what arrives next).

    ``cache_dir``: the match cache (default ``out_dir/cache``; ``run.cache = false`` disables it).
    ``stop_after``: map at most this many new frames, checkpoint and return (``"complete": false``), for
    tests of ``resume`` and for mapping a long survey in sessions.
    ``watch(mapper, source)``: called once the mapper exists, before the first frame, e.g. to
    `OnlineMapper.subscribe` to its map updates (``gapmap run --live`` does, `gapmap.live`).

    Order: settings, input and output folder are checked before anything is written (`gapmap._outdir`);
    SIGINT / SIGTERM stop at the next safe point (module docstring: a frame boundary or the final correction with a
    checkpoint, the mosaic or ``events.npz`` with the last one kept), then raise `Interrupted`; a write failure is
    one `GapmapError` line and keeps the last checkpoint.
    """
    t_wall = time.perf_counter()
    validate(cfg)
    every_n = int(cfg["run"]["checkpoint_every"])
    source = open_source(input, cfg, follow=follow, realtime=realtime, every=every, start=start, end=end,
                         calibration=calibration, topic=topic, camera_info=camera_info)  # before OUT is touched
    check_frame_size(source)
    stride_video(source, cfg, every)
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
                       t_wall=t_wall, watch=watch)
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


def _map(source, folder: OutputFolder, closing: ExitStack, cfg: Config, settings: dict, signals, *, cache_dir,
         seed, resume, quiet, render, stop_after, every_n, t_wall, watch=None) -> dict:
    """The body of `run_mapping` once the folder is ours (locked, manifest written); ``closing`` closes the match
    cache when the run ends (its write-ahead log merged: the folder does not change after gapmap exits). Every
    file is claimed in the manifest before it is written (`OutputFolder.claim`)."""
    out = folder.path
    _remove_stale_temporaries(out)
    t_read = time.perf_counter()
    ckpt, log = load_checkpoint(out, settings) if resume else (None, None)
    t_read = time.perf_counter() - t_read
    if ckpt is not None and ckpt.get("complete") and _report_complete(out) and not getattr(source, "live", False):
        if not quiet:
            print(f"gapmap: the run in {out} is already complete (its checkpoint of {ckpt['mapper']['n']} frames "
                  f"read in {t_read:.2f} s)", file=sys.stderr)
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
    progress = Progress(out, settings, mapper, source, t_wall)
    progress.feed.track_every = source.every // int(settings["every"])  # `stride_video`'s factor
    if progress.feed.enabled and getattr(source, "calibration", None) is not None and hasattr(source, "prepare_with"):
        source.prepare_with(tracking_image(cfg), pixels_digest)  # in the reader: a tracked frame stays distorted
    reader = FrameReader.for_run(source, cfg, signals)  # decodes ahead; a live input's drop policy
    progress.counts = reader.counts
    if ckpt is not None:
        progress.restore(ckpt, log, t_read)  # a state the mapper refuses: one line, the folder as it was
        reader.continue_after(progress.frames, progress.seen, ckpt.get("input_counts"))
        mapper.finished = mapper.finished and reader.replays  # a live run's end is where the next one goes on
    folder.claim(*_TABLES)
    reader.record_into(folder)
    if render and cfg["mosaic"]["keep_frames"] and progress.feed.enabled:
        reader.keep_for_mosaic()  # a video's few keyframes: the video is not decoded again for its mosaic
        if reader.kept is not None:
            closing.callback(reader.kept.close)
    if watch is not None:
        watch(mapper, reader)  # the reader counts a live input's drops, and reads a resumed run's frames again
    done, seen, rejected, mapped = progress.consumed, progress.seen, progress.rejected, progress.frames
    done = done if reader.replays else 0  # a live input goes on with what arrives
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
    pushed: dict[str, tuple] = {}  # (digest, frame) of the frames the feed holds, until they settle

    def settle(frames) -> bool:
        """Record the frames the feed settled (mapped, tracked or refused); whether one was mapped."""
        nonlocal new
        r = None
        for s in frames:
            seen.append(s.name)  # after the frame: a checkpoint never counts a frame it does not hold
            digest, fr = pushed.pop(s.name, ("", None))
            progress.digests.append(digest)
            if s.fate == "rejected":
                rejected.append((s.name, s.reason))
                _warn(f"skipped frame {s.name}: {s.reason}")
            if s.report is not None:
                r = s.report
                mapped.append((s.index, s.time_s))
                if fr is not None:
                    reader.mapped(fr, len(mapped) - 1)
                new += 1
        if r is not None and not quiet:
            bar.set_postfix(flag=r.flag, pairs=mapper.counts["successfully_matched_pairs"],
                            ms=f"{r.latency_s * 1e3:.0f}", refresh=False)
        return r is not None
    try:
        for fr in reader:
            warn_skipped()
            consumed += 1
            if consumed <= done:  # mapped before the checkpoint
                if fr.name != seen[consumed - 1]:
                    raise InputError(f"--resume: frame {fr.name} is not where the checkpoint expects it; the input "
                                     "changed (use --force to start over)")
                check_resumed(progress.recorded, consumed - 1, source, fr)
                continue
            pushed[fr.name] = (frame_digest(source, fr), fr)  # now: a tracked frame's image is gone when it settles
            r = settle(progress.feed.push(fr))
            bar.update(1)
            pause_point("frame")
            if signals.requested is not None and not reader.end_on_signal(signals):
                stop_here()
                if mapper.n:
                    print(f"gapmap: interrupted; progress saved in {out} (continue with --resume)", file=sys.stderr)
                raise Interrupted(signals.requested, saved=True, told=bool(mapper.n))
            if stop_after is not None and new >= stop_after:
                return stop_here()
            # input frames read, not states: a video's keyframes are a few of its frames (`gapmap._keyframes`);
            # a checkpoint holds the settled frames and the resume replays those the feed held
            if consumed % every_n == 0 and mapper.n and progress.due():
                progress.in_background()
        settle(progress.feed.flush())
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
    if getattr(source, "ended", None):
        print(f"gapmap: {source.description}: {source.ended}; mapping the {len(seen)} frames that arrived",
              file=sys.stderr)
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
    accounted = len(result.names) + len(rejected) + progress.feed.unmapped == len(seen) and (
        total is None or len(seen) + len(source.skipped) + reader.dropped == total)
    if not accounted:
        _warn(f"{len(seen) + len(source.skipped)} frames read, {len(result.names)} mapped and "
              f"{len(rejected) + len(source.skipped)} skipped: the run is not complete")
    rep = progress.report(accounted)
    if render:
        stop_point("mosaic")
        folder.claim(*_PICTURES)
        t = time.perf_counter()
        # a live input's frames are re-read from OUT/frames, not as received: no digest to compare
        digests = None if getattr(source, "live", False) else dict(zip(seen, progress.digests))
        try:
            with stoppable():  # a signal stops the rendering at its next tile or frame
                info = render_outputs(out, reader.replay(result.names), result, cfg, quiet=quiet, digests=digests,
                                      kept=reader.kept)
        except Interrupted as e:
            print(f"gapmap: interrupted; the last checkpoint is kept in {out} (continue with --resume)", file=sys.stderr)
            raise Interrupted(e.signum, told=True) from None
        rep["render_s"] = time.perf_counter() - t
        rep["mosaic"] = info["report"]  # size, scale, warning, origin, world_file (= mosaic.pgw), method, ...
        note_missing(rep, info["missing"], _warn)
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
