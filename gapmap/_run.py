"""The driver: `run_mapping` maps a `FrameSource` with the `OnlineMapper` and writes the outputs of INTERFACE.md.

Output folder ``OUT``: ``trajectory.csv`` (``frame, filename, s, theta, tx, ty``, then ``std_s, std_theta,
std_tx, std_ty, component``), ``pairs.csv``, ``report.json``, ``mosaic.png``, ``trajectory.png``, ``events.pkl``
(the mapper's replay log, pickled), ``cache/`` (the match cache, unless ``--cache-dir``) and ``checkpoint/``.

Crash safety: every ``run.checkpoint_every`` mapped frames (and on Ctrl-C, and at the end) the mapper state is
pickled to ``OUT/checkpoint/mapper.pkl`` and the partial tables are rewritten, each by a temporary file and an
atomic rename, so a killed run leaves the last checkpoint and consistent tables (``report.json``: ``"complete":
false``). ``resume=True`` reloads the checkpoint, checks that the input and settings are the same, skips the
frames already mapped and continues: the mapper is deterministic, so the result equals an uninterrupted run's.
An existing non-empty ``OUT`` is an error unless ``resume`` or ``force`` (which rewrites the outputs; the match
cache in ``OUT/cache`` is kept, it is valid for any run with the same front-end settings).
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import threading
import time
from pathlib import Path

import numpy as np

from ._baselines import BASELINES
from ._cache import CachedFrontEnd, MatchCache
from ._config import Config
from ._errors import ConfigError, InputError
from ._mapper import MapResult, OnlineMapper, compilations
from .io import open_frames, render_mosaic, render_trajectory, write_json, write_pairs, write_trajectory

OUTPUT_FILES = ("trajectory.csv", "pairs.csv", "report.json", "mosaic.png", "trajectory.png", "events.pkl",
                "metrics.json")
CHECKPOINT = Path("checkpoint") / "mapper.pkl"
_CHECKPOINT_VERSION = 1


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


def _warn(msg: str) -> None:
    print(f"gapmap: warning: {msg}", file=sys.stderr)


def prepare_out_dir(out_dir: str | Path, resume: bool = False, force: bool = False) -> Path:
    """Create ``out_dir``; refuse a non-empty one unless ``resume`` / ``force`` (force removes old outputs)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path exists and is not a folder: {out}")
    if out.is_dir() and any(out.iterdir()) and not (resume or force):
        raise InputError(f"output folder {out} is not empty: use --resume to continue the run in it or --force "
                         "to overwrite it")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the output folder {out}: {e.strerror}") from None
    if force and not resume:
        for name in OUTPUT_FILES:
            (out / name).unlink(missing_ok=True)
        (out / CHECKPOINT).unlink(missing_ok=True)
    return out


def _atomic_pickle(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class _BackgroundWriter:
    """Runs write jobs one at a time in a thread, so a checkpoint is not a latency spike in the loop.

    Why: at 1000 frames a checkpoint pickles the 4n x 4n square-root factor (128 MB) and the features of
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

    def submit(self, job) -> None:
        self.wait()
        self._thread = threading.Thread(target=self._run, args=(job,), name="gapmap-checkpoint")
        self._thread.start()

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._error is not None:
            e, self._error = self._error, None
            raise e


def write_outputs(out: Path, result: MapResult, report: dict) -> None:
    """``trajectory.csv``, ``pairs.csv``, ``report.json`` (atomic writes)."""
    extra = {}
    if result.std is not None:
        for k, name in enumerate(("std_s", "std_theta", "std_tx", "std_ty")):
            extra[name] = result.std[:, k]
    extra["component"] = np.asarray(result.components, np.int64)
    write_trajectory(out / "trajectory.csv", result.names, result.params, extra)
    write_pairs(out / "pairs.csv", [r._asdict() for r in result.pairs])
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
    info = render_mosaic(out / "mosaic.png", result.params, result.image_size, frames(),
                         max_pixels=int(m["max_pixels"]), blend=bool(m["blend"]))
    if info["warning"] and not quiet:
        _warn(info["warning"])
    render_trajectory(out / "trajectory.png", result.params, result.image_size, result.pairs, result.marginals,
                      result.components, title=title)
    return info


def _settings(input, cfg: Config, seed: int, every: int, start, end) -> dict:
    return {"input": str(Path(os.fspath(input)).resolve()) if Path(os.fspath(input)).exists() else str(input),
            # every section that changes the result (run.* and mosaic.* do not: a resume may change them)
            "config": json.loads(json.dumps({k: v for k, v in cfg.items() if k not in ("run", "mosaic")})),
            "seed": int(seed), "every": int(every),
            "start": None if start is None else str(start), "end": None if end is None else str(end)}


def _progress(total: int | None, initial: int, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, disable=quiet, unit="frame", file=sys.stderr, dynamic_ncols=True,
                desc="mapping", leave=True)


def run_mapping(input, out_dir, cfg: Config, *, cache_dir=None, seed: int = 0, resume: bool = False,
                force: bool = False, quiet: bool = True, every: int = 1, start=None, end=None,
                render: bool = True, stop_after: int | None = None) -> dict:
    """Map ``input`` (folder, glob or video) online into ``out_dir``; returns the report (also ``report.json``).

    ``cache_dir``: the match cache (default ``out_dir/cache``; ``run.cache = false`` disables it).
    ``stop_after``: map at most this many new frames, checkpoint and return (``"complete": false``), for
    tests of ``resume`` and for mapping a long survey in sessions.
    """
    t_wall = time.perf_counter()
    every_n = int(cfg["run"]["checkpoint_every"])
    if every_n < 1:
        raise ConfigError(f"run.checkpoint_every must be at least 1, got {every_n}")
    source = open_frames(input, every=every, start=start, end=end)  # bad input fails before OUT is touched
    settings = _settings(input, cfg, seed, every, start, end)
    out = prepare_out_dir(out_dir, resume=resume, force=force)
    enable_jit_cache(cfg)
    cache = None
    if cfg["run"]["cache"]:
        cache = MatchCache(cache_dir if cache_dir is not None else out / "cache")
    mapper = OnlineMapper(cfg, cache=cache, seed=seed)
    ckpt_path = out / CHECKPOINT
    done, rejected, prior_wall, seen = 0, [], 0.0, []
    if resume and ckpt_path.is_file():
        try:
            with open(ckpt_path, "rb") as f:
                ckpt = pickle.load(f)
        except Exception as e:  # noqa: BLE001 - any unreadable checkpoint is one clear error
            raise InputError(f"cannot read the checkpoint {ckpt_path} ({type(e).__name__}); use --force to "
                             "start over") from None
        if ckpt.get("version") != _CHECKPOINT_VERSION or ckpt.get("settings") != settings:
            raise ConfigError(f"--resume: the run in {out} used another input or other settings; use --force to "
                              "start over, or the same options")
        if ckpt.get("complete") and (out / "report.json").is_file():
            if not quiet:
                print(f"gapmap: the run in {out} is already complete", file=sys.stderr)
            with open(out / "report.json") as f:
                return json.load(f)
        mapper.load_state_dict(ckpt["mapper"])
        done, rejected, prior_wall = int(ckpt["consumed"]), list(ckpt["rejected"]), float(ckpt["wall_s"])
        seen = list(ckpt["seen"])
    c0 = compilations()
    try:
        total = len(source)
    except TypeError:
        total = None
    bar = _progress(total, done, quiet)

    def report(complete: bool) -> dict:
        rep = mapper.report()
        skipped = [{"name": n, "reason": r} for n, r in list(source.skipped) + rejected]
        rep.update(complete=complete, method="proposed", input=settings["input"], skipped_frames=skipped,
                   wall_s=prior_wall + time.perf_counter() - t_wall, jit_compilations_process=compilations() - c0)
        return rep

    def checkpoint(complete: bool) -> None:
        writer.wait()
        _atomic_pickle(ckpt_path, _checkpoint_record(complete))

    def _checkpoint_record(complete: bool) -> dict:
        return {"version": _CHECKPOINT_VERSION, "settings": settings, "consumed": len(seen), "seen": list(seen),
                "rejected": list(rejected), "complete": complete, "mapper": mapper.state_dict(),
                "wall_s": prior_wall + time.perf_counter() - t_wall}

    def checkpoint_in_background() -> None:
        """Checkpoint, then the partial tables (in that order: tables never run ahead of the checkpoint)."""
        record, result, rep = _checkpoint_record(False), mapper.result(), report(False)

        def job():
            _atomic_pickle(ckpt_path, record)
            write_outputs(out, result, rep)

        writer.submit(job)

    writer = _BackgroundWriter()

    consumed = 0
    new = 0  # frames mapped in this session
    try:
        for fr in source:
            consumed += 1
            if consumed <= done:  # mapped before the checkpoint
                if fr.name != seen[consumed - 1]:
                    raise InputError(f"--resume: frame {fr.name} is not where the checkpoint expects it; the input "
                                     "changed (use --force to start over)")
                continue
            seen.append(fr.name)
            try:
                r = mapper.add_frame(fr.image, fr.name)
            except InputError as e:
                rejected.append((fr.name, str(e)))
                bar.update(1)
                continue
            new += 1
            bar.update(1)
            if not quiet:
                bar.set_postfix(flag=r.flag, pairs=mapper.counts["successfully_matched_pairs"],
                                ms=f"{r.latency_s * 1e3:.0f}", refresh=False)
            if stop_after is not None and new >= stop_after:
                checkpoint(False)
                write_outputs(out, mapper.result(), report(False))
                bar.close()
                return report(False)
            if mapper.n % every_n == 0:
                checkpoint_in_background()
    except KeyboardInterrupt:
        bar.close()
        writer.wait()
        if mapper.n:
            checkpoint(False)
            write_outputs(out, mapper.result(), report(False))
            print(f"gapmap: interrupted; progress saved in {out} (continue with --resume)", file=sys.stderr)
        raise
    bar.close()
    writer.wait()
    if mapper.n == 0:
        first = (list(source.skipped) + rejected)[:1]
        raise InputError("no frame could be mapped" + (f" ({first[0][0]}: {first[0][1]})" if first else ""))
    mapper.finish()
    result = mapper.result()
    rep = report(True)
    if render:
        t = time.perf_counter()
        info = render_outputs(out, source, result, cfg, quiet=quiet)
        rep["render_s"] = time.perf_counter() - t
        rep["mosaic"] = {"size": list(info["size"]), "scale": info["scale"], "warning": info["warning"]}
    _atomic_pickle(out / "events.pkl", mapper.events)
    write_outputs(out, result, rep)
    checkpoint(True)
    return rep


def run_baseline(method: str, input, out_dir, cfg: Config, *, cache_dir=None, seed: int = 0, force: bool = False,
                 quiet: bool = True, every: int = 1, start=None, end=None, render: bool = True) -> dict:
    """Run a comparison method of `gapmap._baselines.BASELINES` and write the same outputs as `run_mapping`."""
    if method not in BASELINES:
        raise ConfigError(f"unknown baseline {method!r} (choose from {', '.join(BASELINES)})")
    t_wall = time.perf_counter()
    source = open_frames(input, every=every, start=start, end=end)
    out = prepare_out_dir(out_dir, force=force)
    enable_jit_cache(cfg)
    cache = MatchCache(cache_dir if cache_dir is not None else out / "cache") if cfg["run"]["cache"] else None
    frontend = CachedFrontEnd(cfg, cache, seed=seed)
    try:
        total = len(source)
    except TypeError:
        total = None
    bar = _progress(total, 0, quiet)

    def frames():
        for fr in source:
            bar.update(1)
            yield fr

    c0 = compilations()
    result = BASELINES[method](frames(), cfg, frontend)
    bar.close()
    rep = dict(result.report)
    skipped = [{"name": n, "reason": r} for n, r in source.skipped]
    rep.update(complete=True, method=method, input=str(input),
               skipped_frames=skipped + rep.pop("rejected_frames", []), jit_compilations=compilations() - c0)
    if render:
        info = render_outputs(out, source, result, cfg, quiet=quiet, title=f"{method}: {len(result.names)} frames")
        rep["mosaic"] = {"size": list(info["size"]), "scale": info["scale"], "warning": info["warning"]}
    rep["wall_s"] = time.perf_counter() - t_wall
    write_outputs(out, result, rep)
    return rep
