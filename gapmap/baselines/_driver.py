"""The one driver of ``gapmap baseline METHOD INPUT --out OUT_DIR`` (`run_baseline`) and its in-memory core
(`run_method`): the same checks, output-folder rules, match cache and writers as ``gapmap run``
(`gapmap._run`), plus each method's own files (``correspondences.npz``, ``similarity.npy`` / ``.png``)."""

from __future__ import annotations

import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from .._cache import CachedFrontEnd, MatchCache
from .._config import Config
from .._errors import ConfigError
from ..evaluation import CORRESPONDENCES, save_correspondences
from ._method import Baseline, Outcome
from ._similarity import plot_similarity_matrix


def get_method(name: str) -> Baseline:
    """The registered method ``name`` (`gapmap.baselines.METHODS`); an unknown one is a `ConfigError`."""
    from . import METHODS

    if name not in METHODS:
        raise ConfigError(f"unknown baseline {name!r} (choose from {', '.join(METHODS)})")
    return METHODS[name]


def run_method(method: str, source, cfg: Config, *, cache: MatchCache | str | None = None, seed: int = 0,
               workers: int | None = None) -> Outcome:
    """Run ``method`` on a `FrameSource` in memory (no output folder): its `Outcome`."""
    m = get_method(method)
    m.check(cfg, workers)
    if cache is not None and not isinstance(cache, MatchCache):
        cache = MatchCache(cache)
    return m.run(source, cfg, CachedFrontEnd(cfg, cache, seed=seed), workers)


class _Announced:
    """The frames of ``source``, each counted on ``bar``, and the frames the source skips warned as they go;
    ``where``: frame name -> ``(Frame.index, Frame.time_s)`` of every frame yielded (the methods number the frames
    they keep 0..N-1; the files carry the input's indices, as `run_mapping`'s)."""

    def __init__(self, source, bar):
        self.source, self.bar = source, bar
        self.where: dict[str, tuple[int, float | None]] = {}

    @property
    def skipped(self):
        return self.source.skipped

    def __iter__(self):
        from .._run import _warn

        warned = 0
        for fr in self.source:
            for name, reason in self.source.skipped[warned:]:
                _warn(f"skipped frame {name}: {reason}")
            warned = len(self.source.skipped)
            self.bar.update(1)
            self.where[fr.name] = (int(fr.index), getattr(fr, "time_s", None))
            yield fr


def run_baseline(method: str, input, out_dir, cfg: Config, *, cache_dir=None, seed: int = 0, force: bool = False,
                 quiet: bool = True, every: int = 1, start=None, end=None, render: bool = True,
                 workers: int | None = None, calibration=None, topic: str | None = None,
                 camera_info: str | bool | None = None) -> dict:
    """Run the comparison method ``method`` on ``input`` and write what `run_mapping` writes, plus the method's
    own files; the same checks first, the same output-folder rules (``calibration``: frames undistorted first, as
    `run_mapping`'s; ``topic`` / ``camera_info``: a ROS bag's, `gapmap.io.open_frames`). Returns the report (also ``report.json``)."""
    from .._outdir import OutputFolder, writing
    from .._run import OUTPUT_FILES, _settings, check_frame_size
    from .._schema import validate
    from ..io import open_frames

    m = get_method(method)
    t_wall = time.perf_counter()
    validate(cfg)
    source = open_frames(input, every=every, start=start, end=end,  # bad input fails before OUT is touched
                         calibration=calibration, topic=topic, camera_info=camera_info)
    check_frame_size(source)
    m.check(cfg, workers)
    settings = _settings(input, cfg, seed, every, start, end, source)
    folder = OutputFolder(out_dir, f"baseline:{method}", settings, (*OUTPUT_FILES, *m.files), force=force)
    try:
        with writing(str(folder.path)), ExitStack() as closing:
            return _outputs(m, source, folder.path, closing, cfg, cache_dir=cache_dir, seed=seed, quiet=quiet,
                            input=input, render=render, workers=workers, t_wall=t_wall)
    except BaseException:
        folder.restore()  # a baseline has no checkpoint: a failed one leaves a fresh folder as it was
        raise
    finally:
        folder.release()


def _outputs(m: Baseline, source, out: Path, closing: ExitStack, cfg: Config, *, cache_dir, seed, quiet, input,
             render, workers, t_wall) -> dict:
    from .._compile_log import compilations
    from .._run import _progress, enable_jit_cache, render_outputs, write_outputs

    enable_jit_cache(cfg)
    cache = MatchCache(cache_dir if cache_dir is not None else out / "cache") if cfg["run"]["cache"] else None
    if cache is not None:
        closing.callback(cache.close)  # the write-ahead log merged: the folder does not change after gapmap exits
    frontend = CachedFrontEnd(cfg, cache, seed=seed)
    try:
        total = len(source)
    except TypeError:
        total = None
    bar = _progress(total, 0, quiet)
    c0 = compilations()
    announced = _Announced(source, bar)
    outcome = m.run(announced, cfg, frontend, workers)
    bar.close()
    result = outcome.result
    rep = dict(result.report)
    skipped = [{"name": n, "reason": r} for n, r in source.skipped]
    rep.update(complete=True, method=m.name, input=str(input), camera=source.camera,
               skipped_frames=skipped + rep.pop("rejected_frames", []), jit_compilations=compilations() - c0)
    if outcome.pairs is not None:
        save_correspondences(out / CORRESPONDENCES, result.names, outcome.pairs, result.image_size)
    if outcome.similarity is not None:
        np.save(out / "similarity.npy", outcome.similarity)
        if render:
            plot_similarity_matrix(outcome.similarity, out / "similarity.png")
    if render:
        t = time.perf_counter()
        info = render_outputs(out, source, result, cfg, quiet=quiet, title=f"{m.name}: {len(result.names)} frames")
        rep["render_s"] = time.perf_counter() - t
        rep["mosaic"] = info["report"]  # size, scale, warning, origin, world_file (= mosaic.pgw), method, ...
    rep["wall_s"] = time.perf_counter() - t_wall
    write_outputs(out, result, rep, [announced.where[n] for n in result.names])
    return rep
