"""The settings schema: the declared type and valid range of every key of ``gapmap/data/default.toml``.

One table, ``SCHEMA``, keyed by ``"section.key"``; `validate` checks a config against it in one pass before
any work (the commands call it through `gapmap._config.load_config`, `run_mapping` once more for API callers).
A bad value is a `ConfigError` of one line that names the key and the range. Every float, declared or not,
must be finite: a NaN compares false with every threshold and silently switches a test off.

Ranges are what the code can use, not what is sensible: they stop NaN/inf, negative sizes and sizes whose
arrays cannot be allocated (``search.subset_size = 1e9`` asked for 29.8 GiB). Sizes that only fail together
(the filter's square-root factor, the mosaic canvas) are checked against the machine's memory by
`check_memory`. ``tests/test_schema.py`` asserts that every default key has an entry here.
"""

from __future__ import annotations

import math
import os
from typing import Any, Callable, NamedTuple

from ._errors import ConfigError

INF = math.inf


class Spec(NamedTuple):
    """``kind``: ``int | float | bool | str | list``; ``lo``/``hi``: inclusive bounds (``lo_open``: ``> lo``);
    ``choices``: allowed texts (a callable for lists owned elsewhere); ``item``: element kind of a list,
    ``length``: its exact length (None: 1 to ``max_length``). List bounds apply to every element."""

    kind: type
    lo: float = -INF
    hi: float = INF
    lo_open: bool = False
    choices: tuple[str, ...] | Callable[[], tuple[str, ...]] | None = None
    item: type | None = None
    length: int | None = None
    max_length: int = 64


def I(lo: float = -INF, hi: float = INF) -> Spec:  # noqa: E743 - short names keep the table readable
    """A whole number in ``[lo, hi]``."""
    return Spec(int, lo, hi)


def F(lo: float = -INF, hi: float = INF, lo_open: bool = False) -> Spec:
    """A finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    return Spec(float, lo, hi, lo_open)


def B() -> Spec:
    """true or false."""
    return Spec(bool)


def S(*choices: str) -> Spec:
    """Text; one of ``choices`` when given."""
    return Spec(str, choices=choices or None)


def L(item: type, lo: float = -INF, hi: float = INF, length: int | None = None, lo_open: bool = False,
      max_length: int = 64) -> Spec:
    """A list of ``item`` numbers, each in the range."""
    return Spec(list, lo, hi, lo_open, None, item, length, max_length)


def _backends() -> tuple[str, ...]:
    from .features._extract import BACKENDS  # the front end owns the list (it grows there)

    return tuple(BACKENDS)


SCHEMA: dict[str, Spec] = {
    # [frontend]
    "frontend.backend": Spec(str, choices=_backends),
    "frontend.process_width": I(16, 8192),
    "frontend.process_height": I(16, 8192),
    "frontend.max_features": I(8, 100_000),
    "frontend.illumination_sigma_proc_px": F(0, 1000),
    "frontend.clahe": B(),
    "frontend.clahe_clip": F(0, 100, lo_open=True),
    "frontend.clahe_tiles": I(1, 64),
    "frontend.orb_fast_threshold": I(1, 255),
    "frontend.orb_edge_threshold": I(1, 256),
    "frontend.orb_scale_factor": F(1, 4, lo_open=True),
    "frontend.orb_levels": I(1, 16),
    "frontend.akaze_threshold": F(0, 1, lo_open=True),
    "frontend.sift_contrast_threshold": F(0, 1, lo_open=True),
    "frontend.surf_hessian_threshold": F(0, 1e6),
    "frontend.surf_octaves": I(1, 6),
    "frontend.surf_refine": B(),
    "frontend.surf_upright": B(),
    "frontend.ldb_levels": L(int, 1, 16, max_length=8),
    "frontend.ldb_bits": I(0, 100_000),
    "frontend.ldb_seed": I(0, 2**32 - 1),
    "frontend.ldb_patch_sigmas": F(1, 200),
    "frontend.ldb_patch_samples": I(4, 256),
    "frontend.kornia_device": S("auto", "cpu", "cuda"),
    "frontend.kornia_threads": I(0, 1024),
    # [matching]
    "matching.ratio": F(0, 1, lo_open=True),
    "matching.msac_threshold_proc_px": F(0, 1000, lo_open=True),
    "matching.msac_iterations": I(1, 1_000_000),
    "matching.min_inliers": I(2, 100_000),
    "matching.min_inlier_ratio": F(0, 1),
    "matching.min_spread_frac": F(0, 1),
    "matching.max_scale_change": F(1, 1000),
    "matching.pixel_noise_std_proc_px": F(0, 1000, lo_open=True),
    "matching.mutual": B(),
    "matching.max_corner_std_proc_px": F(0, 1000),
    "matching.guided_radius_proc_px": F(0, 100),
    "matching.guided_min_seed_inliers": I(3, 100_000),
    "matching.guided_distance_factor": F(1, 100),
    "matching.prior_max_radius_proc_px": F(0, 1000),
    "matching.prior_min_inliers": I(3, 100_000),
    "loop.prior_guided": B(),
    "search.similarity_max_descriptors": I(0, 100_000),
    # [loop]: the second-chance path (features/_loop.py)
    "loop.second_chance": B(),
    "loop.max_second_chances": I(0, 100),
    "loop.defer_frames": I(0, 1000),
    "loop.backend": Spec(str, choices=_backends),
    "loop.max_features": I(8, 100_000),
    "loop.sift_contrast_threshold": F(0, 1, lo_open=True),
    "loop.ratio": F(0, 1, lo_open=True),
    "loop.mutual": B(),
    "loop.msac_iterations": I(1, 1_000_000),
    "loop.min_inliers": I(2, 100_000),
    "loop.min_inlier_ratio": F(0, 1),
    "loop.cache_frames": I(1, 1_000_000),
    "loop.guided_radius_proc_px": F(0, 100),
    "loop.guided_min_seed_inliers": I(3, 100_000),
    "loop.guided_distance_factor": F(1, 100),
    "loop.max_corner_std_proc_px": F(0, 1000),
    "loop.photometric_refine": B(),
    "loop.photometric_local_sigma_proc_px": F(0, 1000),
    "loop.photometric_min_ncc": F(-1, 1),
    "loop.photometric_max_move_sigma": F(0, 1000),
    "loop.photometric_move_floor_proc_px": F(0, 1000),
    "loop.max_corner_std_unrefined_proc_px": F(0, 1000),
    # [search]
    "search.overlap_threshold": F(0, 1),
    "search.subset_size": I(0, 100),
    "search.similarity_ratio": F(0, 1, lo_open=True),
    "search.similarity_min_matches": I(1, 100_000),
    "search.similarity_max_candidates": I(1, 10_000),
    "search.similarity_index": S("exhaustive", "ivf", "auto"),
    "search.index_exhaustive_below": I(0, 10**9),
    "search.index_words": I(2, 1 << 20),
    "search.index_train_frames": I(1, 10**6),
    "search.index_probes": I(1, 1 << 20),
    "search.index_max_distance_frac": F(0, 1),
    "search.index_shortlist": I(1, 10**6),
    "search.index_expand_top": I(0, 10**6),
    "search.index_expand_by": S("votes", "counts"),
    "search.index_expand_radius": I(0, 1000),
    "search.index_recent": I(0, 10**6),
    "search.index_max_descriptors": I(0, 100_000),
    "search.index_min_votes": I(1, 100_000),
    "search.spatial_chi2": F(0, 1e6, lo_open=True),
    "search.spatial_radius_frac": F(0, 1000, lo_open=True),
    "search.overlap_grid": I(2, 200),
    "search.omi_R_std": L(float, 0, 1e9, length=4, lo_open=True),
    # [filter]
    "filter.backend": S("auto", "dense_ekf", "active_set"),
    "filter.sparse_above_frames": I(2, 10_000_000),
    "filter.active_frames": I(2, 8192),  # (4 n)^2 float64 held: 2 GiB at 8192
    "filter.initial_capacity": I(2, 65_536),
    "filter.generic_mean": L(float, -1e9, 1e9, length=4),
    "filter.generic_std": L(float, 0, 1e9, length=4, lo_open=True),
    "filter.virtual_std": L(float, 0, 1e9, length=4, lo_open=True),
    "filter.max_observations_per_frame": I(1, 1000),
    "filter.iterations": I(1, 100),
    "filter.sqrt_jitter": F(0, 1),
    # [correction]
    "correction.max_steps": I(1, 100_000),
    "correction.rtol": F(0, 1),
    "correction.atol": F(0, 1e6),
    "correction.solver": S("sparse", "optimistix"),
    "correction.corner_noise_px": F(0, 1e6, lo_open=True),
    "correction.cost": S("paper", "weighted"),
    "correction.robust_loss": S("none", "huber", "cauchy"),
    "correction.robust_scale": F(0, 1e6, lo_open=True),
    "correction.skip_isolated": B(),
    "correction.refresh_frames": I(0, 10**9),
    # [mosaic]
    "mosaic.max_pixels": I(10_000, 10**12),
    "mosaic.blend": B(),
    "mosaic.method": S("multiband", "nearest", "feather", "last_on_top"),
    "mosaic.illumination": S("overlaps", "affine", "multiplicative", "none"),
    "mosaic.frame_gain": B(),
    "mosaic.bands": I(1, 10),
    "mosaic.tile_px": I(16, 65536),
    "mosaic.memory_mb": I(1, 10**7),
    "mosaic.pictures": B(),
    "mosaic.tiled": S("auto", "off", "tiff", "dzi", "both"),
    "mosaic.tiled_compression": S("jpeg", "deflate"),
    "mosaic.tiled_max_pixels": I(10_000, 10**13),
    # [run]
    "run.cache": B(),
    "run.checkpoint_every": I(1, 10**9),
    "run.jit_cache": B(),
    "run.jit_cache_dir": S(),
    # [simulate]
    "simulate.texture_scale": F(0.05, 20),
    "simulate.jump_diagonals": F(0, 100),
    "simulate.margin_px": I(0, 100_000),
    "simulate.motion_blur_px": I(1, 1001),
    "simulate.low_texture_sigma_px": F(0, 1000),
    "simulate.low_texture_contrast": F(0, 1),
    "simulate.vignetting": F(0, 1),
    "simulate.colour_gain_bgr": L(float, 0, 10, length=3),
    "simulate.haze_bgr": L(float, 0, 1, length=3),
    "simulate.haze": F(0, 1),
    "simulate.noise_std": F(0, 255),
    "simulate.blur_sigma_px": F(0, 100),
    "simulate.png_compression": I(0, 9),
    "simulate.overview_max_px": I(16, 100_000),
    "simulate.tile_texture_above_mpx": F(0, 1e6),
    "simulate.texture_tile_px": I(256, 16384),
    # [sweep]
    "sweep.workers": I(0, 4096),
    "sweep.plots": B(),
    "sweep.seeds": S(),
    # [tune]
    "tune.objective": S("truth", "nll", "auto"),
    "tune.params": S(),
    "tune.steps": I(0, 1_000_000),
    "tune.learning_rate": F(0, 100, lo_open=True),
    "tune.max_log_change": F(0, 50, lo_open=True),
    "tune.target": S("online", "final"),
    "tune.select": S("auto", "training", "validation"),
    "tune.prior": F(0, 1e6),
    "tune.observation_scale": L(float, 0, 1e6, length=4, lo_open=True),
    # [offline]
    "offline.workers": I(1, 4096),
    "offline.chunk_pairs": I(1, 10**7),
    "offline.similarity_min_matches": I(1, 100_000),
    "offline.min_predicted_overlap": F(0, 1),
    "offline.refine_rounds": I(0, 100),
}


def _fmt(x: float) -> str:
    if x == int(x) and abs(x) < 1e15:
        return f"{int(x):_}" if abs(x) >= 100_000 else str(int(x))
    return f"{x:g}"


def describe(spec: Spec) -> str:
    """The range in words, e.g. ``a number in (0, 1]``, ``a whole number in [1, 100]``."""
    if spec.kind is bool:
        return "true or false"
    if spec.kind is str:
        choices = spec.choices() if callable(spec.choices) else spec.choices
        return "one of " + ", ".join(repr(c) for c in choices) if choices else "text"
    item = spec.item if spec.kind is list else spec.kind
    what = "whole number" if item is int else "finite number"
    lo, hi = spec.lo, spec.hi
    if lo == -INF and hi == INF:
        rng = ""
    elif hi == INF:
        rng = f" {'>' if spec.lo_open else '>='} {_fmt(lo)}"
    elif lo == -INF:
        rng = f" <= {_fmt(hi)}"
    else:
        rng = f" in {'(' if spec.lo_open else '['}{_fmt(lo)}, {_fmt(hi)}]"
    if spec.kind is list:
        n = f"{spec.length}" if spec.length else f"1 to {spec.max_length}"
        return f"a list of {n} {what}s, each{rng}"
    return f"a {what}{rng}"


def _number_ok(v: Any, item: type, spec: Spec) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    if item is int and not isinstance(v, int):
        return False
    if isinstance(v, float) and not math.isfinite(v):
        return False
    return (v > spec.lo if spec.lo_open else v >= spec.lo) and v <= spec.hi


def check_value(key: str, value: Any, spec: Spec | None) -> None:
    """Raise a one-line `ConfigError` unless ``value`` fits ``spec`` (without a spec: floats must be finite)."""
    if spec is None:
        vals = value if isinstance(value, list) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in vals):
            raise ConfigError(f"{key} must be a finite number, got {value!r}")
        return
    ok: bool
    if spec.kind is bool:
        ok = isinstance(value, bool)
    elif spec.kind is str:
        choices = spec.choices() if callable(spec.choices) else spec.choices
        ok = isinstance(value, str) and (not choices or value in choices)
    elif spec.kind is list:
        ok = (isinstance(value, list) and 1 <= len(value) <= spec.max_length
              and (spec.length is None or len(value) == spec.length)
              and all(_number_ok(v, spec.item or float, spec) for v in value))
    else:
        ok = _number_ok(value, spec.kind, spec)
    if not ok:
        raise ConfigError(f"{key} must be {describe(spec)}, got {value!r}")


def physical_memory() -> int:
    """Bytes of RAM of this machine (a large number where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 1 << 50


# Bytes per mosaic canvas pixel at most: BGR uint8 canvas, a coverage mask and (blend) float32 sums + weight.
_MOSAIC_BYTES_PER_PX = 20


def check_memory(cfg: dict, memory: int | None = None) -> None:
    """Refuse sizes whose first allocation cannot fit in ``memory`` (default: this machine's RAM)."""
    memory = physical_memory() if memory is None else memory
    limit = 0.8 * memory
    gib = 1 << 30
    needs = []
    f = cfg.get("filter", {})
    if "initial_capacity" in f:  # the square-root factor S (4C x 4C float64), a working copy in the update
        cap = int(f["initial_capacity"])
        needs.append(("filter.initial_capacity", 2 * (4 * cap) ** 2 * 8))
    s = cfg.get("search", {})
    if "subset_size" in s and "initial_capacity" in f:  # stacked update rows: K x 4 x 4C
        k = max(int(s["subset_size"]) + 1, int(f.get("max_observations_per_frame", 1)))
        needs.append(("search.subset_size", k * 4 * 4 * int(f["initial_capacity"]) * 8 * 4))
    m = cfg.get("mosaic", {})
    if "max_pixels" in m:
        needs.append(("mosaic.max_pixels", int(m["max_pixels"]) * _MOSAIC_BYTES_PER_PX))
    for key, need in needs:
        if need > limit:
            raise ConfigError(f"{key} = {cfg[key.split('.')[0]][key.split('.')[1]]} needs about {need / gib:.1f} GiB "
                              f"of memory, more than this machine's {memory / gib:.1f} GiB allows")


def validate(cfg: dict, keys: list[str] | None = None) -> dict:
    """Check ``cfg`` (every key, or only ``keys`` given as ``"section.key"``) against `SCHEMA`; returns it.

    Sections / keys not in the schema (a section a caller added) get the finite-float check only.
    """
    if keys is None:
        keys = [f"{s}.{k}" for s, sec in cfg.items() if isinstance(sec, dict) for k in sec]
    for key in keys:
        section, name = key.split(".", 1)
        check_value(key, cfg[section][name], SCHEMA.get(key))
    check_memory(cfg)
    return cfg
